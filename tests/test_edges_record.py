"""The recorder's alignment (maghand.record.align) at its edges, against values computed here: the gap limit
inclusive on both sides of it, a frame exactly at the first or the last sample, a sample flagged valid with a
missing value, one valid sample alone, and the two sources' validity kept apart in the merged pose."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from maghand.record.align import Columns, align, merge_pose

LINEAR = Columns(linear=(0,))


def test_the_gap_limit_is_inclusive():
    times, values, valid = np.array([0.0, 0.25, 0.5]), np.array([[0.0], [1.0], [3.0]]), np.ones(3, bool)
    frames = np.array([0.125, 0.375])
    out = align(frames, times, values, valid, LINEAR, max_gap_s=0.25)
    assert out.valid.all()
    np.testing.assert_allclose(out.values[:, 0], [0.5, 2.0])
    assert not align(frames, times, values, valid, LINEAR, max_gap_s=0.25 * (1 - 1e-9)).valid.any()


def test_frames_exactly_at_the_first_and_last_sample_take_them_as_they_are():
    times, values = np.array([1.0, 2.0, 3.0]), np.array([[10.0], [20.0], [30.0]])
    out = align(np.array([1.0, 3.0, 3.0 + 1e-9, 1.0 - 1e-9]), times, values, np.ones(3, bool), LINEAR, 1.5)
    np.testing.assert_array_equal(out.valid, [True, True, False, False])
    np.testing.assert_array_equal(out.values[:2, 0], [10.0, 30.0])
    np.testing.assert_allclose(out.gap_s, [0.0, 0.0, 1e-9, 1e-9], atol=1e-15)


def test_a_sample_flagged_valid_with_a_missing_value_invalidates_its_brackets_only():
    times = np.arange(5) * 0.1
    values = np.array([[0.0], [1.0], [np.nan], [3.0], [4.0]])
    frames = np.array([0.05, 0.15, 0.25, 0.35])
    out = align(frames, times, values, np.ones(5, bool), LINEAR, 0.2)
    np.testing.assert_array_equal(out.valid, [True, False, False, True])
    np.testing.assert_allclose(out.values[[0, 3], 0], [0.5, 3.5])
    assert np.isnan(out.values[1:3]).all()


def test_one_valid_sample_alone_gives_its_own_frame_only():
    out = align(
        np.array([0.1, 0.2, 0.3]),
        np.array([0.2]),
        np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0]]),
        np.ones(1, bool),
        Columns(linear=(0, 1, 2), quaternion=3),
        1.0,
    )
    np.testing.assert_array_equal(out.valid, [False, True, False])
    np.testing.assert_array_equal(out.values[1], [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("palm_ok, fingers_ok", [(True, False), (False, True)])
def test_a_merged_frame_is_valid_only_where_both_sources_are_and_keeps_each_ones_values(palm_ok, fingers_ok):
    frames = np.array([0.5])
    times = np.array([0.0, 1.0])
    palm = (
        times,
        np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0], [0.2, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0]]),
        np.full(2, palm_ok),
    )
    fingers = (times, np.array([np.full(25, 10.0), np.full(25, 30.0)]), np.full(2, fingers_ok))
    pose, valid, opti, leap = merge_pose(frames, palm, fingers, 2.0, 2.0)
    assert not valid.any() and opti.valid[0] == palm_ok and leap.valid[0] == fingers_ok
    if palm_ok:
        np.testing.assert_allclose(pose[0, :7], [0.1, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], atol=1e-12)  # w >= 0
        assert np.isnan(pose[0, 7:]).all()
    else:
        np.testing.assert_allclose(pose[0, 7:], 20.0)
        assert np.isnan(pose[0, :7]).all()


def test_the_finger_and_palm_gap_limits_are_each_sources_own():
    """Samples 0.4 s apart around a frame: a 0.5 s limit bridges them, a 0.1 s one does not; each source takes
    its own limit (the palm's 0.5 s and the fingers' 0.1 s, then the other way round)."""
    times, frames = np.array([0.0, 0.4]), np.array([0.2])
    palm = (times, np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0]] * 2), np.ones(2, bool))
    fingers = (times, np.array([np.full(25, 10.0), np.full(25, 30.0)]), np.ones(2, bool))
    _, valid, opti, leap = merge_pose(frames, palm, fingers, palm_gap_s=0.5, finger_gap_s=0.1)
    assert opti.valid[0] and not leap.valid[0] and not valid[0]
    pose, valid, opti, leap = merge_pose(frames, palm, fingers, palm_gap_s=0.1, finger_gap_s=0.5)
    assert not opti.valid[0] and leap.valid[0] and not valid[0]
    np.testing.assert_allclose(pose[0, 7:], 20.0)  # half way from 10 to 30 degrees


def test_a_repeated_identical_sample_is_accepted_and_unsorted_samples_refused():
    """A sample delivered twice (same time, same value) is allowed; times that go back are a ValueError."""
    values = np.array([[0.0], [1.0], [1.0], [3.0]])
    out = align(np.array([0.25, 0.75]), np.array([0.0, 0.5, 0.5, 1.0]), values, np.ones(4, bool), LINEAR, 1.0)
    assert out.valid.all()
    np.testing.assert_allclose(out.values[:, 0], [0.5, 2.0])  # 0 -> 1 and 1 -> 3, half way
    with pytest.raises(ValueError, match="sorted"):
        align(np.array([0.25]), np.array([0.0, 1.0, 0.5]), values[:3], np.ones(3, bool), LINEAR, 1.0)


# -- kernel time stamps: the age is subtracted from the read time --------------------------------------------------


class StampedDatagrams:
    """A UDP socket stand-in: each ``recvmsg`` gives the next datagram with a kernel time stamp ``age_s`` before
    now (CLOCK_REALTIME, as Linux's SO_TIMESTAMPNS), then BlockingIOError."""

    def __init__(self, datagrams, age_s: float):
        self.datagrams, self.age_s = list(datagrams), age_s

    def recvmsg(self, bufsize, ancbufsize):
        import socket
        import struct
        import time

        from maghand.io.clock import SO_TIMESTAMPNS

        if not self.datagrams:
            raise BlockingIOError
        stamp = time.time() - self.age_s
        seconds = int(stamp)
        payload = struct.pack("qq", seconds, int((stamp - seconds) * 1e9))
        return self.datagrams.pop(0), [(socket.SOL_SOCKET, SO_TIMESTAMPNS, payload)], 0, ("127.0.0.1", 1)

    def settimeout(self, timeout):
        pass

    def setsockopt(self, *args):
        pass


def test_a_leap_datagrams_arrival_is_its_read_time_less_its_kernel_age():
    """A datagram that waited 0.25 s in the kernel, read at 100 s on the source's clock, arrived at 99.75 s: the
    Leap source subtracts the age (adding it would stamp every sample twice its age late)."""
    from maghand.forward.hand import HandModel
    from maghand.record import leap

    source = object.__new__(leap.EmulatedLeapSource)
    source.hand, source.clock = HandModel("right"), lambda: 100.0
    source.counters = {"frames": 0, "malformed": 0}
    frame = leap.encode_frame(3, 7_000_000, "right", True, "unity", angles_deg=np.full(25, 12.0))
    source.sock = StampedDatagrams([frame, b"not json"], age_s=0.25)
    frames = source.read(0.0)
    assert len(frames) == 1 and source.counters == {"frames": 1, "malformed": 1}
    assert 99.75 - 0.02 < frames[0].arrival_s <= 99.75
    assert frames[0].device_time_s == 7.0 and frames[0].frame_id == 3
    np.testing.assert_allclose(frames[0].finger_angles_deg, 12.0, atol=1e-4)


# -- Leap frames and the Motive frame -------------------------------------------------------------------------------


def test_a_leap_frame_takes_this_hands_angles_and_reads_microseconds():
    """A frame with both hands gives the right hand's angles to a right-hand model and the left's to a left-hand
    one, whichever comes first; the time stamp is in microseconds; a frame with only the other hand is no hand."""
    from maghand.forward.hand import HandModel
    from maghand.record.leap import decode_frame

    message = {
        "id": 9,
        "timestamp": 2_500_000,
        "hands": [
            {"type": "left", "local_euler_deg": [350.0] * 25},  # -10 degrees, Unity's wrapped form
            {"type": "right", "local_euler_deg": [20.0] * 25},
        ],
    }
    right, left = decode_frame(message, HandModel("right")), decode_frame(message, HandModel("left"))
    assert right.tracked and left.tracked and right.device_time_s == 2.5 and right.frame_id == 9
    np.testing.assert_allclose(right.finger_angles_deg, 20.0)
    np.testing.assert_allclose(left.finger_angles_deg, -10.0)
    only_left = {**message, "hands": message["hands"][:1]}
    frame = decode_frame(only_left, HandModel("right"))
    assert not frame.tracked and frame.finger_angles_deg is None


@pytest.mark.parametrize("up", ["y", "z"])
def test_the_motive_origin_is_subtracted_before_the_axes_are_turned(up):
    """The array's origin at (1, 2, 3) m in Motive: that point is the array's (0, 0, 0); 0.1 m along Motive's x
    is 0.1 m along the array's x either way up, 0.1 m along Motive's y is the array's z (Y up) or y (Z up)."""
    from maghand.record.optitrack import MotiveFrame

    frame = MotiveFrame(up, origin_m=(1.0, 2.0, 3.0))
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    points = np.array([[1.0, 2.0, 3.0], [1.1, 2.0, 3.0], [1.0, 2.1, 3.0]])
    pos, quat = frame.to_array(points, identity)
    expect_y = [0.0, 0.0, 0.1] if up == "y" else [0.0, 0.1, 0.0]
    np.testing.assert_allclose(pos, [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], expect_y], atol=1e-12)
    np.testing.assert_allclose(quat, identity, atol=1e-12)


