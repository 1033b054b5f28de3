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


def test_the_table_is_float64_whatever_it_is_given_and_marks_any_nonzero_valid_as_1():
    """A recording read from HDF5 may hold float32 times and poses and an int8 validity: the table's columns are
    float64 (NaN, not None, where a frame is not valid) and ``valid`` is 0 or 1."""
    valid = np.array([1, 7, 0, 1, 1, 1, 1, 1], np.int8)
    table = pose_table((np.arange(N) / 50.0).astype(np.float32), identity().astype(np.float32), valid)
    assert all(table[c].dtype == np.float64 for c in table.columns if c != "valid")
    np.testing.assert_array_equal(table["valid"], [1, 1, 0, 1, 1, 1, 1, 1])
    assert table["valid"].dtype.kind == "i", "written as 0 and 1, not 0.0 and 1.0"
    assert np.isnan(table.iloc[2, 2:].to_numpy(float)).all()


def test_the_csv_cells_have_nine_significant_digits_a_lowercase_exponent_and_nothing_for_nan(tmp_path):
    from maghand.exports.table import write_csv

    poses = identity(3)
    poses[0, 0], poses[1, 1] = 0.0123456789123, 1.5e-12
    path = write_csv(tmp_path / "poses.csv", np.array([0.0, 1 / 120, 2 / 120]), poses, np.array([1, 1, 0], bool))
    header, *rows = (line.split(",") for line in path.read_text().splitlines())
    assert header[:3] == ["time_s", "valid", "palm_x_m"] and len(rows) == 3
    assert rows[0][:3] == ["0", "1", "0.0123456789"] and rows[1][:4] == ["0.00833333333", "1", "0.001", "1.5e-12"]
    assert rows[2][:2] == ["0.0166666667", "0"] and rows[2][2:] == [""] * 32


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


# issue 39, mutmut exports (mexport)


def test_poses_of_takes_the_named_hand_of_a_two_hand_estimate_and_names_the_recording_when_it_refuses():
    """A two-hand live recording (attrs ``hands``): ``hand="right"`` is its second 32-value block (palm x -0.05 m
    in both_hands) with the second column of estimate_valid (frames 2, 3 invalid), ``hand="left"`` the first
    (frames 1 and 5: the flag and the NaN); a side it lacks is refused naming the recording given and the side;
    the refusals without a name say ``recording``, and the missing-estimate one ends with its advice."""
    from maghand.io.recording import RecordingError

    estimate, flags = both_hands()
    extras = {"estimate": estimate, "estimate_valid": flags}
    rec = rec_of(extras=extras, attrs={"hands": ["left", "right"]})
    poses, valid, source = poses_of(rec, "estimate", name="take.h5", hand="right")
    assert source == "estimate" and poses.shape == (N, 32)
    np.testing.assert_array_equal(poses[:, 0], -0.05)
    assert list(np.flatnonzero(~valid)) == [2, 3]
    poses, valid, _ = poses_of(rec, "estimate", name="take.h5", hand="left")
    np.testing.assert_array_equal(poses[:, 0], 0.001 * np.arange(N))
    assert list(np.flatnonzero(~valid)) == [1, 5]
    two_lefts = rec_of(extras=extras, attrs={"hands": ["left", "left"]})
    with pytest.raises(RecordingError, match=r"^take\.h5: .*no right hand"):
        poses_of(two_lefts, "estimate", name="take.h5", hand="right")
    with pytest.raises(ExportError, match="^recording: no frame has a valid pose to export$"):
        poses_of(rec_of(valid=np.zeros(N, bool)))
    with pytest.raises(ExportError, match=r"^recording: no extras/estimate .*; use --source pose$"):
        poses_of(rec_of(), "estimate")


def test_poses_of_logs_only_when_it_chooses_the_estimate_itself(caplog):
    """``source=None`` with no valid pose takes the adapter's estimate and says so (naming the recording); with a
    valid pose it takes the pose and logs nothing."""
    estimate, flags = both_hands()
    live = rec_of(valid=np.zeros(N, bool), extras={"estimate": estimate, "estimate_valid": flags})
    with caplog.at_level("INFO", logger="maghand.exports"):
        assert poses_of(live, name="live.h5")[2] == "estimate"
    assert [r.getMessage() for r in caplog.records if "live.h5: no frame has a valid pose" in r.getMessage()]
    caplog.clear()
    truth = rec_of(extras={"estimate": estimate, "estimate_valid": flags})
    with caplog.at_level("INFO", logger="maghand.exports"):
        assert poses_of(truth, name="truth.h5")[2] == "pose"
    assert not [r for r in caplog.records if r.name == "maghand.exports"]


