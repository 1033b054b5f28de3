"""The record client's parts and loops with stand-in sockets, sources and clocks (fast: no server, no emulator).

The end-to-end recorder tests (test_edges_record.py, test_recorder_e2e.py) run real servers and emulators for
seconds; these hold each loop of ``maghand.record.client`` to what it must do on its own: the hello, the stream's
messages filed, pings paced, Leap and LSL samples buffered, frames released once bracketed and written with
their ground truth, the session's end and its failures.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from maghand.io.recording import load
from maghand.pose import FINGER_SLICE, PALM_QUATERNION_SLICE, POSE_SIZE
from maghand.record import client as client_module
from maghand.record import wire
from maghand.record.client import (
    EXTRAS,
    ClientSettings,
    ClockUncertainty,
    GapCounter,
    RecordClient,
    SampleBuffer,
)


class FixedClock:
    """A host clock that reads ``t`` (s) until told otherwise."""

    def __init__(self, t: float = 50.0):
        self.t = t

    def now(self) -> float:
        return self.t


class ScriptedConnection:
    """A server connection: ``receive`` hands out ``messages`` in order (an exception in the list is raised),
    then None (closed); ``send`` keeps what was sent (or raises ``send_error``)."""

    def __init__(self, messages=(), send_error: Exception | None = None):
        self.messages = list(messages)
        self.sent: list[dict] = []
        self.send_error = send_error
        self.closed = False

    def receive(self, limit: int = wire.MAX_MESSAGE):
        while self.messages and callable(self.messages[0]):  # a step of the script: wait for something
            self.messages.pop(0)()
        if not self.messages:
            return None
        item = self.messages.pop(0)
        if isinstance(item, Exception):
            raise item
        return item

    def send(self, message: dict) -> None:
        if self.send_error is not None:
            raise self.send_error
        self.sent.append(message)

    def close(self) -> None:
        self.closed = True


class CountingStop:
    """A stop event that sets itself after ``waits`` waits, keeping each wait's timeout (s)."""

    def __init__(self, waits: int):
        self.waits_left, self.timeouts = waits, []
        self._set = False

    def is_set(self) -> bool:
        return self._set

    def set(self) -> None:
        self._set = True

    def wait(self, timeout: float) -> bool:
        assert len(self.timeouts) < 1000, "the loop goes on after its stop"  # a guard: fail, not hang
        self.timeouts.append(timeout)
        self.waits_left -= 1
        if self.waits_left <= 0:
            self._set = True
        return self._set


def new_client(**settings) -> RecordClient:
    return RecordClient(ClientSettings(out=settings.pop("out", "unused.h5"), **settings))


def im3d(t: float, seq: int, device_t: float | None = None, value: float = 1.0, tu=None) -> dict:
    message = {
        "type": "im3d",
        "t": t,
        "seq": seq,
        "device_t": t + 100.0 if device_t is None else device_t,
        "v": wire.pack_voltages(np.full((7, 32), value)),
    }
    if tu is not None:
        message["tu"] = tu
    return message


def optitrack(t: float, frame: int, x: float = 0.0, valid: bool = True) -> dict:
    return {"type": "optitrack", "t": t, "frame": frame, "valid": valid, "p": [x, 0.02, 0.1], "q": [0, 0, 0, 1]}


# -- the small parts -------------------------------------------------------------------------------------------


def test_gap_counter_counts_the_numbers_skipped_and_wraps_at_its_modulo():
    gaps = GapCounter()
    for number in (5, 6, 9, 10, 14):
        gaps(number)
    assert gaps.lost == 2 + 3 and gaps.last == 14
    wrapping = GapCounter()
    for number in (2**32 - 2, 2**32 - 1, 0, 2):  # over the wrap: 0 follows 2^32 - 1; then 1 is lost
        wrapping(number)
    assert wrapping.lost == 1
    small = GapCounter(modulo=16)
    for number in (14, 1):  # 15 and 0 skipped
        small(number)
    assert small.lost == 2


def test_a_gap_counters_first_number_loses_nothing_and_a_repeat_counts_a_whole_turn():
    first = GapCounter()
    first(1000)
    assert first.lost == 0 and first.last == 1000
    first(1000)  # the same number again: read as a full turn of the counter, not as nothing
    assert first.lost == 2**32 - 1


