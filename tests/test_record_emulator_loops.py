"""The recorder's device emulators in-process (maghand.record.emulators): their clocks and schedules against closed
forms, and each device's run loop with stand-in sockets and a stand-in clock, its packets read back by the
receivers' own parsers (natnet's, maghand.record.leap's).

The end-to-end tests (test_edges_record.py, test_recorder_e2e.py) run the emulators as processes for seconds;
these hold each loop to what it must send, when, to whom, and what it logs, in well under a second each.
"""

from __future__ import annotations

import re
import socket
from types import SimpleNamespace

import numpy as np
import pytest
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.version import Version

from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, PALM_SLICE
from maghand.record import emulators, leap, optitrack
from maghand.record.emulators import DeviceClockModel, EmulatorSettings, Schedule
from maghand.record.world import World
from tests.test_record_server_loops import SteppedTime

START = 300.0  # the session's start on the stand-in monotonic clock, s


class DatagramPeer:
    """Stands in for a UDP socket: requests arrive at given times on ``clock``; what is sent is kept with the time.

    Args:
        clock: the stand-in clock (SteppedTime).
        requests: (arrival time s, data, sender address) in arrival order.
        interrupt_at_send: raise KeyboardInterrupt on this send (1 = the first), as Ctrl-C would.
        watch: called at each send (what the process had flushed to its standard output by then, say).
    """

    def __init__(self, clock: SteppedTime, requests=(), interrupt_at_send: int = 0, watch=None):
        self.clock = clock
        self.requests = list(requests)
        self.sent: list[tuple[float, bytes, tuple]] = []
        self.bound: tuple | None = None
        self.closed = False
        self.opened = 0  # sockets the emulator made (each of them this one)
        self.interrupt_at_send = interrupt_at_send
        self.watch = watch
        self.watched: list = []

    def bind(self, address: tuple) -> None:
        self.bound = address

    def getsockname(self) -> tuple:
        assert self.bound is not None
        return (self.bound[0], self.bound[1] or 43_210)  # port 0: the system's choice

    def sendto(self, data: bytes, address: tuple) -> int:
        if len(self.sent) + 1 == self.interrupt_at_send:
            raise KeyboardInterrupt
        self.sent.append((self.clock.t, data, address))
        if self.watch is not None:
            self.watched.append(self.watch())
        return len(data)

    def recvfrom(self, size: int) -> tuple[bytes, tuple]:
        assert size >= 65_507, "a read that could cut a datagram short"  # UDP's largest payload over IPv4
        arrival, data, sender = self.requests.pop(0)
        assert arrival <= self.clock.t, "read before it arrived"
        return data, sender

    def select(self, readable, writable, errors, timeout=None):
        """select.select over this socket: ready at once if a request has arrived, else the clock turns to the
        next arrival within ``timeout`` (ready) or by the whole timeout (nothing ready). Anything else in
        ``readable`` (standard input, its line written already) is always ready."""
        assert writable == [] and errors == [] and self in readable
        others = [f for f in readable if f is not self]
        if others:
            arrived = bool(self.requests) and self.requests[0][0] <= self.clock.t
            return others + [self] * arrived, [], []
        assert timeout is not None and timeout >= 0
        if self.requests and self.requests[0][0] <= self.clock.t + timeout:
            self.clock.t = max(self.clock.t, self.requests[0][0])
            return [self], [], []
        self.clock.t += timeout
        return [], [], []

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def clock(monkeypatch) -> SteppedTime:
    """The emulators' ``time`` replaced by a stand-in clock that starts 1 s before the session."""
    stepped = SteppedTime(START - 1.0)
    monkeypatch.setattr(emulators, "time", stepped)
    return stepped


def with_peer(monkeypatch, peer: DatagramPeer) -> DatagramPeer:
    """The emulators' socket and select modules replaced so that every socket they open is ``peer``."""

    def new_socket(family, kind):
        assert (family, kind) == (socket.AF_INET, socket.SOCK_DGRAM)
        peer.opened += 1
        return peer

    stand_in = SimpleNamespace(socket=new_socket, AF_INET=socket.AF_INET, SOCK_DGRAM=socket.SOCK_DGRAM)
    monkeypatch.setattr(emulators, "socket", stand_in)
    monkeypatch.setattr(emulators, "select", SimpleNamespace(select=peer.select))
    return peer


