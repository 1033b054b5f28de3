"""The exports' pure parts against values computed here: which poses and validity a recording gives each source
(every branch of maghand.exports.poses_of, both hands' per-hand validity), the pose each invalid frame holds in
BVH (held: the session's edges and a gap), and the CSV table's rows (NaN never written for a valid frame, the
time of each row)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from maghand.exports import ExportError, held, poses_of
from maghand.exports.table import pose_table
from maghand.io.recording import Recording

N = 8


def identity(n: int = N) -> np.ndarray:
    pose = np.zeros((n, 32))
    pose[:, 6] = 1.0
    pose[:, 0] = 0.001 * np.arange(n)  # frame k's palm x: k mm
    return pose


def rec_of(**change: Any) -> Recording:
    arrays: dict[str, Any] = {
        "time": 2.0 + np.arange(N) / 50.0,
        "voltages": np.zeros((N, 1, 32)),
        "pose": identity(),
        "valid": np.ones(N, bool),
    }
    arrays.update(change)
    return Recording(**arrays)


def both_hands() -> tuple[np.ndarray, np.ndarray]:
    estimate = np.concatenate([identity(), identity()], axis=1)
    estimate[:, 32] = -0.05  # the second hand
    flags = np.ones((N, 2), np.int8)
    flags[1, 0] = 0  # the first hand invalid at frame 1, the second at frames 2 and 3
    flags[2:4, 1] = 0
    estimate[5, 10] = np.nan  # a first-hand value missing at frame 5
    return estimate, flags


def test_each_source_gives_its_poses_and_the_first_hands_validity():
    estimate, flags = both_hands()
    rec = rec_of(valid=np.arange(N) != 4, extras={"estimate": estimate, "estimate_valid": flags})
    poses, valid, source = poses_of(rec)
    assert source == "pose" and list(np.flatnonzero(~valid)) == [4]
    poses, valid, source = poses_of(rec, "estimate")
    assert source == "estimate" and poses.shape == (N, 32) and np.all(poses[:, 0] == 0.001 * np.arange(N))
    assert list(np.flatnonzero(~valid)) == [1, 5]  # the first hand's flag and its finite values
    rec.extras.pop("estimate_valid")
    assert list(np.flatnonzero(~poses_of(rec, "estimate")[1])) == [5]  # valid where finite


def test_a_valid_pose_with_a_nan_is_not_valid_and_no_valid_pose_chooses_the_estimate():
    pose = identity()
    pose[:, 7] = np.nan  # a finger missing in every frame, flagged valid in none
    estimate, flags = both_hands()
    rec = rec_of(pose=pose, valid=np.zeros(N, bool), extras={"estimate": estimate, "estimate_valid": flags})
    assert poses_of(rec)[2] == "estimate"
    with pytest.raises(ExportError, match="no frame has a valid pose to export; .* give --source estimate"):
        poses_of(rec, "pose")
    with pytest.raises(ExportError, match="no frame has a valid pose to plot$"):
        poses_of(rec_of(valid=np.zeros(N, bool)), verb="plot")
    with pytest.raises(ExportError, match="no frame has a valid estimate to export$"):  # no hint to itself
        poses_of(rec_of(extras={"estimate": np.full((N, 32), np.nan)}), "estimate")
    with pytest.raises(ExportError, match="no extras/estimate .* use --source pose"):
        poses_of(rec_of(), "estimate")
    with pytest.raises(ExportError, match="unknown pose source 'truth'"):
        poses_of(rec_of(), "truth")


@pytest.mark.parametrize(
    "valid, holds",
    [
        ([0, 0, 1, 1, 1, 1, 1, 1], [2, 2, 2, 3, 4, 5, 6, 7]),  # first frames invalid: the first valid pose
        ([1, 1, 1, 1, 1, 1, 0, 0], [0, 1, 2, 3, 4, 5, 5, 5]),  # last frames invalid: the last valid one
        ([1, 1, 0, 0, 0, 1, 1, 1], [0, 1, 1, 1, 1, 5, 6, 7]),  # a gap: the pose before it
        ([0, 0, 0, 0, 1, 0, 0, 0], [4] * N),  # a single valid frame
    ],
    ids=["first frames invalid", "last frames invalid", "a gap", "a single valid frame"],
)
def test_an_invalid_frame_holds_the_last_valid_pose_before_it(valid, holds):
    poses = identity()
    poses[~np.asarray(valid, bool)] = np.nan  # what an invalid frame may hold
    out = held(poses, np.asarray(valid, bool))
    np.testing.assert_array_equal(out[:, 0], 0.001 * np.asarray(holds))
    assert np.isfinite(out).all()


def test_the_csv_table_has_each_frames_time_and_no_value_for_an_invalid_frame():
    poses = identity()
    valid = np.array([0, 1, 1, 0, 1, 1, 1, 0], bool)
    time_s = 2.0 + np.arange(N) / 50.0
    table = pose_table(time_s, poses, valid)
    assert list(table.columns[:4]) == ["time_s", "valid", "palm_x_m", "palm_y_m"] and len(table.columns) == 34
    np.testing.assert_array_equal(table["time_s"], time_s)
    np.testing.assert_array_equal(table["valid"], valid.astype(int))
    assert table.iloc[~valid, 2:].isna().all().all() and not table.iloc[valid, 2:].isna().any().any()
    np.testing.assert_array_equal(table["palm_x_m"][valid], 0.001 * np.flatnonzero(valid))


def test_the_bvh_joint_names_are_the_palm_then_each_fingers_three_segments_in_order():
    from maghand.exports.bvh import joint_names

    fingers = ("thumb", "index", "middle", "ring", "little")
    segments = ("proximal", "intermediate", "distal")
    assert joint_names() == ["palm"] + [f"{f}_{s}" for f in fingers for s in segments]
    assert len(joint_names()) == 16
