"""Scoring a trained run on an evaluation session and writing its results folder."""

from __future__ import annotations

import io
import json
import logging
import math
from pathlib import Path

import numpy as np
import pandas as pd

from maghand.io import recording
from maghand.io.recording import check_compatible, history_windows
from maghand.layout import CoilArray
from maghand.config import run_kind
from maghand.metrics import per_frame_errors, summary_report
from maghand.report import MEASURES, PAPER_MEDIANS, cells, rounded, table, write_report
from maghand.net.estimator import load
from maghand.pose import FINGER_NAMES
from maghand.forward.hand import HandModel
from maghand.sim.sessions import ensure_paper_data
from maghand.io.outputs import write_text_atomically

log = logging.getLogger("maghand.evaluate")

#: The measures of a run's results table, in its order (maghand.report.MEASURES).
RESULT_MEASURES = ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg")
#: Significant digits of metrics.json and errors.csv: below them, float noise (threads) would change the bytes of
#: a re-scored run on one machine; above them no error is known anyway.
METRICS_DIGITS, ERRORS_DIGITS = 6, 5
#: Float noise between CPUs, which rounding cannot hide (the network's float32 kernels differ between AMD and Intel
#: CPUs by ~1e-5 of a degree in a finger angle, enough to move the 5th digit of ~1/3 of errors.csv's rows): a
#: per-frame error of errors.csv in metres, degrees or quaternion distance within these of the file already in
#: the results folder is the same error. A re-score that agrees throughout keeps the folder's files.
#: (Beside them, one unit of the file's last digit: a value on a rounding boundary may round either way.)
REPRODUCED_WITHIN = {"_deg": 1e-3, "_quat": 1e-5, "_m": 1e-6}  # by the part of the column's name naming its unit
#: The same for metrics.json's numbers (medians, means, percentiles): relative, with an absolute floor.
REPRODUCED_RELATIVE, REPRODUCED_FLOOR = 1e-3, 1e-6
#: Keys of metrics.json not compared: the evaluation data's fingerprint is a hash of its bits, which the same float
#: noise changes where the session is simulated on the user's CPU (its frames are compared through their errors).
NOT_COMPARED = ("fingerprint_sha256",)


def _eval_recording(run_dir: Path, data: Path | None):
    if not (run_dir / "metadata.json").exists():
        raise FileNotFoundError(f"{run_dir}/metadata.json: no trained run here; run reproduce/train.py first")
    meta = json.loads((run_dir / "metadata.json").read_text())
    if data is None:
        _, data = ensure_paper_data(session_config(meta))
    return meta, Path(data), recording.load(data)


def session_config(meta: dict) -> dict:
    """The configuration whose ``data`` section names the evaluation sessions: the run's own (paper protocol)
    or, for a run trained on simulated streams (the generalist), the shipped paper configuration."""
    from maghand.config import load_config

    return meta["config"] if run_kind(meta["config"]) == "paper" else load_config()


def predict_recording(estimator, rec, source="<recording>") -> np.ndarray:
    """Pose vectors (N, 32) of a recording through an exported run, with the run's own history padding."""
    meta = estimator.metadata
    check_compatible(rec, meta, source)
    windows = history_windows(rec.voltages, meta["input_shape"][0] - 1, meta["history_padding"])
    return estimator.predict(windows)


