"""OptiTrack: the palm rigid body as Motive streams it over NatNet, in the array frame.

Receiving uses the maintained ``natnet`` client from PyPI
(github.com/TimSchneider42/python-natnet-client, MIT): it speaks NatNet 2.x
to 4.x, reads the server's protocol version at connect time and parses each
rigid body's tracking-valid flag (NatNet >= 2.6) and the frame timestamp
(double, NatNet >= 2.7), which is all the recorder needs.

Sending (the emulator's side) has no maintained Python library — Motive is
the only real NatNet server — so :func:`pack_frame` and
:func:`pack_server_info` write the NatNet 4.1 layout of OptiTrack's own
NatNetClient.py by hand, with empty marker sets, skeletons, assets, labelled
markers, force plates and devices.

Frames: Motive streams metres and quaternions xyzw, Y-up by default.
:class:`MotiveFrame` maps Motive's world to the array frame (z up, the
hand entering toward +y); the rigid body is taken to have been created with
the hand flat and the fingers along +y of the array, so its local axes are
Motive's world axes at that pose.
"""

from __future__ import annotations

import queue
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.pose import canonical_quaternions
from maghand.io.clock import KernelStampedSocket

NAT_CONNECT, NAT_SERVERINFO, NAT_FRAMEOFDATA, NAT_KEEPALIVE = 0, 1, 7, 10
NATNET_VERSION = (4, 1, 0, 0)
MOTIVE_VERSION = (3, 1, 0, 0)
_MESSAGE = struct.Struct("<HH")