def natnet_source(stamped):
    """A NatNetSource without its client: the palm is rigid body 1, Motive Z up, read-time stamp 7 s."""
    import queue

    from maghand.record.optitrack import MotiveFrame, NatNetSource

    source = object.__new__(NatNetSource)
    source.rigid_body_id, source.frame, source._arrival = 1, MotiveFrame("z"), 7.0
    source.counters = {"frames": 0, "malformed": 0, "missing_body": 0}
    source._queue, source._stamped = queue.Queue(), stamped
    return source


def natnet_frame(*bodies):
    from types import SimpleNamespace

    return SimpleNamespace(
        rigid_bodies=list(bodies), suffix=SimpleNamespace(timestamp=3.5), prefix=SimpleNamespace(frame_number=42)
    )


def test_a_natnet_frames_arrival_is_the_stamp_of_the_socket_that_read_last():
    """natnet parses each datagram as it reads it, so the frame came on the socket read last (the higher read
    count), stamped by the kernel; without kernel stamps it is the receiver's read time."""
    from types import SimpleNamespace

    body = SimpleNamespace(id_num=1, pos=(0.0, 0.0, 0.1), rot=(0.0, 0.0, 0.0, 1.0), tracking_valid=True)
    for counts, arrival in (((5, 9), 2.0), ((9, 5), 1.0)):
        sockets = [SimpleNamespace(stamped=True, read_count=c, last_arrival=a) for c, a in zip(counts, (1.0, 2.0))]
        source = natnet_source(sockets)
        source._on_frame(natnet_frame(body))
        sample = source.read(0.0)[0]
        assert sample.arrival_s == arrival and sample.valid and sample.device_time_s == 3.5
        np.testing.assert_allclose(sample.position_m, [0.0, 0.0, 0.1])
    source = natnet_source([SimpleNamespace(stamped=False, read_count=1, last_arrival=float("nan"))] * 2)
    source._on_frame(natnet_frame(body))
    assert source.read(0.0)[0].arrival_s == 7.0


def test_a_natnet_frame_without_the_palm_or_not_tracked_is_invalid():
    from types import SimpleNamespace

    source = natnet_source([SimpleNamespace(stamped=True, read_count=1, last_arrival=1.0)])
    other = SimpleNamespace(id_num=2, pos=(0.0, 0.0, 0.1), rot=(0.0, 0.0, 0.0, 1.0), tracking_valid=True)
    lost = SimpleNamespace(id_num=1, pos=(0.0, 0.0, 0.1), rot=(0.0, 0.0, 0.0, 1.0), tracking_valid=False)
    source._on_frame(natnet_frame(other))
    source._on_frame(natnet_frame(lost))
    missing, untracked = source.read(0.0)
    assert not missing.valid and np.isnan(missing.position_m).all() and source.counters["missing_body"] == 1
    assert not untracked.valid and untracked.frame_number == 42


# -- the importers' less-taken formats ----------------------------------------------------------------------------


@pytest.mark.parametrize("units, scale", [("Meters", 1.0), ("Centimeters", 100.0), ("Millimeters", 1000.0)])
def test_a_motive_csv_in_any_length_unit_reads_as_metres(tmp_path, units, scale):
    """The same positions written in m, cm and mm (Z up, so the axes are Motive's) read back in metres."""
    from maghand.record.importers import read_motive_csv
    from maghand.record.samples import write_motive_csv

    pos_m = np.array([[0.01, -0.02, 0.15], [0.03, 0.04, 0.12]])
    quat = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, np.sin(0.1), np.cos(0.1)]])
    written = pos_m * (scale if units == "Centimeters" else 1.0)  # the writer itself scales m to mm only
    write_motive_csv(tmp_path / "t.csv", [0.0, 0.01], written, quat, [True, True], units=units)
    times, values, valid = read_motive_csv(tmp_path / "t.csv", up="z")
    assert valid.all()
    np.testing.assert_allclose(times, [0.0, 0.01])
    np.testing.assert_allclose(values[:, :3], pos_m, atol=1e-9)
    np.testing.assert_allclose(values[:, 3:], quat, atol=1e-9)