def test_a_sample_buffer_keeps_times_values_and_counts():
    buffer = SampleBuffer(3)
    assert buffer.latest() == -np.inf
    times, values, valid = buffer.snapshot()
    assert times.shape == (0,) and values.shape == (0, 3) and valid.shape == (0,) and valid.dtype == bool
    buffer.append(1.0, [1, 2, 3], True, number=10)
    buffer.append(2.0, np.array([4.0, 5, 6]), False, number=13)
    buffer.append(3.0, [7, 8, 9], 1)
    assert buffer.received == 3 and buffer.invalid == 1 and buffer.frame_gaps.lost == 2
    assert buffer.latest() == 3.0
    times, values, valid = buffer.snapshot(shift_s=0.5)
    np.testing.assert_array_equal(times, [1.5, 2.5, 3.5])
    np.testing.assert_array_equal(values, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert values.dtype == float and valid.tolist() == [True, False, True]
    whole = SampleBuffer(2)
    whole.append(1.0, [1, 2], True)
    assert whole.snapshot()[1].dtype == float, "integer samples are stored as floats (NaN must fit)"


@pytest.mark.parametrize(
    "before, kept",
    [(-1.0, [0, 1, 2, 3]), (0.0, [0, 1, 2, 3]), (1.5, [1, 2, 3]), (2.0, [1, 2, 3]), (2.5, [2, 3]), (9.0, [3])],
)
def test_trimming_a_buffer_keeps_the_last_sample_before_the_time_as_a_bracket(before, kept):
    buffer = SampleBuffer(1)
    for t in (0.0, 1.0, 2.0, 3.0):
        buffer.append(t, [10 * t], t != 2.0)
    buffer.trim_before(before)
    times, values, valid = buffer.snapshot()
    np.testing.assert_array_equal(times, kept)
    np.testing.assert_array_equal(values[:, 0], [10 * t for t in kept])
    assert valid.tolist() == [t != 2.0 for t in kept]


def test_clock_uncertainty_keeps_the_largest_and_the_last_finite_value_per_stream():
    record = ClockUncertainty()
    for value in (0.002, None, 0.005, float("nan"), float("inf"), 0.001):
        record.add("im3d", value)
    record.add("leap", 0.0)
    record.add("optitrack", None)
    assert record.as_dict() == {"im3d": {"max": 0.005, "last": 0.001}, "leap": {"max": 0.0, "last": 0.0}}
    copy = record.as_dict()
    copy["im3d"]["max"] = 1.0
    assert record.as_dict()["im3d"]["max"] == 0.005, "as_dict hands out a copy"


def test_the_lsl_stream_is_none_without_lsl_and_needs_its_buffer():
    client = new_client()
    assert client._lsl_stream() is None
    client.lsl = SimpleNamespace(width=2)
    with pytest.raises(RuntimeError, match=r"^the record client's LSL source has no sample buffer"):
        client._lsl_stream()
    client.lsl_buffer = buffer = SampleBuffer(2)
    assert client._lsl_stream() == (client.lsl, buffer)


# -- the hello -------------------------------------------------------------------------------------------------


@pytest.fixture()
def dial(monkeypatch):
    """``socket.create_connection`` answered by a socket pair whose far end has ``reply`` ready; returns what the
    client asked for and the far end."""
    asked = {}
    ends = []

    def answer_with(reply: dict | None):
        ours, theirs = socket.socketpair()
        ends.extend((ours, theirs))
        if reply is not None:
            wire.Connection(theirs).send(reply)
        else:
            theirs.shutdown(socket.SHUT_WR)

        def create_connection(address, timeout=None):
            asked["address"], asked["timeout"] = address, timeout
            ours.settimeout(timeout)
            return ours

        monkeypatch.setattr(socket, "create_connection", create_connection)
        return asked, wire.Connection(theirs)

    yield answer_with
    for end in ends:
        end.close()


@pytest.mark.parametrize(
    "server, address",
    [("10.1.2.3:9000", ("10.1.2.3", 9000)), (":7", ("127.0.0.1", 7)), ("fe80::1:9000", ("fe80::1", 9000))],
)
def test_connect_sends_the_hello_and_returns_the_session(dial, server, address):
    asked, far = dial({"type": "welcome", "session": {"coil_pitch_m": 0.03}})
    client = new_client(server=server, token="s3cret")
    assert client.connect() == {"coil_pitch_m": 0.03}
    assert asked == {"address": address, "timeout": 10.0}
    assert client.conn.sock.gettimeout() is None, "the stream has no timeout once connected"
    assert far.receive() == {"type": "hello", "version": wire.VERSION, "token": "s3cret"}


@pytest.mark.parametrize(
    "reply, words",
    [
        ({"type": "refused", "reason": "bad token"}, "bad token"),
        ({"type": "refused"}, "?"),
        (None, "connection closed"),
    ],
)
def test_a_refused_or_closed_hello_is_a_permission_error_naming_why(dial, reply, words):
    dial(reply)
    with pytest.raises(
        PermissionError, match=rf"^the record server refused the connection: {words}$".replace("?", r"\?")
    ):
        new_client(token="t").connect()


def test_a_hello_answered_by_anything_else_is_a_wire_error(dial):
    dial({"type": "pong"})
    with pytest.raises(wire.WireError, match=r"^expected 'welcome' from the server, got 'pong'$"):
        new_client(token="t").connect()


# -- the stream ------------------------------------------------------------------------------------------------


def test_the_receive_loop_files_each_message_until_the_server_closes():
    client = new_client()
    client.conn = ScriptedConnection([im3d(1.0, 1), optitrack(1.0, 1), im3d(1.1, 2)])
    client.receive_loop(n_markers=7)
    assert client.state.ended and client.state.end_reason == "server closed the connection"
    assert client.state.received_frames == 2 and client.optitrack.received == 1


def test_the_receive_loop_stops_at_the_servers_end_and_reads_no_further():
    client = new_client()
    client.conn = conn = ScriptedConnection([im3d(1.0, 1), {"type": "end"}, im3d(1.1, 2)])
    client.receive_loop(n_markers=7)
    assert client.state.ended and client.state.end_reason == "server finished"
    assert client.state.received_frames == 1 and len(conn.messages) == 1


@pytest.mark.parametrize("error", [OSError("reset by peer"), wire.WireError("message without a 'type'")])
def test_a_lost_connection_ends_the_receive_loop_naming_the_error(error):
    client = new_client()
    client.conn = ScriptedConnection([im3d(1.0, 1), error, im3d(1.1, 2)])
    client.receive_loop(n_markers=7)
    assert client.state.ended and client.state.end_reason == f"connection lost ({error})"
    assert client.state.received_frames == 1


def test_the_receive_loop_does_not_read_once_stopped():
    client = new_client()
    client.conn = conn = ScriptedConnection([im3d(1.0, 1)])
    client.stop.set()
    client.receive_loop(n_markers=7)
    assert client.state.ended and client.state.end_reason == "" and len(conn.messages) == 1


def test_malformed_messages_are_counted_and_only_the_first_three_logged(caplog):
    client = new_client()
    bad = [{"type": "im3d", "t": 1.0}, {"type": "optitrack"}, {**im3d(1.0, 1), "v": "AAAA"}, {"type": "pong"}]
    client.conn = ScriptedConnection([*bad, im3d(2.0, 5), {"type": "optitrack", "t": "late"}, {"type": "end"}])
    with caplog.at_level(logging.WARNING, logger=client_module.log.name):
        client.receive_loop(n_markers=7)
    assert client.state.malformed == 5 and client.state.received_frames == 1
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3
    assert warnings[0].startswith("malformed 'im3d' message (KeyError(")
    assert warnings[1].startswith("malformed 'optitrack' message (")


def test_an_im3d_message_is_filed_with_its_times_sequence_and_voltages():
    client = new_client()
    client.take(im3d(1.25, 41, device_t=7.5, value=0.5, tu=0.002), n_markers=7)
    client.take(im3d(1.5, 44, tu=0.001), n_markers=7)
    (t, seq, device_t, volts), _ = client.state.frames
    assert (t, seq, device_t) == (1.25, 41, 7.5)
    assert type(t) is float and type(seq) is int and type(device_t) is float
    assert volts.shape == (7, 32) and np.all(volts == 0.5)
    assert client.state.received_frames == 2 and client.state.im3d_gaps.lost == 2
    assert client.clock_uncertainty.as_dict() == {"im3d": {"max": 0.002, "last": 0.001}}


def test_an_optitrack_message_is_one_sample_of_position_and_quaternion():
    client = new_client()
    client.take({**optitrack(2.0, 10, x=0.05), "tu": 0.003}, n_markers=7)
    client.take(optitrack(2.1, 12, valid=False), n_markers=7)
    times, values, valid = client.optitrack.snapshot()
    np.testing.assert_array_equal(times, [2.0, 2.1])
    np.testing.assert_array_equal(values[0], [0.05, 0.02, 0.1, 0, 0, 0, 1])
    assert valid.tolist() == [True, False] and client.optitrack.frame_gaps.lost == 1
    assert client.clock_uncertainty.as_dict() == {"optitrack": {"max": 0.003, "last": 0.003}}


def test_a_pong_is_one_exchange_of_the_clock_offset_and_other_types_are_ignored():
    client = new_client()
    client.clock = FixedClock(10.2)
    client.take({"type": "pong", "t0": 10.0, "ts": 110.3, "tu": 5.0}, n_markers=7)
    assert client.offset.ready
    assert client.offset.offset_s == pytest.approx(110.3 - 10.1)
    assert client.offset.uncertainty_s == pytest.approx(0.1)
    client.take({"type": "status", "t": 1.0}, n_markers=7)
    assert client.state.received_frames == 0 and client.optitrack.received == 0
    assert client.clock_uncertainty.as_dict() == {}, "only the im3d and optitrack stamps carry a stream's tu"


def test_pings_carry_this_hosts_time_quickly_at_first_then_steadily():
    client = new_client()
    client.clock = FixedClock(3.0)
    client.stop = stop = CountingStop(waits=25)
    client.conn = conn = ScriptedConnection()
    client.ping_loop()
    assert len(conn.sent) == 25 and conn.sent[0] == {"type": "ping", "t0": 3.0}
    assert stop.timeouts == [0.02] * 19 + [0.25] * 6


def test_pinging_stops_when_the_stream_has_ended_or_the_send_fails():
    client = new_client()
    client.conn = conn = ScriptedConnection()
    client.state.ended = True
    client.ping_loop()
    assert conn.sent == []
    client = new_client()
    client.stop = stop = CountingStop(waits=5)
    client.conn = ScriptedConnection(send_error=BrokenPipeError("gone"))
    client.ping_loop()
    assert stop.timeouts == [], "a failed send ends the loop before it waits"


# -- Leap and LSL ----------------------------------------------------------------------------------------------


class OneReadSource:
    """A sample source whose first read returns ``items`` and sets the client's stop; keeps the read's argument."""

    def __init__(self, client: RecordClient, items):
        self.client, self.items, self.asked = client, list(items), []

    def read(self, arg):
        self.asked.append(arg)
        self.client.stop.set()
        items, self.items = self.items, []
        return items


class ShiftingClock:
    """A Leap stream clock that maps each frame to its arrival + 1 s at once; keeps what it was pushed."""

    def __init__(self):
        self.mapper = SimpleNamespace(uncertainty_s=0.004)
        self.pushed = []

    def push(self, device_time_s, arrival_s, frame):
        self.pushed.append((device_time_s, arrival_s))
        return [(arrival_s + 1.0, frame)]


def leap_frame(frame_id: int, tracked: bool, arrival: float) -> SimpleNamespace:
    return SimpleNamespace(
        frame_id=frame_id,
        tracked=tracked,
        device_time_s=arrival - 0.5,
        arrival_s=arrival,
        finger_angles_deg=np.arange(25.0) + frame_id,
    )


def test_leap_frames_go_through_the_stream_clock_into_the_buffer():
    client = new_client()
    client.leap_clock = clock = ShiftingClock()
    source = OneReadSource(client, [leap_frame(3, True, 1.0), leap_frame(5, False, 1.1)])
    client.leap_loop(source)
    assert source.asked == [0.05] and clock.pushed == [(0.5, 1.0), (pytest.approx(0.6), 1.1)]
    times, values, valid = client.leap.snapshot()
    np.testing.assert_allclose(times, [2.0, 2.1])
    np.testing.assert_array_equal(values[0], np.arange(25.0) + 3)
    assert np.isnan(values[1]).all(), "a frame without a hand holds no angles"
    assert valid.tolist() == [True, False] and client.leap.frame_gaps.lost == 1 and client.leap.invalid == 1
    assert client.clock_uncertainty.as_dict() == {"leap": {"max": 0.004, "last": 0.004}}


def test_leap_frames_are_held_for_the_clocks_first_samples_then_mapped_onto_this_hosts_clock():
    client = new_client()
    frames = [leap_frame(k, True, 3.0 + 0.01 * k) for k in range(20)]  # device time 0.5 s behind each arrival
    client.leap_loop(OneReadSource(client, frames))
    times, values, _ = client.leap.snapshot()
    np.testing.assert_allclose(times, 3.0 + 0.01 * np.arange(20), atol=1e-9)
    np.testing.assert_array_equal(values[:, 0], np.arange(20))


def test_lsl_samples_are_read_on_this_hosts_clock_into_their_buffer():
    client = new_client()
    buffer = SampleBuffer(2)
    source = OneReadSource(client, [(1.0, [1.0, 2.0], True), (1.1, [3.0, 4.0], False)])
    client.lsl_loop(source, buffer)
    assert source.asked == [client.clock.now]
    times, values, valid = buffer.snapshot()
    np.testing.assert_array_equal(times, [1.0, 1.1])
    np.testing.assert_array_equal(values, [[1, 2], [3, 4]])
    assert valid.tolist() == [True, False]


# -- frames released and written -------------------------------------------------------------------------------


def bracketed_client(offset_s: float = 0.0, now: float = 10.0, stale: float = 0.25) -> RecordClient:
    """A client whose server clock is ``offset_s`` ahead of its host clock (``now`` s there) with frames at
    1.0, 1.1, ..., 1.5 s (server time)."""
    client = new_client(stale=stale)
    client.clock = FixedClock(now)
    client.offset.add(now, now + offset_s, now)
    client.state.frames = [(1.0 + 0.1 * k, k, 0.0, None) for k in range(6)]
    return client


def test_no_frame_is_released_before_the_servers_clock_is_known():
    client = new_client()
    client.state.frames = [(1.0, 0, 0.0, None)]
    assert client.ready_frames(final=True) == [] and len(client.state.frames) == 1


@pytest.mark.parametrize("opti_last, leap_last, released", [(1.3, 2.0, 3), (2.0, 1.25, 3), (1.0, 9.0, 0), (9, 9, 6)])
def test_frames_are_released_once_every_source_has_a_sample_past_them(opti_last, leap_last, released):
    client = bracketed_client(offset_s=100.0, now=1.0 - 100.0 + 0.2)  # the server's now is 1.2: nothing stale
    client.optitrack.append(opti_last, np.zeros(7), True)
    client.leap.append(leap_last - 100.0, np.zeros(25), True)  # the host's clock: the offset shifts it
    assert client.horizon() == pytest.approx(min(opti_last, leap_last))
    ready = client.ready_frames(final=False)
    assert [f[1] for f in ready] == list(range(released))
    assert [f[1] for f in client.state.frames] == list(range(released, 6))
    assert [f[1] for f in client.ready_frames(final=True)] == list(range(released, 6))
    assert client.state.frames == []


def test_a_frame_is_released_stale_once_the_stale_time_has_passed_after_it():
    client = bracketed_client(now=1.0 + 0.25 + 0.2 + 1e-9)  # frames before 1.2 are stale, 1.2 itself not yet
    assert [f[1] for f in client.ready_frames(final=False)] == [0, 1, 2]
    client = bracketed_client(now=1.25)  # the stale time after frame 0 exactly: not yet
    assert client.ready_frames(final=False) == []
    client = bracketed_client(offset_s=100.0, now=1.45 + 1e-9 - 100.0)  # on the server's clock, as the frames
    assert [f[1] for f in client.ready_frames(final=False)] == [0, 1, 2]


def test_a_frame_at_the_horizon_itself_waits():
    client = bracketed_client(now=1.0)
    client.optitrack.append(1.2, np.zeros(7), True)
    client.leap.append(1.2, np.zeros(25), True)
    assert [f[1] for f in client.ready_frames(final=False)] == [0, 1]


def test_the_horizon_and_the_counts_include_the_lsl_stream_when_recorded():
    client = bracketed_client(offset_s=2.0)
    client.optitrack.append(5.0, np.zeros(7), True)
    client.leap.append(3.0, np.zeros(25), True)
    assert client.horizon() == 5.0 and client.sources_received() == (1, 1)
    client.lsl_buffer = SampleBuffer(1)
    client.lsl_buffer.append(1.5, [0.0], True)
    client.lsl_buffer.append(1.6, [0.0], True)
    assert client.horizon() == 3.6 and client.sources_received() == (1, 1, 2)


def test_draining_needs_the_servers_clock():
    assert new_client().drain_sources(limit_s=60.0) == "no clock"


class KeptWriter:
    """A recording writer that keeps each appended frame's columns."""

    def __init__(self):
        self.rows: list[dict] = []

    def append(self, **columns):
        self.rows.append(columns)


def written_client(offset_s: float = 0.25, lsl: bool = False) -> RecordClient:
    """A client with OptiTrack moving along x at 1 m/s and Leap angles growing 10 degrees/s, sampled every 0.05 s
    from 0.9 s (server time; Leap on the host's clock, ``offset_s`` behind), OptiTrack's sample at 1.15 s invalid."""
    client = new_client(optitrack_gap=0.06, leap_gap=0.06)
    client.offset.add(0.0, offset_s, 0.0)
    for k in range(12):
        t = 0.9 + 0.05 * k
        client.optitrack.append(t, [t, 0.0, 0.1, 0, 0, 0, 1], abs(t - 1.15) > 1e-9)
        client.leap.append(t - offset_s, np.full(25, 10.0 * t), True)
    if lsl:
        client.lsl_buffer = SampleBuffer(1)
        client.lsl = SimpleNamespace(width=1)
        for k in range(12):
            t = 0.9 + 0.05 * k
            client.lsl_buffer.append(t - offset_s, [2.0 * t], True)
    client.writer = KeptWriter()
    return client


def test_written_frames_carry_their_interpolated_ground_truth_and_times():
    client = written_client()
    frames = [(1.0, 7, 11.0, np.zeros((7, 32))), (1.025, 8, 11.025, np.ones((7, 32))), (1.15, 9, 11.15, None)]
    client.write(frames)
    rows = client.writer.rows
    assert [r["time"] for r in rows] == pytest.approx([0.0, 0.025, 0.15])
    assert [r["sequence"] for r in rows] == [7, 8, 9] and [r["server_time_s"] for r in rows] == [1.0, 1.025, 1.15]
    assert [r["device_time_s"] for r in rows] == [11.0, 11.025, 11.15]
    assert rows[1]["voltages"] is frames[1][3]
    np.testing.assert_allclose(rows[1]["pose"][:3], [1.025, 0.0, 0.1])  # halfway between two samples
    np.testing.assert_allclose(rows[1]["pose"][PALM_QUATERNION_SLICE], [0, 0, 0, 1])
    np.testing.assert_allclose(rows[1]["pose"][FINGER_SLICE], 10.25)  # Leap shifted onto the server's clock
    assert [r["valid"] for r in rows] == [True, True, False], "OptiTrack's sample at 1.15 s was invalid"
    assert [r["optitrack_valid"] for r in rows] == [1.0, 1.0, 0.0] and [r["leap_valid"] for r in rows] == [1.0] * 3
    assert rows[1]["optitrack_gap_s"] == pytest.approx(0.025) and rows[1]["leap_gap_s"] == pytest.approx(0.025)
    assert np.isnan(rows[2]["pose"][:7]).all() and rows[2]["pose"].shape == (POSE_SIZE,)
    assert client.written == 3 and client.valid_written == 2 and client.first_time == 1.0
    assert set(rows[0]) == {"time", "voltages", "pose", "valid", *EXTRAS}


def test_later_writes_keep_the_sessions_first_time_and_trim_the_buffers_to_a_second_back():
    client = written_client()
    client.write([(1.0, 1, 0.0, None)])
    client.write([(1.45, 2, 0.0, None)])
    assert client.writer.rows[1]["time"] == pytest.approx(0.45) and client.first_time == 1.0
    assert client.written == 2 and client.valid_written == 2
    opti_times, _, _ = client.optitrack.snapshot()
    leap_times, _, _ = client.leap.snapshot(client.offset.offset_s)
    # kept from the last sample before 1.45 - 1.0 = 0.45 s: every sample here is later (0.9 s on) - all kept
    assert opti_times[0] == pytest.approx(0.9) and leap_times[0] == pytest.approx(0.9)
    client.write([(2.0, 3, 0.0, None)])  # the buffers end at 1.45: everything before 1.0 s goes but a bracket
    opti_times, _, _ = client.optitrack.snapshot()
    leap_times, _, _ = client.leap.snapshot(client.offset.offset_s)
    assert opti_times[0] == pytest.approx(0.95) and leap_times[0] == pytest.approx(0.95)
    assert client.written == 3 and client.valid_written == 2, "2.0 s is past every sample: invalid"


def test_the_alignment_gaps_kept_for_the_status_are_the_last_500_finite_ones():
    client = written_client()
    client.alignment_gaps["optitrack"] = [9.0] * 499
    client.write([(1.0, 1, 0.0, None), (1.02, 2, 0.0, None), (5.0, 3, 0.0, None)])  # 5.0 s: 3.55 s past the last
    assert len(client.alignment_gaps["optitrack"]) == 500
    assert client.alignment_gaps["optitrack"][:497] == [9.0] * 497
    assert client.alignment_gaps["optitrack"][-3:] == pytest.approx([0.0, 0.02, 3.55])
    assert client.alignment_gaps["leap"] == pytest.approx([0.0, 0.02, 3.55])
    client = written_client()
    client.leap = SampleBuffer(25)  # no Leap sample at all: no distance (inf), none kept
    client.write([(1.0, 1, 0.0, None)])
    assert client.alignment_gaps == {"optitrack": [0.0], "leap": []}


def test_the_lsl_stream_is_written_beside_the_frames_on_the_servers_clock():
    client = written_client(lsl=True)
    client.write([(1.0, 1, 0.0, None), (1.025, 2, 0.0, None), (3.0, 3, 0.0, None)])
    rows = client.writer.rows
    assert rows[1]["lsl"] == pytest.approx([2.05]) and rows[1]["lsl_valid"] == 1.0
    assert rows[1]["lsl_gap_s"] == pytest.approx(0.025)
    assert rows[2]["lsl_valid"] == 0.0, "3.0 s is beyond the LSL stream's samples"
    times, _, _ = client.lsl_buffer.snapshot(client.offset.offset_s)
    assert times[0] == pytest.approx(1.45), "trimmed a second back from the last frame, on the server's clock"
    client = written_client(lsl=True)
    client.write([(1.5, 1, 0.0, None)])  # kept from 0.5 s (server): every sample, the first at 0.9 s
    times, _, _ = client.lsl_buffer.snapshot(client.offset.offset_s)
    assert times[0] == pytest.approx(0.9)


def test_writing_nothing_needs_no_writer_and_writing_frames_does():
    client = new_client()
    client.write([])
    with pytest.raises(RuntimeError, match=r"^the record client writes frames only once run\(\) has opened"):
        client.write([(1.0, 0, 0.0, None)])


def test_the_status_line_names_rates_losses_alignment_and_offset():
    client = new_client()
    rates = {"im3d": 60.04, "optitrack": 120.0, "leap": 89.96}
    line = client.status(rates)
    assert line == (
        "im3d  60.0/s received 0 lost 0 | optitrack 120.0/s lost 0 invalid 0 | leap  90.0/s lost 0 no-hand 0 | "
        "align -/- ms | offset ? | written 0"
    )
    client.offset.add(0.0, 0.5125, 1.0)
    client.alignment_gaps = {"optitrack": [0.001, 0.003, 0.5], "leap": [0.25]}
    client.state.received_frames, client.written = 12, 10
    line = client.status(rates)
    assert "align 3.0/250.0 ms | offset +0.0125 s +- 500.00 ms | written 10" in line and "received 12" in line


def test_a_failed_loop_is_counted_and_stops_the_session():
    client = new_client()
    client.thread_failed()
    client.thread_failed()
    assert client.thread_failures == 2 and client.stop.is_set()


def test_the_summary_of_a_session_shorter_than_a_second_gives_its_rate():
    done = dict.fromkeys(
        ("im3d_lost", "malformed_messages", "optitrack_samples", "optitrack_lost", "optitrack_invalid"), 0
    )
    done.update(frames=30, valid=30, end="stopped", leap_samples=0, leap_lost=0, leap_no_hand=0)
    assert client_module.summary_lines(done, 0.5, "s.h5")[0].startswith("30 frames in 0.5 s (60.0 frames/s)")


# -- a whole session -------------------------------------------------------------------------------------------


class QuietLeap:
    """A Leap source with no frames; ``read`` waits a little as a device would (and notes whether the thread
    reading it is a daemon: a read that blocks must not keep the process alive once the session is over)."""

    def __init__(self):
        self.closed = 0
        self.daemon: set[bool] = set()

    def read(self, timeout_s):
        import time

        self.daemon.add(threading.current_thread().daemon)
        time.sleep(0.005)
        return []

    def close(self):
        self.closed += 1


SESSION = {"marker_frequencies_hz": [1.0e5 + 1e3 * k for k in range(7)], "coil_pitch_m": 0.03, "coil_radius_m": 0.01}


def streamed_client(tmp_path, messages, **settings) -> tuple[RecordClient, QuietLeap]:
    """A client whose connection hands out ``messages`` (the pong that sets its clock first), with Leap samples
    already buffered past every frame; its host clock stands still at 50 s, equal to the server's."""
    client = new_client(out=str(tmp_path / "s.h5"), status=0, **settings)
    client.clock = FixedClock(50.0)
    client.connect = lambda: SESSION
    client.conn = ScriptedConnection([{"type": "pong", "t0": 50.0, "ts": 50.0}, *messages])
    for k in range(12):
        client.leap.append(0.9 + 0.05 * k, np.full(25, 5.0), True)
    return client, QuietLeap()


def test_a_session_is_recorded_with_its_attributes_and_summary(tmp_path, caplog):
    frames = [im3d(1.0 + 0.02 * k, k + 1, value=k) for k in range(10)]
    opti = [optitrack(0.95 + 0.05 * k, k + 1, x=0.01 * k) for k in range(8)]
    client, leap = streamed_client(tmp_path, [*opti, *frames, {"type": "end"}], optitrack_gap=0.06, leap_gap=0.07)
    with caplog.at_level(logging.INFO, logger=client_module.log.name):
        assert client.run(leap) == 0
    rec = load(tmp_path / "s.h5")
    assert rec.n_frames == 10 and rec.valid.all()
    np.testing.assert_allclose(rec.time, 0.02 * np.arange(10), atol=1e-9)
    np.testing.assert_array_equal(rec.voltages[:, 0, 0], np.arange(10))
    np.testing.assert_array_equal(rec.extras["sequence"], np.arange(1, 11))
    np.testing.assert_allclose(rec.pose[:, 0], 0.2 * (rec.time + 0.05), atol=1e-12)  # OptiTrack's x: 0.2 m/s
    np.testing.assert_allclose(rec.pose[:, FINGER_SLICE], 5.0)
    assert rec.attrs["marker_frequencies_hz"] == pytest.approx(SESSION["marker_frequencies_hz"])
    assert rec.attrs["coil_pitch_m"] == 0.03 and rec.attrs["coil_radius_m"] == 0.01
    assert rec.attrs["source"] == "maghand.record" and rec.attrs["hand"] == "right"
    recorder = rec.attrs["recorder"]
    assert recorder["server"] == SESSION and recorder["leap"] == "ultraleap"
    assert recorder["optitrack_gap_s"] == 0.06 and recorder["leap_gap_s"] == 0.07 and "lsl" not in recorder
    assert "host_offset" in rec.attrs["clock_uncertainty_s"]
    done = [r.getMessage() for r in caplog.records if r.getMessage().startswith("done ")]
    summary = json.loads(done[0][len("done ") :])
    assert summary["frames"] == 10 and summary["valid"] == 10 and summary["end"] == "server finished"
    assert summary["clock_offset_s"] == 0.0 and summary["optitrack_samples"] == 8 and summary["leap_samples"] == 12
    assert leap.closed == 1 and leap.daemon <= {True}
    assert not list(tmp_path.glob("*.partial*")) and sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]


