"""How good a recording's estimate is: the paper's metrics of the estimate against the recording's ground truth.

The estimate is the one the file holds (``maghand estimate`` writes ``extras/estimate`` with its validity in
``valid`` and the input's truth in ``extras/input_pose`` / ``extras/input_valid``; ``maghand live --record``
writes ``extras/estimate``), or one made by the caller. The truth is the exact simulated pose (``pose_true``)
where the file has one, else the recorded pose where it is valid. The errors are maghand.metrics' and the
statistics, tables and names maghand.report's, so a score reads like every other result of the project.
"""

from __future__ import annotations

import numpy as np

from maghand.errors import MaghandError
from maghand.io.recording import HISTORY, Recording, hand_index
from maghand.metrics import per_frame_errors, summary_report
from maghand.pose import FINGERS, POSE_SIZE
from maghand.report import MEASURES, PAPER_MEDIANS, table

#: Which ground truth a score compares with: the exact simulated pose, the recorded one, or the first there is.
TRUTHS = ("auto", "exact", "recorded")
#: The measures of a score's table, in its order (names of maghand.report.MEASURES).
SCORE_MEASURES = ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg")


class ScoreError(MaghandError, ValueError):
    """A recording cannot be scored as asked (no ground truth, no estimate, no frame both hold)."""


def truth_of(rec: Recording, truth: str = "auto", name: str = "recording") -> tuple[np.ndarray, np.ndarray, str]:
    """The ground-truth poses (N, 32), their validity (N,) and what they are (``exact`` or ``recorded``).

    ``recorded`` is the recorded pose where valid: the input's (``extras/input_pose``) in a file that
    ``maghand estimate`` wrote, whose own ``pose`` is the estimate."""
    if truth not in TRUTHS:
        raise ScoreError(f"unknown truth {truth!r}; expected one of {', '.join(TRUTHS)}")
    if truth == "exact" or (truth == "auto" and rec.pose_true is not None):
        if rec.pose_true is None:
            raise ScoreError(f"{name}: no pose_true (only simulated recordings have one); give --truth recorded")
        return rec.pose_true, np.ones(rec.n_frames, bool), "exact"
    if "input_pose" in rec.extras:
        pose = np.asarray(rec.extras["input_pose"], dtype=float)
        valid = np.asarray(rec.extras.get("input_valid", np.isfinite(pose).all(axis=1)), dtype=bool)
    else:
        pose, valid = rec.pose, rec.valid
    valid = valid & np.isfinite(pose).all(axis=1)
    if not valid.any():
        raise ScoreError(f"{name}: no frame has a valid ground-truth pose to score against (field 'valid')")
    return pose, valid, "recorded"


def recorded_estimate(
    rec: Recording, hand: str | None = None, source: str = "recording"
) -> tuple[np.ndarray, np.ndarray] | None:
    """The estimate a recording holds (N, 32) and its validity (N,), or None: ``maghand estimate``'s output (its
    ``valid``), or the adapter's per-frame estimate (of ``hand`` in a two-hand recording, by default the first:
    maghand.io.recording.hand_index; valid where its flag is and finite)."""
    if "estimate" not in rec.extras:
        return None
    k = hand_index(rec, hand, source)
    pose = np.asarray(rec.extras["estimate"], dtype=float)[:, k * POSE_SIZE : (k + 1) * POSE_SIZE]
    finite = np.isfinite(pose).all(axis=1)
    if "input_pose" in rec.extras:  # written by maghand estimate: its valid is the estimate's
        return pose, rec.valid & finite
    if "estimate_valid" not in rec.extras:
        return pose, finite
    flags = np.asarray(rec.extras["estimate_valid"]).reshape(rec.n_frames, -1)[:, k] > 0  # (N, hands)
    return pose, flags & finite


def score(
    estimate: np.ndarray,
    estimate_valid: np.ndarray,
    truth: np.ndarray,
    truth_valid: np.ndarray,
    include_invalid: bool = False,
    history: int = HISTORY,
) -> tuple[dict, np.ndarray, dict]:
    """The score report (maghand.metrics.summary_report, SI units, plus ``frames``: counts), the scored frame
    indices and their per-frame errors: the frames with a valid truth and a valid estimate (or, with
    ``include_invalid``, any finite estimate). ``history``: frames before which a window is incomplete."""
    estimate, truth = np.asarray(estimate, dtype=float), np.asarray(truth, dtype=float)
    finite = np.isfinite(estimate).all(axis=1)
    with_truth = np.asarray(truth_valid, bool)
    chosen = finite if include_invalid else finite & np.asarray(estimate_valid, bool)
    frames = np.flatnonzero(with_truth & chosen)
    if frames.size == 0:
        raise ScoreError(
            f"no frame has both a valid ground truth ({int(with_truth.sum())} frames) and a valid estimate "
            f"({int(chosen.sum())} frames)"
        )
    errors = per_frame_errors(estimate[frames], truth[frames])
    full = frames >= history
    report = summary_report(errors, full if full.any() else np.ones_like(full))
    if not full.any():  # a recording shorter than one window: no frame saw its full history
        report["full_history"] = {}
    report["frames"] = {
        "total": int(len(estimate)),
        "with_truth": int(with_truth.sum()),
        "estimate_valid": int((with_truth & np.asarray(estimate_valid, bool) & finite).sum()),
        "scored": int(frames.size),
    }
    return report, frames, errors


def medians_line(report: dict) -> str:
    """One line of a score's medians: palm position mm, rotation (quaternion distance and degrees), fingers."""

    def show(name: str) -> str:
        return MEASURES[name].show(report[name]["median"])

    return (
        f"median errors over {report['frames']['scored']} frames: palm position {show('palm_position_m')} mm, "
        f"rotation {show('palm_rotation_quat')} (quaternion distance) = {show('palm_rotation_deg')}°, "
        f"finger angles {show('finger_angle_deg')}°"
    )


def tables(report: dict) -> list[str]:
    """A score as Markdown: the measures (median, p90, the paper's median) and the fingers (median, p90, °)."""
    measures = table(
        ["measure", "median", "p90", "median, full history", "paper: median"],
        [
            [
                MEASURES[k].label,
                MEASURES[k].show(report[k]["median"]),
                MEASURES[k].show(report[k]["p90"]),
                MEASURES[k].show(report["full_history"][k]["median"]) if report["full_history"] else None,
                MEASURES[k].show(PAPER_MEDIANS[k]) if k in PAPER_MEDIANS else None,
            ]
            for k in SCORE_MEASURES
        ],
    )
    unit = MEASURES["finger_angle_deg"]
    fingers = table(
        ["finger", f"median ({unit.unit})", f"p90 ({unit.unit})"],
        [
            [
                finger,
                unit.show(report["finger_angle_deg_per_finger"][finger]["median"]),
                unit.show(report["finger_angle_deg_per_finger"][finger]["p90"]),
            ]
            for finger in FINGERS
        ],
    )
    return [*measures, "", *fingers]
