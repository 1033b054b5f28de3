"""The record server's parts and loops with stand-in sources, clocks and socket pairs (fast: no subprocess).

test_record_server.py attacks a running server process (floods, trickles, deep JSON); these hold each part of
``maghand.record.server`` to what it must do on its own: the outbox's bound, the sources' messages and their
times, the hello and the one seat, the pending connections' deadlines, the sender's hand-back of a message a
client did not take, the accept loop's errors, the token's sources.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from maghand.record import server as server_module
from maghand.record import wire
from tests.test_record_client_loops import FixedClock
from maghand.record.server import (
    HELLO_DEADLINE_S,
    MAX_PENDING,
    Outbox,
    RateMeter,
    RecordServer,
    ServerSettings,
    TokenError,
    resolve_token,
)

TOKEN = "s3cret-token"


class SteppedTime:
    """Stands in for the ``time`` module: ``monotonic`` reads ``t`` (s); ``sleep`` advances it."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def monotonic(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t = round(self.t + seconds, 9)  # steps of 0.05 s add up exactly


class KeptConnection:
    """A client connection that keeps what it is sent (or fails with ``error`` from the ``fail_at``-th send)."""

    def __init__(self, error: Exception | None = None, fail_at: int = 0):
        self.sent: list[dict] = []
        self.error, self.fail_at = error, fail_at
        self.closed = False

    def send(self, message: dict) -> None:
        if self.error is not None and len(self.sent) >= self.fail_at:
            raise self.error
        self.sent.append(message)

    def close(self) -> None:
        self.closed = True


def new_server(**settings) -> RecordServer:
    return RecordServer(ServerSettings(im3d="loop://", token=settings.pop("token", TOKEN), **settings))


# -- the outbox and the meters ---------------------------------------------------------------------------------


def taken_within(box: Outbox, timeout_s: float):
    """``box.take(timeout_s)`` in a thread of its own: a take that waits for ever fails the test (after 30 s)."""
    got = []
    taker = threading.Thread(target=lambda: got.append(box.take(timeout_s)), daemon=True)
    taker.start()
    taker.join(timeout=30)
    assert not taker.is_alive(), f"a take of {timeout_s} s did not return"
    return got[0]


def test_the_outbox_hands_messages_out_oldest_first_and_drops_the_oldest_when_full():
    box = Outbox(3)
    assert taken_within(box, 0.01) is None and len(box) == 0
    for k in range(5):
        box.put({"k": k})
    assert len(box) == 3 and box.dropped == 2
    assert box.take(0.0) == {"k": 2}
    box.put_back({"k": "again"})
    assert [box.take(0.0) for _ in range(4)] == [{"k": "again"}, {"k": 3}, {"k": 4}, None]
    assert box.dropped == 2


def test_a_waiting_take_is_woken_by_a_put():
    box = Outbox(10)
    got = []
    taker = threading.Thread(target=lambda: got.append(box.take(30.0)))
    taker.start()
    box.put({"k": 1})
    taker.join(timeout=30)
    assert got == [{"k": 1}]


def test_the_rate_meter_counts_per_second_since_it_was_last_read(monkeypatch):
    clock = SteppedTime(10.0)
    monkeypatch.setattr(server_module, "time", clock)
    meter = RateMeter()
    meter.count = 30
    clock.t = 10.5
    assert meter.rate() == pytest.approx(60.0)
    meter.count = 45
    clock.t = 11.0
    assert meter.rate() == pytest.approx(30.0)
    assert meter.rate() == 0.0, "no time and no samples since: no rate, not a division by zero"


def test_the_server_needs_its_token():
    with pytest.raises(ValueError, match=r"^the record server needs its shared token \(settings\.token"):
        RecordServer(ServerSettings(im3d="loop://"))


def test_the_servers_clock_is_this_hosts_monotonic_clock_shifted_by_the_offset():
    import time

    before = time.monotonic()
    now = new_server(clock_offset=250.0).clock.now()
    assert before + 250.0 <= now <= time.monotonic() + 250.0


def test_the_servers_session_describes_its_sources_and_array():
    server = new_server(optitrack="10.0.0.2:1510", frequencies=(1.0e5, 1.1e5), coil_pitch=0.03, coil_radius=0.012)
    assert server.session == {
        "server_version": wire.VERSION,
        "im3d": "loop://",
        "optitrack": "10.0.0.2:1510",
        "marker_frequencies_hz": [1.0e5, 1.1e5],
        "coil_pitch_m": 0.03,
        "coil_radius_m": 0.012,
    }
    assert server.client is None and server.token == TOKEN and not server.stop.is_set()