def test_a_session_records_its_lsl_stream_when_asked(tmp_path):
    frames = [im3d(1.0 + 0.02 * k, k + 1) for k in range(5)]
    opti = [optitrack(0.95 + 0.05 * k, k + 1) for k in range(6)]
    lsl_read = threading.Event()

    daemon = []

    def read(now):
        daemon.append(threading.current_thread().daemon)
        if lsl_read.is_set():
            return []
        lsl_read.set()
        return [(1.3, [0.0, 0.0], True)]

    client, leap = streamed_client(
        tmp_path,
        [*opti, *frames, lambda: lsl_read.wait(30), {"type": "end"}],
        optitrack_gap=0.06,
        leap_gap=0.06,
        lsl_gap=0.2,
    )
    client.lsl = SimpleNamespace(width=2, description={"name": "EEG"}, read=read)
    client.lsl_buffer = SampleBuffer(2)
    for k in range(8):
        client.lsl_buffer.append(0.9 + 0.05 * k, [k, -k], True)
    assert client.run(leap) == 0
    rec = load(tmp_path / "s.h5")
    assert rec.attrs["recorder"]["lsl"] == {"name": "EEG"} and rec.attrs["recorder"]["lsl_gap_s"] == 0.2
    assert rec.extras["lsl"].shape == (5, 2) and rec.extras["lsl_valid"].tolist() == [1.0] * 5
    np.testing.assert_allclose(rec.extras["lsl"][0], [2.0, -2.0])  # 1.0 s: the third sample
    assert client.lsl_buffer.received == 9, "the LSL loop ran beside the stream"
    assert set(daemon) == {True}


