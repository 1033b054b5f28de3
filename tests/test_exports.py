"""maghand export: BVH, CSV and C3D read back by readers not written here and checked against HandModel.forward.

The BVH goes through the ``bvh`` package's parser and a forward kinematics written in this test from the BVH
definition (world = parent · T(OFFSET) · Rz · Rx · Ry, elementary matrices by hand); the C3D through ezc3d; the
CSV through pandas. Joint positions must equal the hand model's to 0.01 mm.
"""

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from maghand.forward.hand import HandModel
from maghand.io.recording import Recording, save
from maghand.pose import FINGERS, JOINT_POINT_NAMES, MARKER_NAMES
from tests.conftest import ROOT

TOLERANCE_MM = 0.01
#: The tracker the test recordings name (an export reads no voltage: any marker frequencies do).
TRACKER_ATTRS = {"marker_frequencies_hz": [1.0] * 7, "coil_pitch_m": 0.04, "coil_radius_m": 0.015}


def random_poses(n: int, hand: HandModel, seed: int) -> np.ndarray:
    """Poses over the whole joint range and any palm orientation, 5-25 cm above the array."""
    rng = np.random.default_rng(seed)
    limits = hand.joint_limits_deg
    poses = np.empty((n, 32))
    poses[:, :3] = rng.uniform([-0.15, -0.15, 0.05], [0.15, 0.15, 0.25], (n, 3))
    poses[:, 3:7] = Rotation.random(n, random_state=seed).as_quat()
    poses[:, 7:] = rng.uniform(limits[:, 0], limits[:, 1], (n, 25))
    return poses


def write_recording(path, poses, valid, side="right", rate_hz=120.0, extras=None):
    n = len(poses)
    rec = Recording(
        np.arange(n) / rate_hz,
        np.zeros((n, 7, 32), np.float32),
        np.where(valid[:, None], poses, np.nan),
        valid,
        attrs={"hand": side, **TRACKER_ATTRS, "source": "tests"},
        extras=extras or {},
    )
    save(rec, path)
    return path