@pytest.mark.parametrize("backlog, held", [(0.5, 200), (1.0, 400)])
def test_the_backlog_holds_400_messages_a_second(backlog, held):
    server = new_server(backlog=backlog)
    for k in range(held + 1):
        server.outbox.put({"k": k})
    assert len(server.outbox) == held and server.outbox.dropped == 1


# -- the sources -----------------------------------------------------------------------------------------------


class ScriptedIM3D:
    """Stands in for maghand.record.im3d.IM3DSource: each read returns the next batch of samples (an exception
    is raised); the reads done, it stops the server."""

    made: list = []

    def __init__(self, url, frequencies, clock):
        self.url, self.frequencies, self.clock = url, list(frequencies), clock
        self.opened = True
        self.closed = False
        ScriptedIM3D.made.append(self)

    def open(self, stop) -> bool:
        self.stops = [stop]
        return self.opened

    def read(self, stop):
        self.stops.append(stop)
        if not self.batches:
            self.server.stop.set()
            return []
        batch = self.batches.pop(0)
        if isinstance(batch, Exception):
            raise batch
        return batch

    def close(self):
        self.closed = True


def im3d_sample(k: int) -> SimpleNamespace:
    """Frame k: device time 0.01 k s, arriving exactly 1 s later on the host clock."""
    return SimpleNamespace(
        device_time_s=0.01 * k, arrival_s=1.0 + 0.01 * k, sequence=100 + k, voltages=np.full((7, 32), float(k))
    )


@pytest.fixture()
def im3d_source(monkeypatch):
    import maghand.record.im3d as im3d_module

    ScriptedIM3D.made = []

    def install(server, batches, opened=True):
        class Source(ScriptedIM3D):
            def __init__(self, url, frequencies, clock):
                super().__init__(url, frequencies, clock)
                self.server, self.batches, self.opened = server, list(batches), opened

        monkeypatch.setattr(im3d_module, "IM3DSource", Source)

    return install


def test_im3d_frames_are_stamped_on_the_host_clock_and_queued_in_order(im3d_source, caplog, monkeypatch):
    clock = SteppedTime(0.0)
    monkeypatch.setattr(server_module, "time", clock)
    server = new_server(frequencies=(1.0e5,) * 7)
    samples = [im3d_sample(k) for k in range(30)]
    im3d_source(server, [samples[:10], RuntimeError("bad frame"), samples[10:25], [], OSError(5), samples[25:]])
    with caplog.at_level(logging.WARNING, logger=server_module.log.name):
        server.read_im3d()
    (source,) = ScriptedIM3D.made
    assert source.url == "loop://" and source.frequencies == [1.0e5] * 7 and source.clock == server.clock.now
    assert source.closed and server.im3d is source
    assert source.stops == [server.stop.is_set] * 8, "the port's open and reads give up when the server stops"
    messages = [server.outbox.take(0.0) for _ in range(len(server.outbox))]
    assert [m["seq"] for m in messages] == [100 + k for k in range(30)]
    assert all(m["type"] == "im3d" for m in messages)
    np.testing.assert_allclose([m["t"] for m in messages], [1.0 + 0.01 * k for k in range(30)], atol=1e-9)
    assert [m["device_t"] for m in messages] == [0.01 * k for k in range(30)]
    assert [m["arrival"] for m in messages] == [1.0 + 0.01 * k for k in range(30)]
    assert wire.unpack_voltages(messages[7]["v"], 7)[0, 0] == 7.0
    assert all(m["tu"] is None or m["tu"] >= 0 for m in messages), "the mapping's uncertainty (None: too early)"
    assert server.meters["im3d"].count == 30 and server.counters["im3d_errors"] == 2
    assert clock.t == 0.02, "10 ms of rest after each failed read, no more: the port's buffer keeps filling"
    assert [r.getMessage() for r in caplog.records] == [
        "IM3D read failed (RuntimeError('bad frame')); going on",
        "IM3D read failed (OSError(5)); going on",
    ]


def test_a_stream_shorter_than_the_hold_is_released_at_its_end(im3d_source):
    server = new_server()
    im3d_source(server, [[im3d_sample(k) for k in range(5)]])
    server.read_im3d()
    messages = [server.outbox.take(0.0) for _ in range(len(server.outbox))]
    assert [m["seq"] for m in messages] == [100, 101, 102, 103, 104]
    np.testing.assert_allclose([m["t"] for m in messages], 1.0 + 0.01 * np.arange(5), atol=1e-9)
    assert all("tu" in m for m in messages)


