"""The OptiTrack source's own connection and receiver (``NatNetSource.__init__``, ``_receive``, ``close``).

Two kinds of counterpart: a stand-in Motive on a UDP socket of the test (it answers a connect request with
the server info written by :func:`optitrack.pack_server_info` and sends the frames the test gives it) for
the real ``natnet`` client end to end, and a stand-in client (``natnet.NatNetClient`` replaced) for the
arguments the source passes and the refusals it makes. Each test takes well under a second.
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from contextlib import contextmanager
from types import SimpleNamespace

import natnet
import numpy as np
import pytest
from natnet import Version

from maghand.io.clock import KernelStampedSocket
from maghand.record import optitrack
from maghand.record.optitrack import MotiveFrame, NatNetSource


class StandInMotive:
    """A NatNet server on 127.0.0.1: answers NAT_CONNECT with its server info, sends frames to who connected."""

    def __init__(self, natnet_version=optitrack.NATNET_VERSION, answers=True):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.natnet_version, self.answers = natnet_version, answers
        self.client, self.connected, self._stop = None, threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._answer, daemon=True)
        self._thread.start()

    def _answer(self) -> None:
        while not self._stop.is_set():
            if not select.select([self.sock], [], [], 0.02)[0]:
                continue
            data, addr = self.sock.recvfrom(65536)
            if self.answers and optitrack.parse_request(data) == optitrack.NAT_CONNECT:
                self.client = addr
                info = optitrack.pack_server_info("a Motive", data_port=self.port, natnet_version=self.natnet_version)
                self.sock.sendto(info, addr)
                self.connected.set()

    def send(self, packet: bytes) -> None:
        self.sock.sendto(packet, self.client)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.sock.close()


@contextmanager
def motive(**kwargs):
    server = StandInMotive(**kwargs)
    try:
        yield server
    finally:
        server.close()


def read_until(source: NatNetSource, count: int, timeout_s: float = 10.0) -> list:
    """``count`` samples, waiting at most ``timeout_s`` (a guard: a receiver that stopped fails the test)."""
    samples, deadline = [], time.monotonic() + timeout_s
    while len(samples) < count and time.monotonic() < deadline:
        samples += source.read(0.5)
    return samples


def test_the_real_client_connects_receives_the_palm_and_skips_what_it_cannot_parse():
    """Against a NatNet 4.1 server: its info, each frame's pose in the array frame, its Motive time and number,
    an arrival on our clock between sending and reading, three malformed datagrams counted and the stream on."""
    with motive() as server:
        source = NatNetSource(command_port=server.port, timeout_s=5.0, frame=MotiveFrame("z"), rigid_body_id=3)
        try:
            assert server.connected.is_set()
            assert source.server_info == {"application": "a Motive", "natnet_version": "4.1.0.0"}
            good = optitrack.pack_frame(5, 1.25, 3, [0.01, 0.02, 0.1], [0.0, 0.0, 0.0, 1.0], True)
            before = time.monotonic()
            for bad in (good[:40], good[:4] + b"\xff" * 30, optitrack._message(optitrack.NAT_FRAMEOFDATA, b"\1\2")):
                server.send(bad)
            server.send(good)
            server.send(optitrack.pack_frame(6, 1.5, 4, [0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0], True))  # not the palm
            samples = read_until(source, 2)
            after = time.monotonic()
            assert [s.frame_number for s in samples] == [5, 6] and [s.valid for s in samples] == [True, False]
            np.testing.assert_allclose(samples[0].position_m, [0.01, 0.02, 0.1], atol=1e-7)  # float32 on the wire
            np.testing.assert_allclose(samples[0].quat_xyzw, [0.0, 0.0, 0.0, 1.0])
            assert samples[0].device_time_s == 1.25 and samples[1].device_time_s == 1.5
            assert all(before <= s.arrival_s <= after for s in samples)
            assert source.counters == {"frames": 2, "malformed": 3, "missing_body": 1}
        finally:
            source.close()
        assert not source._thread.is_alive()


def test_a_server_that_does_not_answer_is_refused_naming_where_and_how_long():
    with motive(answers=False) as server:
        with pytest.raises(ConnectionError) as refused:
            NatNetSource(command_port=server.port, timeout_s=0.3)
    assert str(refused.value) == f"no NatNet server answered at 127.0.0.1:{server.port} within 0.3 s"
    assert refused.value.__cause__ is None and refused.value.__suppress_context__


@pytest.mark.parametrize("version, refused", [((2, 6, 9, 9), True), ((2, 7, 0, 0), False)])
def test_natnet_before_2_7_is_refused_and_2_7_accepted(version, refused):
    """2.7 is the first protocol with the tracking-valid flag and double time stamps; a refused client is shut."""
    with motive(natnet_version=version) as server:
        if refused:
            with pytest.raises(ConnectionError, match=r"NatNet 2\.6\.9\.9 lacks the tracking-valid flag.*>= 2\.7"):
                NatNetSource(command_port=server.port, timeout_s=5.0)
            return
        source = NatNetSource(command_port=server.port, timeout_s=5.0)
        try:
            assert source.server_info["natnet_version"] == "2.7.0.0"
        finally:
            source.close()


class StandInClient:
    """``natnet.NatNetClient`` as the source uses it: keyword arguments kept, connect and shutdown counted, two
    UDP sockets of its own (the source wraps them), ``update_sync`` running ``script``'s steps in turn."""

    made: list[StandInClient] = []

    def __init__(self, **kwargs):
        self.kwargs, self.connects, self.shutdowns = kwargs, [], 0
        self.on_data_frame_received_event = SimpleNamespace(handlers=[])
        self.protocol_version = Version(4, 1, 0, 0)
        self.server_info = SimpleNamespace(application_name="Motive 3.1")
        self.connect_error: Exception | None = None
        self._NatNetClient__command_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._NatNetClient__data_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.originals = (self._NatNetClient__command_socket, self._NatNetClient__data_socket)
        StandInClient.made.append(self)

    def connect(self, timeout):
        self.connects.append(timeout)
        if self.connect_error is not None:
            raise self.connect_error

    def update_sync(self):
        pass

    def shutdown(self):
        self.shutdowns += 1
        for sock in self.originals:
            sock.close()