def test_a_leap_csvs_tracked_column_marks_frames_lost_even_with_angles(tmp_path):
    """A row with ``tracked`` 0 is no hand though its angle cells are filled; Unity's 0..360 angles come back in
    (-180, 180]; ``time_s`` is read as seconds."""
    import pandas as pd

    from maghand.forward.hand import HandModel
    from maghand.pose import FINGER_NAMES
    from maghand.record.importers import read_leap_log

    table = {"time_s": [1.0, 1.01, 1.02], "tracked": [1, 0, 1]}
    table.update({name: [350.0, 10.0, 190.0] for name in FINGER_NAMES})
    pd.DataFrame(table).to_csv(tmp_path / "leap.csv", index=False)
    times, angles, tracked = read_leap_log(tmp_path / "leap.csv", HandModel("right"))
    np.testing.assert_array_equal(tracked, [True, False, True])
    np.testing.assert_allclose(times, [1.0, 1.01, 1.02])
    np.testing.assert_allclose(angles[[0, 2]], [[-10.0] * 25, [-170.0] * 25])


def test_a_frame_log_holding_every_frame_twice_imports_each_once(tmp_path):
    """A capture that repeats frames (the same device time twice: a re-sent block) keeps one of each."""
    from maghand.record.importers import import_session

    data = Path(__file__).parent / "data" / "im3d_frames.bin"
    (tmp_path / "twice.bin").write_bytes(data.read_bytes() * 2)
    once = import_session(data, None, None)
    twice = import_session(tmp_path / "twice.bin", None, None)
    assert twice.n_frames == once.n_frames
    np.testing.assert_array_equal(twice.time, once.time)
    np.testing.assert_array_equal(twice.voltages, once.voltages)


# -- the record client's pure parts ----------------------------------------------------------------------------


def test_frame_number_gaps_count_lost_samples_across_the_counters_wrap():
    """2^32 - 2, 2^32 - 1, 0, 2: one sample (1) lost, the wrap itself none."""
    from maghand.record.client import GapCounter

    gaps = GapCounter()
    for number in (2**32 - 2, 2**32 - 1, 0, 2):
        gaps(number)
    assert gaps.lost == 1


def test_trimming_a_sample_buffer_keeps_the_last_sample_before_the_time_as_a_bracket():
    from maghand.record.client import SampleBuffer

    for t, kept in ((2.5, [2.0, 3.0]), (2.0, [1.0, 2.0, 3.0]), (-1.0, [0.0, 1.0, 2.0, 3.0])):
        buffer = SampleBuffer(1)
        for s in (0.0, 1.0, 2.0, 3.0):
            buffer.append(s, [s], s != 1.0)
        buffer.trim_before(t)
        times, values, valid = buffer.snapshot()
        np.testing.assert_array_equal(times, kept)
        np.testing.assert_array_equal(values[:, 0], kept)
        np.testing.assert_array_equal(valid, [s != 1.0 for s in kept])
    assert buffer.received == 4 and buffer.invalid == 1


class FrameSink:
    """A streaming writer stand-in: the frames appended, by field."""

    def __init__(self):
        self.rows: list[dict] = []

    def append(self, **columns):
        self.rows.append(columns)


def offset_client(offset_s: float, **settings):
    """A record client whose server clock is ``offset_s`` ahead of its own (one exchange of no delay); host clock
    fixed at 100 s."""
    from types import SimpleNamespace

    from maghand.record.client import ClientSettings, RecordClient

    client = RecordClient(ClientSettings(out="unused.h5", **settings))
    client.offset.add(100.0, 100.0 + offset_s, 100.0)
    client.clock = SimpleNamespace(now=lambda: 100.0)
    return client


def test_leap_samples_go_onto_the_servers_clock_by_adding_its_offset():
    """The server's clock 10 s ahead: Leap samples at host 100 and 101 s are at server 110 and 111 s, so a frame
    at server 110.5 s is bracketed (20 degrees, half way) and the horizon is the Leap's 111 s, not 91 s."""
    client = offset_client(10.0, optitrack_gap=2.0, leap_gap=2.0)
    for host_t, angle in ((100.0, 10.0), (101.0, 30.0)):
        client.leap.append(host_t, np.full(25, angle), True)
    for server_t in (110.0, 112.0):
        client.optitrack.append(server_t, [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], True)
    assert client.horizon() == 111.0
    client.writer = sink = FrameSink()
    client.write([(110.5, 1, 5.0, np.zeros((7, 32))), (111.5, 2, 5.1, np.zeros((7, 32)))])
    first, second = sink.rows
    assert first["valid"] and first["leap_valid"] == 1.0 and first["server_time_s"] == 110.5
    np.testing.assert_allclose(first["pose"][7:], 20.0)
    assert first["leap_gap_s"] == pytest.approx(0.5)
    assert not second["valid"] and second["optitrack_valid"] == 1.0 and second["leap_valid"] == 0.0  # Leap ended
    assert (first["time"], second["time"]) == (0.0, 1.0)  # seconds from the first frame
    assert client.written == 2 and client.valid_written == 1


def test_a_frame_is_ready_once_every_source_has_passed_it_or_stale_seconds_before_now():
    """Now 100 s, --stale 0.25 s: a frame at 99.7 s is stale and goes; one at 99.8 s waits until every source has
    a sample past it; at the end (final) every frame goes."""
    client = offset_client(0.0, stale=0.25)
    client.state.frames = [(t, k, t, None) for k, t in enumerate((99.0, 99.7, 99.8, 99.9))]
    assert [f[0] for f in client.ready_frames(final=False)] == [99.0, 99.7]
    client.optitrack.append(99.85, np.zeros(7), True)
    client.leap.append(99.85, np.zeros(25), True)
    assert [f[0] for f in client.ready_frames(final=False)] == [99.8]
    assert [f[0] for f in client.ready_frames(final=True)] == [99.9]


# -- the server's and the wire's pure parts ------------------------------------------------------------------------


def test_the_outbox_holds_its_bound_and_drops_the_oldest():
    from maghand.record.server import Outbox

    box = Outbox(3)
    for k in range(5):
        box.put({"k": k})
    assert len(box) == 3 and box.dropped == 2
    first = box.take(0.0)
    box.put_back(first)
    assert [box.take(0.0)["k"] for _ in range(3)] == [2, 3, 4] and box.take(0.0) is None


def test_the_token_comes_from_the_option_then_the_file_stripped_then_the_environment(tmp_path):
    from maghand.record.server import TokenError, resolve_token

    (tmp_path / "token.txt").write_text("  s3cret\n")
    env = {"MAGHAND_RECORD_TOKEN": "from-env"}
    assert resolve_token("given", str(tmp_path / "token.txt"), env) == ("given", False)
    assert resolve_token(None, str(tmp_path / "token.txt"), env) == ("s3cret", False)
    assert resolve_token(None, None, env) == ("from-env", False)
    token, generated = resolve_token(None, None, {})
    assert generated and len(token) >= 16
    (tmp_path / "empty.txt").write_text("\n")
    with pytest.raises(TokenError, match="empty.txt: the token file is empty"):
        resolve_token(None, str(tmp_path / "empty.txt"), env)
    with pytest.raises(TokenError, match="missing.txt: cannot read"):
        resolve_token(None, str(tmp_path / "missing.txt"), env)