def test_a_failed_loop_ends_the_session_with_exit_2_and_keeps_the_frames(tmp_path):
    frames = [im3d(1.0 + 0.02 * k, k + 1) for k in range(4)]
    client, leap = streamed_client(tmp_path, [*frames])

    class FailingLeap(QuietLeap):
        def read(self, timeout_s):
            raise RuntimeError("the Leap service went away")

    assert client.run(FailingLeap()) == 2
    assert client.thread_failures == 1
    assert load(tmp_path / "s.h5").n_frames == 4


def test_a_refused_client_exits_3_and_an_unreachable_server_2(tmp_path, caplog):
    client, leap = streamed_client(tmp_path, [])

    def refuse():
        raise PermissionError("the record server refused the connection: bad token")

    client.connect = refuse
    with caplog.at_level(logging.ERROR, logger=client_module.log.name):
        assert client.run(leap) == 3
    assert caplog.records[-1].getMessage() == "the record server refused the connection: bad token"
    assert leap.closed == 1, "the Leap source is closed on a refusal too"
    client, leap = streamed_client(tmp_path, [], server="10.9.9.9:1")

    def unreachable():
        raise ConnectionRefusedError(111, "Connection refused")

    client.connect = unreachable
    with caplog.at_level(logging.ERROR, logger=client_module.log.name):
        assert client.run(leap) == 2
    assert caplog.records[-1].getMessage() == "cannot reach the record server at 10.9.9.9:1: Connection refused"
    assert leap.closed == 1
    assert not (tmp_path / "s.h5").exists()


