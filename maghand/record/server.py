"""The recorder's first PC: reads IM3D and OptiTrack, timestamps every sample, streams them over TCP.

    maghand record server --im3d /dev/ttyUSB0 --optitrack 127.0.0.1:1510 --token-file token.txt

Every sample is stamped on arrival with this host's monotonic clock; its
device timestamp is then mapped onto that clock (maghand.io.clock), so
bursts and late packets keep their true spacing (the first 0.15 s of each
source are held back and mapped in hindsight). Samples queue until a
client has presented the shared token, and queue again while it is away
(up to ``--backlog`` seconds). The server listens on localhost only unless
``--bind`` names another interface (the paper's second PC).
"""

from __future__ import annotations

import collections
import json
import logging
import secrets
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from maghand.cli import boundary
from maghand.errors import EXIT_USER_ERROR, MaghandError
from maghand.forward.physics import MarkerSet
from maghand.layout import CoilArray
from maghand.record import wire
from maghand.record.wire import SEND_TIMEOUT_S
from maghand.io.clock import HostClock, StreamClock

if TYPE_CHECKING:  # for annotations only: the sources import their device libraries
    from maghand.record.im3d import IM3DSource
    from maghand.record.optitrack import NatNetSource

log = logging.getLogger(__name__)

#: Longest time a connection may take to present its hello (all bytes of it), s.
HELLO_DEADLINE_S = 5.0
#: Connections waiting to authenticate at once; a newer one evicts the oldest (a flood of idle connections
#: cannot exhaust the server's descriptors, and an honest client, whose hello takes milliseconds, still gets in).
MAX_PENDING = 32


class Outbox:
    """Messages waiting for a client, oldest first; bounded (the oldest go first when full, counted)."""

    def __init__(self, max_messages: int):
        self._queue: collections.deque = collections.deque()
        self._max = max_messages
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, message: dict) -> None:
        with self._cond:
            if len(self._queue) >= self._max:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(message)
            self._cond.notify()

    def take(self, timeout_s: float) -> dict | None:
        with self._cond:
            if not self._queue:
                self._cond.wait(timeout_s)
            return self._queue.popleft() if self._queue else None

    def put_back(self, message: dict) -> None:
        with self._cond:
            self._queue.appendleft(message)

    def __len__(self) -> int:
        return len(self._queue)


class RateMeter:
    """Samples per second over the last status interval."""

    def __init__(self):
        self.count = 0
        self._last_count, self._last_t = 0, time.monotonic()

    def rate(self) -> float:
        now = time.monotonic()
        rate = (self.count - self._last_count) / max(now - self._last_t, 1e-9)
        self._last_count, self._last_t = self.count, now
        return rate


@dataclass(frozen=True)
class ServerSettings:
    """What the record server reads and where it listens (``maghand record server``'s options).

    Attributes:
        im3d: serial port or pyserial URL of the IM3D tracker.
        optitrack: Motive's NatNet ``HOST:COMMAND_PORT``.
        rigid_body: Motive rigid-body id of the palm.
        natnet_local: this PC's address on Motive's network.
        natnet_multicast: Motive's multicast group to join (None: unicast).
        motive_up: Motive's up axis, ``y`` or ``z``.
        frequencies: marker resonant frequencies, Hz.
        coil_pitch: pickup-coil pitch, m.
        coil_radius: pickup-coil radius, m.
        bind: interface to listen on (localhost by default).
        port: TCP port (0: any free).
        backlog: seconds of samples kept while no client is connected, s.
        send_timeout: a client taking no data this long is dropped, s.
        token: the shared secret a client must present.
        token_file: where the token was read from (None: given or generated).
        status: a status line every this many seconds (0: off).
        duration: stop after this many seconds (None: until stopped).
        clock_offset: added to this host's clock, s (testing two PCs on one).
    """

    # a field list, one field an option (token to clock_offset as the client's: each command's own options)
    im3d: str
    optitrack: str = "127.0.0.1:1510"
    rigid_body: int = 1
    natnet_local: str = "127.0.0.1"
    natnet_multicast: str | None = None
    motive_up: str = "y"
    frequencies: tuple[float, ...] = field(default_factory=lambda: tuple(MarkerSet().frequencies_hz))
    coil_pitch: float = field(default_factory=lambda: CoilArray().pitch)
    coil_radius: float = field(default_factory=lambda: CoilArray().radius)
    bind: str = "127.0.0.1"
    port: int = 9876
    backlog: float = 60.0
    send_timeout: float = SEND_TIMEOUT_S
    token: str | None = None
    token_file: str | None = None
    status: float = 1.0
    duration: float | None = None
    clock_offset: float = 0.0