def test_a_message_of_exactly_the_limit_is_read_and_one_byte_more_refused():
    import io

    from maghand.record.wire import WireError, encode, read_message

    data = encode({"type": "ping", "t0": 1.5})
    body = len(data) - 4
    assert read_message(io.BytesIO(data), limit=body) == {"type": "ping", "t0": 1.5}
    with pytest.raises(WireError, match=f"message of {body} bytes announced \\(limit {body - 1}\\)"):
        read_message(io.BytesIO(data), limit=body - 1)
    assert read_message(io.BytesIO(b"")) is None
    with pytest.raises(WireError, match="closed inside a message"):
        read_message(io.BytesIO(data[:-1]))


def test_the_clock_uncertainty_keeps_each_streams_largest_and_last_value():
    from maghand.record.client import ClockUncertainty

    uncertainty = ClockUncertainty()
    for value in (2e-4, 5e-4, None, float("nan"), 1e-4):
        uncertainty.add("im3d", value)
    uncertainty.add("leap", 3e-3)
    assert uncertainty.as_dict() == {"im3d": {"max": 5e-4, "last": 1e-4}, "leap": {"max": 3e-3, "last": 3e-3}}


def test_a_leap_spec_names_the_emulators_port_up_to_65535(monkeypatch):
    from maghand.forward.hand import HandModel
    from maghand.record import leap

    opened = []
    monkeypatch.setattr(leap, "EmulatedLeapSource", lambda port, hand, clock: opened.append(port) or port)
    hand = HandModel("right")
    assert leap.open_leap("emulated:65535", hand) == 65535 and leap.open_leap("emulated:0", hand) == 0
    for spec in ("emulated:65536", "emulated:", "emulated:-1", "leapc", "emulated:80:81"):
        with pytest.raises(leap.LeapUnavailable, match="--leap must be"):
            leap.open_leap(spec, hand)
    assert opened == [65535, 0]


def test_a_natnet_request_is_its_id_only_when_its_size_is_the_rest_of_the_datagram():
    import struct

    from maghand.record.optitrack import NAT_CONNECT, parse_request

    request = struct.pack("<HH", NAT_CONNECT, 4) + b"ping"
    assert parse_request(request) == NAT_CONNECT
    assert parse_request(request[:-1]) is None and parse_request(request + b"x") is None
    assert parse_request(b"\x00\x00\x00") is None


def test_a_motive_csv_without_a_rigid_body_or_with_several_asks_for_the_palms(tmp_path):
    from maghand.io.recording import RecordingError
    from maghand.record.importers import read_motive_csv
    from maghand.record.samples import write_motive_csv

    path = tmp_path / "t.csv"
    write_motive_csv(path, [0.0], np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), [True])
    text = path.read_text().splitlines()
    for kinds, words in (("Marker", "0 rigid bodies"), (None, "2 rigid bodies")):
        lines = list(text)
        if kinds is None:  # the second half of the body columns named after another body
            lines[3] = lines[3].replace(",palm,palm,palm,palm,palm:Marker1", ",wrist,wrist,wrist,wrist,palm:Marker1")
        else:
            lines[2] = lines[2].replace("Rigid Body,", "Marker,").replace("Rigid Body Marker", "Marker")
        path.write_text("\n".join(lines) + "\n")
        with pytest.raises(RecordingError, match=f"t.csv: field 'Name': {words}"):
            read_motive_csv(path)


@pytest.mark.parametrize("command", ["server", "client"])
def test_the_settings_defaults_are_the_commands_defaults(command):
    """``maghand record server|client`` with only what it requires gives the settings a Python caller gets by
    default (one default in two places: a change to one would make the library and the command differ)."""
    import dataclasses

    from maghand.cli.record import build_parser
    from maghand.config import settings_from
    from maghand.record.client import ClientSettings
    from maghand.record.server import ServerSettings

    required = {"server": ["--im3d", "/dev/ttyUSB0"], "client": ["--out", "s.h5"]}[command]
    args = build_parser().parse_args([command, *required])
    cls = {"server": ServerSettings, "client": ClientSettings}[command]
    leave = ("command",) if command == "server" else ("command", "overwrite")
    if command == "server":
        args.frequencies = None  # filled from the physics when the command runs, as the settings' default is
    parsed = settings_from(cls, args, leave=leave)
    default = cls(**{f.name: getattr(parsed, f.name) for f in dataclasses.fields(cls) if f.name in ("im3d", "out")})
    for f in dataclasses.fields(cls):
        if f.name != "frequencies":
            assert getattr(parsed, f.name) == getattr(default, f.name), f.name


def test_the_server_welcomes_one_client_with_the_token_and_answers_its_pings_on_its_own_clock():
    """In process, over socket pairs: a client with the token is welcomed with the session and each ping is
    answered with its own t0 and the server's time (clock offset 1000 s); a wrong token and a second client are
    refused, each with its reason; when the client leaves its seat is free."""
    import socket
    import threading
    import time

    from maghand.record import wire
    from maghand.record.server import RecordServer, ServerSettings

    server = RecordServer(ServerSettings(im3d="loop://", token="s3cret", clock_offset=1000.0))

    def connect(token):
        ours, theirs = socket.socketpair()
        thread = threading.Thread(target=server.serve_client, args=(theirs, ("127.0.0.1", 5)))
        thread.start()
        conn = wire.Connection(ours)
        conn.send({"type": "hello", "version": wire.VERSION, "token": token})
        return conn, conn.receive(), thread

    client, welcome, thread = connect("s3cret")
    assert welcome["type"] == "welcome" and welcome["session"]["coil_pitch_m"] == server.settings.coil_pitch
    before = time.monotonic()
    client.send({"type": "ping", "t0": 1.5})
    pong = client.receive()
    assert pong["type"] == "pong" and pong["t0"] == 1.5
    assert before + 1000.0 <= pong["ts"] <= time.monotonic() + 1000.0
    for token, reason in (("wrong", "bad token"), ("s3cret", "another client is connected")):
        other, answer, other_thread = connect(token)
        assert answer == {"type": "refused", "reason": reason}
        other_thread.join(timeout=10)
        other.close()
    assert server.counters["refused"] == 1 and server.counters["clients"] == 1
    client.close()
    thread.join(timeout=10)
    assert server.client is None


def test_the_client_files_each_message_of_the_stream_where_it_belongs():
    """A pong sent at 99.99 s, stamped 110.0 s by the server and back at 100.01 s: the server is 10 s ahead,
    within 10 ms; an OptiTrack message is a palm sample at its server time (position then quaternion) counting
    a lost frame; each stream's clock uncertainty is kept."""
    client = offset_client(0.0)
    client.offset = type(client.offset)()
    client.clock.now = lambda: 100.01
    client.take({"type": "pong", "t0": 99.99, "ts": 110.0}, 7)
    assert client.offset.offset_s == pytest.approx(10.0, abs=1e-12)
    assert client.offset.uncertainty_s == pytest.approx(0.01, abs=1e-12)
    for frame, t in ((4, 110.0), (6, 110.01)):
        client.take(
            {
                "type": "optitrack",
                "t": t,
                "frame": frame,
                "valid": True,
                "p": [0.1, 0.2, 0.3],
                "q": [0, 0, 0, 1],
                "tu": 2e-4,
            },
            7,
        )
    times, values, valid = client.optitrack.snapshot()
    np.testing.assert_array_equal(times, [110.0, 110.01])
    np.testing.assert_array_equal(values[0], [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0])
    assert valid.all() and client.optitrack.frame_gaps.lost == 1
    assert client.clock_uncertainty.as_dict() == {"optitrack": {"max": 2e-4, "last": 2e-4}}