def test_a_write_that_fails_stops_the_session_naming_the_file_and_keeps_what_was_flushed(tmp_path, monkeypatch):
    from maghand.io.outputs import OutputWriteError
    from maghand.io.streaming import StreamingRecordingWriter

    frames = [im3d(1.0 + 0.02 * k, k + 1) for k in range(4)]
    client, leap = streamed_client(tmp_path, [*frames, {"type": "end"}])

    def full_disk(self, **columns):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(StreamingRecordingWriter, "append", full_disk)
    with pytest.raises(
        OutputWriteError, match=r"s\.h5: recording stopped after 0 frames: No space left on device$"
    ) as err:
        client.run(leap)
    assert err.value.errno == 28, "the command's exit names the OS error"
    assert client.stop.is_set() and leap.closed == 1
    assert load(tmp_path / "s.h5").n_frames == 0, "the file is closed and renamed into place"


def test_main_refuses_to_start_without_a_token(monkeypatch, capsys):
    monkeypatch.delenv("MAGHAND_RECORD_TOKEN", raising=False)
    assert client_module.main(ClientSettings(out="unused.h5")) == 2
    assert capsys.readouterr().err == (
        "record client: no token given (--token, --token-file or $MAGHAND_RECORD_TOKEN)\n"
    )


def test_main_runs_the_client_with_the_resolved_token_and_stops_on_a_signal(monkeypatch, tmp_path):
    import signal

    import maghand.record.leap as leap_module

    (tmp_path / "token.txt").write_text("from-the-file\n")
    opened, handlers, ran = [], {}, []
    monkeypatch.setattr(leap_module, "open_leap", lambda spec, hand, clock: opened.append((spec, hand.side)) or "L")
    monkeypatch.setattr(signal, "signal", lambda number, handler: handlers.__setitem__(number, handler))
    monkeypatch.setattr(RecordClient, "run", lambda self, source: ran.append((self, source)) or 7)
    settings = ClientSettings(
        out="unused.h5", token_file=str(tmp_path / "token.txt"), leap="emulated:5000", hand="left"
    )
    assert client_module.main(settings) == 7
    ((client, source),) = ran
    assert client.settings.token == "from-the-file" and source == "L" and opened == [("emulated:5000", "left")]
    assert set(handlers) == {signal.SIGTERM, signal.SIGINT}
    handlers[signal.SIGTERM]()
    assert client.stop.is_set()