def test_an_im3d_port_that_never_opens_reads_nothing(im3d_source):
    server = new_server()
    im3d_source(server, [[im3d_sample(0)]], opened=False)
    server.read_im3d()
    assert len(server.outbox) == 0 and server.meters["im3d"].count == 0


def optitrack_sample(k: int, valid: bool = True) -> SimpleNamespace:
    return SimpleNamespace(
        device_time_s=0.005 * k,
        arrival_s=2.0 + 0.005 * k,
        frame_number=500 + k,
        valid=valid,
        position_m=np.array([0.01 * k, 0.0, 0.1]) if valid else np.full(3, np.nan),
        quat_xyzw=np.array([0.0, 0.0, 0.0, 1.0]) if valid else np.full(4, np.nan),
    )


@pytest.fixture()
def natnet(monkeypatch):
    """Stands in for NatNetSource: refuses ``refusals`` times (ConnectionError), then reads ``batches``."""
    import maghand.record.optitrack as optitrack_module

    made = []

    def install(server, batches, refusals=0, stop_after_refusals=False):
        state = {"refusals": refusals}

        class Source:
            def __init__(self, host, rigid_body, frame, **options):
                made.append((host, rigid_body, frame.up, options))
                if state["refusals"]:
                    state["refusals"] -= 1
                    if stop_after_refusals and not state["refusals"]:
                        server.stop.set()
                    raise ConnectionError("no NatNet server answered")
                self.server_info = {"application": "Motive", "natnet_version": "4.1"}
                self.batches, self.closed, self.asked = list(batches), False, []
                self.counters = {"malformed": 0}
                made.append(self)

            def read(self, timeout_s):
                self.asked.append(timeout_s)
                if not self.batches:
                    server.stop.set()
                    return []
                return self.batches.pop(0)

            def close(self):
                self.closed = True

        monkeypatch.setattr(optitrack_module, "NatNetSource", Source)
        return made

    return install


def test_optitrack_samples_are_queued_with_their_pose_and_validity_after_a_retry(natnet, caplog):
    server = new_server(
        optitrack="fe80::5:1600", rigid_body=3, natnet_local="10.0.0.5", natnet_multicast="239.1.1.1", motive_up="z"
    )
    samples = [optitrack_sample(k, valid=k != 3) for k in range(40)]
    made = natnet(server, [samples[:20], samples[20:]], refusals=1)
    with caplog.at_level(logging.INFO, logger=server_module.log.name):
        server.read_optitrack()
    asked, _, source = made
    assert asked == (
        "fe80::5",
        3,
        "z",
        {
            "command_port": 1600,
            "local": "10.0.0.5",
            "timeout_s": 1.0,
            "multicast": "239.1.1.1",
            "clock": server.clock.now,
        },
    )
    assert made[1] == asked, "asked again the same way after a refusal"
    assert "OptiTrack not answering (no NatNet server answered); retrying" in [r.getMessage() for r in caplog.records]
    assert server.session["natnet"] == {"application": "Motive", "natnet_version": "4.1"}
    assert source.asked == [0.1] * 3 and source.closed and server.optitrack is source
    messages = [server.outbox.take(0.0) for _ in range(len(server.outbox))]
    assert [m["frame"] for m in messages] == [500 + k for k in range(40)]
    assert {m["type"] for m in messages} == {"optitrack"}
    np.testing.assert_allclose([m["t"] for m in messages], [2.0 + 0.005 * k for k in range(40)], atol=1e-9)
    assert messages[5]["p"] == pytest.approx([0.05, 0.0, 0.1]) and messages[5]["q"] == [0.0, 0.0, 0.0, 1.0]
    assert messages[3]["valid"] is False and messages[3]["p"] == [0.0, 0.0, 0.0] and messages[3]["q"] == [0.0] * 4
    assert messages[4]["valid"] is True
    assert all("tu" in m for m in messages)
    assert [m["device_t"] for m in messages[:2]] == [0.0, 0.005] and messages[1]["arrival"] == 2.005
    json.dumps(messages)  # what goes on the wire is plain JSON (no NaN, no arrays)
    assert server.meters["optitrack"].count == 40 and server.counters["optitrack_invalid"] == 1


def test_an_optitrack_stream_shorter_than_the_hold_is_released_at_its_end(natnet):
    server = new_server(optitrack=":1510")
    made = natnet(server, [[optitrack_sample(k) for k in range(4)]])
    server.read_optitrack()
    assert made[0][0] == "127.0.0.1", "no host: this one"
    messages = [server.outbox.take(0.0) for _ in range(len(server.outbox))]
    assert [m["frame"] for m in messages] == [500, 501, 502, 503]
    np.testing.assert_allclose([m["t"] for m in messages], 2.0 + 0.005 * np.arange(4), atol=1e-9)
    assert all("tu" in m for m in messages)


