"""The recorder's parts: alignment, clocks, Leap bones, NatNet packets, Motive frames, log importers."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.io import protocol, recording
from maghand.io.recording import RecordingError
from maghand.forward.physics import MarkerSet
from maghand.pose import FINGER_NAMES, FINGER_SLICE, FINGERS
from maghand.record import importers, leap, optitrack
from maghand.record.align import PALM_COLUMNS, Columns, align
from maghand.record.rig import client_command
from maghand.io.clock import DeviceClock, RoundTripOffset, StreamClock
from maghand.record.samples import write_motive_csv, write_samples
from maghand.record.world import World
from maghand.forward.hand import HandModel

# -- alignment -----------------------------------------------------------------------------------------------


def test_align_is_exact_for_linear_motion_and_uniform_rotation():
    """Linear interpolation of a straight-line motion and Slerp of a constant-rate rotation are exact."""
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 1, 200))
    velocity, start = np.array([0.1, -0.2, 0.05]), np.array([0.0, 0.01, 0.1])
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    omega = 2.0  # rad/s

    def truth(times):
        return np.hstack(
            [start + np.outer(times, velocity), Rotation.from_rotvec(np.outer(omega * times, axis)).as_quat()]
        )

    frames = np.linspace(0.05, 0.95, 77)
    out = align(frames, t, truth(t), np.ones(t.size, bool), PALM_COLUMNS, max_gap_s=1.0)
    assert out.valid.all()
    np.testing.assert_allclose(out.values[:, :3], truth(frames)[:, :3], atol=1e-12)
    dq = Rotation.from_quat(out.values[:, 3:]).inv() * Rotation.from_quat(truth(frames)[:, 3:])
    assert np.max(dq.magnitude()) < 1e-9


@pytest.mark.parametrize("at, before, after, expected", [(0.5, 179.0, -179.0, 180.0), (0.25, 170.0, -170.0, 175.0)])
def test_align_interpolates_angles_across_the_wrap(at, before, after, expected):
    out = align(
        np.array([at]),
        np.array([0.0, 1.0]),
        np.array([[before], [after]]),
        np.ones(2, bool),
        Columns(angles_deg=(0,)),
        max_gap_s=2.0,
    )
    assert out.values[0, 0] == pytest.approx(expected)


def test_align_marks_missing_stale_and_invalid_frames():
    times = np.array([0.00, 0.01, 0.02, 0.06, 0.07, 0.08, 0.09])
    valid = np.array([True, True, True, True, False, True, True])
    values = np.arange(7.0)[:, None]
    frames = np.array([-0.005, 0.005, 0.02, 0.04, 0.065, 0.075, 0.085, 0.095])
    out = align(frames, times, values, valid, Columns(linear=(0,)), max_gap_s=0.025)
    #  before start | inside | exact | 40 ms gap | next to invalid (x2) | inside | after the end
    np.testing.assert_array_equal(out.valid, [False, True, True, False, False, False, True, False])
    assert out.values[1, 0] == pytest.approx(0.5) and out.values[2, 0] == 2.0 and out.values[6, 0] == pytest.approx(5.5)
    assert np.isnan(out.values[3, 0])
    np.testing.assert_allclose(out.gap_s[[1, 2, 3]], [0.005, 0.0, 0.02])


def test_align_without_samples_marks_every_frame_missing():
    out = align(np.array([0.1, 0.2]), np.zeros(0), np.zeros((0, 25)), np.zeros(0, bool), Columns(angles_deg=(0,)), 0.03)
    assert out.values.shape == (2, 25) and not out.valid.any() and np.all(np.isinf(out.gap_s))


# -- clocks ------------------------------------------------------------------------------------------------------


def test_device_clock_recovers_the_offset_from_late_bursty_arrivals():
    rng = np.random.default_rng(1)
    device = np.arange(0, 10, 1 / 120)
    offset, min_delay = 1234.5, 0.0004
    delay = min_delay + rng.exponential(0.003, device.size)
    arrival = np.maximum.accumulate(device + offset + delay)  # in-order delivery makes bursts
    clock = DeviceClock()
    mapped = np.array([clock.map(d, a) for d, a in zip(device, arrival)])
    error = mapped[240:] - (device[240:] + offset)
    assert np.all(error >= min_delay - 1e-4) and np.max(error) < min_delay + 3e-4


@pytest.mark.parametrize("quiet_s, limit_s", [(3.0, 1e-5), (0.4, 1e-4), (0.05, 1e-3)])
def test_device_clock_holds_on_a_busy_machine_and_follows_drift(quiet_s, limit_s):
    """A receiver that waits 10-40 ms for a CPU except ``quiet_s`` of every 3 s, a device clock 60 ppm fast:
    the lower envelope over 20 s maps every sample within ``limit_s`` of its true time (plus the smallest
    delay); a running minimum over 2 s was 10 ms off here. Its uncertainty stays below its own bound."""
    rng = np.random.default_rng(2)
    device = np.arange(0, 60, 1 / 120)
    true_host = 777.0 + device * (1 + 60e-6)
    min_delay = 0.0004
    busy = (device % 3.0) > quiet_s
    delay = min_delay + np.where(busy, 0.010 + rng.exponential(0.01, device.size), rng.exponential(0.0005, device.size))
    arrival = np.maximum.accumulate(true_host + delay)
    clock = DeviceClock()
    mapped = np.array([clock.map(d, a) for d, a in zip(device, arrival)])
    error = mapped - true_host - min_delay
    settled = device > 20.0  # one window of history
    assert np.max(np.abs(error[settled])) < limit_s
    assert clock.jumps == 0 and clock.uncertainty_s < limit_s


def test_device_clock_envelope_is_exact_on_a_line_and_below_every_sample():
    """Independent check of the hull: samples on a line plus positive delays give back the line itself, and the
    fitted line never lies above a kept bucket minimum."""
    rng = np.random.default_rng(3)
    device = np.sort(rng.uniform(0, 20, 3000))
    line = 5.0 - 40e-6 * device
    lag = line + np.where(rng.random(device.size) < 0.2, 0.0, rng.exponential(0.002, device.size))
    clock = DeviceClock(bucket_s=0.5)
    for d, y in zip(device, lag):
        clock.map(d, d + y)
    bucket = (device // 0.5).astype(int)
    kept = device >= device[-1] - clock.window_s + 0.5  # within the window: every such bucket's minimum is kept
    for b in np.unique(bucket[kept]):
        fastest = np.flatnonzero(bucket == b)[np.argmin(lag[bucket == b])]
        assert clock.offset_at(device[fastest]) <= lag[fastest] + 1e-12
    np.testing.assert_allclose(
        [clock.offset_at(d) for d in (0.0, 10.0, 20.0)], 5.0 - 40e-6 * np.array([0, 10, 20.0]), atol=1e-9
    )


@pytest.mark.parametrize("drift", [900e-6, -900e-6])
def test_device_clock_follows_a_drift_within_its_bound(drift):
    """The accepting side of the drift bound: a clock 900 ppm off (beyond any crystal) is still followed."""
    device = np.arange(0, 30, 1 / 120)
    arrival = 50.0 + device * (1 + drift) + 0.0004
    clock = DeviceClock()
    mapped = np.array([clock.map(d, a) for d, a in zip(device, arrival)])
    np.testing.assert_allclose(mapped[device > 3.0], arrival[device > 3.0], atol=1e-9)


def test_device_clock_does_not_read_a_growing_backlog_as_drift():
    """A receiver that falls ever further behind (0.5 s of backlog per second, the whole window long: a starved
    adapter at 240 Hz) raises the lower envelope too; read as drift, every mapped time would carry the backlog.
    Held at 1000 ppm, the mapping stays on the first, fastest arrival: within the bound's 1 ms per second."""
    device = np.arange(0, 8, 1 / 240)
    true_host = 900.0 + device
    arrival = true_host + 0.0004 + 0.5 * device
    clock = DeviceClock()
    mapped = np.array([clock.map(d, a) for d, a in zip(device, arrival)])
    error = mapped - true_host - 0.0004
    assert np.all(np.abs(error) <= 1e-3 * device + 1e-9), error.max()