def evaluate_run(
    run_dir: Path, results_dir: Path, data: Path | None = None, truth: str = "recorded", reference: Path | None = None
) -> Path:
    """Predict the evaluation session with the run's verified weights, score it, write metrics, tables and figures.
    ``reference``: the results folder of the committed reference run, drawn beside this run in Fig. 4 and 5.
    Numbers are written to METRICS_DIGITS / ERRORS_DIGITS significant digits and PNGs without dates, so that
    re-scoring a run on the same data writes the same bytes."""
    from maghand import plots
    from maghand.io.recording import RecordingError

    meta, data, rec = _eval_recording(Path(run_dir), data)
    estimator = load(run_dir)
    estimate = predict_recording(estimator, rec, data)
    if truth == "recorded" and not rec.valid.any():
        raise RecordingError(f"{data}: field 'valid': no frame has valid ground truth to score against")
    if truth == "exact":
        if rec.pose_true is None:
            raise ValueError(f"{data}: has no pose_true (not simulated); use --truth recorded")
        scored, reference_pose = np.arange(rec.n_frames), rec.pose_true
    else:
        scored, reference_pose = np.flatnonzero(rec.valid), rec.pose
    history = meta["input_shape"][0] - 1
    errors = per_frame_errors(estimate[scored], reference_pose[scored])
    report = summary_report(errors, scored >= history)
    report["scored_against"] = truth
    report["evaluation_data"] = {
        "path": str(data),
        "frames": rec.n_frames,
        "scored_frames": int(len(scored)),
        "fingerprint_sha256": rec.fingerprint(),
    }
    if rec.pose_true is not None and truth == "recorded":
        exact = per_frame_errors(estimate, rec.pose_true)
        report["against_exact_pose"] = {k: summary_report(exact, np.arange(rec.n_frames) >= history)[k] for k in exact}
    report = rounded(report, METRICS_DIGITS)
    results_dir = Path(results_dir)
    errors_csv = _errors_table(scored, rec, errors).to_csv(index=False, float_format=f"%.{ERRORS_DIGITS}g")
    if reproduces(results_dir, report, errors_csv):
        log.info(
            f"the scores reproduce {results_dir}/ within float noise (maghand.net.evaluation.REPRODUCED_WITHIN): "
            "its files are kept as they are (remove the folder to draw them again)"
        )
        return results_dir
    write_report(results_dir, report, run_readme(report, meta["config"], Path(run_dir).name, results_dir))
    write_text_atomically(results_dir / "errors.csv", errors_csv)

    if reference is not None and not comparable(Path(reference), results_dir, truth):
        reference = None
    reference_name = "paper" if reference is None else reference.name
    if (results_dir / "history.csv").exists():
        reference_history = (
            pd.read_csv(reference / "history.csv", index_col="epoch")
            if reference is not None and (reference / "history.csv").exists()
            else None
        )
        plots.plot_loss_history(
            pd.read_csv(results_dir / "history.csv", index_col="epoch"),
            results_dir / "fig4_loss.png",
            reference_history,
            reference_name,
        )
    if (results_dir / "history_general.csv").exists():
        history_general = pd.read_csv(results_dir / "history_general.csv").drop_duplicates("epoch", keep="last")
        plots.plot_learning_curve(history_general, results_dir / "learning_curve.png")
    plots.plot_error_figure(
        scored,
        errors,
        results_dir / "fig5_errors.png",
        full_history_from=history,
        paper=PAPER_MEDIANS,
        reference=reference_errors(reference) if reference is not None else None,
        reference_name=reference_name,
    )
    hand = HandModel(side=rec.attrs.get("hand", "right"))
    picks = scored[np.linspace(history, len(scored) - 1, 3).astype(int)]
    layout = CoilArray(pitch=rec.attrs["coil_pitch_m"], radius=rec.attrs["coil_radius_m"])
    truth_pose = rec.pose_true if rec.pose_true is not None else rec.pose
    plots.plot_estimated_skeletons(
        layout,
        hand.forward(truth_pose[picks]),
        hand.forward(estimate[picks]),
        range(len(picks)),
        results_dir / "skeletons.png",
        labels=picks,
    )
    return results_dir


def suite_table(compare: dict) -> str:
    """Markdown: medians (p90) of every estimator on every session of reproduce/compare.py's metrics.json."""
    estimators = list(dict.fromkeys(e for entry in compare["sessions"].values() for e in entry["estimators"]))
    rows = []
    for name, entry in compare["sessions"].items():
        values = [entry["estimators"].get(e) for e in estimators] + [entry.get("bound")]
        rows.append([name, *(None if v is None else f"{cells(v)}<br>({cells(v, statistic='p90')})" for v in values)])
    lines = [
        "## On the evaluation suite (reproduce/compare.py, against the exact pose)",
        "",
        "Medians of palm position (mm) / palm rotation (°) / finger angles (°); p90 in the second line of "
        f"each cell. Classical fits and the bound on the first {compare['classical_frames']} frames of each "
        "session, the CNNs on every frame.",
        "",
        *table(["session", *estimators, "bound"], rows),
    ]
    return "\n".join(lines) + "\n"


