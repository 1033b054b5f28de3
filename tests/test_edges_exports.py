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


def test_the_csv_columns_are_each_pose_values_name_and_unit():
    """The table's 34 columns written out: time and validity, the palm position in metres, the quaternion
    (unitless, xyzw), then each finger's five angles in degrees, thumb to little, as maghand.pose orders them."""
    palm = ["palm_x_m", "palm_y_m", "palm_z_m", "palm_qx", "palm_qy", "palm_qz", "palm_qw"]
    joints = ("proximal_flexion", "proximal_abduction", "proximal_twist", "intermediate_flexion", "distal_flexion")
    fingers = [f"{f}_{j}_deg" for f in ("thumb", "index", "middle", "ring", "little") for j in joints]
    table = pose_table(np.arange(N) / 50.0, identity(), np.ones(N, bool))
    assert list(table.columns) == ["time_s", "valid", *palm, *fingers]
    np.testing.assert_array_equal(table["palm_qw"], 1.0)  # the pose's index 6 under its own name


def test_the_c3d_size_check_accepts_the_full_file_and_refuses_one_byte_short(tmp_path):
    """The header's word 9 (bytes 16-17) names the 1-based block the points start in; the file must hold those
    blocks of 512 bytes and then 16 bytes (x, y, z, residual as float32) per point and frame: cut to exactly that
    it is accepted, one byte shorter refused, and a header whose data start is no later block (0 or 1) refused."""
    from maghand.exports.c3d import check_c3d_size, point_labels, write_c3d
    from maghand.forward.hand import HandModel
    from maghand.io.outputs import OutputWriteError

    n, points = 3, len(point_labels())
    path = write_c3d(
        tmp_path / "h.c3d", identity(n) + np.r_[0, 0, 0.1, np.zeros(29)], np.ones(n, bool), HandModel("right"), 100.0
    )
    data = path.read_bytes()
    start_block = int.from_bytes(data[16:18], "little")
    needed = (start_block - 1) * 512 + n * points * 16
    assert start_block >= 2 and len(data) >= needed
    for size, ok in ((len(data), True), (needed, True), (needed - 1, False)):
        cut = tmp_path / f"cut{size}.c3d"
        cut.write_bytes(data[:size])
        if ok:
            check_c3d_size(cut, n, points)
        else:
            with pytest.raises(OutputWriteError, match="stopped short"):
                check_c3d_size(cut, n, points)
    for start in (0, 1):  # a header naming no data block: refused however long the file is
        bad = tmp_path / f"start{start}.c3d"
        bad.write_bytes(data[:16] + start.to_bytes(2, "little") + data[18:])
        with pytest.raises(OutputWriteError, match="stopped short"):
            check_c3d_size(bad, 1, 1)


def test_euler_angles_just_off_gimbal_lock_are_the_angles_themselves():
    """X 1e-5 degrees from +-90 (cos x ~ 2e-7, far above the lock's 1e-9): Z and Y are still separate, so the
    angles come back themselves (1e-6 degrees) and rebuild the matrix Rz Rx Ry (elementary matrices here) to
    1e-9; taking such a rotation as locked would put Y's turn into Z (tens of degrees off)."""
    from maghand.exports.bvh import euler_zxy_deg
    from tests.test_exports import elementary

    angles = np.array([[30.0, 90 - 1e-5, 40.0], [-120.0, -(90 - 1e-5), 70.0], [10.0, 90 - 3e-5, -50.0]])
    matrices = elementary("z", angles[:, 0]) @ elementary("x", angles[:, 1]) @ elementary("y", angles[:, 2])
    euler = euler_zxy_deg(matrices)
    np.testing.assert_allclose(euler, angles, atol=1e-6)
    rebuilt = elementary("z", euler[:, 0]) @ elementary("x", euler[:, 1]) @ elementary("y", euler[:, 2])
    np.testing.assert_allclose(rebuilt, matrices, atol=1e-9)


def test_bvh_motion_lines_carry_each_channel_to_a_micrometre_and_a_microdegree(tmp_path):
    """The palm's six channels and each finger joint's three in BVH's order (positions X Y Z, rotations Z X Y), then
    the MOTION section of write_bvh: ``Frames: N``, ``Frame Time`` the period to 8 decimals (1/120 s is
    0.00833333), then per frame 6 + 15 x 3 = 51 values: the palm in cm (metres x 100) to 1e-6 and its rotation's
    Z, X, Y angles (scipy's intrinsic ZXY here) to 1e-5 degrees; an invalid last frame holds the one before."""
    from scipy.spatial.transform import Rotation

    from maghand.exports.bvh import write_bvh
    from maghand.forward.hand import HandModel

    n = 4
    poses = identity(n)
    poses[:, :3] = [[0.0123456, -0.0456789, 0.1234567]] * n + 0.001 * np.arange(n)[:, None]
    turns = np.array([[10.0, 20.0, 30.0], [-40.0, 15.0, 100.0], [170.0, -60.0, -5.0], [0.0, 0.0, 0.0]])
    poses[:, 3:7] = Rotation.from_euler("ZXY", turns, degrees=True).as_quat()
    valid = np.array([True, True, True, False])
    text = write_bvh(tmp_path / "h.bvh", poses, valid, HandModel("right"), 1 / 120).read_text()
    channels = [line.strip() for line in text[: text.index("MOTION")].splitlines() if "CHANNELS" in line]
    assert (
        channels
        == ["CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
        + ["CHANNELS 3 Zrotation Xrotation Yrotation"] * 15
    )
    motion = text[text.index("MOTION\n") :].splitlines()
    assert motion[1:3] == ["Frames: 4", "Frame Time: 0.00833333"]
    values = np.array([[float(v) for v in line.split()] for line in motion[3:]])
    assert values.shape == (4, 51)
    held = [0, 1, 2, 2]
    np.testing.assert_allclose(values[:, :3], poses[held, :3] * 100, atol=1e-6)
    np.testing.assert_allclose(values[:, 3:6], turns[held], atol=1e-5)