def test_stream_clock_maps_the_first_samples_in_hindsight():
    device = np.arange(0, 3, 1 / 60)
    delay = np.full(device.size, 0.0003)
    delay[:3] = [0.004, 0.003, 0.002]  # the first frames arrive late (start-up)
    clock, out = StreamClock(hold_s=0.5), []
    for k, (d, a) in enumerate(zip(device, device + 50.0 + delay)):
        out += clock.push(d, a, k)
    times, payloads = np.array([t for t, _ in out]), [p for _, p in out]
    assert payloads == list(range(device.size))  # every sample, in order, none lost in the hold
    np.testing.assert_allclose(times - (device + 50.0), 0.0003, atol=1e-9)  # the first ones too


def test_round_trip_offset_uses_the_fastest_exchange():
    est = RoundTripOffset()
    offset = 37.25
    for t0, up, down in [(0.0, 0.004, 0.001), (1.0, 0.0002, 0.0002), (2.0, 0.01, 0.0)]:
        est.add(t0, t0 + up + offset, t0 + up + down)
    assert est.offset_s == pytest.approx(offset, abs=1e-12)
    assert est.uncertainty_s == pytest.approx(0.0002)


# -- Leap bones --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("side", ["right", "left"])
def test_leap_bones_round_trip_to_the_finger_angles(side):
    hand = HandModel(side)
    pose = World("free", 3.0, seed=4, hand=side).pose(np.linspace(0, 3, 90))
    palm, bones = leap.bones_from_pose(pose, hand)
    np.testing.assert_allclose(leap.finger_angles_from_bones(palm, bones, hand), pose[:, FINGER_SLICE], atol=1e-8)