def reproduces(results_dir: Path, report: dict, errors_csv: str) -> bool:
    """Whether a re-scored run's report and errors.csv text are those already in ``results_dir`` up to float noise
    between CPUs: the same keys, counts, texts (NOT_COMPARED aside) and frames, every per-frame error within
    REPRODUCED_WITHIN of its column's unit, every other number within REPRODUCED_RELATIVE. False where either file
    is missing or unreadable."""
    try:
        old_report = json.loads((Path(results_dir) / "metrics.json").read_text())
        old = pd.read_csv(Path(results_dir) / "errors.csv")
    except (OSError, ValueError):  # absent, or not what evaluate writes: written anew
        return False
    new = pd.read_csv(io.StringIO(errors_csv))
    if list(old.columns) != list(new.columns) or len(old) != len(new) or not _same_numbers(old_report, report):
        return False
    for column in new.columns:
        within = next((tol for unit, tol in REPRODUCED_WITHIN.items() if _has_unit(column, unit)), 0.0)
        old_values, new_values = old[column].to_numpy(float), new[column].to_numpy(float)
        if not np.array_equal(np.isnan(old_values), np.isnan(new_values)):
            return False
        if within:
            within = within + 10.0 ** (1 - ERRORS_DIGITS) * np.maximum(np.abs(old_values), np.abs(new_values))
        if np.any(np.abs(old_values - new_values) > within):  # NaN beside NaN compares False
            return False
    return True


def _has_unit(column: str, unit: str) -> bool:
    """Whether errors.csv's ``column`` (e.g. palm_position_m, palm_rotation_quat_signless, finger_angle_deg_mean)
    is in ``unit``; frame and time_s are in none (compared exactly)."""
    return column.endswith(unit) or f"{unit}_" in column


def _same_numbers(old, new) -> bool:
    """Two reports equal in their structure, texts and integers, their floats within REPRODUCED_RELATIVE."""
    if isinstance(new, dict):
        return (
            isinstance(old, dict)
            and old.keys() == new.keys()
            and all(_same_numbers(old[k], new[k]) for k in new if k not in NOT_COMPARED)
        )
    if isinstance(new, list):
        return isinstance(old, list) and len(old) == len(new) and all(map(_same_numbers, old, new))
    if isinstance(new, float) and isinstance(old, (int, float)) and not isinstance(old, bool):
        return math.isclose(old, new, rel_tol=REPRODUCED_RELATIVE, abs_tol=REPRODUCED_FLOOR) or (
            math.isnan(old) and math.isnan(new)
        )
    return type(old) is type(new) and old == new


def comparable(reference: Path, results_dir: Path, truth: str) -> bool:
    """Whether the reference's scores may be drawn beside this run's: another folder, scored against the same
    truth (recorded or exact: its metrics.json says which)."""
    if reference.resolve() == Path(results_dir).resolve() or not (reference / "metrics.json").exists():
        return False
    return json.loads((reference / "metrics.json").read_text()).get("scored_against") == truth


def reference_errors(results_dir: Path) -> dict | None:
    """A scored run's per-frame errors from its errors.csv, by the keys of per_frame_errors (finger angles as
    (N, 25)); None when it has none."""
    path = Path(results_dir) / "errors.csv"
    if not path.exists():
        return None
    table = pd.read_csv(path)
    errors = {k: table[k].to_numpy() for k in ("palm_position_m", "palm_rotation_quat") if k in table}
    fingers = [f"{name}_deg" for name in FINGER_NAMES]
    if all(c in table for c in fingers):
        errors["finger_angle_deg"] = table[fingers].to_numpy()
    return errors


def _errors_table(frames: np.ndarray, rec, errors: dict) -> pd.DataFrame:
    table = {"frame": frames, "time_s": rec.time[frames]}
    for name, values in errors.items():
        if values.ndim == 1:
            table[name] = values
    for k, name in enumerate(FINGER_NAMES):
        table[f"{name}_deg"] = errors["finger_angle_deg"][:, k]
    table["finger_angle_deg_mean"] = errors["finger_angle_deg"].mean(axis=1)
    return pd.DataFrame(table)