def test_optitrack_that_never_answers_before_the_stop_reads_nothing(natnet):
    server = new_server()
    made = natnet(server, [], refusals=2, stop_after_refusals=True)
    server.read_optitrack()
    assert len(made) == 2 and "natnet" not in server.session and server.optitrack is None
    assert len(server.outbox) == 0


# -- the hello and the seat ------------------------------------------------------------------------------------


@pytest.fixture()
def pair():
    """A connected socket pair: (the server's end, the client's Connection)."""
    ours, theirs = socket.socketpair()
    theirs.settimeout(30)  # a guard: a server end that never answers fails the test instead of hanging it
    yield ours, wire.Connection(theirs)
    ours.close()
    theirs.close()


def serve(server, sock):
    """serve_client in a thread, as run() starts it; returns the thread."""
    thread = threading.Thread(target=server.serve_client, args=(sock, ("10.0.0.9", 5555)), daemon=True)
    thread.start()
    return thread


def test_a_client_with_the_token_is_welcomed_answered_and_its_seat_freed_when_it_leaves(pair, caplog):
    caplog.set_level(logging.INFO, logger=server_module.log.name)
    sock, client = pair
    server = new_server(send_timeout=3.5)
    server.clock = FixedClock(42.0)
    server._pending[sock] = 0.0
    thread = serve(server, sock)
    client.send({"type": "hello", "version": wire.VERSION, "token": TOKEN})
    assert client.receive() == {"type": "welcome", "session": server.session}
    assert server.client is not None and server.client.sock is sock
    assert sock.gettimeout() == 3.5, "a client that stops reading is dropped after the send timeout"
    assert sock not in server._pending
    client.send({"type": "status"})  # not a ping: no answer
    client.send({"type": "ping", "t0": 7.25})
    assert client.receive() == {"type": "pong", "t0": 7.25, "ts": 42.0}
    client.sock.shutdown(socket.SHUT_WR)
    thread.join(timeout=30)
    assert not thread.is_alive() and server.client is None and server.counters["clients"] == 1
    assert client.receive() is None, "the server closed its end"
    assert [r.getMessage() for r in caplog.records] == ["client 10.0.0.9:5555 connected", "client 10.0.0.9:5555 left"]
    again, far = socket.socketpair()
    thread = serve(server, again)
    far_end = wire.Connection(far)
    far_end.send({"type": "hello", "token": TOKEN})
    assert far_end.receive()["type"] == "welcome"
    far.shutdown(socket.SHUT_WR)
    thread.join(timeout=30)
    assert server.counters["clients"] == 2, "every client counted"
    far.close()


@pytest.mark.parametrize(
    "hello",
    [
        {"type": "hello", "version": wire.VERSION, "token": "wrong"},
        {"type": "hello", "version": wire.VERSION},
        {"type": "ping", "token": TOKEN},
    ],
)
def test_a_wrong_token_or_no_hello_is_refused_and_counted(pair, hello, caplog):
    caplog.set_level(logging.INFO, logger=server_module.log.name)
    sock, client = pair
    server = new_server()
    thread = serve(server, sock)
    client.send(hello)
    assert client.receive() == {"type": "refused", "reason": "bad token"}
    thread.join(timeout=30)
    assert server.counters["refused"] == 1 and server.client is None and server.counters["clients"] == 0
    assert client.receive() is None
    assert [r.getMessage() for r in caplog.records] == ["refused 10.0.0.9:5555: bad token"]
    again, far = socket.socketpair()
    wire.Connection(far).send(hello)
    server.serve_client(again, ("10.0.0.9", 5555))
    assert server.counters["refused"] == 2
    far.close()


def test_a_second_client_is_refused_while_the_seat_is_taken(pair):
    sock, client = pair
    server = new_server()
    server.client = seated = KeptConnection()
    thread = serve(server, sock)
    client.send({"type": "hello", "version": wire.VERSION, "token": TOKEN})
    assert client.receive() == {"type": "refused", "reason": "another client is connected"}
    thread.join(timeout=30)
    assert server.client is seated and server.counters["refused"] == 0 and server.counters["clients"] == 0