def test_leap_bone_axes_follow_the_skeleton():
    """Independent of the angle inversion: each bone's LeapC -z axis points from its joint to the next one."""
    hand = HandModel("right")
    pose = World("free", 2.0, seed=5).pose(np.linspace(0, 2, 40))
    _, bones = leap.bones_from_pose(pose, hand)
    joints = hand.forward(pose)["joints"]  # (N, 5, 4, 3)
    for f in range(5):
        for s, b in enumerate((0, 1, 3) if f == 0 else (1, 2, 3)):
            direction = joints[:, f, s + 1] - joints[:, f, s]
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            np.testing.assert_allclose(Rotation.from_quat(bones[:, f, b]).apply([0, 0, -1]), direction, atol=1e-9)


def test_leap_frames_decode_both_formats_and_the_unity_wrap():
    hand = HandModel("right")
    pose = World("paper", 1.0, seed=6).pose([0.3])
    palm, bones = leap.bones_from_pose(pose, hand)
    unity = json.loads(leap.encode_frame(3, 12_000_000, "right", True, "unity", angles_deg=pose[0, FINGER_SLICE]))
    raw = np.array(unity["hands"][0]["local_euler_deg"])
    assert raw.min() >= 0 and raw.max() < 360 and np.any(pose[0, FINGER_SLICE] < 0)  # negative angles arrive wrapped
    for fmt in ("unity", "leapc"):
        frame = leap.decode_frame(
            leap.encode_frame(
                3, 12_000_000, "right", True, fmt, angles_deg=pose[0, FINGER_SLICE], palm=palm[0], bones=bones[0]
            ),
            hand,
        )
        assert frame.tracked and frame.device_time_s == 12.0
        np.testing.assert_allclose(frame.finger_angles_deg, pose[0, FINGER_SLICE], atol=1e-3)
    lost = leap.decode_frame(leap.encode_frame(4, 1, "right", False, "unity"), hand)
    assert not lost.tracked
    with pytest.raises(ValueError, match="timestamp"):
        leap.decode_frame(b'{"hands": []}', hand)


# -- OptiTrack / NatNet -----------------------------------------------------------------------------------------


def test_natnet_frames_parse_with_the_natnet_client_library():
    from natnet import DataFrame, PacketBuffer, ServerInfo, Version

    buffer = PacketBuffer(optitrack.pack_server_info(data_port=1511))
    assert buffer.read_uint16() == optitrack.NAT_SERVERINFO
    buffer.read_uint16()
    info = ServerInfo.read_from_buffer(buffer, None)
    assert info.nat_net_protocol_version == Version(4, 1, 0, 0)
    for valid in (True, False):
        packet = optitrack.pack_frame(42, 12.345678, 1, [0.1, 0.2, 0.3], [0.0, 0.0, 0.6, 0.8], valid)
        buffer = PacketBuffer(packet)
        assert buffer.read_uint16() == optitrack.NAT_FRAMEOFDATA and buffer.read_uint16() == len(packet) - 4
        frame = DataFrame.read_from_buffer(buffer, info.nat_net_protocol_version)
        body = frame.rigid_bodies[0]
        assert frame.prefix.frame_number == 42 and frame.suffix.timestamp == 12.345678
        assert body.id_num == 1 and body.tracking_valid is valid
        np.testing.assert_allclose(body.pos, [0.1, 0.2, 0.3], rtol=1e-6)
        np.testing.assert_allclose(body.rot, [0.0, 0.0, 0.6, 0.8], rtol=1e-6)


