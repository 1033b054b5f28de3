"""maghand.live.scoring's choices on their less-taken sides, against values computed here: which frames are
scored (a truth gap, an invalid estimate, a non-finite one, ``include_invalid``), the full-history frames at
their boundary, the counts, which truth and which estimate a recording gives (every branch), and the refusals."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from maghand.io.recording import HISTORY, Recording
from maghand.live.scoring import ScoreError, recorded_estimate, score, truth_of

N = 10


def identity(n: int = N) -> np.ndarray:
    pose = np.zeros((n, 32))
    pose[:, 6] = 1.0
    return pose


def offsets(values: np.ndarray) -> np.ndarray:
    """Estimates whose palm is ``values`` (m) off the identity truth along x, all else exact."""
    estimate = identity(len(values))
    estimate[:, 0] = values
    return estimate


def test_the_scored_frames_are_those_with_a_valid_truth_and_a_valid_finite_estimate():
    """Errors 1..10 mm; frame 2 has no truth, frame 7 an invalid estimate, frame 9 a NaN one flagged valid."""
    estimate = offsets(0.001 * np.arange(1, N + 1))
    estimate[9, 4] = np.nan
    truth_valid = np.arange(N) != 2
    estimate_valid = np.arange(N) != 7
    report, frames, errors = score(estimate, estimate_valid, identity(), truth_valid)
    assert list(frames) == [0, 1, 3, 4, 5, 6, 8]
    mm = 0.001 * (frames + 1)
    np.testing.assert_allclose(errors["palm_position_m"], mm, atol=1e-15)
    assert report["palm_position_m"]["median"] == pytest.approx(np.median(mm))
    full = frames >= HISTORY  # frame 5 is the first with HISTORY frames before it
    assert report["full_history"]["palm_position_m"]["median"] == pytest.approx(np.median(mm[full]))
    assert report["full_history"]["palm_position_m"]["n"] == 3
    assert report["frames"] == {"total": N, "with_truth": 9, "estimate_valid": 7, "scored": 7}

    report, frames, _ = score(estimate, estimate_valid, identity(), truth_valid, include_invalid=True)
    assert list(frames) == [0, 1, 3, 4, 5, 6, 7, 8]  # the invalid estimate in, the NaN one still out
    assert report["palm_position_m"]["median"] == pytest.approx(np.median(0.001 * (frames + 1)))
    assert report["frames"]["estimate_valid"] == 7 and report["frames"]["scored"] == 8


def test_full_history_starts_at_frame_history_and_is_empty_before_it():
    estimate = offsets(0.001 * np.arange(1, N + 1))
    early = np.arange(N) < HISTORY  # frames 0..4: none saw a full history
    report, _, _ = score(estimate, np.ones(N, bool), identity(), early)
    assert report["full_history"] == {} and report["palm_position_m"]["n"] == HISTORY
    one_more = np.arange(N) <= HISTORY
    report, _, _ = score(estimate, np.ones(N, bool), identity(), one_more)
    assert report["full_history"]["palm_position_m"]["n"] == 1
    assert report["full_history"]["palm_position_m"]["median"] == pytest.approx(0.001 * (HISTORY + 1))


def test_a_single_scored_frame_and_none_at_all():
    estimate = offsets(np.full(N, 0.002))
    lone = np.arange(N) == N - 1  # the last frame alone
    report, frames, _ = score(estimate, lone, identity(), np.ones(N, bool))
    assert list(frames) == [N - 1] and report["palm_position_m"]["median"] == pytest.approx(0.002)
    with pytest.raises(ScoreError, match=r"valid ground truth \(4 frames\) and a valid estimate \(6 frames\)"):
        score(estimate, np.arange(N) >= 4, identity(), np.arange(N) < 4)


def estimate_of(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """The estimate a recording holds and its validity (it must hold one)."""
    out = recorded_estimate(rec)
    assert out is not None
    return out


def rec_of(**change: Any) -> Recording:
    arrays: dict[str, Any] = {
        "time": np.arange(N) / 100.0,
        "voltages": np.zeros((N, 1, 32)),
        "pose": identity(),
        "valid": np.ones(N, bool),
    }
    arrays.update(change)
    return Recording(**arrays)


def test_each_truth_is_the_one_named():
    exact = identity()
    exact[:, 1] = 0.05
    recorded = rec_of(pose_true=exact, valid=np.arange(N) != 3)
    pose, valid, kind = truth_of(recorded)
    assert kind == "exact" and pose[0, 1] == 0.05 and valid.all()
    pose, valid, kind = truth_of(recorded, "recorded")
    assert kind == "recorded" and pose[0, 1] == 0.0 and list(np.flatnonzero(~valid)) == [3]
    with pytest.raises(ScoreError, match="no pose_true .* give --truth recorded"):
        truth_of(rec_of(), "exact")
    with pytest.raises(ScoreError, match="unknown truth 'best'"):
        truth_of(rec_of(), "best")
    with pytest.raises(ScoreError, match="no frame has a valid ground-truth pose"):
        truth_of(rec_of(valid=np.zeros(N, bool)))


def test_maghand_estimates_output_is_scored_against_its_inputs_pose():
    """A file of ``maghand estimate``: the truth is extras/input_pose where input_valid (or where finite when it
    has no input_valid), the estimate its extras/estimate where its own valid and finite."""
    source = identity()
    source[:, 2] = 0.1
    source[6, 0] = np.nan
    input_valid = (np.arange(N) != 1).astype(np.int8)
    estimate = identity()
    estimate[8, 5] = np.nan
    rec = rec_of(
        valid=np.arange(N) != 4,
        extras={"input_pose": source, "input_valid": input_valid, "estimate": estimate},
    )
    pose, valid, kind = truth_of(rec)
    assert kind == "recorded" and pose[0, 2] == 0.1 and list(np.flatnonzero(~valid)) == [1, 6]
    rec.extras.pop("input_valid")
    assert list(np.flatnonzero(~truth_of(rec)[1])) == [6]
    pose, flags = estimate_of(rec)
    assert pose.shape == (N, 32) and list(np.flatnonzero(~flags)) == [4, 8]


def test_a_live_recordings_estimate_is_its_first_hands_with_that_hands_validity():
    estimate = np.concatenate([identity(), identity()], axis=1)
    estimate[:, 0] = 0.01  # the first hand
    estimate[:, 32] = 0.02
    estimate[2, 3] = np.nan
    flags = np.ones((N, 2), np.int8)
    flags[5, 0] = 0  # the first hand invalid at frame 5, the second at frame 6
    flags[6, 1] = 0
    rec = rec_of(extras={"estimate": estimate, "estimate_valid": flags})
    pose, valid = estimate_of(rec)
    assert pose.shape == (N, 32) and np.all(pose[:, 0] == 0.01)
    assert list(np.flatnonzero(~valid)) == [2, 5]
    rec.extras.pop("estimate_valid")
    assert list(np.flatnonzero(~estimate_of(rec)[1])) == [2]
    assert recorded_estimate(rec_of()) is None