def test_main_passes_a_given_token_an_lsl_stream_and_the_clock_and_stops_on_either_signal(monkeypatch):
    import signal

    import maghand.record.leap as leap_module
    import maghand.record.lsl_source as lsl_module

    class Stream:
        def __init__(self, name):
            self.name, self.width = name, 3

    clocks, handlers, ran = [], {}, []
    monkeypatch.setenv("MAGHAND_RECORD_TOKEN", "from-the-environment")
    monkeypatch.setattr(lsl_module, "LslSource", Stream)
    monkeypatch.setattr(leap_module, "open_leap", lambda spec, hand, clock: clocks.append(clock) or "L")
    monkeypatch.setattr(signal, "signal", lambda number, handler: handlers.__setitem__(number, handler))
    monkeypatch.setattr(RecordClient, "run", lambda self, source: ran.append(self) or 0)
    assert client_module.main(ClientSettings(out="unused.h5", token="given", lsl="EEG")) == 0
    (client,) = ran
    assert client.settings.token == "given"
    assert isinstance(client.lsl, Stream) and client.lsl.name == "EEG" and client.lsl_buffer.width == 3
    assert clocks == [client.clock.now]
    handlers[signal.SIGINT]()
    assert client.stop.is_set()


# -- the session's loop and its end, on a clock the test turns -------------------------------------------------