def test_the_importers_refuse_what_they_cannot_read_naming_the_file_and_field(tmp_path):
    from maghand.forward.hand import HandModel
    from maghand.io.recording import RecordingError
    from maghand.record.importers import read_im3d_log, read_leap_log, read_motive_csv
    from maghand.record.samples import write_motive_csv

    hand = HandModel("right")
    write_motive_csv(tmp_path / "in.csv", [0.0], np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]]), [True], "Inches")
    with pytest.raises(RecordingError, match="in.csv: field 'Length Units': unknown unit 'Inches'"):
        read_motive_csv(tmp_path / "in.csv")
    (tmp_path / "plain.csv").write_text("Format Version,1.23\n,Type,Rigid Body\n,Name,palm\n")
    with pytest.raises(RecordingError, match="plain.csv: field 'header'"):
        read_motive_csv(tmp_path / "plain.csv")
    (tmp_path / "leap.csv").write_text("timestamp_us,palm_qx\n1,0.0\n")
    with pytest.raises(RecordingError, match="leap.csv: field 'palm_qy': need the 25 angle columns or the bone"):
        read_leap_log(tmp_path / "leap.csv", hand)
    (tmp_path / "leap.jsonl").write_text('{"id": 1, "timestamp": 5}\n')
    with pytest.raises(RecordingError, match="leap.jsonl: field 'frames': Leap frame without"):
        read_leap_log(tmp_path / "leap.jsonl", hand)
    for read, args, what in (
        (read_motive_csv, (), "Motive CSV"),
        (read_leap_log, (hand,), "Leap log"),
        (read_im3d_log, ([1e5],), "IM3D frame log"),
    ):
        with pytest.raises(RecordingError, match=f"none: no such {what}"):
            read(tmp_path / "none", *args)


def test_a_leap_json_log_is_read_as_a_list_or_one_frame_per_line(tmp_path):
    from maghand.forward.hand import HandModel
    from maghand.record.importers import read_leap_log
    from maghand.record.leap import encode_frame

    frames = [
        encode_frame(0, 1_000_000, "right", True, "unity", angles_deg=np.full(25, 5.0)).decode(),
        encode_frame(1, 1_010_000, "right", False, "unity").decode(),
    ]
    (tmp_path / "list.json").write_text("[" + ",".join(frames) + "]")
    (tmp_path / "lines.jsonl").write_text("\n".join(frames) + "\n\n")
    for name in ("list.json", "lines.jsonl"):
        times, angles, tracked = read_leap_log(tmp_path / name, HandModel("right"))
        np.testing.assert_allclose(times, [1.0, 1.01])
        np.testing.assert_array_equal(tracked, [True, False])
        np.testing.assert_allclose(angles[0], 5.0, atol=1e-4)
        assert np.isnan(angles[1]).all()


def test_an_lsl_stream_goes_onto_the_servers_clock_and_is_interpolated_within_its_own_gap():
    """LSL samples at host 100 and 101 s (the server 10 s ahead): a frame at server 110.5 s takes their mean with
    --lsl-gap 2 s, none with 0.5 s; the horizon waits for the LSL stream (server 111 s), the others being at 112 s."""
    from types import SimpleNamespace

    from maghand.record.client import SampleBuffer

    for gap, valid in ((2.0, True), (0.5, False)):
        client = offset_client(10.0, optitrack_gap=2.0, leap_gap=2.0, lsl_gap=gap)
        client.lsl, client.lsl_buffer = SimpleNamespace(description={}), SampleBuffer(2)
        for host_t in (100.0, 101.0, 102.0):
            client.leap.append(host_t, np.zeros(25), True)
            client.optitrack.append(host_t + 10.0, [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], True)
        for host_t, values in ((100.0, [0.0, 0.0]), (101.0, [2.0, 4.0])):
            client.lsl_buffer.append(host_t, values, True)
        assert client.horizon() == 111.0
        client.writer = sink = FrameSink()
        client.write([(110.5, 1, 5.0, np.zeros((7, 32)))])
        (row,) = sink.rows
        assert row["lsl_valid"] == float(valid) and row["lsl_gap_s"] == pytest.approx(0.5)
        if valid:
            np.testing.assert_allclose(row["lsl"], [1.0, 2.0])
        else:
            assert np.isnan(row["lsl"]).all()


def test_im3d_frames_read_in_one_chunk_carry_their_device_seconds_and_the_chunks_arrival():
    """The committed capture (90 frames, device clock from 5 s at 60 Hz) read as one chunk: each frame's device
    time in seconds from its microseconds, its sequence number, and the one arrival the chunk was read at; a
    vanished port is reopened and counted, giving no frames."""
    import serial

    from maghand.forward.physics import MarkerSet
    from maghand.record.im3d import IM3DSource

    class Link:
        def __init__(self, chunks):
            self.chunks, self.opened = list(chunks), 0

        def read(self):
            chunk = self.chunks.pop(0)
            if isinstance(chunk, Exception):
                raise chunk
            return chunk

        def close(self):
            pass

        def open(self, stop):
            self.opened += 1
            return True

    data = (Path(__file__).parent / "data" / "im3d_frames.bin").read_bytes()
    source = IM3DSource("loop://", MarkerSet().frequencies_hz, clock=lambda: 42.0)
    source._link = Link([serial.SerialException("gone"), data + b"\x00"])
    assert source.read(lambda: False) == [] and source.counters.reconnects == 1
    samples = source.read(lambda: False)
    assert [s.sequence for s in samples] == list(range(90))
    np.testing.assert_allclose([s.device_time_s for s in samples], 5.0 + np.arange(90) / 60, atol=1e-6)
    assert {s.arrival_s for s in samples} == {42.0} and samples[0].voltages.shape == (7, 32)
    assert samples[0].voltages.dtype == np.float32