@pytest.fixture
def stand_in_client(monkeypatch):
    StandInClient.made = []
    monkeypatch.setattr(natnet, "NatNetClient", StandInClient)
    yield StandInClient
    for client in StandInClient.made:
        for sock in client.originals:
            sock.close()


def test_unicast_passes_the_server_local_address_and_port_and_nothing_of_multicast(stand_in_client):
    clock = lambda: 12.5  # noqa: E731
    source = NatNetSource("10.0.0.2", command_port=1600, local="10.0.0.9", timeout_s=2.5, clock=clock)
    try:
        client = stand_in_client.made[0]
        assert client.kwargs == {
            "server_ip_address": "10.0.0.2",
            "local_ip_address": "10.0.0.9",
            "use_multicast": False,
            "command_port": 1600,
        }
        assert client.connects == [2.5] and client.shutdowns == 0
        assert client.on_data_frame_received_event.handlers == [source._on_frame]
        assert source.server_info == {"application": "Motive 3.1", "natnet_version": "4.1.0.0"}
        assert source.counters == {"frames": 0, "malformed": 0, "missing_body": 0}
        assert source.rigid_body_id == 1 and source.frame == MotiveFrame() and source.clock is clock
        # both sockets wrapped for the kernel's arrival stamps on our clock, and the client reads the wrapped ones
        wrapped = (client._NatNetClient__command_socket, client._NatNetClient__data_socket)
        assert list(wrapped) == source._stamped == source._sockets
        assert all(isinstance(w, KernelStampedSocket) and w._clock is clock for w in wrapped)
        assert [w._sock for w in wrapped] == list(client.originals)
        assert source._thread.name == "natnet" and source._thread.daemon and source._thread.is_alive()
        assert source._queue.empty() and not source._stop.is_set()
    finally:
        source.close()
    assert client.shutdowns == 1 and not source._thread.is_alive()