def test_motive_y_up_frame():
    frame = optitrack.MotiveFrame("y", origin_m=(0.5, 0.0, -0.2))
    pos, quat = frame.to_array(np.array([[0.5, 0.3, -0.2]]), np.array([[0, 0, 0, 1.0]]))
    np.testing.assert_allclose(pos, [[0, 0, 0.3]], atol=1e-15)  # Motive's up (Y) is the array's z
    yaw_motive = Rotation.from_euler("y", 30, degrees=True).as_quat()  # turning about Motive's up axis
    _, quat = frame.to_array(np.zeros(3), yaw_motive)
    np.testing.assert_allclose(Rotation.from_quat(quat).as_rotvec(), [[0, 0, np.radians(30)]], atol=1e-12)
    rng = np.random.default_rng(2)
    p, q = rng.normal(size=(5, 3)), Rotation.random(5, random_state=3).as_quat()
    p2, q2 = frame.to_array(*frame.from_array(p, q))
    np.testing.assert_allclose(p2, p, atol=1e-12)
    assert np.max((Rotation.from_quat(q2).inv() * Rotation.from_quat(q)).magnitude()) < 1e-9


# -- importers ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """IM3D byte log at 60 Hz, Motive CSV at 120 Hz (mm, offset clock, occlusions), Leap logs at 110 Hz."""
    from maghand.sim.simulator import Simulator

    tmp = tmp_path_factory.mktemp("logs")
    world, rng = World("free", 4.0, seed=7), np.random.default_rng(8)
    frame_t = np.arange(0, 4.0, 1 / 60)
    volts = Simulator().voltages(world.pose(frame_t), rng=rng)
    start_us = 5_000_000
    (tmp / "frames.bin").write_bytes(
        b"".join(
            protocol.encode_demodulated(k, start_us + int(round(t * 1e6)), v)
            for k, (t, v) in enumerate(zip(frame_t, volts))
        )
    )
    opti_t = 0.003 + np.arange(480) / 120  # samples fall between the frames, 3 ms after a frame time at most
    palm = world.pose(opti_t)[:, :7]
    occluded = (opti_t > 1.0) & (opti_t < 1.2)
    pos_m, quat_m = optitrack.MotiveFrame("y").from_array(palm[:, :3], palm[:, 3:7])
    write_motive_csv(tmp / "take.csv", opti_t + 100.0, pos_m, quat_m, ~occluded, units="Millimeters")
    leap_t = 0.002 + np.arange(440) / 110
    pose = world.pose(leap_t)
    lost = (leap_t > 2.0) & (leap_t < 2.1)
    table = {"timestamp_us": ((leap_t + 9.0) * 1e6).round(), "tracked": (~lost).astype(int)}
    table.update({name: np.mod(pose[:, 7 + k], 360.0) for k, name in enumerate(FINGER_NAMES)})
    import pandas as pd

    pd.DataFrame(table).to_csv(tmp / "leap_unity.csv", index=False)
    palm_leap, bones = leap.bones_from_pose(pose, HandModel("right"))
    quats = {f"palm_q{c}": palm_leap[:, i] for i, c in enumerate("xyzw")}
    for f, finger in enumerate(FINGERS):
        for b, bone in enumerate(leap.BONES):
            quats.update({f"{finger}_{bone}_q{c}": bones[:, f, b, i] for i, c in enumerate("xyzw")})
    bone_table = pd.DataFrame({"timestamp_us": table["timestamp_us"], **quats})
    bone_table.loc[lost, list(quats)] = np.nan  # a lost hand leaves empty cells
    bone_table.to_csv(tmp / "leap_bones.csv", index=False)
    entries = [
        json.loads(
            leap.encode_frame(
                k, int(table["timestamp_us"][k]), "right", not lost[k], "leapc", palm=palm_leap[k], bones=bones[k]
            )
        )
        for k in range(len(leap_t))
    ]
    (tmp / "leap.json").write_text(json.dumps(entries))
    truth = world.pose(frame_t)

    def bracket_valid(sample_t, sample_ok):  # the samples either side of each frame, by index arithmetic
        j = np.floor((frame_t - sample_t[0]) / (sample_t[1] - sample_t[0])).astype(int)
        inside = (j >= 0) & (j + 1 < sample_t.size)
        j = np.clip(j, 0, sample_t.size - 2)
        return inside & sample_ok[j] & sample_ok[j + 1]

    expect = bracket_valid(opti_t, ~occluded) & bracket_valid(leap_t, ~lost)
    return {"dir": tmp, "truth": truth, "frame_t": frame_t, "expect_valid": expect}