@pytest.mark.parametrize(
    "send", [b"", b"\x00\x10\x00\x00" + b"x" * 10, wire.encode({"type": "hello", "pad": "x" * 5000})]
)
def test_a_connection_without_a_whole_hello_is_closed_and_counted(pair, send):
    sock, client = pair
    server = new_server()
    server._pending[sock] = 0.0
    client.sock.sendall(send)
    client.sock.shutdown(socket.SHUT_WR)
    server.serve_client(sock, ("10.0.0.9", 5555))
    assert server.counters["hello_failures"] == 1 and server.counters["refused"] == 0
    assert sock not in server._pending and sock.fileno() == -1
    again, far = socket.socketpair()
    far.close()
    server.serve_client(again, ("10.0.0.9", 5555))
    assert server.counters["hello_failures"] == 2


def test_a_connection_closed_before_its_hello_is_logged_for_debugging_with_its_peer(pair, caplog):
    sock, client = pair
    client.sock.shutdown(socket.SHUT_WR)
    with caplog.at_level(logging.DEBUG, logger=server_module.log.name):
        new_server().serve_client(sock, ("10.0.0.9", 5555))
    assert [r.getMessage() for r in caplog.records] == [
        "('10.0.0.9', 5555): no valid hello (WireError('closed before a hello'))"
    ]


def test_the_hello_is_read_under_the_hello_deadline(pair):
    sock, client = pair
    server = new_server()
    client.send({"type": "hello", "token": TOKEN})
    assert server._receive_hello(sock, wire.Connection(sock), ("x", 1)) == {"type": "hello", "token": TOKEN}
    assert sock.gettimeout() == HELLO_DEADLINE_S


def test_a_welcome_that_cannot_be_sent_frees_the_seat(pair, monkeypatch):
    sock, client = pair
    server = new_server()
    client.send({"type": "hello", "token": TOKEN})

    def fail(self, message):
        raise BrokenPipeError("gone")

    monkeypatch.setattr(wire.Connection, "send", fail)
    server.serve_client(sock, ("10.0.0.9", 5555))
    assert server.client is None and server.counters["clients"] == 0


@contextlib.contextmanager
def socket_pairs(n: int):
    """``n`` connected socket pairs, closed afterwards."""
    pairs = [socket.socketpair() for _ in range(n)]
    try:
        yield pairs
    finally:
        for a, b in pairs:
            a.close()
            b.close()


def test_pending_connections_are_cut_off_at_their_deadline_or_when_too_many_wait(monkeypatch):
    clock = SteppedTime(100.0)
    monkeypatch.setattr(server_module, "time", clock)
    server = new_server()
    with socket_pairs(MAX_PENDING + 1) as pairs:
        for ours, _ in pairs[:MAX_PENDING]:
            server._admit(ours)
            clock.t += 0.01
        assert len(server._pending) == MAX_PENDING and server.counters["refused_busy"] == 0
        assert list(server._pending.values())[0] == 100.0 + HELLO_DEADLINE_S
        server._admit(pairs[MAX_PENDING][0])  # one too many: the oldest goes
        assert server.counters["refused_busy"] == 1 and len(server._pending) == MAX_PENDING

        assert pairs[0][0] not in server._pending and pairs[0][1].recv(10) == b"", "the oldest was shut down"
        clock.t = 100.01 + HELLO_DEADLINE_S  # the second one's deadline exactly: it stays
        server._admit(None)
        assert pairs[1][0] in server._pending
        clock.t = 100.025 + HELLO_DEADLINE_S  # past the second's and the third's
        server._admit(None)
        assert pairs[1][0] not in server._pending and pairs[2][0] not in server._pending
        assert pairs[3][0] in server._pending and len(server._pending) == MAX_PENDING - 2
        assert pairs[2][1].recv(10) == b""


def test_each_connection_over_the_pending_limit_evicts_one_and_is_counted():
    server = new_server()
    with socket_pairs(MAX_PENDING + 2) as pairs:
        for ours, _ in pairs:
            server._admit(ours)
        assert server.counters["refused_busy"] == 2 and list(server._pending) == [p[0] for p in pairs[2:]]


def test_leaving_frees_only_ones_own_seat_and_a_refusal_survives_a_closed_socket():
    server = new_server()
    seated, other = KeptConnection(), KeptConnection()
    server.client = seated
    server._leave(other, ("x", 1))
    assert server.client is seated and other.closed
    server._leave(seated, ("x", 1))
    assert server.client is None and seated.closed
    refused = KeptConnection(error=BrokenPipeError("gone"))
    RecordServer._refuse(refused, "bad token")
    assert refused.closed and refused.sent == []
    kept = KeptConnection()
    RecordServer._refuse(kept, "busy")
    assert kept.sent == [{"type": "refused", "reason": "busy"}] and kept.closed


# -- the sender ------------------------------------------------------------------------------------------------