def test_a_leap_frame_that_is_not_one_is_refused_and_a_non_finite_hand_is_no_hand():
    from maghand.forward.hand import HandModel
    from maghand.record.leap import decode_frame, encode_frame, finger_angles_from_unity

    hand = HandModel("right")
    for message, words in (
        ({"id": 1, "hands": []}, "without 'timestamp' or 'hands'"),
        ({"timestamp": 1, "hands": [{"type": "right"}]}, "without 'local_euler_deg' or 'digits'"),
        (
            {"timestamp": 1, "hands": [{"type": "right", "palm": {"orientation": [0, 0, 0, 1]}, "digits": []}]},
            "5 digits",
        ),
    ):
        with pytest.raises(ValueError, match=words):
            decode_frame(message, hand)
    frame = decode_frame({"timestamp": 1, "hands": [{"type": "right", "local_euler_deg": [float("nan")] * 25}]}, hand)
    assert not frame.tracked and frame.finger_angles_deg is None and frame.frame_id is None
    with pytest.raises(ValueError, match="needs its finger angles"):
        encode_frame(1, 0, "right", True, "unity")
    with pytest.raises(ValueError, match="needs its palm and bone rotations"):
        encode_frame(1, 0, "right", True, "leapc", palm=np.array([0.0, 0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="expected 25 Unity angles"):
        finger_angles_from_unity(np.zeros((2, 24)))


def _leapc_datagrams(n: int, side: str = "right"):
    """``n`` LeapC-format datagrams of the paper session's first seconds and their true finger angles (N, 25)."""
    from maghand.forward.hand import HandModel
    from maghand.record import leap
    from maghand.record.world import World

    pose = World("paper", 10.0, 3).pose(np.linspace(0.0, 9.0, n))
    palm, bones = leap.bones_from_pose(pose, HandModel(side))
    return [leap.encode_frame(k, 1000 * k, side, True, "leapc", palm=palm[k], bones=bones[k]) for k in range(n)], pose[
        :, 7:
    ]


@pytest.mark.parametrize("side", ["right", "left"])
def test_leap_frames_decoded_together_are_each_frame_decoded_alone_and_a_bad_one_spoils_no_other(side):
    """decode_frames converts the bones of many frames in one call: the same frames as decode_frame one by one,
    the simulated hand's own angles, and a malformed datagram (bad JSON, a zero or NaN quaternion, the wrong shape)
    is None and counted while the frames beside it keep their angles."""
    import json

    from maghand.forward.hand import HandModel
    from maghand.record.leap import decode_frame, decode_frames

    hand = HandModel(side)
    good, truth = _leapc_datagrams(6, side)
    message = json.loads(good[1])
    zero = json.loads(good[1])
    zero["hands"][0]["digits"][2]["bones"][1]["rotation"] = [0.0, 0.0, 0.0, 0.0]
    nan_palm = json.loads(good[1])
    nan_palm["hands"][0]["palm"]["orientation"] = [float("nan"), 0.0, 0.0, 1.0]
    short_palm = {**message, "hands": [{**message["hands"][0], "palm": {"orientation": [0.0, 0.0, 1.0]}}]}
    unity = {"timestamp": 7, "hands": [{"type": side, "local_euler_deg": [10.0] * 25}]}
    other_hand = {"timestamp": 8, "hands": []}
    items = [good[0], b"{not json", zero, good[2], nan_palm, unity, short_palm, other_hand, good[3]]
    frames, malformed = decode_frames(items, hand)
    assert malformed == 4 and [f is None for f in frames] == [False, True, True, False, True, False, True, False, False]
    with pytest.raises(ValueError, match=r"^Leap frame: a palm or bone quaternion is zero or not finite$"):
        decode_frame(zero, hand)
    with pytest.raises(ValueError, match=r"^Leap frame: expected a palm quaternion of 4 values, got shape \(3,\)$"):
        decode_frame(short_palm, hand)
    for k, item in enumerate(items):
        if frames[k] is None:
            with pytest.raises(ValueError):
                decode_frame(item, hand)
            continue
        alone = decode_frame(item, hand)
        assert (frames[k].tracked, frames[k].device_time_s) == (alone.tracked, alone.device_time_s)
        if alone.tracked:
            np.testing.assert_array_equal(frames[k].finger_angles_deg, alone.finger_angles_deg)
    for k, j in ((0, 0), (3, 2), (8, 3)):
        np.testing.assert_allclose(frames[k].finger_angles_deg, truth[j], atol=1e-3)  # quaternions sent to 7 digits
    assert not frames[7].tracked and frames[7].finger_angles_deg is None
    assert decode_frames([], hand) == ([], 0)


def test_the_emulated_leap_source_hands_a_backlog_on_in_parts_with_each_datagrams_arrival():
    """A backlog of 300 datagrams (a reader that fell behind) comes out MAX_READ at a time, in order, each
    frame stamped with its kernel arrival (not the read's time), a malformed one counted and skipped."""
    import socket
    import time

    from maghand.forward.hand import HandModel
    from maghand.record.leap import MAX_READ, EmulatedLeapSource

    source = EmulatedLeapSource(0, HandModel("right"))
    try:
        good, _ = _leapc_datagrams(300)
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sent_at = time.monotonic()
        for k, data in enumerate(good):
            sender.sendto(b"[1, 2" if k == 10 else data, ("127.0.0.1", source.port))
        sender.close()
        time.sleep(0.3)
        first = source.read(0.5)
        read_at = time.monotonic()
        rest = source.read(0.5)
        assert len(first) == MAX_READ - 1 and len(rest) == 300 - MAX_READ  # the malformed one among the first
        ids = [f.frame_id for f in first + rest]
        assert ids == [k for k in range(300) if k != 10]
        arrivals = np.array([f.arrival_s for f in first])
        assert np.all(arrivals >= sent_at - 0.01) and np.all(arrivals < read_at - 0.2)  # sent, not read, times
        assert source.counters == {"frames": 299, "malformed": 1}
        assert source.read(0.01) == []
        sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender.sendto(good[0], ("127.0.0.1", source.port))
        sender.close()
        started = time.monotonic()
        assert len(source.read(3.0)) == 1 and time.monotonic() - started < 0.9  # what came is handed on at once
    finally:
        source.close()


def test_a_real_leaps_tracking_event_is_queued_as_a_message_and_decoded_in_reads():
    """The Ultraleap bindings' events (stand-ins here: the bindings are optional) are copied into the emulated
    service's message on the listener's thread and converted in read, together: the angles the bones imply, the
    other hand's event untracked, the event's frame id and the arrival at delivery."""
    import queue
    from types import SimpleNamespace as NS

    from maghand.forward.hand import HandModel
    from maghand.record import leap
    from maghand.record.world import World

    hand = HandModel("right")
    pose = World("paper", 10.0, 3).pose(np.array([1.0, 2.0]))
    palm, bones = leap.bones_from_pose(pose, hand)

    def quat(q):
        return NS(x=q[0], y=q[1], z=q[2], w=q[3])

    def event(k, side):
        digits = [NS(bones=[NS(rotation=quat(bones[k, f, b])) for b in range(4)]) for f in range(5)]
        h = NS(type=f"HandType.{side.capitalize()}", palm=NS(orientation=quat(palm[k])), digits=digits)
        return NS(timestamp=1_000_000 * (k + 1), tracking_frame_id=40 + k, hands=[h])

    source = object.__new__(leap.UltraleapSource)  # without the bindings' connection
    source.hand, source.counters, source._queue = hand, {"frames": 0, "malformed": 0}, queue.Queue()
    clock = iter([5.0, 6.0, 7.0])
    source.clock = lambda: next(clock)
    source._deliver(event(0, "right"))
    source._deliver(event(1, "left"))
    source._deliver(event(1, "right"))
    frames = source.read(0.1)
    assert [(f.tracked, f.frame_id, f.arrival_s, f.device_time_s) for f in frames] == [
        (True, 40, 5.0, 1.0),
        (False, 41, 6.0, 2.0),
        (True, 41, 7.0, 2.0),
    ]
    np.testing.assert_allclose(frames[0].finger_angles_deg, pose[0, 7:], atol=1e-8)
    np.testing.assert_allclose(frames[2].finger_angles_deg, pose[1, 7:], atol=1e-8)
    assert source.counters == {"frames": 3, "malformed": 0} and source.read(0.0) == []


def test_each_leap_spec_opens_its_source_with_the_hand_and_clock_given(monkeypatch):
    """``ultraleap`` opens the bindings' source (a stand-in module here) and ``emulated:PORT`` the datagram
    source, each with the hand model and arrival clock handed in; without the bindings ``ultraleap`` is refused
    naming them."""
    import sys
    import types

    from maghand.forward.hand import HandModel
    from maghand.record import leap

    hand, clock = HandModel("left"), lambda: 12.5
    monkeypatch.setitem(sys.modules, "leap", None)  # no bindings: ``import leap`` fails
    with pytest.raises(leap.LeapUnavailable) as refused:
        leap.open_leap("ultraleap", hand)
    assert str(refused.value) == (
        "the Ultraleap Python bindings ('leap') are not installed; use --leap emulated:PORT or install "
        "leapc-python-bindings"
    )
    fake = types.ModuleType("leap")
    opened = []

    class Connection:
        def add_listener(self, listener):
            opened.append(listener)

        def open(self):
            class Context:
                def __enter__(self):
                    opened.append("entered")

                def __exit__(self, kind, value, traceback):  # what a context manager is given
                    opened.append(("left", kind, value, traceback))

            return Context()

    fake.Listener, fake.Connection = type("Listener", (), {}), Connection
    monkeypatch.setitem(sys.modules, "leap", fake)
    source = leap.open_leap("ultraleap", hand, clock)
    assert isinstance(source, leap.UltraleapSource) and source.hand is hand and source.clock is clock
    assert opened[1] == "entered" and isinstance(opened[0], fake.Listener)
    assert source.counters == {"frames": 0, "malformed": 0} and source.read(0.0) == []
    # the bindings call the listener on their own thread: the event reaches the next read, stamped by the clock
    opened[0].on_tracking_event(types.SimpleNamespace(timestamp=4_000_000, tracking_frame_id=3, hands=[]))
    (frame,) = source.read(0.0)
    assert (frame.frame_id, frame.device_time_s, frame.arrival_s, frame.tracked) == (3, 4.0, 12.5, False)
    assert source.counters == {"frames": 1, "malformed": 0}
    three_digits = types.SimpleNamespace(
        type="HandType.Left",
        palm=types.SimpleNamespace(orientation=types.SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)),
        digits=[types.SimpleNamespace(bones=[]) for _ in range(3)],
    )
    for k in range(2):  # a hand the bindings gave with 3 digits: counted malformed each time, the others kept
        opened[0].on_tracking_event(
            types.SimpleNamespace(timestamp=5_000_000 + k, tracking_frame_id=4, hands=[three_digits])
        )
        opened[0].on_tracking_event(types.SimpleNamespace(timestamp=6_000_000 + k, tracking_frame_id=5, hands=[]))
        assert [f.frame_id for f in source.read(0.0)] == [5]
    assert source.counters == {"frames": 3, "malformed": 2}
    source.close()
    assert opened[-1] == ("left", None, None, None)
    emulated = leap.open_leap("emulated:0", hand, clock)
    try:
        assert isinstance(emulated, leap.EmulatedLeapSource) and emulated.hand is hand and emulated.clock is clock
    finally:
        emulated.close()


def test_a_real_leaps_left_hand_and_events_without_a_frame_id_and_reads_that_wait_or_stop_at_max_read():
    """A left-hand model takes the left hand of a bindings event; an event without ``tracking_frame_id`` has no
    frame id (not a malformed one); an empty read waits its timeout for an event delivered meanwhile; a queue
    longer than MAX_READ comes out MAX_READ at a time."""
    import queue
    import threading
    import time
    from types import SimpleNamespace as NS

    from maghand.forward.hand import HandModel
    from maghand.record import leap
    from maghand.record.world import World

    hand = HandModel("left")
    pose = World("paper", 10.0, 3, "left").pose(np.array([1.0]))
    palm, bones = leap.bones_from_pose(pose, hand)

    def quat(q):
        return NS(x=q[0], y=q[1], z=q[2], w=q[3])

    digits = [NS(bones=[NS(rotation=quat(bones[0, f, b])) for b in range(4)]) for f in range(5)]
    left = NS(type="HandType.Left", palm=NS(orientation=quat(palm[0])), digits=digits)
    source = object.__new__(leap.UltraleapSource)
    source.hand, source.counters, source._queue, source.clock = (
        hand,
        {"frames": 0, "malformed": 0},
        queue.Queue(),
        time.monotonic,
    )
    source._deliver(NS(timestamp=2_000_000, hands=[left]))  # no tracking_frame_id
    (frame,) = source.read(0.1)
    assert frame.tracked and frame.frame_id is None and frame.device_time_s == 2.0
    np.testing.assert_allclose(frame.finger_angles_deg, pose[0, 7:], atol=1e-8)
    later = threading.Timer(0.15, source._deliver, [NS(timestamp=3_000_000, tracking_frame_id=7, hands=[])])
    started = time.monotonic()
    later.start()
    frames = source.read(2.0)
    waited = time.monotonic() - started
    assert [f.frame_id for f in frames] == [7] and not frames[0].tracked and 0.14 <= waited < 0.9  # not to 2 s
    started = time.monotonic()
    assert source.read(0.0) == [] and time.monotonic() - started < 0.5  # nothing queued, no time to wait
    for k in range(leap.MAX_READ + 3):
        source._deliver(NS(timestamp=k, tracking_frame_id=k, hands=[]))
    assert len(source.read(0.0)) == leap.MAX_READ and [f.frame_id for f in source.read(0.0)] == [
        leap.MAX_READ,
        leap.MAX_READ + 1,
        leap.MAX_READ + 2,
    ]


def test_align_takes_one_column_values_integer_flags_and_a_quaternion_before_other_columns():
    """A source of one value per sample (1-D values), validity given as 0/1 integers, and a quaternion in the
    first four columns with a position after it: the same alignment as the 2-D, boolean, quaternion-last form;
    no samples at all leaves every frame invalid (boolean flags) at an infinite distance; unsorted samples are
    refused with that message alone."""
    from scipy.spatial.transform import Rotation, Slerp

    t, frames = np.array([0.0, 0.01, 0.02, 0.03]), np.array([0.005, 0.015, 0.025, 0.04])
    one = align(frames, t, np.array([0.0, 1.0, 2.0, 3.0]), np.array([1, 1, 0, 1]), Columns(linear=(0,)), 0.02)
    assert one.valid.dtype == bool and one.valid.tolist() == [True, False, False, False]
    np.testing.assert_allclose(one.values[:, 0], [0.5, np.nan, np.nan, np.nan])
    quats = Rotation.from_euler("z", [[0], [10], [20], [30]], degrees=True).as_quat()
    first = np.column_stack([quats, 1e-3 * np.arange(4)])  # quaternion in 0-3, a position in 4
    got = align(frames, t, first, np.ones(4, bool), Columns(linear=(4,), quaternion=0), 0.02)
    np.testing.assert_allclose(
        got.values[:3, :4], Slerp(t, Rotation.from_quat(quats))(frames[:3]).as_quat(), atol=1e-12
    )
    np.testing.assert_allclose(got.values[:3, 4], 1e-3 * np.array([0.5, 1.5, 2.5]), atol=1e-15)
    assert got.valid.tolist() == [True, True, True, False]
    empty = align(frames, np.zeros(0), np.zeros((0, 2)), np.zeros(0, bool), Columns(linear=(0, 1)), 0.02)
    assert empty.valid.dtype == bool and not empty.valid.any() and np.all(np.isinf(empty.gap_s))
    assert empty.values.shape == (4, 2) and np.all(np.isnan(empty.values))
    with pytest.raises(ValueError, match="^sample times must be sorted ascending$"):
        align(frames, t[::-1], np.zeros(4), np.ones(4, bool), Columns(linear=(0,)), 0.02)


def _emulator(kind: str, *args: str):
    import subprocess
    import sys

    return subprocess.Popen(
        [sys.executable, "-m", "maghand.record.emulators", kind, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_an_emulator_started_from_stdin_sends_nothing_before_the_start_it_is_told():
    """``--start-from-stdin``: set up ("ready"), the Leap emulator waits for a start time on standard input and
    sends its first frame at that time, not before; a line that is not a time, or standard input closed first, is
    a clear error (exit 2); with ``--start-at`` as well it is refused."""
    import socket
    import time

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    port = str(receiver.getsockname()[1])
    quiet = ("--duration", "0.3", "--jitter-ms", "0", "--dropout", "0", "--finger-noise", "0")
    proc = _emulator("leap", "--to", port, *quiet, "--start-from-stdin")
    try:
        assert proc.stdout.readline().strip() == "ready"
        receiver.settimeout(0.4)
        with pytest.raises(socket.timeout):  # no start told: nothing sent
            receiver.recv(65536)
        start = time.monotonic() + 0.3
        proc.stdin.write(f"{start:.6f}\n")
        proc.stdin.flush()
        receiver.settimeout(10.0)
        receiver.recv(65536)
        assert time.monotonic() >= start
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
        receiver.close()
    for told, words in (("soon\n", "expected the session's start time (s), got 'soon'"), ("", "standard input closed")):
        proc = _emulator("leap", "--to", port, *quiet, "--start-from-stdin")
        assert proc.stdout.readline().strip() == "ready"
        _, err = proc.communicate(told, timeout=30)
        assert proc.returncode == 2 and words in err
    proc = _emulator("leap", "--to", port, "--start-at", "5", "--start-from-stdin")
    _, err = proc.communicate("", timeout=30)
    assert proc.returncode == 2 and "not allowed with argument" in err


def test_the_natnet_emulator_answers_a_connect_while_it_waits_for_its_start():
    """The record server connects to Motive before the session starts: the OptiTrack emulator waiting on standard
    input for its start still answers NAT_CONNECT with its server info."""
    import socket

    from maghand.record import optitrack

    proc = _emulator("optitrack", "--port", "0", "--duration", "0.2", "--start-from-stdin")
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        line = proc.stdout.readline()
        assert line.startswith("port: ")
        client.settimeout(10.0)
        client.sendto(optitrack._message(optitrack.NAT_CONNECT, b""), ("127.0.0.1", int(line.split(": ")[1])))
        reply, _ = client.recvfrom(65536)
        assert reply == optitrack.pack_server_info(data_port=int(line.split(": ")[1]))  # the port chosen, not 0
    finally:
        client.close()
        _, err = proc.communicate("", timeout=30)  # no start: standard input closed
    assert proc.returncode == 2 and "standard input closed" in err


def test_an_emulators_start_from_standard_input_answers_requests_while_it_waits(monkeypatch):
    """session_start with ``start_from_stdin``: requests on the socket are answered while no line has come, the
    first line is the start (s), and a line that is no finite time, or standard input closed, is a StartError
    naming it; without the option the start given is the start."""
    import os
    import socket

    from maghand.record.emulators import EmulatorSettings, StartError, session_start

    args = EmulatorSettings("optitrack", start_from_stdin=True)
    assert session_start(EmulatorSettings("optitrack", start_at=3.25)) == 3.25
    for told, start_or_error in (
        ("12.5\n", 12.5),
        ("-4e2\n", -400.0),
        ("soon\n", "--start-from-stdin: expected the session's start time (s), got 'soon'"),
        ("inf\n", "--start-from-stdin: expected the session's start time (s), got 'inf'"),
        ("", "--start-from-stdin: standard input closed before the session's start time came"),
    ):
        read_end, write_end = os.pipe()
        stdin = os.fdopen(read_end)
        monkeypatch.setattr("sys.stdin", stdin)
        server, client = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        answered = []

        def answer(sock):
            answered.append(sock.recv(100))
            os.write(write_end, told.encode())  # the start comes after the request was answered
            os.close(write_end)

        client.send(b"connect")
        try:
            if isinstance(start_or_error, float):
                assert session_start(args, server, answer) == start_or_error
            else:
                with pytest.raises(StartError, match=f"^{re.escape(start_or_error)}$"):
                    session_start(args, server, answer)
            assert answered == [b"connect"]
        finally:
            stdin.close()
            server.close()
            client.close()
    read_end, write_end = os.pipe()
    os.write(write_end, b"7\n")
    os.close(write_end)
    monkeypatch.setattr("sys.stdin", os.fdopen(read_end))
    assert session_start(args) == 7.0  # no socket to answer (the Leap and IM3D emulators)


def test_the_bones_a_hand_model_lacks_are_the_palms_and_unity_angles_of_one_frame_read_as_its_own():
    """bones_from_pose: the four fingers' metacarpals and the thumb's intermediate bone (none in our hand model)
    carry the palm's orientation; finger_angles_from_unity takes one frame's 25 angles (25,) as well as (N, 25)."""
    from maghand.forward.hand import HandModel
    from maghand.record import leap
    from maghand.record.world import World

    pose = World("paper", 10.0, 3).pose(np.array([0.5, 1.5]))
    palm, bones = leap.bones_from_pose(pose, HandModel("right"))
    for f in range(1, 5):
        np.testing.assert_array_equal(bones[:, f, 0], palm)
    np.testing.assert_array_equal(bones[:, 0, 2], palm)
    one = np.arange(25.0) * 14.0  # 0 ... 336 degrees
    np.testing.assert_allclose(leap.finger_angles_from_unity(one), leap.finger_angles_from_unity(one[None])[0])
    assert leap.finger_angles_from_unity(one).shape == (25,)