@pytest.mark.parametrize("leap_log", ["leap_unity.csv", "leap_bones.csv", "leap.json"])
def test_import_merges_the_logs_onto_the_im3d_frames(logs, leap_log):
    d = logs["dir"]
    rec = importers.import_session(
        d / "frames.bin", d / "take.csv", d / leap_log, motive_offset_s=5.0 - 100.0, leap_offset_s=5.0 - 9.0
    )
    assert rec.n_frames == len(logs["frame_t"]) and rec.voltages.shape[1:] == (7, 32)
    np.testing.assert_allclose(rec.time, logs["frame_t"], atol=1e-6)
    np.testing.assert_array_equal(rec.valid, logs["expect_valid"])
    assert 0 < np.sum(~rec.valid) < 40
    v, truth = rec.valid, logs["truth"]
    assert np.max(np.linalg.norm(rec.pose[v, :3] - truth[v, :3], axis=1)) < 2e-4  # m: linear between 120 Hz samples
    assert np.max(np.abs(rec.pose[v, 7:] - truth[v, 7:])) < 1.0  # degrees: linear between 110 Hz samples
    path = recording.save(rec, d / f"imported_{leap_log}.h5")
    assert recording.load(path).extras["sequence"][-1] == len(logs["frame_t"]) - 1


def import_command(
    im3d: Path, motive: Path, leap: Path, motive_offset_s: float, leap_offset_s: float, out: Path
) -> list[str]:
    """The ``maghand record import`` command line of the three devices' logs, with each optical log's offset (s)."""
    import sys

    logs = ["--im3d", str(im3d), "--motive", str(motive), "--leap", str(leap)]
    offsets = ["--motive-offset", str(motive_offset_s), "--leap-offset", str(leap_offset_s)]
    return [sys.executable, "-m", "maghand.cli.record", "import", *logs, *offsets, "--out", str(out)]