def test_the_sender_drains_the_outbox_before_it_stops():
    server = new_server()
    server.client = conn = KeptConnection()
    for k in range(5):
        server.outbox.put({"k": k})
    server.stop.set()
    server.send_loop()
    assert conn.sent == [{"k": k} for k in range(5)] and len(server.outbox) == 0


def test_a_message_the_client_did_not_take_goes_back_first_and_the_seat_is_freed():
    server = new_server()
    server.client = conn = KeptConnection(error=TimeoutError("stalled"), fail_at=2)
    for k in range(5):
        server.outbox.put({"k": k})
    server.stop.set()
    server.send_loop()
    assert conn.sent == [{"k": 0}, {"k": 1}] and conn.closed and server.client is None
    assert [server.outbox.take(0.0) for _ in range(3)] == [{"k": 2}, {"k": 3}, {"k": 4}]


def test_the_sender_waits_for_a_client_and_keeps_the_messages_meanwhile(monkeypatch):
    server = new_server()
    server.outbox.put({"k": 0})
    conn = KeptConnection()

    class Seating(SteppedTime):
        def sleep(self, seconds):
            super().sleep(seconds)
            if self.t >= 0.03:  # a client arrives after three of the sender's naps, and the server is stopped
                server.client = conn
                server.stop.set()

    clock = Seating(0.0)
    monkeypatch.setattr(server_module, "time", clock)
    server.send_loop()
    assert conn.sent == [{"k": 0}] and clock.t == 0.03, "naps of 10 ms while no client is connected"


def test_the_sender_stops_when_told_though_no_message_comes():
    server = new_server()
    server.client = KeptConnection()
    sender = threading.Thread(target=server.send_loop, daemon=True)
    sender.start()
    server.stop.set()
    sender.join(timeout=30)
    assert not sender.is_alive(), "each wait for a message is bounded: the stop is seen"


class ScriptedOutbox:
    """An outbox whose takes hand out ``items`` in order (None: a wait that timed out); once empty it stops the
    server."""

    def __init__(self, server, items):
        self.server, self.items = server, list(items)
        self.timeouts: list[float] = []

    def take(self, timeout_s):
        self.timeouts.append(timeout_s)
        if not self.items:
            self.server.stop.set()
            return None
        return self.items.pop(0)

    def __len__(self):
        return len(self.items)


def test_the_sender_goes_on_after_a_wait_that_brought_nothing():
    server = new_server()
    server.client = conn = KeptConnection()
    server.outbox = outbox = ScriptedOutbox(server, [None, {"k": 1}, None, {"k": 2}])
    server.send_loop()
    assert conn.sent == [{"k": 1}, {"k": 2}]
    assert outbox.timeouts == [0.05] * 5, "each wait for a message short enough to see a stop within 50 ms"


def test_the_status_line_names_the_sources_queue_and_client(monkeypatch):
    clock = SteppedTime(10.0)
    monkeypatch.setattr(server_module, "time", clock)
    server = new_server()
    server.meters["im3d"].count, server.meters["optitrack"].count = 60, 240
    clock.t = 11.0
    server.im3d = SimpleNamespace(
        counters=SimpleNamespace(as_dict=lambda: {"lost_frames": 2, "decoder_crc_errors": 3, "decoder_cobs_errors": 4})
    )
    server.optitrack = SimpleNamespace(counters={"malformed": 5})
    server.counters["optitrack_invalid"], server.counters["refused"] = 6, 7
    server.outbox.put({})
    server.client = KeptConnection()
    assert server.status() == (
        "im3d  60.0/s lost 2 bad 7 | optitrack 240.0/s invalid 6 malformed 5 | queued 1 dropped 0 | client yes refused 7"
    )
    server.im3d = server.optitrack = server.client = None
    assert server.status().endswith("| queued 1 dropped 0 | client no refused 7")
    assert "lost 0 bad 0" in server.status() and "malformed 0" in server.status()


# -- a whole run -----------------------------------------------------------------------------------------------


def test_a_run_serves_a_client_its_messages_and_the_end(monkeypatch, capsys):
    import time

    server = new_server(port=0, status=0.05)
    sent = threading.Event()

    def im3d():
        server.outbox.put({"type": "im3d", "seq": 1})
        sent.set()

    server.read_im3d = im3d
    server.read_optitrack = lambda: None
    received, ports = [], []
    create_server = socket.create_server

    def listen(address):
        assert address == ("127.0.0.1", 0), "localhost unless --bind says otherwise"
        listener = create_server(address)
        ports.append(listener.getsockname()[1])
        return listener

    monkeypatch.setattr(socket, "create_server", listen)

    def client():
        while not ports:
            time.sleep(0.01)
        conn = wire.Connection(socket.create_connection(("127.0.0.1", ports[0]), timeout=30))
        conn.send({"type": "hello", "token": TOKEN})
        while (message := conn.receive()) is not None:
            received.append(message["type"])
            if message["type"] == "im3d":
                server.stop.set()  # as SIGTERM would: the server ends the session with "end"
        conn.close()

    thread = threading.Thread(target=client)
    thread.start()
    assert server.run() == 0
    thread.join(timeout=30)
    assert capsys.readouterr().out == f"port: {ports[0]}\n"
    assert sent.is_set() and received[:2] == ["welcome", "im3d"] and received[-1] == "end"
    assert server.counters["clients"] == 1 and server.counters["thread_failures"] == 0