class RecordServer:
    """Source threads feed the outbox; one authenticated client at a time drains it."""

    def __init__(self, settings: "ServerSettings") -> None:
        if settings.token is None:
            raise ValueError("the record server needs its shared token (settings.token; main resolves one)")
        self.settings = settings
        self.token: str = settings.token
        self.clock = HostClock(settings.clock_offset)
        self.stop = threading.Event()
        self.outbox = Outbox(int(settings.backlog * 400))  # ~60 IM3D + 120 OptiTrack messages/s, with margin
        self.meters = {"im3d": RateMeter(), "optitrack": RateMeter()}
        self.counters = {
            "refused": 0,
            "clients": 0,
            "optitrack_invalid": 0,
            "refused_busy": 0,
            "accept_errors": 0,
            "hello_failures": 0,
            "im3d_errors": 0,
            "thread_failures": 0,
        }
        self.client: wire.Connection | None = None
        self._client_lock = threading.Lock()
        # Connections still owing their hello: socket -> hello deadline (monotonic s), oldest first.
        self._pending: collections.OrderedDict = collections.OrderedDict()
        self._pending_lock = threading.Lock()
        self.im3d: IM3DSource | None = None
        self.optitrack: NatNetSource | None = None
        self.session = {
            "server_version": wire.VERSION,
            "im3d": settings.im3d,
            "optitrack": settings.optitrack,
            "marker_frequencies_hz": list(settings.frequencies),
            "coil_pitch_m": settings.coil_pitch,
            "coil_radius_m": settings.coil_radius,
        }

    # -- sources ---------------------------------------------------------------------------------------------
    def read_im3d(self) -> None:
        from maghand.record.im3d import IM3DSource

        self.im3d = im3d = IM3DSource(self.settings.im3d, self.settings.frequencies, clock=self.clock.now)
        stream: StreamClock[dict] = StreamClock()
        if not im3d.open(self.stop.is_set):
            return
        while not self.stop.is_set():
            try:
                samples = im3d.read(self.stop.is_set)
            except Exception as err:  # noqa: BLE001 - one bad frame or read must not end the IM3D stream
                self.counters["im3d_errors"] += 1
                log.warning(f"IM3D read failed ({err!r}); going on")
                time.sleep(0.01)
                continue
            for sample in samples:
                self.meters["im3d"].count += 1
                message = {
                    "type": "im3d",
                    "arrival": sample.arrival_s,
                    "device_t": sample.device_time_s,
                    "seq": sample.sequence,
                    "v": wire.pack_voltages(sample.voltages),
                }
                for t, ready in stream.push(sample.device_time_s, sample.arrival_s, message):
                    self.outbox.put({**ready, "t": t, "tu": stream.mapper.uncertainty_s})
        for t, ready in stream.release():
            self.outbox.put({**ready, "t": t, "tu": stream.mapper.uncertainty_s})
        im3d.close()

    def read_optitrack(self) -> None:
        from maghand.record.optitrack import MotiveFrame, NatNetSource

        host, _, port = self.settings.optitrack.rpartition(":")
        while not self.stop.is_set():
            try:
                self.optitrack = optitrack = NatNetSource(
                    host or "127.0.0.1",
                    self.settings.rigid_body,
                    MotiveFrame(self.settings.motive_up),
                    command_port=int(port),
                    local=self.settings.natnet_local,
                    timeout_s=1.0,
                    multicast=self.settings.natnet_multicast,
                    clock=self.clock.now,
                )
                break
            except ConnectionError as err:
                log.info(f"OptiTrack not answering ({err}); retrying")
        else:
            return
        self.session["natnet"] = optitrack.server_info
        stream: StreamClock[dict] = StreamClock()
        while not self.stop.is_set():
            for s in optitrack.read(0.1):
                self.meters["optitrack"].count += 1
                self.counters["optitrack_invalid"] += not s.valid
                message = {
                    "type": "optitrack",
                    "arrival": s.arrival_s,
                    "device_t": s.device_time_s,
                    "frame": s.frame_number,
                    "valid": s.valid,
                    "p": np.nan_to_num(s.position_m).tolist(),
                    "q": np.nan_to_num(s.quat_xyzw).tolist(),
                }
                for t, ready in stream.push(s.device_time_s, s.arrival_s, message):
                    self.outbox.put({**ready, "t": t, "tu": stream.mapper.uncertainty_s})
        for t, ready in stream.release():
            self.outbox.put({**ready, "t": t, "tu": stream.mapper.uncertainty_s})
        optitrack.close()

    # -- the client --------------------------------------------------------------------------------------------
    def serve_client(self, sock: socket.socket, peer) -> None:
        """One connection: its hello within HELLO_DEADLINE_S, then (if it is the client) its pings until it leaves.

        Holds one of MAX_PENDING slots until authenticated; anything it sends
        that is not a valid hello, or any error, closes it without harming the server.
        """
        conn = wire.Connection(sock)
        try:
            hello = self._receive_hello(sock, conn, peer)
        finally:
            with self._pending_lock:
                self._pending.pop(sock, None)
        if hello is None:
            return
        if hello.get("type") != "hello" or not wire.token_matches(hello.get("token"), self.token):
            self.counters["refused"] += 1
            log.info(f"refused {peer[0]}:{peer[1]}: bad token")
            self._refuse(conn, "bad token")
            return
        with self._client_lock:  # check and take the seat at once: two clients must never both be welcomed
            if self.client is not None:
                busy = True
            else:
                busy = False
                self.client = conn
        if busy:
            self._refuse(conn, "another client is connected")
            return
        sock.settimeout(self.settings.send_timeout)
        try:
            conn.send({"type": "welcome", "session": self.session})
        except OSError:
            self._leave(conn, peer)
            return
        self.counters["clients"] += 1
        log.info(f"client {peer[0]}:{peer[1]} connected")
        try:
            while True:  # until the client leaves, or run() closes the connection after its "end"
                message = conn.receive()
                if message is None:
                    break
                if message["type"] == "ping":
                    conn.send({"type": "pong", "t0": message.get("t0"), "ts": self.clock.now()})
        except (OSError, wire.WireError):
            pass
        self._leave(conn, peer)

    def _receive_hello(self, sock: socket.socket, conn: wire.Connection, peer) -> dict | None:
        """The hello, or None (connection closed, counted) if none arrives whole within the deadline."""
        # The socket timeout bounds each read; the whole hello's deadline is kept by the accept loop
        # (_admit), which shuts down a connection still pending after HELLO_DEADLINE_S.
        sock.settimeout(HELLO_DEADLINE_S)
        try:
            hello = conn.receive(limit=wire.MAX_HELLO)
            if hello is None:
                raise wire.WireError("closed before a hello")
            return hello
        except Exception as err:  # noqa: BLE001 - whatever a stranger sends ends only its own connection
            self.counters["hello_failures"] += 1
            log.debug(f"{peer}: no valid hello ({err!r})")
            conn.close()
            return None

    def _admit(self, sock: socket.socket | None) -> None:
        """Register a new connection (``None``: none arrived) and cut off the pending ones that are due.

        A connection past its hello deadline, or the oldest one when MAX_PENDING
        are waiting, is shut down; its own thread then sees the end and closes it.
        """
        now = time.monotonic()
        with self._pending_lock:
            while self._pending and next(iter(self._pending.values())) < now:  # deadlines grow in arrival order
                _shutdown(self._pending.popitem(last=False)[0])
            if sock is None:
                return
            if len(self._pending) >= MAX_PENDING:
                self.counters["refused_busy"] += 1
                _shutdown(self._pending.popitem(last=False)[0])
            self._pending[sock] = now + HELLO_DEADLINE_S

    def _leave(self, conn: wire.Connection, peer) -> None:
        with self._client_lock:
            if self.client is conn:
                self.client = None
        conn.close()
        log.info(f"client {peer[0]}:{peer[1]} left")

    @staticmethod
    def _refuse(conn: wire.Connection, reason: str) -> None:
        try:
            conn.send({"type": "refused", "reason": reason})
        except OSError:
            pass
        conn.close()

    def send_loop(self) -> None:
        """Drain the outbox into the connected client; keep messages while none is connected."""
        while not (self.stop.is_set() and not len(self.outbox)):
            conn = self.client
            if conn is None:
                if self.stop.is_set():
                    return
                time.sleep(0.01)
                continue
            message = self.outbox.take(0.05)
            if message is None:
                continue
            try:
                conn.send(message)
            except OSError:  # gone, or stalled past SEND_TIMEOUT_S: the seat is freed, the message kept
                self.outbox.put_back(message)
                with self._client_lock:
                    if self.client is conn:
                        self.client = None
                conn.close()

    def status(self) -> str:
        im3d = self.im3d.counters.as_dict() if self.im3d else {}
        opti = self.optitrack.counters if self.optitrack else {}
        return (
            f"im3d {self.meters['im3d'].rate():5.1f}/s lost {im3d.get('lost_frames', 0)} "
            f"bad {im3d.get('decoder_crc_errors', 0) + im3d.get('decoder_cobs_errors', 0)} | "
            f"optitrack {self.meters['optitrack'].rate():5.1f}/s invalid {self.counters['optitrack_invalid']} "
            f"malformed {opti.get('malformed', 0)} | queued {len(self.outbox)} dropped {self.outbox.dropped} | "
            f"client {'yes' if self.client else 'no'} refused {self.counters['refused']}"
        )

    def run(self) -> int:
        listener = socket.create_server((self.settings.bind, self.settings.port))
        listener.settimeout(0.2)
        log.info(f"listening on {self.settings.bind}:{listener.getsockname()[1]}")
        print(f"port: {listener.getsockname()[1]}", flush=True)
        threads = [
            threading.Thread(target=self.run_guarded, args=(f,), daemon=True, name=f.__name__)
            for f in (self.read_im3d, self.read_optitrack, self.send_loop)
        ]
        for t in threads:
            t.start()
        deadline = time.monotonic() + self.settings.duration if self.settings.duration else None
        last_status = time.monotonic()
        try:
            while not self.stop.is_set():
                try:
                    sock, peer = listener.accept()
                except socket.timeout:
                    sock = None
                except OSError as err:  # out of file descriptors, or the like: wait a moment and go on
                    self.counters["accept_errors"] += 1
                    if self.counters["accept_errors"] in (1, 10, 100, 1000):
                        log.warning(f"accept failed ({err}); {self.counters['accept_errors']} times so far")
                    time.sleep(0.05)
                    sock = None
                self._admit(sock)
                if sock is not None:
                    threading.Thread(target=self.serve_client, args=(sock, peer), daemon=True).start()
                if self.settings.status and time.monotonic() - last_status >= self.settings.status:
                    log.info(f"{self.status()}")
                    last_status = time.monotonic()
                if deadline is not None and time.monotonic() > deadline:
                    break
        except KeyboardInterrupt:
            pass
        self.stop.set()
        for t in threads[:2]:
            t.join(timeout=2.0)
        threads[2].join(timeout=5.0)  # the backlog goes out before the end message
        client = self.client
        if client is not None:
            try:
                client.send({"type": "end"})
            except OSError:
                pass
            client.close()
        listener.close()
        log.info(f"at the end: {self.status()}")
        log.info(f"done {json.dumps(self.counters)}")
        return EXIT_USER_ERROR if self.counters["thread_failures"] else 0

    def run_guarded(self, source) -> None:
        """Run a source or sender thread; its failure is one counted line and stops the server (exit 2)."""
        boundary.guarded(source, log, self.thread_failed)()

    def thread_failed(self) -> None:
        """Count a failed source or sender thread and stop the server."""
        self.counters["thread_failures"] += 1
        self.stop.set()


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


class TokenError(MaghandError, ValueError):
    """The shared token cannot be read (``--token-file`` missing, unreadable or empty)."""


def resolve_token(token: str | None, token_file: str | None, env: Mapping[str, str]) -> tuple[str, bool]:
    """The shared token from --token, --token-file or $MAGHAND_RECORD_TOKEN; a fresh one if none (True)."""
    if token:
        return token, False
    if token_file:
        try:
            token = open(token_file).read().strip()
        except OSError as err:
            raise TokenError(f"{token_file}: cannot read the token file: {err.strerror}") from None
        if not token:
            raise TokenError(f"{token_file}: the token file is empty")
        return token, False
    if env.get("MAGHAND_RECORD_TOKEN"):
        return env["MAGHAND_RECORD_TOKEN"], False
    return secrets.token_urlsafe(16), True


def main(settings: ServerSettings) -> int:
    import os
    import signal

    token, generated = resolve_token(settings.token, settings.token_file, os.environ)
    settings = replace(settings, token=token)
    if generated:
        log.info(f"token {token} (give it to the client with --token)")
    server = RecordServer(settings)
    signal.signal(signal.SIGTERM, lambda *_: server.stop.set())
    return server.run()