def test_multicast_joins_the_group_on_the_data_port(stand_in_client):
    source = NatNetSource(rigid_body_id=4, multicast="239.255.42.99", data_port=1700, command_port=1600)
    try:
        assert stand_in_client.made[0].kwargs == {
            "server_ip_address": "127.0.0.1",
            "local_ip_address": "127.0.0.1",
            "use_multicast": True,
            "command_port": 1600,
            "multicast_address": "239.255.42.99",
            "data_port": 1700,
        }
        assert source.rigid_body_id == 4 and stand_in_client.made[0].connects == [5.0]
    finally:
        source.close()
    source = NatNetSource(multicast="239.255.42.99")  # Motive's default ports: commands 1510, data 1511
    try:
        kwargs = stand_in_client.made[1].kwargs
        assert kwargs["command_port"] == 1510 and kwargs["data_port"] == 1511
    finally:
        source.close()


def test_a_connect_that_times_out_is_a_connection_error_and_an_old_protocol_shuts_the_client(
    stand_in_client, monkeypatch
):
    def failing(error=None, version=None):
        def init(self, **kwargs):
            StandInClient.__init__(self, **kwargs)
            self.connect_error = error
            if version is not None:
                self.protocol_version = version

        return type("Failing", (StandInClient,), {"__init__": init})

    monkeypatch.setattr(natnet, "NatNetClient", failing(error=TimeoutError()))
    with pytest.raises(ConnectionError, match=r"^no NatNet server answered at 127\.0\.0\.1:1510 within 5\.0 s$"):
        NatNetSource()
    monkeypatch.setattr(natnet, "NatNetClient", failing(version=Version(2, 6)))
    with pytest.raises(ConnectionError, match=r"^NatNet 2\.6 lacks"):
        NatNetSource()
    assert [c.shutdowns for c in StandInClient.made] == [0, 1]  # a timed-out client is shut by natnet itself


class Readiness:
    """A socket for select(): not ready at its first select, ready from its second (a datagram written to it as
    select asks for its descriptor), so the receiver's first wait times out and its second does not."""

    def __init__(self):
        self.reader, self.writer = socket.socketpair()
        self.selects = 0

    def fileno(self):
        self.selects += 1
        if self.selects == 2:
            self.writer.send(b"x")
        return self.reader.fileno()

    def close(self):
        self.reader.close()
        self.writer.close()


def receiver(steps, clock=lambda: 4.0):
    """A NatNetSource made without connecting, its client's ``update_sync`` running ``steps`` in turn (each an
    exception to raise, or None); the stop is set after the last. Returns the source and its Readiness."""
    from tests.test_edges_record import natnet_source

    source = natnet_source([])
    source._stop, source.clock = threading.Event(), clock
    ready = Readiness()
    source._sockets = [ready]
    calls = []

    def update_sync():
        step = steps[len(calls)]
        calls.append(step)
        if len(calls) == len(steps):
            source._stop.set()
        if step is not None:
            raise step

    source._client = SimpleNamespace(update_sync=update_sync)
    return source, ready, calls


def test_the_receiver_waits_while_nothing_is_ready_and_stamps_the_read_when_something_is():
    source, ready, calls = receiver([None])
    try:
        source._receive()
    finally:
        ready.close()
    assert ready.selects == 2 and calls == [None] and source._arrival == 4.0


def test_each_parse_error_is_counted_and_skipped_and_a_socket_error_ends_the_receiver():
    errors = [struct.error("short"), ValueError("v"), UnicodeDecodeError("utf-8", b"\xff", 0, 1, "bad"),
              TypeError("t"), IndexError("i")]  # fmt: skip
    source, ready, calls = receiver([*errors, None])
    try:
        source._receive()
    finally:
        ready.close()
    assert len(calls) == 6 and source.counters["malformed"] == 5
    source, ready, calls = receiver([OSError("gone"), None])
    try:
        source._receive()  # returns at the socket error: the second step is never asked for, the stop never set
    finally:
        ready.close()
    assert len(calls) == 1 and not source._stop.is_set() and source.counters["malformed"] == 0