def test_a_failed_source_stops_the_run_with_exit_2(caplog):
    server = new_server(port=0, status=0)

    def broken():
        raise RuntimeError("the port vanished")

    server.read_im3d = broken
    server.read_optitrack = lambda: None
    with caplog.at_level(logging.ERROR, logger=server_module.log.name):
        assert server.run() == 2
    assert server.counters["thread_failures"] == 1
    assert "broken: the port vanished" in [r.getMessage() for r in caplog.records]


class TurnedListener:
    """A listening socket on a turned clock: each accept waits 0.25 s and times out (``errors``: the first ones
    fail as when the process is out of descriptors; ``connections``: handed out on these calls)."""

    def __init__(self, clock, errors=0, connections=None, stop_after=None, server=None):
        self.clock, self.errors, self.connections = clock, errors, dict(connections or {})
        self.stop_after, self.server = stop_after, server
        self.calls, self.timeouts, self.closed = 0, [], False

    def settimeout(self, seconds):
        self.timeouts.append(seconds)

    def getsockname(self):
        return ("127.0.0.1", 4321)

    def accept(self):
        self.calls += 1
        assert self.calls < 20_000, "the run does not end"  # a guard: fail, not hang the test
        if self.stop_after is not None and self.calls > self.stop_after:
            self.server.stop.set()
        if self.calls <= self.errors:
            raise OSError(24, "Too many open files")
        if self.calls in self.connections:
            return self.connections[self.calls], ("10.0.0.9", 5555)
        self.clock.t = round(self.clock.t + 0.25, 9)
        raise socket.timeout("timed out")

    def close(self):
        self.closed = True


def turned_run(monkeypatch, listener_options=(), **settings):
    """A server whose sources and sender do nothing, on a clock turned by its listener; returns it, its
    listener, what it printed and the clock."""
    clock = SteppedTime(100.0)
    monkeypatch.setattr(server_module, "time", clock)
    server = new_server(**settings)
    server.threads = []  # (name, daemon) of each thread the run starts

    def note_thread(*args):
        server.threads.append((threading.current_thread().name, threading.current_thread().daemon))

    def read_im3d():
        note_thread()

    def read_optitrack():
        note_thread()

    def send_loop():
        note_thread()

    server.read_im3d, server.read_optitrack, server.send_loop = read_im3d, read_optitrack, send_loop
    server.serve_client = note_thread
    listener = TurnedListener(clock, server=server, **dict(listener_options))
    monkeypatch.setattr(socket, "create_server", lambda address: listener)
    printed = []
    monkeypatch.setattr(server_module, "print", lambda *a, **k: printed.append((a, k)), raising=False)
    return server, listener, printed, clock


def test_a_run_lasts_its_duration_and_logs_its_status_every_interval(monkeypatch, caplog):
    server, listener, printed, clock = turned_run(monkeypatch, duration=1.0, status=0.5)
    with caplog.at_level(logging.INFO, logger=server_module.log.name):
        assert server.run() == 0
    assert listener.calls == 5 and clock.t == 101.25, "the first accept past the deadline ends the run"
    assert listener.timeouts == [0.2] and listener.closed
    assert printed == [(("port: 4321",), {"flush": True})], "the port goes out at once to a parent reading a pipe"
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "listening on 127.0.0.1:4321"
    status = server.status()
    assert lines[1:] == [status, status, f"at the end: {status}", f"done {json.dumps(server.counters)}"]
    assert sorted(server.threads) == [("read_im3d", True), ("read_optitrack", True), ("send_loop", True)], (
        "named after what they do; daemons: a source stuck in a read does not keep the process alive"
    )


def test_a_run_without_status_lines_logs_none(monkeypatch, caplog):
    server, listener, _, _ = turned_run(monkeypatch, duration=1.0, status=0)
    with caplog.at_level(logging.INFO, logger=server_module.log.name):
        assert server.run() == 0
    assert [r.getMessage().split(" ")[0] for r in caplog.records] == ["listening", "at", "done"]