def settings(device: str, **changes) -> EmulatorSettings:
    """10 frames at 100 Hz from START, no jitter, no dropouts, no log unless the test names one."""
    quiet = {"duration": 0.1, "rate": 100.0, "start_at": START, "jitter_ms": 0.0, "dropout": 0.0}
    return EmulatorSettings(device, **{**quiet, **changes})


def log_of(path) -> dict:
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


# --- clocks and schedules -------------------------------------------------------------------------------------------


def test_a_device_clock_runs_from_its_offset_at_its_rate_and_back():
    clock = DeviceClockModel(offset_s=2.5, drift_ppm=100.0)
    np.testing.assert_allclose(clock.device_time([0.0, 10.0]), [2.5, 2.5 + 10.0 * 1.0001], rtol=1e-15)
    np.testing.assert_allclose(clock.session_time(np.array([2.5, 12.501])), [0.0, 10.0], rtol=1e-14)
    assert DeviceClockModel().device_time(3.25) == 3.25 and DeviceClockModel().session_time(3.25) == 3.25


def test_a_schedule_is_even_on_the_device_clock_and_sent_after_its_latency():
    """Samples every 1/rate s of the device's own clock from its offset, their session times by its drift, each
    written at the start plus its session time plus the link's latency (0.5 ms unless given)."""
    clock = DeviceClockModel(offset_s=1.0, drift_ppm=1000.0)
    plan = Schedule.make(10.0, 0.5, clock, 50.0, 0.0, np.random.default_rng(0))
    np.testing.assert_allclose(plan.device_t, [1.0, 1.1, 1.2, 1.3, 1.4], rtol=1e-15)
    np.testing.assert_allclose(plan.session_t, np.arange(5) * 0.1 / 1.001, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(plan.send_at, 50.0 + plan.session_t + 0.5e-3, rtol=1e-15)
    later = Schedule.make(10.0, 0.5, clock, 50.0, 0.0, np.random.default_rng(0), latency_ms=3.0)
    np.testing.assert_allclose(later.send_at, 50.0 + plan.session_t + 3e-3, rtol=1e-15)
    moved = plan.started(7.0)
    np.testing.assert_allclose(moved.send_at, plan.send_at + 7.0, rtol=1e-15)
    assert moved.session_t is plan.session_t and moved.device_t is plan.device_t
    np.testing.assert_allclose(plan.send_at, 50.0 + plan.session_t + 0.5e-3, rtol=1e-15)  # the original unmoved
    rng = np.random.default_rng(0)
    Schedule.make(10.0, 0.5, clock, 50.0, 0.0, rng)
    assert rng.random() == np.random.default_rng(0).random()  # no jitter: nothing drawn, the faults' draws unmoved
    small = Schedule.make(10.0, 0.5, DeviceClockModel(), 0.0, 0.5, np.random.default_rng(3))
    extra = small.send_at - small.session_t - 0.5e-3
    np.testing.assert_allclose(extra, np.random.default_rng(3).exponential(0.5e-3, 5), rtol=1e-9, atol=1e-15)


def test_a_schedules_jitter_is_the_generators_exponential_delay_and_the_link_keeps_order():
    """Spaced far beyond the jitter (0.1 s against 5 ms), each sample's extra delay is its draw of an exponential of
    mean jitter_ms; packed closer (1 ms against 20 ms), a sample drawn earlier than the one before it waits for it."""
    n = 2000
    plan = Schedule.make(10.0, n / 10.0, DeviceClockModel(), 0.0, 5.0, np.random.default_rng(7))
    extra = plan.send_at - plan.session_t - 0.5e-3
    draws = np.random.default_rng(7).exponential(5e-3, n)
    kept = np.flatnonzero(extra[1:] > extra[:-1] - 0.1 + 1e-9) + 1  # where no earlier packet held it back
    np.testing.assert_allclose(extra[kept], draws[kept], rtol=1e-9, atol=1e-12)
    assert kept.size > 0.99 * n
    dense = Schedule.make(1000.0, 1.0, DeviceClockModel(), 0.0, 20.0, np.random.default_rng(8))
    steps = np.diff(dense.send_at)
    assert np.all(steps >= 0) and np.mean(steps == 0) > 0.3  # in order: held back to the one before, often
    np.testing.assert_array_less(dense.session_t + 0.5e-3 - 1e-12, dense.send_at)


def test_waiting_sleeps_until_the_time_and_not_at_all_once_it_has_passed(clock):
    emulators.wait_until(clock.t + 0.25)
    assert clock.t == START - 0.75
    emulators.wait_until(clock.t - 5.0)  # already passed: no sleep (a negative one would turn the clock back)
    assert clock.t == START - 0.75


def test_the_log_is_written_whole_under_its_name_with_numpys_suffix_and_only_when_asked(tmp_path):
    plan = Schedule(np.array([0.0, 0.1]), np.array([1.0, 1.1]), np.array([5.0, 5.1]))
    emulators.write_log(None, plan, np.array([True, False]), np.array([True, True]))
    emulators.write_log("", plan, np.array([True, False]), np.array([True, True]))
    assert list(tmp_path.iterdir()) == []
    emulators.write_log(tmp_path / "truth", plan, np.array([True, False]), np.array([False, True]), extra=np.ones(2))
    emulators.write_log(str(tmp_path / "kept.npz"), plan, np.array([True, True]), np.array([True, True]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.npz", "truth.npz"]  # no temporary left
    log = log_of(tmp_path / "truth.npz")
    assert sorted(log) == ["device_t", "extra", "send_at", "sent", "session_t", "valid"]
    np.testing.assert_array_equal(log["session_t"], [0.0, 0.1])
    np.testing.assert_array_equal(log["device_t"], [1.0, 1.1])
    np.testing.assert_array_equal(log["send_at"], [5.0, 5.1])
    np.testing.assert_array_equal(log["valid"], [True, False])
    np.testing.assert_array_equal(log["sent"], [False, True])


def test_an_optical_stream_is_the_worlds_pose_observed_with_the_noise_dropouts_and_loss_asked_for():
    world = World("paper", 2.0, 0)
    args = settings("optitrack", duration=2.0, position_noise=0.01, dropout=0.0, loss=0.0, jitter_ms=2.0)
    plan, truth, observed, valid, lost = emulators.optical_stream(args, world, np.random.default_rng(1))
    assert plan.session_t.size == 200 and valid.all() and not lost.any()
    assert 1e-3 < np.mean(plan.send_at - plan.session_t - 0.5e-3) < 3e-3  # the jitter drawn from the generator
    np.testing.assert_allclose(truth, world.pose(plan.session_t), rtol=1e-12)
    noise = observed[:, PALM_POSITION_SLICE] - truth[:, PALM_POSITION_SLICE]
    assert 0.008 < noise.std() < 0.012  # m, as asked
    np.testing.assert_allclose(observed[:, FINGER_SLICE], truth[:, FINGER_SLICE], atol=1e-12)  # no finger noise
    args = settings("optitrack", duration=2.0, dropout=0.3, dropout_frames=4.0, loss=1.0)
    _, _, _, valid, lost = emulators.optical_stream(args, world, np.random.default_rng(1))
    assert lost.all() and 0.15 < 1 - valid.mean() < 0.45
    args = settings("optitrack", duration=2.0, loss=0.25)
    _, _, _, _, lost = emulators.optical_stream(args, world, np.random.default_rng(2))
    assert 0.15 < lost.mean() < 0.35


# --- Leap -------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["unity", "leapc"])
def test_the_leap_emulator_sends_each_kept_frame_on_time_with_its_device_stamp_and_angles(
    fmt, clock, monkeypatch, tmp_path, capsys
):
    """Every frame not lost on the link is sent to the recorder's port when its schedule says (start + session
    time + latency), stamped with its device time in us, tracked where the occlusion model says; its angles are
    the true ones (no finger noise asked for) read back by the receiver's own decoder; the log says what was
    sent and the truth; the socket is closed and the count told."""
    peer = with_peer(monkeypatch, DatagramPeer(clock))
    args = settings(
        "leap", to=6438, format=fmt, log=str(tmp_path / "leap"), dropout=0.3, dropout_frames=2.0, loss=0.2,
        clock_offset=4.0, drift_ppm=500.0, fault_seed=3, finger_noise=0.0, hand="left",
    )  # fmt: skip
    world = World("paper", 0.1, 0, "left")
    assert emulators.run_leap(args, world, np.random.default_rng(3)) == 0
    log = log_of(tmp_path / "leap.npz")
    assert 0 < log["sent"].sum() < 10 and (~log["valid"]).any() and log["valid"].any()  # both kinds, some lost
    assert log["sent"][np.flatnonzero(~log["sent"])[0] :].any()  # a frame lost on the link: the next ones go on
    assert log["valid"].dtype == bool and log["sent"].dtype == bool
    np.testing.assert_allclose(log["send_at"], START + log["session_t"] + 0.5e-3, rtol=1e-15)
    assert [j for j in range(10) if log["sent"][j]] == [
        leap.decode_frame(d, world.hand).frame_id for _, d, _ in peer.sent
    ]
    np.testing.assert_allclose(log["device_t"], 4.0 + np.arange(10) * 0.01, rtol=1e-14)
    np.testing.assert_allclose(log["session_t"], np.arange(10) * 0.01 / 1.0005, rtol=1e-12)
    np.testing.assert_allclose(log["finger_true"], world.pose(log["session_t"])[:, FINGER_SLICE], rtol=1e-12)
    for when, data, address in peer.sent:
        frame = leap.decode_frame(data, world.hand)
        j = frame.frame_id
        assert address == ("127.0.0.1", 6438)
        assert when == pytest.approx(START + log["session_t"][j] + 0.5e-3, abs=1e-9)
        assert frame.device_time_s == pytest.approx(log["device_t"][j], abs=1e-6)
        assert frame.tracked == log["valid"][j]
        if frame.tracked:
            np.testing.assert_allclose(
                frame.finger_angles_deg, log["finger_true"][j], atol=2e-3 if fmt == "unity" else 0.05
            )
    assert peer.closed and peer.opened == 1
    out, err = capsys.readouterr()
    assert out == "ready\n" and f"leap: sent {log['sent'].sum()} of 10 frames" in err


def test_the_leap_emulator_adds_the_finger_noise_asked_for_only_where_the_hand_is_seen(clock, monkeypatch, tmp_path):
    peer = with_peer(monkeypatch, DatagramPeer(clock))
    args = settings("leap", to=7000, duration=0.5, finger_noise=3.0, dropout=0.2, log=str(tmp_path / "l.npz"))
    world = World("paper", 0.5, 1)
    emulators.run_leap(args, world, np.random.default_rng(5))
    log = log_of(tmp_path / "l.npz")
    errors = []
    for _, data, _ in peer.sent:
        frame = leap.decode_frame(data, world.hand)
        assert frame.tracked == log["valid"][frame.frame_id]
        if frame.tracked:
            errors.append(frame.finger_angles_deg - log["finger_true"][frame.frame_id])
    assert len(peer.sent) == 50 and 1.5 < np.std(errors) < 4.5  # degrees, as asked


def test_an_interrupted_leap_emulator_keeps_what_it_sent_in_its_log(clock, monkeypatch, tmp_path, capsys):
    peer = with_peer(monkeypatch, DatagramPeer(clock, interrupt_at_send=4))
    args = settings("leap", to=6438, log=str(tmp_path / "leap.npz"))
    assert emulators.run_leap(args, World("paper", 0.1, 0), np.random.default_rng(0)) == 0
    log = log_of(tmp_path / "leap.npz")
    np.testing.assert_array_equal(log["sent"], [True] * 3 + [False] * 7)
    assert peer.closed and "leap: sent 3 of 10 frames" in capsys.readouterr().err


# --- OptiTrack --------------------------------------------------------------------------------------------------------


def natnet_frame(data: bytes):
    assert optitrack.parse_request(data) == optitrack.NAT_FRAMEOFDATA
    return DataFrame.read_from_buffer(PacketBuffer(data[4:]), Version(4, 1))


@pytest.mark.parametrize("up", ["y", "z"])
def test_the_natnet_emulator_streams_to_the_last_client_that_connected_from_when_it_did(
    up, clock, monkeypatch, tmp_path, capsys
):
    """Frames due before any client connected are not sent; a connect is answered with the server info and
    streamed to from then on; another request changes nothing; a second client's connect takes the stream. Each
    frame is Motive's: the palm in Motive's frame (zeros and identity while untracked), its device time and
    clock ticks, its tracking flag; frames lost on the link are not sent."""
    first, other, second = ("127.0.0.1", 50_001), ("127.0.0.1", 50_002), ("127.0.0.1", 50_003)
    connect = optitrack._message(optitrack.NAT_CONNECT, b"")
    keepalive = optitrack._message(optitrack.NAT_KEEPALIVE, b"")
    requests = [
        (START - 0.5, b"\x00", other),  # not a request at all: ignored
        (START + 0.025, connect, first),
        (START + 0.045, keepalive, other),
        (START + 0.065, connect, second),
    ]
    peer = with_peer(monkeypatch, DatagramPeer(clock, requests))
    args = settings(
        "optitrack", port=0, up=up, log=str(tmp_path / "ot"), dropout=0.4, dropout_frames=2.0, loss=0.1,
        position_noise=0.0, rotation_noise=0.0, clock_offset=2.0, fault_seed=4,
    )  # fmt: skip
    world = World("paper", 0.1, 2)
    assert emulators.run_optitrack(args, world, np.random.default_rng(4)) == 0
    assert peer.bound == ("127.0.0.1", 0) and peer.closed
    replies = [
        (when, address) for when, data, address in peer.sent if data == optitrack.pack_server_info(data_port=43_210)
    ]
    assert replies == [(START + 0.025, first), (START + 0.065, second)]
    frames = [
        (when, natnet_frame(data), address)
        for when, data, address in peer.sent
        if optitrack.parse_request(data) == optitrack.NAT_FRAMEOFDATA
    ]
    log = log_of(tmp_path / "ot.npz")
    due = START + log["session_t"] + 0.5e-3
    expected = [j for j in range(10) if due[j] >= START + 0.025 and log["sent"][j]]
    assert [f.prefix.frame_number for _, f, _ in frames] == expected and 0 < len(expected) < 8
    assert not log["sent"][due < START + 0.025].any() and log["valid"].any() and (~log["valid"]).any()
    motive = optitrack.MotiveFrame(up=up)
    for when, frame, address in frames:
        j = frame.prefix.frame_number
        assert when == pytest.approx(due[j], abs=1e-9)
        assert address == (first if due[j] < START + 0.065 else second)
        (body,) = frame.rigid_bodies
        assert body.id_num == 1 and body.tracking_valid == log["valid"][j]
        assert frame.suffix.timestamp == pytest.approx(log["device_t"][j], abs=1e-12)
        assert frame.suffix.stamp_data_received == int(log["device_t"][j] * 1e7)
        if body.tracking_valid:
            pos, quat = motive.to_array(np.array(body.pos), np.array(body.rot))
            np.testing.assert_allclose(pos[0], log["pose_true"][j, PALM_POSITION_SLICE], atol=1e-6)
            np.testing.assert_allclose(np.abs(quat[0] @ log["pose_true"][j, PALM_QUATERNION_SLICE]), 1.0, atol=1e-6)
        else:
            assert body.pos == (0.0, 0.0, 0.0) and body.rot == (0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(log["pose_true"], world.pose(log["session_t"])[:, PALM_SLICE], rtol=1e-12)
    out, err = capsys.readouterr()
    assert out == "port: 43210\n" and f"optitrack: sent {log['sent'].sum()} of 10 frames" in err


def test_the_natnet_emulators_palm_noise_is_what_was_asked(clock, monkeypatch, tmp_path):
    connect = optitrack._message(optitrack.NAT_CONNECT, b"")
    peer = with_peer(monkeypatch, DatagramPeer(clock, [(START - 0.5, connect, ("127.0.0.1", 5))]))
    args = settings("optitrack", duration=0.5, position_noise=0.002, rotation_noise=0.0, log=str(tmp_path / "o"))
    emulators.run_optitrack(args, World("paper", 0.5, 0), np.random.default_rng(6))
    log = log_of(tmp_path / "o.npz")
    frames = [natnet_frame(data) for _, data, _ in peer.sent[1:]]
    pos, _ = optitrack.MotiveFrame().to_array(
        np.array([f.rigid_bodies[0].pos for f in frames]), np.tile([0, 0, 0, 1.0], (50, 1))
    )
    assert len(frames) == 50 and 0.0015 < np.std(pos - log["pose_true"][:, PALM_POSITION_SLICE]) < 0.0025


def test_an_interrupted_natnet_emulator_closes_and_keeps_what_it_sent_in_its_log(clock, monkeypatch, tmp_path, capsys):
    connect = optitrack._message(optitrack.NAT_CONNECT, b"")
    peer = with_peer(monkeypatch, DatagramPeer(clock, [(START - 0.5, connect, ("127.0.0.1", 5))], interrupt_at_send=4))
    args = settings("optitrack", log=str(tmp_path / "o.npz"))
    assert emulators.run_optitrack(args, World("paper", 0.1, 0), np.random.default_rng(0)) == 0
    np.testing.assert_array_equal(log_of(tmp_path / "o.npz")["sent"], [True] * 2 + [False] * 8)  # the reply was 1
    assert peer.closed and "optitrack: sent 2 of 10 frames" in capsys.readouterr().err


def test_a_natnet_emulator_started_from_standard_input_answers_a_connect_before_its_start(clock, monkeypatch, tmp_path):
    """With ``--start-from-stdin`` the server info goes out while the emulator waits for its start, and the
    client that connected then is streamed to from the session's first frame."""
    import os

    read_end, write_end = os.pipe()
    os.write(write_end, f"{START}\n".encode())
    os.close(write_end)
    monkeypatch.setattr("sys.stdin", os.fdopen(read_end))
    connect = optitrack._message(optitrack.NAT_CONNECT, b"")
    peer = with_peer(monkeypatch, DatagramPeer(clock, [(clock.t, connect, ("127.0.0.1", 9))]))
    args = settings("optitrack", port=0, start_at=None, start_from_stdin=True, log=str(tmp_path / "o"))
    emulators.run_optitrack(args, World("paper", 0.1, 0), np.random.default_rng(0))
    assert peer.sent[0][1] == optitrack.pack_server_info(data_port=43_210) and peer.sent[0][0] == START - 1.0
    assert [natnet_frame(data).prefix.frame_number for _, data, _ in peer.sent[1:]] == list(range(10))
    np.testing.assert_allclose(log_of(tmp_path / "o.npz")["send_at"], START + np.arange(10) * 0.01 + 0.5e-3)


class FlushedLines:
    """Stands in for standard output: the text written and how much of it had been flushed."""

    def __init__(self):
        self.text, self.flushed = "", 0

    def write(self, text: str) -> int:
        self.text += text
        return len(text)

    def flush(self) -> None:
        self.flushed = len(self.text)

    def seen(self) -> str:
        """What a reader at the other end of a pipe has been given."""
        return self.text[: self.flushed]


@pytest.mark.parametrize("device", ["leap", "optitrack"])
def test_an_optical_emulators_first_line_is_flushed_before_it_sends_anything(device, clock, monkeypatch):
    """A rig reads "ready" or the port from the emulator's standard output through a pipe before it starts the
    session: the line must have left the process by the first datagram."""
    out = FlushedLines()
    monkeypatch.setattr("sys.stdout", out)
    connect = optitrack._message(optitrack.NAT_CONNECT, b"")
    peer = with_peer(monkeypatch, DatagramPeer(clock, [(START - 0.5, connect, ("127.0.0.1", 9))], watch=out.seen))
    run = emulators.run_leap if device == "leap" else emulators.run_optitrack
    run(settings(device, to=6438, port=0), World("paper", 0.1, 0), np.random.default_rng(0))
    assert peer.watched[0] == ("ready\n" if device == "leap" else "port: 43210\n")


# --- IM3D -------------------------------------------------------------------------------------------------------------


class StandInPort:
    """Stands in for maghand.live.emulator's PtyPort and SocketPort: what was done to it, in order."""

    def __init__(self, *args):
        self.args, self.url, self.done = args, f"socket://stand-in{args}", []

    def drain(self):
        self.done.append("drain")

    def close(self):
        self.done.append("close")

    def shutdown(self):
        self.done.append("shutdown")


@pytest.fixture
def im3d(monkeypatch):
    """maghand.live.emulator's ports and play() stood in: play keeps its arguments, calls ``on_play`` and returns
    ``sent`` (or raises ``error``)."""
    from maghand.live import emulator

    record = SimpleNamespace(ports=[], played=None, sent=6, error=None, on_play=lambda: None)

    class Pty(StandInPort):
        def __init__(self, *args):
            super().__init__(*args)
            record.ports.append(("pty", self))

    class Sock(StandInPort):
        def __init__(self, *args):
            super().__init__(*args)
            record.ports.append(("socket", self))

    def play(port, voltages, frequencies, rate, kind, faults, fault_seed, start, stamp_us):
        record.played = SimpleNamespace(**locals())
        record.on_play()
        if record.error:
            raise record.error
        return record.sent

    monkeypatch.setattr(emulator, "PtyPort", Pty)
    monkeypatch.setattr(emulator, "SocketPort", Sock)
    monkeypatch.setattr(emulator, "play", play)
    return record


@pytest.mark.parametrize("frame_type", ["demodulated", "raw"])
def test_the_im3d_emulator_plays_the_worlds_voltages_on_its_socket_stamped_on_its_clock(
    frame_type, im3d, tmp_path, capsys
):
    """The voltages are the simulator's at the world's pose of each frame (its noise from the generator given),
    played at the session's start with a clean link, each frame stamped with the device clock's us at the time it
    was scheduled; the port is drained, then shut down; the log holds every frame sent."""
    from maghand.io import protocol
    from maghand.live import emulator
    from maghand.sim.simulator import Simulator

    args = settings(
        "im3d", socket=0, frame_type=frame_type, duration=0.1, rate=60.0, clock_offset=2.0, drift_ppm=100.0,
        fault_seed=9, log=str(tmp_path / "im3d.npz"), host="127.0.0.2",
    )  # fmt: skip
    world = World("paper", 0.1, 0)
    assert emulators.run_im3d(args, world, np.random.default_rng(11)) == 0
    (kind, port), played = im3d.ports[0], im3d.played
    assert kind == "socket" and port.args == (0, "127.0.0.2") and port.done == ["drain", "shutdown"]
    assert played.port is port and played.rate == 60.0 and played.fault_seed == 9 and played.start == START
    assert played.kind == (protocol.FRAME_RAW if frame_type == "raw" else protocol.FRAME_DEMODULATED)
    assert played.faults == emulator.Faults()
    sim = Simulator()
    assert played.frequencies == list(sim.tracker.markers.frequencies_hz)
    want = sim.voltages(world.pose(np.arange(6) / 60.0), rng=np.random.default_rng(11))
    np.testing.assert_allclose(played.voltages, want, rtol=1e-12)
    assert played.stamp_us(START) == 2_000_000 and played.stamp_us(START + 1.5) == round((2.0 + 1.5 * 1.0001) * 1e6)
    log = log_of(tmp_path / "im3d.npz")
    np.testing.assert_allclose(log["session_t"], np.arange(6) / 60.0, rtol=1e-15)
    np.testing.assert_allclose(log["device_t"], 2.0 + np.arange(6) / 60.0 * 1.0001, rtol=1e-15)
    assert log["valid"].all() and log["sent"].all() and log["valid"].size == 6
    assert log["valid"].dtype == bool and log["sent"].dtype == bool
    np.testing.assert_allclose(log["send_at"], START + np.arange(6) / 60.0, rtol=1e-15)  # play()'s schedule
    out, err = capsys.readouterr()
    assert out == f"port: {port.url}\n" and "im3d: sent 6 frames" in err


def test_the_im3d_emulator_on_a_pty_closes_it_even_when_playing_fails(im3d, capsys):
    args = settings("im3d", pty=True, duration=0.05, rate=60.0)
    assert emulators.run_im3d(args, World("paper", 0.05, 0), np.random.default_rng(0)) == 0
    (kind, port) = im3d.ports[0]
    assert kind == "pty" and port.args == () and port.done == ["drain", "close"]
    assert "im3d: sent 6 frames" in capsys.readouterr().err
    im3d.error = OSError("the pty went away")
    with pytest.raises(OSError, match="the pty went away"):
        emulators.run_im3d(args, World("paper", 0.05, 0), np.random.default_rng(0))
    assert im3d.ports[1][1].done == ["close"]  # not drained: nothing more to read
    assert "sent" not in capsys.readouterr().err


def test_the_im3d_emulators_port_line_is_flushed_before_it_plays(im3d, monkeypatch):
    out = FlushedLines()
    monkeypatch.setattr("sys.stdout", out)
    flushed = []
    im3d.on_play = lambda: flushed.append(out.seen())
    emulators.run_im3d(settings("im3d", socket=7), World("paper", 0.05, 0), np.random.default_rng(0))
    assert flushed == [f"port: {im3d.ports[0][1].url}\n"]


def test_the_im3d_emulator_needs_a_pty_or_a_socket(im3d):
    with pytest.raises(
        ValueError, match=r"^the im3d emulator serves a pseudo-terminal \(pty\) or a socket port: neither is set$"
    ):
        emulators.run_im3d(settings("im3d"), World("paper", 0.05, 0), np.random.default_rng(0))
    assert im3d.ports == []


# --- the command ------------------------------------------------------------------------------------------------------


@pytest.fixture
def runs(monkeypatch):
    """Each device's run stood in: what main hands it, and a return code of its own."""
    calls = []
    for name, code in (("run_im3d", 11), ("run_optitrack", 12), ("run_leap", 13)):
        monkeypatch.setattr(
            emulators,
            name,
            lambda s, w, r, code=code: calls.append(SimpleNamespace(settings=s, world=w, rng=r)) or code,
        )
    return calls


def test_main_hands_each_device_its_settings_with_its_defaults(runs, clock):
    assert emulators.main(["leap", "--to", "6438", "--start-at", "5"]) == 13
    s = runs[-1].settings
    assert (s.device, s.rate, s.finger_noise, s.position_noise, s.rotation_noise, s.to, s.format) == (
        "leap", 110.0, 2.0, 0.0, 0.0, 6438, "unity",
    )  # fmt: skip
    assert (s.start_at, s.session, s.duration, s.seed, s.hand, s.fault_seed, s.host) == (
        5.0, "paper", 20.0, 0, "right", 1, "127.0.0.1",
    )  # fmt: skip
    assert runs[-1].rng.random() == np.random.default_rng(1).random()
    w = runs[-1].world
    assert (w.protocol, w.duration_s, w.seed, w.side) == ("paper", 20.0, 0, "right")
    assert emulators.main(["optitrack", "--session", "free", "--duration", "3", "--seed", "4", "--hand", "left"]) == 12
    s = runs[-1].settings
    assert (s.rate, s.position_noise, s.rotation_noise, s.finger_noise, s.port, s.up) == (
        120.0,
        0.0002,
        0.1,
        0.0,
        1510,
        "y",
    )
    assert s.start_at == START - 1.0 + 1.0  # one second after it was started, on the monotonic clock
    w = runs[-1].world
    assert (w.protocol, w.duration_s, w.seed, w.side) == ("free", 3.0, 4, "left")
    assert emulators.main(["im3d", "--pty", "--fault-seed", "8", "--start-from-stdin"]) == 11
    s = runs[-1].settings
    assert (s.rate, s.pty, s.socket, s.frame_type, s.start_at, s.start_from_stdin) == (
        60.0,
        True,
        None,
        "demodulated",
        None,
        True,
    )
    assert runs[-1].rng.random() == np.random.default_rng(8).random()


def test_a_start_not_given_is_refused_by_name():
    with pytest.raises(
        ValueError, match=r"^the emulator's start_at is not set \(main sets it to one second from now\)$"
    ):
        emulators.session_start(EmulatorSettings("leap"))


def test_main_refuses_a_clock_that_starts_below_zero_and_accepts_zero(runs, clock, capsys):
    with pytest.raises(SystemExit) as exit_:
        emulators.main(["leap", "--to", "1", "--clock-offset", "-0.5"])
    assert exit_.value.code == 2 and re.search(r"--clock-offset must be >= 0 s", capsys.readouterr().err)
    assert runs == []
    assert emulators.main(["leap", "--to", "1", "--clock-offset", "0"]) == 13
    assert runs[-1].settings.clock_offset == 0.0