def test_euler_angles_of_exactly_locked_matrices_keep_the_whole_turn_in_z():
    """Rz(a) · Rx(±90°) written out with exact zeros (a right-angle turn as a tool writes it):
    [[ca, 0, sa], [sa, 0, -ca], [0, 1, 0]] for +90° and [[ca, 0, -sa], [sa, 0, ca], [0, -1, 0]] for -90°. Here
    R[2,0] = R[2,2] = 0 and R[0,1] = R[1,1] = 0, so only the locked branch finds z = a (y = 0); the general
    formula would give atan2(0, 0) = 0 for z, losing the turn."""
    from maghand.exports.bvh import euler_zxy_deg

    a = np.radians([30.0, -120.0, 170.0])
    ca, sa, zero, one = np.cos(a), np.sin(a), np.zeros(3), np.ones(3)
    up = np.moveaxis(np.array([[ca, zero, sa], [sa, zero, -ca], [zero, one, zero]]), (0, 1), (-2, -1))
    down = np.moveaxis(np.array([[ca, zero, -sa], [sa, zero, ca], [zero, -one, zero]]), (0, 1), (-2, -1))
    np.testing.assert_allclose(euler_zxy_deg(up), np.c_[np.degrees(a), [90.0] * 3, zero], atol=1e-9)
    np.testing.assert_allclose(euler_zxy_deg(down), np.c_[np.degrees(a), [-90.0] * 3, zero], atol=1e-9)


def test_bvh_hierarchy_text_nests_by_tabs_and_its_offsets_are_the_hands_bones_in_cm(tmp_path):
    """The file starts ``HIERARCHY`` / ``ROOT palm``; every line is indented by one tab per open brace (the
    layout of BVH files and of readers that split on it); each finger's first OFFSET is its base in the palm
    frame in cm (x negated for a left hand), the next three (two joints and the End Site) its bones along +y."""
    from maghand.exports.bvh import write_bvh
    from maghand.forward.hand import HandModel
    from maghand.pose import FINGERS

    for side, mirror in (("right", 1.0), ("left", -1.0)):
        hand = HandModel(side)
        text = write_bvh(tmp_path / f"{side}.bvh", identity(2), np.ones(2, bool), hand, 0.01).read_text()
        lines = text[: text.index("MOTION")].splitlines()
        assert lines[:3] == ["HIERARCHY", "ROOT palm", "{"]
        depth = 0
        for line in lines[1:]:
            depth -= line.strip() == "}"
            assert len(line) - len(line.lstrip("\t")) == depth, repr(line)
            depth += line.strip() == "{"
        assert depth == 0
        offsets = [[float(v) for v in line.split()[1:]] for line in lines if line.strip().startswith("OFFSET")]
        offsets = np.array(offsets[1:]).reshape(5, 4, 3)  # after the root's: per finger base, 2 joints, End Site
        bases = np.asarray(hand.finger_bases) * [mirror, 1.0, 1.0] * 100.0
        np.testing.assert_allclose(offsets[:, 0], bases, atol=1e-6)
        np.testing.assert_allclose(offsets[:, 1:, 1], np.asarray(hand.bone_lengths) * 100.0, atol=1e-6)
        np.testing.assert_array_equal(offsets[:, 1:, [0, 2]], 0.0)
        joints = [line.split()[1] for line in lines if line.strip().startswith("JOINT")]
        assert joints == [f"{f}_{s}" for f in FINGERS for s in ("proximal", "intermediate", "distal")]


def c3d_of(tmp_path, valid, **options):
    """A left hand's C3D of N poses (palm at x = k mm, z = 0.1 m in frame k) read back by ezc3d."""
    import ezc3d

    from maghand.exports.c3d import write_c3d
    from maghand.forward.hand import HandModel

    poses = identity() + np.r_[0, 0, 0.1, np.zeros(29)]
    path = write_c3d(tmp_path / "h.c3d", poses, np.asarray(valid, bool), HandModel("left"), 119.5, **options)
    return ezc3d.c3d(str(path)), poses


def test_c3d_parameters_and_residuals_read_by_ezc3d(tmp_path):
    """Read by ezc3d: POINT:RATE the rate given (119.5 frames/s, not rounded), UNITS ``mm``, LABELS the 7 markers,
    ``palm`` then the 20 joints; MAGHAND:HAND the side and POSE_SOURCE ``pose`` unless told; the palm point the
    pose's palm position x 1000 (mm); each point's residual 0 in a valid frame and -1 (C3D's "not seen") in an
    invalid one, whose points read back as NaN."""
    from maghand.pose import JOINT_POINT_NAMES, MARKER_NAMES

    valid = np.arange(N) != 3
    c3d, poses = c3d_of(tmp_path, valid)
    point = c3d["parameters"]["POINT"]
    assert point["RATE"]["value"][0] == pytest.approx(119.5) and c3d["header"]["points"]["frame_rate"] == 119.5
    assert point["UNITS"]["value"] == ["mm"]
    assert point["LABELS"]["value"] == [*MARKER_NAMES, "palm", *JOINT_POINT_NAMES]
    assert c3d["parameters"]["MAGHAND"]["HAND"]["value"] == ["left"]
    assert c3d["parameters"]["MAGHAND"]["POSE_SOURCE"]["value"] == ["pose"]
    xyz = c3d["data"]["points"][:3]  # (3, P, N)
    assert xyz.shape == (3, 28, N)
    np.testing.assert_allclose(xyz[:, 7, valid].T, poses[valid, :3] * 1000.0, atol=1e-3)
    residuals = c3d["data"]["meta_points"]["residuals"][0]  # (P, N)
    np.testing.assert_array_equal(residuals[:, valid], 0.0)
    np.testing.assert_array_equal(residuals[:, ~valid], -1.0)
    assert np.isnan(xyz[:, :, 3]).all()
    again, _ = c3d_of(tmp_path, valid, source="estimate")
    assert again["parameters"]["MAGHAND"]["POSE_SOURCE"]["value"] == ["estimate"]