def test_a_run_registers_each_connection_for_its_hello_deadline(monkeypatch):
    ours, theirs = socket.socketpair()
    try:
        server, listener, _, _ = turned_run(monkeypatch, {"connections": {2: ours}}, duration=1.0, status=0)
        pending_seen = []
        accept = listener.accept

        def accept_and_look():
            if listener.calls == 2:
                pending_seen.append(ours in server._pending)
            return accept()

        listener.accept = accept_and_look
        assert server.run() == 0
        assert pending_seen == [True]
        assert [daemon for name, daemon in server.threads if not name.startswith(("read_", "send_"))] == [True]
    finally:
        theirs.close()
        ours.close()


def test_accept_errors_are_counted_logged_at_1_10_100_and_1000_and_the_run_goes_on(monkeypatch, caplog):
    server, listener, _, clock = turned_run(monkeypatch, {"errors": 1000, "stop_after": 1000}, status=0)
    with caplog.at_level(logging.WARNING, logger=server_module.log.name):
        assert server.run() == 0
    assert server.counters["accept_errors"] == 1000
    assert clock.t == 150.25, "50 ms of rest after each failed accept, then the last accept's wait of 0.25 s"
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == [f"accept failed ([Errno 24] Too many open files); {n} times so far" for n in (1, 10, 100, 1000)]


def test_every_failed_thread_is_counted():
    server = new_server()
    server.thread_failed()
    server.thread_failed()
    assert server.counters["thread_failures"] == 2 and server.stop.is_set()


def test_shutting_down_a_closed_socket_is_harmless():
    a, b = socket.socketpair()
    a.close()
    server_module._shutdown(a)
    b.close()


# -- the token -------------------------------------------------------------------------------------------------


def test_the_token_comes_from_the_option_the_file_or_the_environment_in_that_order(tmp_path):
    path = tmp_path / "token.txt"
    path.write_text("  from-file \n")
    env = {"MAGHAND_RECORD_TOKEN": "from-env"}
    assert resolve_token("given", str(path), env) == ("given", False)
    assert resolve_token(None, str(path), env) == ("from-file", False)
    assert resolve_token("", None, env) == ("from-env", False)
    token, generated = resolve_token(None, None, {"MAGHAND_RECORD_TOKEN": ""})
    assert generated and len(token) >= 20 and token != resolve_token(None, None, {})[0]


def test_a_token_file_that_is_missing_or_empty_is_refused_naming_it(tmp_path):
    with pytest.raises(TokenError, match=r"^.*nope\.txt: cannot read the token file: No such file or directory$"):
        resolve_token(None, str(tmp_path / "nope.txt"), {})
    (tmp_path / "empty.txt").write_text(" \n")
    with pytest.raises(TokenError, match=r"^.*empty\.txt: the token file is empty$"):
        resolve_token(None, str(tmp_path / "empty.txt"), {"MAGHAND_RECORD_TOKEN": "env"})


def test_main_logs_a_generated_token_and_runs_with_it(monkeypatch, caplog):
    import signal

    handlers, ran = {}, []
    monkeypatch.delenv("MAGHAND_RECORD_TOKEN", raising=False)
    monkeypatch.setattr(signal, "signal", lambda number, handler: handlers.__setitem__(number, handler))
    monkeypatch.setattr(RecordServer, "run", lambda self: ran.append(self) or 5)
    with caplog.at_level(logging.INFO, logger=server_module.log.name):
        assert server_module.main(ServerSettings(im3d="loop://")) == 5
    (server,) = ran
    assert [r.getMessage() for r in caplog.records] == [f"token {server.token} (give it to the client with --token)"]
    assert server.settings.token == server.token and len(server.token) >= 20
    handlers[signal.SIGTERM]()
    assert server.stop.is_set() and set(handlers) == {signal.SIGTERM}
    ran.clear()
    caplog.clear()
    with caplog.at_level(logging.INFO, logger=server_module.log.name):
        assert server_module.main(ServerSettings(im3d="loop://", token="given")) == 5
    assert ran[0].token == "given" and caplog.records == []


def test_main_reads_the_token_file(monkeypatch, tmp_path):
    import signal

    (tmp_path / "token.txt").write_text("filed\n")
    ran = []
    monkeypatch.setattr(signal, "signal", lambda number, handler: None)
    monkeypatch.setattr(RecordServer, "run", lambda self: ran.append(self) or 0)
    assert server_module.main(ServerSettings(im3d="loop://", token_file=str(tmp_path / "token.txt"))) == 0
    assert ran[0].token == "filed"