@dataclass(frozen=True)
class MotiveFrame:
    """Motive's world frame relative to the array frame.

    Attributes:
        up: "y" (Motive's default Y-up: array = (X, -Z, Y)) or "z" (Z-up: array = (X, Y, Z)).
        origin_m: the array frame's origin in Motive coordinates, m.
    """

    up: str = "y"
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def axes(self) -> np.ndarray:
        """Rotation matrix taking Motive coordinates to array coordinates."""
        if self.up == "y":
            return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
        if self.up == "z":
            return np.eye(3)
        raise ValueError(f"Motive up axis must be 'y' or 'z', got {self.up!r}")

    def to_array(self, position_m: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigid-body positions (N, 3) m and quaternions (N, 4) from Motive's world to the array frame."""
        a = self.axes
        pos = (np.atleast_2d(position_m) - np.asarray(self.origin_m)) @ a.T
        rot = a @ Rotation.from_quat(np.atleast_2d(quat_xyzw)).as_matrix() @ a.T
        return pos, canonical_quaternions(Rotation.from_matrix(rot).as_quat())

    def from_array(self, position_m: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of :meth:`to_array` (what Motive would stream for an array-frame pose)."""
        a = self.axes
        pos = np.atleast_2d(position_m) @ a + np.asarray(self.origin_m)
        rot = a.T @ Rotation.from_quat(np.atleast_2d(quat_xyzw)).as_matrix() @ a
        return pos, Rotation.from_matrix(rot).as_quat()


def _message(message_id: int, payload: bytes) -> bytes:
    return _MESSAGE.pack(message_id, len(payload)) + payload


def pack_server_info(
    app_name: str = "maghand Motive emulator",
    data_port: int = 1511,
    clock_frequency_hz: int = 10_000_000,
    natnet_version: tuple[int, int, int, int] = NATNET_VERSION,
) -> bytes:
    """NAT_SERVERINFO: app name, versions, high-resolution clock frequency (Hz), data port, multicast info.
    ``natnet_version`` is the protocol the server says it speaks (an older one to test a client's refusal)."""
    name = app_name.encode()[:255].ljust(256, b"\0")
    payload = (
        name
        + bytes(MOTIVE_VERSION)
        + bytes(natnet_version)
        + struct.pack("<QHB4s", clock_frequency_hz, data_port, 0, bytes((239, 255, 42, 99)))
    )
    return _message(NAT_SERVERINFO, payload)


def pack_frame(
    frame_number: int,
    timestamp_s: float,
    rigid_body_id: int,
    position_m,
    quat_xyzw,
    tracking_valid: bool,
    clock_ticks: int = 0,
    marker_error_m: float = 0.0002,
) -> bytes:
    """NAT_FRAMEOFDATA (NatNet 4.1) with one rigid body; ``timestamp_s`` is Motive's frame time, s."""
    empty = struct.pack("<II", 0, 0)  # count, data size (NatNet >= 4.1)
    body = struct.pack(
        "<I3f4ffH",
        rigid_body_id,
        *np.asarray(position_m, float),
        *np.asarray(quat_xyzw, float),
        marker_error_m,
        0x01 if tracking_valid else 0x00,
    )
    rigid_bodies = struct.pack("<II", 1, len(body)) + body
    suffix = struct.pack(
        "<IIdQQQIIHi", 0, 0, timestamp_s, clock_ticks, clock_ticks, clock_ticks, int(timestamp_s), 0, 0, 0
    )
    payload = (
        struct.pack("<I", frame_number) + empty + empty + rigid_bodies + empty + empty + empty + empty + empty + suffix
    )  # skeletons, assets, labelled, plates, devices
    return _message(NAT_FRAMEOFDATA, payload)


def parse_request(data: bytes) -> int | None:
    """The message id of a client request, or None if it is not one."""
    if len(data) < _MESSAGE.size:
        return None
    message_id, size = _MESSAGE.unpack_from(data)
    return message_id if size == len(data) - _MESSAGE.size else None


@dataclass
class RigidBodySample:
    """One Motive frame of the palm rigid body, already in the array frame; arrival on the host clock, s."""

    device_time_s: float
    frame_number: int
    valid: bool
    position_m: np.ndarray
    quat_xyzw: np.ndarray
    arrival_s: float


class NatNetSource:
    """The palm rigid body from Motive (or the emulator) through the ``natnet`` client.

    Unicast by default (the emulator speaks only unicast); ``multicast`` (Motive's default group
    is 239.255.42.99, data port 1511) joins Motive's multicast stream on the interface ``local``.

    ``read(timeout_s)`` returns the samples that arrived. A frame without our
    rigid body counts as invalid; a packet the client cannot parse is
    counted (``malformed``) and skipped.
    """

    def __init__(
        self,
        server: str = "127.0.0.1",
        rigid_body_id: int = 1,
        frame: MotiveFrame = MotiveFrame(),
        command_port: int = 1510,
        local: str = "127.0.0.1",
        timeout_s: float = 5.0,
        multicast: str | None = None,
        data_port: int = 1511,
        clock=time.monotonic,
    ):
        from natnet import NatNetClient, Version

        self.rigid_body_id, self.frame, self.clock = rigid_body_id, frame, clock
        self._arrival = 0.0
        self.counters = {"frames": 0, "malformed": 0, "missing_body": 0}
        self._queue: queue.Queue[RigidBodySample] = queue.Queue()
        options = {"multicast_address": multicast, "data_port": data_port} if multicast else {}
        self._client = NatNetClient(
            server_ip_address=server,
            local_ip_address=local,
            use_multicast=bool(multicast),
            command_port=command_port,
            **options,
        )
        self._client.on_data_frame_received_event.handlers.append(self._on_frame)
        try:
            self._client.connect(timeout=timeout_s)
        except TimeoutError:
            raise ConnectionError(
                f"no NatNet server answered at {server}:{command_port} within {timeout_s} s"
            ) from None
        version = self._client.protocol_version
        if version < Version(2, 7):
            self._client.shutdown()
            raise ConnectionError(f"NatNet {version} lacks the tracking-valid flag and double timestamps; need >= 2.7")
        self.server_info = {"application": self._client.server_info.application_name, "natnet_version": str(version)}
        # Our own receiver thread (not the client's run_async) so that a packet the client cannot parse is
        # counted and skipped instead of ending the client's thread; select() on its sockets keeps it from
        # polling, which in unicast mode would send a keep-alive per poll. natnet 0.3 has no public way to reach
        # or replace its sockets, so its private (name-mangled) attributes are used (natnet pinned to 0.3.0 in
        # requirements-common.txt).
        # Both sockets are wrapped so that each frame's arrival is the kernel's time stamp of its datagram (in
        # unicast mode frames come on the command socket): on a busy machine this thread may wake milliseconds
        # after the packet came (maghand.io.clock).
        self._stamped = [
            KernelStampedSocket(self._client._NatNetClient__command_socket, clock),
            KernelStampedSocket(self._client._NatNetClient__data_socket, clock),
        ]
        self._client._NatNetClient__command_socket, self._client._NatNetClient__data_socket = self._stamped
        self._sockets = list(self._stamped)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True, name="natnet")
        self._thread.start()

    def _receive(self) -> None:
        import select

        while not self._stop.is_set():
            ready, _, _ = select.select(self._sockets, [], [], 0.1)
            if not ready:
                continue
            self._arrival = self.clock()  # read-time stamp: kept where a datagram has no kernel time stamp
            try:
                self._client.update_sync()
            except (struct.error, ValueError, UnicodeDecodeError, TypeError, IndexError):
                self.counters["malformed"] += 1
            except OSError:
                return

    def _on_frame(self, frame) -> None:
        # the socket that read last delivered this frame (natnet parses each datagram as it reads it)
        latest = max(self._stamped, key=lambda sock: sock.read_count)
        arrival = latest.last_arrival if latest.stamped else self._arrival
        bodies = [rb for rb in frame.rigid_bodies if rb.id_num == self.rigid_body_id]
        t = float(frame.suffix.timestamp)
        if not bodies:
            self.counters["missing_body"] += 1
            self._queue.put(
                RigidBodySample(t, frame.prefix.frame_number, False, np.full(3, np.nan), np.full(4, np.nan), arrival)
            )
            return
        rb = bodies[0]
        pos, quat = self.frame.to_array(np.array(rb.pos), np.array(rb.rot))
        valid = bool(rb.tracking_valid and np.all(np.isfinite(pos)) and np.all(np.isfinite(quat)))
        self._queue.put(RigidBodySample(t, frame.prefix.frame_number, valid, pos[0], quat[0], arrival))

    def read(self, timeout_s: float) -> list[RigidBodySample]:
        out = []
        try:
            out.append(self._queue.get(timeout=timeout_s))
            while True:
                out.append(self._queue.get_nowait())
        except queue.Empty:
            pass
        self.counters["frames"] += len(out)
        return out

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._client.shutdown()