def test_a_c3d_cut_short_by_the_writer_is_refused_and_the_old_file_kept(tmp_path, monkeypatch):
    """ezc3d reports no write error: a file it leaves short (here one byte short of its header blocks and
    N x 28 points x 16 bytes) is caught by the size check before the rename, so the file already at the path
    stays as it was and no temporary file is left."""
    import ezc3d

    from maghand.io.outputs import OutputWriteError

    (tmp_path / "h.c3d").write_bytes(b"the old export")
    write = ezc3d.c3d.write

    def short(self, path, **options):
        write(self, path, **options)
        with open(path, "r+b") as f:
            start = int.from_bytes(f.read(18)[16:18], "little")
            f.truncate((start - 1) * 512 + N * 28 * 16 - 1)

    monkeypatch.setattr(ezc3d.c3d, "write", short)
    with pytest.raises(OutputWriteError, match="stopped short"):
        c3d_of(tmp_path, np.ones(N, bool))
    assert (tmp_path / "h.c3d").read_bytes() == b"the old export"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.c3d"]


def test_the_c3d_size_check_takes_block_2_as_the_first_data_block(tmp_path):
    """Data starting in block 2 (right after the 512-byte header) is a layout the check accepts: the file must
    then hold 512 bytes and 16 per point and frame (2 x 3 x 16 = 96): 608 bytes pass, 607 are refused."""
    from maghand.exports.c3d import check_c3d_size
    from maghand.io.outputs import OutputWriteError

    header = bytes(16) + (2).to_bytes(2, "little")
    path = tmp_path / "h.c3d"
    path.write_bytes(header + bytes(608 - len(header)))
    check_c3d_size(path, 2, 3)
    path.write_bytes(header + bytes(607 - len(header)))
    with pytest.raises(OutputWriteError, match="607 bytes of 608"):
        check_c3d_size(path, 2, 3)


@pytest.mark.parametrize("side", ["right", "left"])
def test_bvh_and_c3d_written_here_read_back_as_the_hand_models_joints(tmp_path, side):
    """In this process (no subprocess), both sides: the BVH through the ``bvh`` parser and this suite's forward
    kinematics (world = parent · T(OFFSET) · Rz Rx Ry, tests.test_exports), the C3D through ezc3d, give every
    joint centre of ``HandModel.forward`` to 0.01 mm for poses over the whole joint range and any palm turn;
    BVH's palm is the pose's position in cm, C3D's points are mm, an invalid frame (2) holds frame 1 in BVH."""
    import ezc3d

    from maghand.exports.bvh import write_bvh
    from maghand.exports.c3d import write_c3d
    from maghand.forward.hand import HandModel
    from maghand.pose import FINGERS
    from tests.test_exports import bvh_joint_positions_cm, random_poses

    hand = HandModel(side)
    poses = random_poses(5, hand, seed=21 if side == "right" else 22)
    valid = np.arange(5) != 2
    held_poses = poses[[0, 1, 1, 3, 4]]
    expected = hand.forward(held_poses)["joints"] * 1e3  # (N, 5, 4, 3) mm
    joints = bvh_joint_positions_cm(write_bvh(tmp_path / "h.bvh", poses, valid, hand, 1 / 100))
    np.testing.assert_allclose(joints["palm"] * 10, held_poses[:, :3] * 1e3, atol=0.01)
    for f, finger in enumerate(FINGERS):
        for k, segment in enumerate(("proximal", "intermediate", "distal", "distal_end")):
            np.testing.assert_allclose(joints[f"{finger}_{segment}"] * 10, expected[:, f, k], atol=0.01)
    c3d = ezc3d.c3d(str(write_c3d(tmp_path / "h.c3d", poses, valid, hand, 100.0)))
    points = np.transpose(c3d["data"]["points"][:3], (2, 1, 0))  # (N, 28, 3) mm
    out = hand.forward(poses)
    np.testing.assert_allclose(points[valid, :7], out["marker_positions"][valid] * 1e3, atol=0.01)
    np.testing.assert_allclose(points[valid, 8:], out["joints"][valid].reshape(4, 20, 3) * 1e3, atol=0.01)