class TurnedTime:
    """Stands in for the ``time`` module: ``monotonic`` reads ``t`` (s); ``sleep`` turns it on (rounded to 1 ns, so
    that steps of 0.02 s add up exactly), first waiting for real on each gate it would reach: a (time, predicate)
    pair that holds the clock until the other threads have done their part."""

    def __init__(self, t: float, gates=()):
        self.t = t
        self.gates = sorted(gates, key=lambda gate: gate[0])
        self.held_at: float | None = None  # the gate the clock waits at now

    def monotonic(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        import time

        while self.gates and self.t + seconds >= self.gates[0][0]:
            self.held_at, ready = self.gates.pop(0)
            wait_for(ready)
            self.held_at = None
        self.t = round(self.t + seconds, 9)
        time.sleep(1e-4)  # let the receiving thread run


def wait_for(ready, limit_s: float = 60.0) -> None:
    """Wait (for real) until ``ready()``; a guard of ``limit_s`` fails the test instead of hanging it."""
    import time

    give_up = time.monotonic() + limit_s
    while not ready():
        assert time.monotonic() < give_up, "a step of the scripted session never came"
        time.sleep(1e-3)


def test_the_session_loop_writes_bracketed_frames_reports_rates_and_drains_at_the_end(monkeypatch, tmp_path, caplog):
    """Frames and OptiTrack samples arrive in two batches, a second apart on the client's clock; the status lines
    give each second's rates and what was written; the last frame, past OptiTrack's last sample, waits until the
    drain gives up (2 s) and is written then, invalid."""
    t0 = 1000.0
    first_done, second_done = threading.Event(), threading.Event()
    client = new_client(out=str(tmp_path / "s.h5"), stale=5.0, status=0.5, optitrack_gap=0.03, leap_gap=0.06)
    turned = TurnedTime(t0, gates=[(t0, first_done.is_set), (t0 + 1.5, second_done.is_set)])
    monkeypatch.setattr(client_module, "time", turned)
    client.clock = SimpleNamespace(now=turned.monotonic)
    client.connect = lambda: SESSION
    for k in range(12):
        client.leap.append(t0 - 0.1 + 0.05 * k, np.full(25, 5.0), True)
    client.conn = ScriptedConnection(
        [
            {"type": "pong", "t0": t0, "ts": t0},
            *[im3d(t0 + 0.02 * k, k + 1) for k in range(6)],
            *[optitrack(t0 + 0.02 * (k - 1), k + 1) for k in range(5)],
            first_done.set,
            lambda: wait_for(lambda: turned.t >= t0 + 1.2),
            *[im3d(t0 + 0.02 * (k + 6), k + 7) for k in range(3)],
            im3d(t0 + 0.02 * 10, 10),
            *[optitrack(t0 + 0.02 * (k + 4), k + 6) for k in range(6)],
            second_done.set,
            lambda: wait_for(lambda: turned.held_at == t0 + 2.2),  # the loop is at 2.2 s: the stream ends there
            {"type": "end"},
        ]
    )
    turned.gates.append((t0 + 2.2, lambda: client.state.ended))
    with caplog.at_level(logging.INFO, logger=client_module.log.name):
        assert client.run(QuietLeap()) == 0
    lines = [r.getMessage() for r in caplog.records]
    status = [line for line in lines if " received " in line]
    tail = "align 0.0/10.0 ms | offset +0.0000 s +- 0.00 ms | written"
    assert status == [  # every half second: the rates since the last line
        f"im3d  12.0/s received 6 lost 0 | optitrack  10.0/s lost 0 invalid 0 | leap  24.0/s lost 0 no-hand 0 | {tail} 3",
        f"im3d   0.0/s received 6 lost 0 | optitrack   0.0/s lost 0 invalid 0 | leap   0.0/s lost 0 no-hand 0 | {tail} 3",
        f"im3d   8.0/s received 10 lost 0 | optitrack  12.0/s lost 0 invalid 0 | leap   0.0/s lost 0 no-hand 0 | {tail} 9",
        f"im3d   0.0/s received 10 lost 0 | optitrack   0.0/s lost 0 invalid 0 | leap   0.0/s lost 0 no-hand 0 | {tail} 9",
    ]
    assert lines[0] == f"recording to {tmp_path / 's.h5'}"
    assert lines[-4:-1] == [
        "10 frames in 4.2 s (2.4 frames/s), 90.0 % with ground truth; ended: server finished",
        "im3d lost 0, malformed messages 0; optitrack 11 samples, lost 0, invalid 0; leap 12 samples, lost 0, "
        "no hand 0",
        f"wrote {tmp_path / 's.h5'}",
    ]
    rec = load(tmp_path / "s.h5")
    assert rec.n_frames == 10 and rec.valid.tolist() == [True] * 9 + [False]
    np.testing.assert_allclose(rec.time, 0.02 * np.array([*range(9), 10]), atol=1e-9)


def test_status_lines_are_off_at_zero(monkeypatch, tmp_path, caplog):
    client, leap = streamed_client(tmp_path, [])
    turned = TurnedTime(0.0, gates=[(0.5, lambda: True)])
    monkeypatch.setattr(client_module, "time", turned)
    client.conn.receive = lambda limit=None: wait_for(lambda: turned.t >= 0.3) or {"type": "end"}
    with caplog.at_level(logging.INFO, logger=client_module.log.name):
        assert client.run(leap) == 0
    assert not [r for r in caplog.records if " received " in r.getMessage()]


def test_a_session_with_a_duration_stops_after_it_not_at_it(monkeypatch, tmp_path, caplog):
    client, leap = streamed_client(tmp_path, [], duration=0.1)
    turned = TurnedTime(10.0)
    monkeypatch.setattr(client_module, "time", turned)
    returned = threading.Event()
    client.conn.receive = lambda limit=None: wait_for(returned.is_set) or None  # the stream outlasts the run
    with caplog.at_level(logging.INFO, logger=client_module.log.name):
        assert client.run(leap) == 0
    returned.set()
    assert turned.t == 10.12, "the loop's steps of 20 ms: the first past 0.1 s"
    summary = json.loads([r.getMessage() for r in caplog.records if r.getMessage().startswith("done ")][0][5:])
    assert summary["end"] == "stopped"
    assert load(tmp_path / "s.h5").n_frames == 0
    assert client.stop.is_set() and leap.closed == 1


def drained(monkeypatch, frame_times, horizon, stale=5.0):
    """A client past the stream's end with frames at ``frame_times`` and every source's last sample at
    ``horizon`` (server time), on a turned clock at 0 s."""
    client = new_client(stale=stale)
    client.offset.add(0.0, 0.0, 0.0)
    client.state.frames = [(t, k, t, None) for k, t in enumerate(frame_times)]
    client.optitrack.append(horizon, np.zeros(7), True)
    client.leap.append(horizon, np.zeros(25), True)
    turned = TurnedTime(0.0)
    monkeypatch.setattr(client_module, "time", turned)
    return client, turned


def test_draining_gives_up_after_its_limit_exactly(monkeypatch):
    client, turned = drained(monkeypatch, [0.5, 1.0], horizon=0.7)  # past the first frame only
    assert client.drain_sources() == "limit" and turned.t == 2.0
    client, turned = drained(monkeypatch, [1.0], horizon=1.0)  # a sample at the last frame is not past it
    assert client.drain_sources(limit_s=0.5) == "limit" and turned.t == 0.5


def test_draining_stops_once_the_senders_are_quiet_for_the_stale_time(monkeypatch):
    client, turned = drained(monkeypatch, [1.0], horizon=0.5, stale=0.1)
    assert client.drain_sources() == "quiet" and turned.t == 0.12


def test_draining_with_no_frame_left_or_every_source_past_the_last_does_not_wait(monkeypatch):
    client, turned = drained(monkeypatch, [], horizon=0.5)
    assert client.drain_sources() == "passed" and turned.t == 0.0
    client, turned = drained(monkeypatch, [0.5, 1.0], horizon=1.0 + 1e-6)
    assert client.drain_sources() == "passed" and turned.t == 0.0