def run_readme(
    report: dict, config: dict, run: str, results_dir: Path, compare: Path = Path("results/compare/metrics.json")
) -> str:
    """results/<run>/README.md: the run's table (:func:`results_readme`), the suite's where reproduce/compare.py
    scored the run, and the hand-written ``discussion.md`` kept across re-runs."""
    readme = results_readme(report, config, run)
    if compare.exists() and f"CNN {run}" in compare.read_text():
        readme += "\n" + suite_table(json.loads(compare.read_text()))
    discussion = Path(results_dir) / "discussion.md"
    if discussion.exists():
        readme += "\n" + discussion.read_text()
    return readme


def results_readme(report: dict, config: dict, run: str) -> str:
    """Our medians beside the paper's, written from the measured values (``config``: the run's configuration)."""
    epochs = config["training"]["epochs"]
    data = report["evaluation_data"]
    against = "recorded (optical) ground truth" if report["scored_against"] == "recorded" else "exact simulated pose"
    rows = [
        [
            MEASURES[k].label,
            MEASURES[k].show(report[k]["median"], 4),
            MEASURES[k].show(report[k]["p90"], 4),
            MEASURES[k].show(report["full_history"][k]["median"], 4),
            MEASURES[k].show(PAPER_MEDIANS[k], 5) if k in PAPER_MEDIANS else None,
        ]
        for k in RESULT_MEASURES
    ]
    lines = [
        f"# Results of run `{run}`",
        "",
        f"Evaluation session: `{data['path']}` ({data['scored_frames']} scored frames of {data['frames']}), "
        f"scored against the {against}; models trained {epochs} epochs. Written by `reproduce/evaluate.py`.",
        "",
        *table(["measure", "ours: median", "ours: p90", "ours: median, full history", "paper: median"], rows),
    ]
    if "against_exact_pose" in report:
        exact = report["against_exact_pose"]
        lines += [
            "",
            "Against the simulator's exact pose (all frames; the recorded truth itself carries optical "
            "noise): "
            + ", ".join(
                f"{MEASURES[k].label} median {MEASURES[k].show(exact[k]['median'], 4)}" for k in RESULT_MEASURES
            ),
        ]
    lines += [
        "",
        "Ratio of our median to the paper's: "
        + ", ".join(f"{MEASURES[k].label} {report[k]['median'] / v:.2f}×" for k, v in PAPER_MEDIANS.items()),
        "",
    ]
    lines += [
        "Per finger (median degrees): "
        + ", ".join(f"{finger} {v['median']:.3g}" for finger, v in report["finger_angle_deg_per_finger"].items()),
        "",
    ]
    figures = [("fig4_loss.png", "Fig. 4") if run_kind(config) == "paper" else ("learning_curve.png", "learning curve")]
    lines += [f"![{label}]({name})" for name, label in figures]
    lines += ["", "![Fig. 5](fig5_errors.png)", "", "![skeletons](skeletons.png)", ""]
    return "\n".join(lines)


def evaluate_conditions(run_dir: Path, results_dir: Path, sessions_dir: Path = Path("data/conditions")) -> Path:
    """Score a run on the 8 symmetry conditions (each hand from each edge) -> results_dir/conditions.json.

    Sessions are simulated into ``sessions_dir`` where missing (498 frames each, seeds eval_seed + 100 + k,
    independent of every training session). Errors against the recorded ground truth of valid frames;
    rotation as the geodesic angle and the sign-blind quaternion distance, since at 180 degrees of yaw the
    w >= 0 convention puts near-identical rotations in opposite hemispheres.
    """
    from maghand.sim.sessions import CONDITIONS, condition_sessions

    estimator = load(run_dir)
    config = session_config(estimator.metadata)
    paths = condition_sessions(
        config, sessions_dir, config["data"]["eval_frames"], config["data"]["eval_seed"] + 100, "session"
    )
    table = {}
    for (hand, edge), path in zip(CONDITIONS, paths):
        rec = recording.load(path)
        estimate = predict_recording(estimator, rec, path)
        ok = rec.valid
        errors = per_frame_errors(estimate[ok], rec.pose[ok])
        table[f"{hand} {edge}"] = {k: float(np.median(v)) for k, v in errors.items()}
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    out = results_dir / "conditions.json"
    write_text_atomically(
        out, json.dumps({"run": Path(run_dir).name, "medians": table, "sessions": [str(p) for p in paths]}, indent=2)
    )
    return out