def test_import_command_writes_a_loadable_recording(logs, tmp_path):
    import subprocess

    d, out = logs["dir"], tmp_path / "imported.h5"
    cmd = import_command(d / "frames.bin", d / "take.csv", d / "leap.json", -95, -4, out)
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    rec = recording.load(out)
    np.testing.assert_array_equal(rec.valid, logs["expect_valid"])
    missing = import_command(d / "frames.bin", d / "missing.csv", d / "leap.json", -95, -4, out)
    bad = subprocess.run([*missing, "--overwrite"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "missing.csv: no such Motive CSV" in bad.stderr


SAMPLES = Path(__file__).resolve().parent / "data"


def test_committed_sample_logs_import_onto_the_truth_they_were_made_from(tmp_path):
    """tests/data/ (written by `python -m maghand.record.samples`) imports with docs/recorder.md's command."""
    import subprocess

    info = json.loads((SAMPLES / "samples.json").read_text())
    for leap_log in ("leap_unity.csv", "leap_unity.json"):
        out = tmp_path / f"samples_{Path(leap_log).suffix[1:]}.h5"
        cmd = import_command(
            SAMPLES / "im3d_frames.bin",
            SAMPLES / "motive_take.csv",
            SAMPLES / leap_log,
            info["motive_offset_s"],
            info["leap_offset_s"],
            out,
        )
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        rec = recording.load(out)
        truth = write_samples(tmp_path / "again", info["seconds"])  # the same world, made again
        assert rec.n_frames == len(truth["frame_t"])
        np.testing.assert_allclose(rec.voltages, recording.load(out).voltages)
        v = rec.valid
        assert 0.6 < v.mean() < 1.0, "the occlusion and the lost hand leave some frames invalid"
        assert np.max(np.linalg.norm(rec.pose[v, :3] - truth["truth"][v, :3], axis=1)) < 2e-4
        assert np.max(np.abs(rec.pose[v, 7:] - truth["truth"][v, 7:])) < 1.0


def test_import_errors_name_the_file_and_field(logs, tmp_path):
    d = logs["dir"]
    opti_t = np.arange(0, 1, 1 / 120)
    write_motive_csv(
        tmp_path / "euler.csv", opti_t, np.zeros((120, 3)), np.zeros((120, 4)), np.ones(120, bool), rotation="XYZ"
    )
    with pytest.raises(RecordingError, match="euler.csv: field 'Rotation Type'"):
        importers.import_session(d / "frames.bin", tmp_path / "euler.csv", d / "leap_unity.csv")
    with pytest.raises(RecordingError, match="no rigid body 'wrist'"):
        importers.import_session(d / "frames.bin", d / "take.csv", d / "leap_unity.csv", rigid_body="wrist")
    (tmp_path / "noise.bin").write_bytes(np.random.default_rng(0).integers(1, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(RecordingError, match="noise.bin: field 'frames': no valid IM3D frame"):
        importers.import_session(tmp_path / "noise.bin", d / "take.csv", d / "leap_unity.csv")
    (tmp_path / "leap.csv").write_text("frame,thumb_proximal_flexion\n1,3.0\n")
    with pytest.raises(RecordingError, match="leap.csv: field 'timestamp_us'"):
        importers.import_session(d / "frames.bin", d / "take.csv", tmp_path / "leap.csv")


# -- the client's stream handling ------------------------------------------------------------------------------


def test_client_skips_malformed_messages_and_keeps_the_stream():
    import socket

    from maghand.record import wire
    from maghand.record.client import ClientSettings, RecordClient

    client = RecordClient(ClientSettings(out="unused.h5"))
    ours, theirs = socket.socketpair()
    client.conn, server = wire.Connection(ours), wire.Connection(theirs)
    good = {"type": "im3d", "t": 1.0, "device_t": 5.0, "seq": 7, "v": wire.pack_voltages(np.ones((7, 32)))}
    for message in (
        {"type": "im3d", "t": 0.5},
        {**good, "v": "AAAA"},
        good,
        {"type": "optitrack", "t": "x"},
        {**good, "seq": 9, "t": 1.1},
        {"type": "end"},
    ):
        server.send(message)
    client.receive_loop(n_markers=7)
    assert client.state.malformed == 3 and client.state.end_reason == "server finished"
    assert [f[1] for f in client.state.frames] == [7, 9] and client.state.im3d_gaps.lost == 1
    server.close()
    client.conn.close()


def drained_client(leap_times, trickle=()):
    """A client whose stream has ended with frames at 0..1 s and OptiTrack past them; Leap's samples at
    ``leap_times`` (s, server time) so far, and ``trickle``: more of them, sent one every 50 ms by a late sender
    while the client drains."""
    import threading
    import time

    from maghand.record.client import ClientSettings, RecordClient

    client = RecordClient(ClientSettings(out="unused.h5"))
    client.offset.add(0.0, 0.0, 0.0)  # server and host clocks equal
    client.state.frames = [(t, k, t, None) for k, t in enumerate(np.arange(0.0, 1.0001, 0.1))]
    for t in (0.0, 0.5, 1.2):
        client.optitrack.append(t, np.zeros(7), True)
    for t in leap_times:
        client.leap.append(t, np.zeros(25), True)

    def send_late():
        for t in trickle:
            time.sleep(0.05)
            client.leap.append(t, np.zeros(25), True)

    sender = threading.Thread(target=send_late)
    return client, sender


def test_the_client_waits_for_a_late_senders_last_samples_after_the_stream_ends():
    client, sender = drained_client([0.0, 0.3], trickle=[0.5, 0.7, 0.9, 1.1])
    sender.start()
    assert client.drain_sources(limit_s=60.0) == "passed"
    sender.join()
    assert client.leap.latest() == 1.1 and client.leap.received == 6  # every sample the late sender sent


def test_the_client_stops_waiting_for_a_quiet_sender_or_at_its_limit():
    client, _ = drained_client([0.0, 0.3])  # Leap went quiet before the last frame
    assert client.drain_sources(limit_s=60.0) == "quiet"
    client, sender = drained_client([0.0], trickle=[0.01 * k for k in range(1, 40)])  # never passes the last frame
    sender.start()
    assert client.drain_sources(limit_s=0.5) == "limit"
    sender.join()


def test_the_client_does_not_wait_once_every_source_has_passed_the_last_frame():
    client, _ = drained_client([0.0, 1.1])
    assert client.drain_sources(limit_s=60.0) == "passed"
    client, _ = drained_client([0.0, 1.1])
    client.offset = type(client.offset)()  # the server's clock never known: nothing to wait for
    assert client.drain_sources(limit_s=60.0) == "no clock"


def test_device_clock_reset_and_jump_are_re_anchored_at_once():
    """A device clock reset to 0 (or a +1000 s glitch) used to leave ~2 s of samples mapped with the old offset."""
    clock = DeviceClock(window_s=2.0)
    rng = np.random.default_rng(0)
    host = 50.0 + np.arange(0, 10, 1 / 60)
    device = host - 40.0  # device clock 40 s behind the host
    device[host >= 55.0] -= device[host >= 55.0][0]  # reset to 0 at host 55 s
    device[host >= 58.0] += 1000.0  # and a glitch forward at host 58 s
    arrival = host + rng.exponential(0.002, host.size)
    mapped = np.array([clock.map(d, a) for d, a in zip(device, arrival)])
    assert clock.jumps == 2
    after = (host > 55.05) & ((host < 58.0) | (host > 58.05))
    assert np.max(np.abs(mapped[after] - host[after])) < 0.01


def test_record_client_against_a_closed_port_says_so_and_exits_2(tmp_path):
    import socket
    import subprocess
    import sys

    with socket.socket() as probe:  # a port that was free a moment ago: nothing listens there
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    done = subprocess.run(
        [sys.executable, *client_command(f"127.0.0.1:{port}", "t", "emulated:0", tmp_path / "x.h5")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "cannot reach the record server" in done.stderr
    assert "Traceback" not in done.stderr and not list(tmp_path.iterdir())


def test_a_streaming_recording_grows_under_a_temporary_name_and_is_renamed_at_close(tmp_path):
    """An existing file of the name stays whole until the session closes; the attributes known only at the end
    are in the renamed file."""
    from maghand.io.outputs import growing_path
    from maghand.io.streaming import StreamingRecordingWriter

    path = tmp_path / "s.h5"
    path.write_bytes(b"the previous session")
    attrs = {
        "marker_frequencies_hz": list(MarkerSet().frequencies_hz),
        "coil_pitch_m": 0.04,
        "coil_radius_m": 0.015,
        "source": "test",
        "hand": "right",
    }
    writer = StreamingRecordingWriter(path, 7, attrs, flush_interval_s=0.0)
    for k in range(5):
        writer.append(time=k / 60, voltages=np.full((7, 32), 1e-3), pose=np.full(32, np.nan), valid=False)
    assert path.read_bytes() == b"the previous session"
    assert growing_path(path) == writer.partial_path and recording.load(writer.partial_path).n_frames == 5
    writer.close(attrs={"clock_uncertainty_s": {"im3d": {"max": 1e-4, "last": 1e-5}}})
    rec = recording.load(path)
    assert rec.n_frames == 5 and rec.attrs["clock_uncertainty_s"]["im3d"]["last"] == 1e-5
    assert not writer.partial_path.exists()


def test_a_streaming_recording_that_wrote_nothing_can_be_discarded(tmp_path):
    from maghand.io.streaming import StreamingRecordingWriter

    path = tmp_path / "s.h5"
    path.write_bytes(b"keep")
    writer = StreamingRecordingWriter(path, 7, {"source": "test"})
    writer.close(keep=False)
    assert path.read_bytes() == b"keep" and list(tmp_path.iterdir()) == [path]


def test_kernel_time_stamps_give_a_datagrams_age_however_late_it_is_read():
    """A datagram read 0.3 s after it came is 0.3 s old whatever the machine did meanwhile (its arrival is the
    kernel's stamp, not the moment this process got to read it)."""
    import socket
    import time

    from maghand.io.clock import enable_kernel_timestamps, recv_with_age

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        assert enable_kernel_timestamps(rx)
        # Linux turns receive stamping on through deferred work (a static key): a datagram that arrives before it
        # runs is stamped when read. Wait until a datagram left 50 ms in the queue shows its age, then measure.
        for _ in range(100):
            tx.sendto(b"warm-up", rx.getsockname())
            time.sleep(0.05)
            if recv_with_age(rx)[2] >= 0.04:
                break
        sent = time.monotonic()  # before the send: the kernel's stamp cannot precede it, however late we run
        tx.sendto(b"frame", rx.getsockname())
        time.sleep(0.3)
        data, _, age = recv_with_age(rx)
        read = time.monotonic()
    assert data == b"frame"
    assert 0.3 - 0.01 <= age <= read - sent + 0.01


def test_import_of_a_capture_from_the_tracker_alone_has_no_ground_truth(logs, tmp_path, capsys):
    """``record import`` required --motive and --leap: a capture from a tracker alone could not be imported."""
    from maghand.cli.record import main

    d, out = logs["dir"], tmp_path / "tracker_only.h5"
    assert main(["import", "--im3d", str(d / "frames.bin"), "--out", str(out)]) == 0
    rec = recording.load(out)
    assert rec.n_frames == len(logs["frame_t"]) and rec.voltages.shape[1:] == (7, 32)
    assert not rec.valid.any() and np.isnan(rec.pose).all()
    np.testing.assert_allclose(rec.extras["device_time_s"] - rec.extras["device_time_s"][0], rec.time)
    err = capsys.readouterr().err
    assert "without ground truth" in err and "maghand estimate" in err
    half = ["import", "--im3d", str(d / "frames.bin"), "--motive", str(d / "take.csv"), "--out", str(tmp_path / "h.h5")]
    assert main(half) == 2 and "together" in capsys.readouterr().err and not (tmp_path / "h.h5").exists()


def test_the_record_clients_summary_names_what_it_recorded():
    from maghand.record.client import summary_lines

    done = {
        "frames": 600,
        "valid": 540,
        "end": "server ended",
        "im3d_lost": 2,
        "malformed_messages": 0,
        "optitrack_samples": 1200,
        "optitrack_lost": 1,
        "optitrack_invalid": 3,
        "leap_samples": 1100,
        "leap_lost": 4,
        "leap_no_hand": 5,
    }
    lines = summary_lines(done, 10.0, "s1.h5")
    assert lines[0] == "600 frames in 10.0 s (60.0 frames/s), 90.0 % with ground truth; ended: server ended"
    assert "im3d lost 2" in lines[1] and "optitrack 1200 samples, lost 1, invalid 3" in lines[1]
    assert lines[-1] == "wrote s1.h5"


def _stamping_warmed(rx, tx) -> None:
    """Wait until the kernel stamps datagrams on arrival (Linux turns stamping on through deferred work: one that
    arrives before that is stamped when read): a datagram left 50 ms in the queue shows its age."""
    import socket
    import time

    from maghand.io.clock import recv_with_age

    rx.setblocking(True)
    for _ in range(100):
        tx.sendto(b"warm-up", rx.getsockname())
        time.sleep(0.05)
        if recv_with_age(rx)[2] >= 0.04:
            break
    rx.settimeout(None)
    assert isinstance(rx, socket.socket)


def test_kernel_stamped_arrivals_are_the_read_time_less_the_age_for_natnet_and_leap():
    """A datagram read 0.2 s after it came arrived 0.2 s before the read, on the source's clock: the socket
    wrapper natnet reads through and the Leap source both subtract the age (never add it)."""
    import socket
    import time

    from maghand.io.clock import KernelStampedSocket, enable_kernel_timestamps

    hand = HandModel("right")
    source = leap.EmulatedLeapSource(0, hand)
    try:
        with (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx,
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx,
        ):
            rx.bind(("127.0.0.1", 0))
            assert enable_kernel_timestamps(rx)
            _stamping_warmed(rx, tx)
            wrapped = KernelStampedSocket(rx)
            sent = time.monotonic()
            tx.sendto(b"natnet", rx.getsockname())
            time.sleep(0.2)
            data, _ = wrapped.recvfrom(65536)
            read = time.monotonic()
            assert data == b"natnet" and sent - 0.01 <= wrapped.last_arrival <= read - 0.19

            _stamping_warmed(source.sock, tx)
            sent = time.monotonic()
            tx.sendto(leap.encode_frame(1, 5_000_000, "right", False, "unity"), ("127.0.0.1", source.port))
            time.sleep(0.2)
            frames = source.read(0.5)
            read = time.monotonic()
    finally:
        source.close()
    assert len(frames) == 1 and sent - 0.01 <= frames[0].arrival_s <= read - 0.19


def test_the_load_bound_counts_bytes_not_elements(tmp_path, monkeypatch):
    """A recording's declared size is its datasets' bytes: a bound between its element count and its byte count
    refuses it (an element count would let 8x more through), a bound at its bytes accepts it."""
    import h5py

    rec = recording.Recording(
        np.arange(50) / 60.0,
        np.zeros((50, 7, 32), np.float32),
        np.full((50, 32), np.nan),
        np.zeros(50, bool),
        attrs={
            "marker_frequencies_hz": [1.0] * 7,
            "coil_pitch_m": 0.04,
            "coil_radius_m": 0.015,
            "source": "t",
            "hand": "right",
        },
    )
    path = tmp_path / "r.h5"
    recording.save(rec, path)
    with h5py.File(path, "r") as f:
        datasets: list = []
        f.visititems(lambda name, item: datasets.append(item) if isinstance(item, h5py.Dataset) else None)
        elements = sum(ds.size for ds in datasets)
        nbytes = sum(ds.size * ds.dtype.itemsize for ds in datasets)
    assert nbytes > 2 * elements
    monkeypatch.setattr(recording, "MAX_LOAD_BYTES", nbytes)
    assert recording.load(path).n_frames == 50
    monkeypatch.setattr(recording, "MAX_LOAD_BYTES", (elements + nbytes) // 2)
    with pytest.raises(RecordingError, match="refusing to load more than"):
        recording.load(path)


def test_the_growing_file_is_the_newest_temporary_whatever_its_name(tmp_path):
    """A killed session left one temporary, the running one writes another: the newest by modification time is
    the one growing (whichever sorts first by name); with none left, the renamed file itself."""
    import os

    from maghand.io.outputs import growing_path

    path = tmp_path / "s.h5"
    assert growing_path(path) == path
    low, high = tmp_path / "s.partial-100.h5", tmp_path / "s.partial-999.h5"
    for newest, oldest in ((low, high), (high, low)):
        for p in (low, high):
            p.write_bytes(b"x")
        os.utime(oldest, ns=(10**18, 10**18))
        os.utime(newest, ns=(2 * 10**18, 2 * 10**18))
        assert growing_path(path) == newest
    low.unlink()
    high.unlink()
    (tmp_path / "other.partial-5.h5").write_bytes(b"x")  # another output's temporary is not this one's
    assert growing_path(path) == path