def export(*args):
    return subprocess.run(
        [sys.executable, "-m", "maghand.cli", "export", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def elementary(axis: str, degrees: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) about one axis, written out (not scipy's Euler code)."""
    a = np.radians(degrees)
    c, s, one, zero = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    rows = {
        "x": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
        "y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
        "z": [[c, -s, zero], [s, c, zero], [zero, zero, one]],
    }[axis]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def bvh_joint_positions_cm(path) -> dict[str, np.ndarray]:
    """World positions (N, 3) cm of every joint and end site of a BVH file: the bvh package parses, this test
    does the kinematics."""
    from bvh import Bvh

    mocap = Bvh(path.read_text())
    n = mocap.nframes
    world = {}

    def local_rotation(name):
        channels = mocap.joint_channels(name)
        out = np.broadcast_to(np.eye(3), (n, 3, 3))
        values = np.array(mocap.frames_joint_channels(name, channels), dtype=float)
        for k, channel in enumerate(channels):
            if channel.endswith("rotation"):
                out = out @ elementary(channel[0].lower(), values[:, k])
        position = np.zeros((n, 3))
        for k, channel in enumerate(channels):
            if channel.endswith("position"):
                position[:, "XYZ".index(channel[0])] = values[:, k]
        return out, position

    for name in mocap.get_joints_names():
        joint = mocap.get_joint(name)
        offset = np.array(mocap.joint_offset(name), dtype=float)
        rotation, position = local_rotation(name)
        parent = mocap.joint_parent(name)
        if parent is None:
            world[name] = (rotation, position + offset)
        else:
            parent_rotation, parent_position = world[parent.name]
            world[name] = (parent_rotation @ rotation, parent_position + parent_rotation @ offset)
        for child in joint.filter("End"):  # the End Site: a fixed offset in this joint's frame
            end_offset = np.array([float(v) for v in child["OFFSET"]])
            world[name + "_end"] = (world[name][0], world[name][1] + world[name][0] @ end_offset)
    return {name: position for name, (_, position) in world.items()}


@pytest.mark.parametrize("side", ["right", "left"])
def test_bvh_joints_through_an_independent_parser_equal_the_hand_model(tmp_path, side):
    hand = HandModel(side)
    poses = random_poses(40, hand, seed=3 if side == "right" else 4)
    valid = np.ones(40, bool)
    valid[[7, 8]] = False  # BVH has no gap: these frames hold frame 6's pose
    source = write_recording(tmp_path / "in.h5", poses, valid, side)
    result = export(source, "--bvh", tmp_path / "hand.bvh")
    assert result.returncode == 0, result.stderr
    joints = bvh_joint_positions_cm(tmp_path / "hand.bvh")
    expected = hand.forward(np.where(valid[:, None], poses, poses[6]))["joints"] * 1e3  # (N, 5, 4, 3) mm
    np.testing.assert_allclose(
        joints["palm"] * 10, np.where(valid[:, None], poses, poses[6])[:, :3] * 1e3, atol=TOLERANCE_MM
    )
    for f, finger in enumerate(FINGERS):
        for k, name in enumerate(
            (f"{finger}_proximal", f"{finger}_intermediate", f"{finger}_distal", f"{finger}_distal_end")
        ):
            np.testing.assert_allclose(joints[name] * 10, expected[:, f, k], atol=TOLERANCE_MM, err_msg=name)


def test_bvh_frame_time_is_the_recordings(tmp_path):
    from bvh import Bvh

    hand = HandModel("right")
    source = write_recording(tmp_path / "in.h5", random_poses(10, hand, 1), np.ones(10, bool), rate_hz=240.0)
    assert export(source, "--bvh", tmp_path / "h.bvh").returncode == 0
    mocap = Bvh((tmp_path / "h.bvh").read_text())
    assert mocap.nframes == 10 and abs(mocap.frame_time - 1 / 240) < 1e-8


def test_c3d_points_read_by_ezc3d_equal_the_hand_model_and_mark_gaps(tmp_path):
    import ezc3d

    hand = HandModel("left")
    poses = random_poses(30, hand, seed=5)
    valid = np.ones(30, bool)
    valid[12] = False
    source = write_recording(tmp_path / "in.h5", poses, valid, "left", rate_hz=120.0)
    assert export(source, "--c3d", tmp_path / "hand.c3d").returncode == 0
    c3d = ezc3d.c3d(str(tmp_path / "hand.c3d"))
    labels = c3d["parameters"]["POINT"]["LABELS"]["value"]
    assert labels == list(MARKER_NAMES) + ["palm"] + list(JOINT_POINT_NAMES)
    assert c3d["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert c3d["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(120.0)
    assert c3d["parameters"]["MAGHAND"]["HAND"]["value"] == ["left"]
    points = np.transpose(c3d["data"]["points"][:3], (2, 1, 0))  # (N, P, 3) mm
    out = hand.forward(poses)
    ok = np.flatnonzero(valid)
    np.testing.assert_allclose(points[ok, :7], out["marker_positions"][ok] * 1e3, atol=TOLERANCE_MM)
    np.testing.assert_allclose(points[ok, 7], poses[ok, :3] * 1e3, atol=TOLERANCE_MM)
    np.testing.assert_allclose(points[ok, 8:], out["joints"][ok].reshape(len(ok), 20, 3) * 1e3, atol=TOLERANCE_MM)
    assert np.all(np.isnan(points[12]))  # an invalid frame is a gap, not a made-up hand


def test_csv_columns_carry_units_and_gaps_stay_empty(tmp_path):
    hand = HandModel("right")
    poses = random_poses(20, hand, seed=6)
    valid = np.ones(20, bool)
    valid[3] = False
    source = write_recording(tmp_path / "in.h5", poses, valid)
    assert export(source, "--csv", tmp_path / "hand.csv").returncode == 0
    table = pd.read_csv(tmp_path / "hand.csv")
    assert list(table.columns[:5]) == ["time_s", "valid", "palm_x_m", "palm_y_m", "palm_z_m"]
    assert table.columns[9] == "thumb_proximal_flexion_deg" and len(table.columns) == 34
    np.testing.assert_allclose(table.iloc[[0, 1, 2, 4], 2:].to_numpy(), poses[[0, 1, 2, 4]], rtol=1e-8, atol=1e-12)
    assert table["valid"].tolist()[2:5] == [1, 0, 1] and table.iloc[3, 2:].isna().all()


def test_estimate_source_exports_the_adapters_estimate(tmp_path):
    hand = HandModel("right")
    poses = random_poses(10, hand, seed=7)
    estimate = poses + 0.001
    source = write_recording(tmp_path / "in.h5", poses, np.ones(10, bool), extras={"estimate": estimate})
    assert export(source, "--source", "estimate", "--csv", tmp_path / "e.csv").returncode == 0
    np.testing.assert_allclose(pd.read_csv(tmp_path / "e.csv").iloc[:, 2:].to_numpy(), estimate, atol=1e-9)
    plain = write_recording(tmp_path / "plain.h5", poses, np.ones(10, bool))
    result = export(plain, "--source", "estimate", "--csv", tmp_path / "x.csv")
    assert result.returncode == 2 and "extras/estimate" in result.stderr and not (tmp_path / "x.csv").exists()


def test_export_writes_over_nothing_it_was_not_told_to(tmp_path):
    hand = HandModel("right")
    source = write_recording(tmp_path / "in.h5", random_poses(5, hand, 8), np.ones(5, bool))
    before = source.read_bytes()
    result = export(source, "--bvh", source)
    assert result.returncode == 2 and "is the input" in result.stderr and source.read_bytes() == before
    existing = tmp_path / "old.csv"
    existing.write_text("keep me")
    result = export(source, "--csv", existing)
    assert result.returncode == 2 and "--overwrite" in result.stderr and existing.read_text() == "keep me"
    assert export(source, "--csv", existing, "--overwrite").returncode == 0 and existing.read_text() != "keep me"
    result = export(tmp_path / "missing.h5", "--csv", tmp_path / "m.csv")
    assert result.returncode == 2 and "missing.h5" in result.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.h5", "old.csv"]  # no temporary file left


def live_recording(path, n=240, rate_hz=120.0, lost=(), hand="right", pose_valid=False, seed=9):
    """A recording as ``maghand live --record`` writes it: host arrival times in bursts (4 frames a chunk, and a
    burst every 30 frames that arrives late), device times on the device's clock (whole microseconds), no valid
    pose, the adapter's estimate and its validity; frames ``lost`` never arrived."""
    keep = np.setdiff1d(np.arange(n + len(lost)), lost)
    device = 1234.5 + np.round(keep / rate_hz * 1e6) * 1e-6
    host = np.floor(keep / 4) * 4 / rate_hz * 1.02 + 0.01 + np.where(keep % 30 < 4, 0.02, 0.0)
    host = np.maximum.accumulate(host) + np.arange(len(keep)) * 1e-6  # strictly increasing, as the adapter keeps them
    poses = random_poses(len(keep), HandModel("left" if hand == "left" else "right"), seed)
    valid = np.ones(len(keep), bool)
    valid[5] = False
    extras = {
        "estimate": poses,
        "estimate_valid": valid[:, None].astype(float),
        "device_time_s": device,
        "sequence": keep.astype(float),
    }
    rec = Recording(
        host,
        np.zeros((len(keep), 7, 32), np.float32),
        poses if pose_valid else np.full((len(keep), 32), np.nan),
        np.full(len(keep), pose_valid),
        attrs={"hand": hand, **TRACKER_ATTRS, "source": "maghand.live.adapter"},
        extras=extras,
    )
    save(rec, path)
    return path, poses, valid


def export_here(*args):
    from maghand.cli.export import main

    return main([str(a) for a in args])


def test_a_live_recording_exports_at_the_devices_rate_and_duration(tmp_path, capsys):
    """Bursty host times would give 122 frames/s and a longer session; the device's clock gives its 120 Hz, and
    frames x period equals its duration within one frame in BVH, C3D and CSV (no --source: the estimate)."""
    import ezc3d
    from bvh import Bvh

    source, poses, valid = live_recording(tmp_path / "live.h5")
    rec_time = __import__("maghand.io.recording", fromlist=["load"]).load(source).time
    assert abs(1 / np.median(np.diff(rec_time)) - 120) > 2  # the host's own times are off
    assert (
        export_here(source, "--bvh", tmp_path / "a.bvh", "--c3d", tmp_path / "a.c3d", "--csv", tmp_path / "a.csv") == 0
    )
    assert "estimate" in capsys.readouterr().out
    device_duration = 240 / 120.0
    mocap = Bvh((tmp_path / "a.bvh").read_text())
    assert mocap.nframes == 240 and mocap.frame_time == pytest.approx(1 / 120, abs=1e-6)  # stamps in whole us
    assert abs(mocap.nframes * mocap.frame_time - device_duration) < 1 / 120
    c3d = ezc3d.c3d(str(tmp_path / "a.c3d"))
    assert c3d["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(120.0, rel=1e-4)
    assert c3d["data"]["points"].shape[2] == 240
    assert c3d["parameters"]["MAGHAND"]["POSE_SOURCE"]["value"] == ["estimate"]
    table = pd.read_csv(tmp_path / "a.csv")
    np.testing.assert_allclose(np.diff(table["time_s"]), 1 / 120, atol=1e-6)
    assert table["time_s"][0] == pytest.approx(rec_time[0])
    assert table["valid"].tolist()[4:7] == [1, 0, 1]  # the adapter's own validity of its estimate
    np.testing.assert_allclose(table.iloc[[0, 1], 2:].to_numpy(), poses[[0, 1]], rtol=1e-8, atol=1e-12)


def test_frames_lost_on_the_way_are_gaps_on_the_devices_grid(tmp_path):
    import ezc3d
    from bvh import Bvh

    source, poses, _ = live_recording(tmp_path / "live.h5", n=100, lost=(50, 51, 52))
    assert (
        export_here(source, "--bvh", tmp_path / "a.bvh", "--c3d", tmp_path / "a.c3d", "--csv", tmp_path / "a.csv") == 0
    )
    mocap = Bvh((tmp_path / "a.bvh").read_text())
    assert mocap.nframes == 103 and mocap.frame_time == pytest.approx(1 / 120, abs=1e-6)
    points = ezc3d.c3d(str(tmp_path / "a.c3d"))["data"]["points"]
    assert points.shape[2] == 103 and np.all(np.isnan(points[:3, :, 50:53])) and np.isfinite(points[:3, :, 53]).all()
    table = pd.read_csv(tmp_path / "a.csv")
    assert len(table) == 100 and table["time_s"][50] - table["time_s"][49] == pytest.approx(4 / 120, abs=1e-6)


def test_a_device_that_restarted_falls_back_to_host_times(tmp_path):
    from maghand.io.recording import load
    from maghand.io.timeline import timeline

    source, _, _ = live_recording(tmp_path / "live.h5", n=60)
    rec = load(source)
    rec.extras["device_time_s"][30:] -= 100.0  # the device's clock ran back
    frames = timeline(rec)
    assert frames.source == "host" and frames.n_slots == 60
    assert frames.period_s == pytest.approx((rec.time[-1] - rec.time[0]) / 59)


def test_device_slots_come_from_its_counter_or_its_steady_stamps():
    from maghand.io.timeline import timeline

    def rec_with(device, sequence=None):
        extras = {"device_time_s": device} | ({} if sequence is None else {"sequence": sequence})
        return SimpleNamespace(time=np.arange(len(device)) * 0.01, extras=extras, n_frames=len(device))

    steady = np.r_[0:20, 23:40] / 100.0  # 3 frames lost, no counter: the stamps' grid shows them
    frames = timeline(rec_with(steady))
    assert frames.n_slots == 40 and frames.period_s == pytest.approx(0.01)
    jitter = np.arange(40) / 100.0 + np.random.default_rng(2).uniform(0, 0.007, 40)  # late writes, no grid
    frames = timeline(rec_with(jitter))
    assert frames.source == "device" and frames.n_slots == 40
    assert abs(frames.duration_s - (jitter[-1] - jitter[0] + frames.period_s)) <= frames.period_s / 2
    late = np.arange(360) / 120.0
    late[0] += 0.003  # the first stamp written late: the median step is still the device's
    assert timeline(rec_with(late)).rate_hz == pytest.approx(120.0)
    alternating = np.cumsum(np.r_[0, np.tile([8333e-6, 8333e-6, 8334e-6], 20000)])  # 120 Hz in whole us, 1 h
    frames = timeline(rec_with(alternating, np.arange(alternating.size)))
    assert abs(frames.duration_s - (alternating[-1] - alternating[0] + frames.period_s)) < frames.period_s / 2
    assert frames.rate_hz == pytest.approx(120.0, rel=1e-6)
    counted = timeline(rec_with(jitter, np.r_[2**32 - 2 : 2**32, 0:38] % 2**32))  # the counter wraps
    assert counted.n_slots == 40 and list(counted.slots[:4]) == [0, 1, 2, 3]


def test_an_empty_pose_names_the_flag_and_an_unknown_side_asks_for_hand(tmp_path, capsys):
    source, _, _ = live_recording(tmp_path / "live.h5", n=20)
    assert export_here(source, "--source", "pose", "--csv", tmp_path / "x.csv") == 2
    err = capsys.readouterr().err
    assert "no frame has a valid pose to export" in err and "--source estimate" in err
    assert not (tmp_path / "x.csv").exists()
    both, _, _ = live_recording(tmp_path / "both.h5", n=20, hand="both")
    assert export_here(both, "--csv", tmp_path / "x.csv") == 2 and "--hand" in capsys.readouterr().err
    assert export_here(both, "--csv", tmp_path / "x.csv", "--hand", "left") == 0
    truth, poses, _ = live_recording(tmp_path / "truth.h5", n=20, pose_valid=True)  # a valid pose wins
    assert export_here(truth, "--csv", tmp_path / "t.csv") == 0 and " of pose " in capsys.readouterr().out


def test_euler_angles_rebuild_every_rotation_even_at_gimbal_lock():
    from maghand.exports.bvh import euler_zxy_deg

    rng = np.random.default_rng(11)
    angles = rng.uniform(-180, 180, (200, 3))
    angles[:, 1] /= 2.01  # X within (-90, 90): one decomposition per rotation
    angles[:50, 1] = 90.0  # locked: the X angle at +-90 degrees, exactly and nearly
    angles[50:100, 1] = -90.0
    angles[100:120, 1] = 90.0 - 1e-7
    matrices = elementary("z", angles[:, 0]) @ elementary("x", angles[:, 1]) @ elementary("y", angles[:, 2])
    euler = euler_zxy_deg(matrices)
    rebuilt = elementary("z", euler[:, 0]) @ elementary("x", euler[:, 1]) @ elementary("y", euler[:, 2])
    np.testing.assert_allclose(rebuilt, matrices, atol=1e-9)
    np.testing.assert_allclose(euler[120:], angles[120:], atol=1e-7)  # away from the lock: the angles themselves


def test_bvh_of_right_angle_fingers_is_right_and_warns_nothing(tmp_path, recwarn):
    import warnings

    hand = HandModel("right")
    poses = random_poses(12, hand, seed=12)
    poses[:, 7:] = 0.0
    poses[:, 7::5] = 90.0  # every proximal flexion at a right angle, then the palm turned a right angle too
    poses[6:, 3:7] = Rotation.from_euler("x", 90, degrees=True).as_quat()
    source = write_recording(tmp_path / "in.h5", poses, np.ones(12, bool))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert export_here(source, "--bvh", tmp_path / "r.bvh") == 0
    joints = bvh_joint_positions_cm(tmp_path / "r.bvh")
    expected = hand.forward(poses)["joints"] * 1e3
    for f, finger in enumerate(FINGERS):
        for k, name in enumerate((f"{finger}_proximal", f"{finger}_intermediate", f"{finger}_distal")):
            np.testing.assert_allclose(joints[name] * 10, expected[:, f, k], atol=TOLERANCE_MM, err_msg=name)


EDGES = {  # which of 12 frames have a valid pose: the session edges a consumer of recordings meets
    "first frames invalid": np.arange(12) >= 4,
    "last frames invalid": np.arange(12) < 8,
    "a gap": (np.arange(12) < 5) | (np.arange(12) >= 8),
    "a single valid frame": np.arange(12) == 6,
}


@pytest.mark.parametrize("edge", EDGES)
def test_session_edges_export_no_nan_and_hold_the_right_pose(tmp_path, edge):
    """BVH holds, for an invalid frame, the last valid pose before it, or the first valid one before the first
    (never frame 0's missing pose: no NaN in the file); CSV and C3D keep every invalid frame a gap and every
    valid one exact. The held index here is written out frame by frame."""
    import ezc3d

    hand = HandModel("right")
    poses = random_poses(12, hand, seed=21)
    valid = EDGES[edge]
    source = write_recording(tmp_path / "in.h5", poses, valid)
    out = {suffix: tmp_path / f"hand.{suffix}" for suffix in ("bvh", "csv", "c3d")}
    assert export_here(source, "--bvh", out["bvh"], "--csv", out["csv"], "--c3d", out["c3d"]) == 0
    first = int(np.flatnonzero(valid)[0])
    held = [max((j for j in range(i + 1) if valid[j]), default=first) for i in range(12)]
    text = out["bvh"].read_text()
    assert "nan" not in text.lower()
    joints = bvh_joint_positions_cm(out["bvh"])
    np.testing.assert_allclose(joints["palm"] * 10, poses[held, :3] * 1e3, atol=TOLERANCE_MM)
    tip = hand.forward(poses[held])["joints"][:, 1, 3] * 1e3  # the index fingertip, mm
    np.testing.assert_allclose(joints["index_distal_end"] * 10, tip, atol=TOLERANCE_MM)
    table = pd.read_csv(out["csv"])
    assert table["valid"].tolist() == valid.astype(int).tolist()
    np.testing.assert_allclose(table.iloc[valid, 2:].to_numpy(), poses[valid], rtol=1e-8, atol=1e-12)
    assert table.iloc[~valid, 2:].isna().all().all()
    points = np.transpose(ezc3d.c3d(str(out["c3d"]))["data"]["points"][:3], (2, 1, 0))  # (N, P, 3) mm
    np.testing.assert_allclose(points[valid, 7], poses[valid, :3] * 1e3, atol=TOLERANCE_MM)
    assert np.all(np.isnan(points[~valid])) and np.all(np.isfinite(points[valid]))


@pytest.mark.parametrize(
    "options, side, scale", [([], "right", 1.0), (["--hand-scale", "1.2", "--hand", "left"], "left", 1.2)]
)
def test_hand_and_hand_scale_give_the_skeleton_they_name(tmp_path, options, side, scale):
    """The BVH skeleton is the hand the options name: its side, and every bone ``--hand-scale`` times the default
    hand's (the joints through the independent parser equal HandModel(side).scaled(scale)'s)."""
    hand = HandModel(side).scaled(scale)
    poses = random_poses(6, HandModel("right"), seed=31)
    source = write_recording(tmp_path / "in.h5", poses, np.ones(6, bool), "right")
    assert export_here(source, "--bvh", tmp_path / "h.bvh", *options) == 0
    joints = bvh_joint_positions_cm(tmp_path / "h.bvh")
    expected = hand.forward(poses)["joints"] * 1e3
    for f, finger in enumerate(FINGERS):
        np.testing.assert_allclose(joints[f"{finger}_distal_end"] * 10, expected[:, f, 3], atol=TOLERANCE_MM)


@pytest.mark.parametrize("source", ["pose", "estimate"])
def test_view_source_shows_the_poses_it_names_and_first_invalid_frames_as_gaps(tmp_path, monkeypatch, source):
    """``maghand view --source``: the replayed frames carry the recording's pose or the adapter's estimate (as
    the export does, maghand.exports.poses_of), an invalid frame no palm; the page's server is a stand-in here."""
    from maghand.cli import view
    from maghand.live import webview

    published = []

    class Server:
        def __init__(self, port, host="127.0.0.1", mode="live", on_message=None):
            self.port, self.info, self.url = 1, {}, "http://127.0.0.1:1/"

        def publish(self, message):
            published.append(message)

        def close(self):
            pass

    monkeypatch.setattr(webview, "ViewServer", Server)
    monkeypatch.setattr(view.signal, "signal", lambda *a: None)
    hand = HandModel("right")
    poses = random_poses(6, hand, seed=41)
    valid = np.arange(6) >= 2  # the first two frames invalid
    estimate = poses + 0.002
    path = write_recording(tmp_path / "in.h5", poses, valid, extras={"estimate": estimate})
    assert view.main([str(path), "--source", source, "--speed", "20", "--duration", "0.4", "--quiet"]) == 0
    seen = {m["index"]: m for m in published}
    assert {0, 1, 2, 3} <= set(seen)
    expected = estimate if source == "estimate" else poses
    for k, message in seen.items():
        if source == "pose" and k < 2:
            assert message["valid"] is False and message["palm"] is None and "joints" not in message
        else:
            np.testing.assert_allclose(message["palm"], expected[k, :3], atol=1e-12)
