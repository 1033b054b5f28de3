"""Leap Motion finger posture: per-bone orientations in, the pose vector's 25 finger angles out.

Two representations arrive, both as a Leap/Unity pipeline delivers them:

- ``"leapc"``: per-bone rotations as LeapC reports them, quaternions xyzw of
  the palm and of the 4 bones of each digit (metacarpal, proximal,
  intermediate, distal; the thumb's metacarpal has zero length and is
  ignored). A LeapC basis has +x toward the little finger (right hand), +y
  out of the back of the hand and +z toward the wrist (along the bone, toward
  its base). Our segment frames (maghand.forward.hand) have +y along the bone toward
  the tip and +z dorsal, so ``R_ours = R_leap * LEAP_TO_SEGMENT``.
- ``"unity"``: the paper's pipeline, Unity's ``localEulerAngles`` of the 3
  parts of each finger, degrees in [0, 360): the 25 values in
  :data:`maghand.pose.FINGER_NAMES` order, wrapped (a Unity-side logger maps
  its axes onto our joint axes; docs/recorder.md).

:func:`finger_angles_from_bones` inverts the kinematics of
:meth:`maghand.forward.hand.HandModel.segment_frames_local`; both routes end in
(-180, 180] degrees via :func:`maghand.angles.wrap_degrees`.
"""

from __future__ import annotations

from maghand.errors import MaghandError

import json
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.angles import to_leap_degrees, wrap_degrees
from maghand.pose import FINGER_SLICE, N_FINGER_ANGLES, PALM_QUATERNION_SLICE
from maghand.forward.hand import HandModel
from maghand.io.clock import enable_kernel_timestamps, recv_with_age

BONES = ("metacarpal", "proximal", "intermediate", "distal")
#: Columns of our segment axes (x, y, z) in LeapC bone axes: x -> x, y (along, to the tip) -> -z, z (dorsal) -> +y.
LEAP_TO_SEGMENT = Rotation.from_matrix([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_MIRROR = np.diag([-1.0, 1.0, 1.0])


def _segment_bones(finger: int) -> tuple[int, int, int]:
    """LeapC bone indices of our 3 segments: the thumb's metacarpal is our first thumb segment."""
    return (0, 1, 3) if finger == 0 else (1, 2, 3)


def _unmirror(rot: Rotation, side: str) -> Rotation:
    """A left hand's rotations as the right-hand geometry they mirror (M R M), identity for the right."""
    if side == "right":
        return rot
    return Rotation.from_matrix(_MIRROR @ rot.as_matrix() @ _MIRROR)


def bones_from_pose(pose: np.ndarray, hand: HandModel) -> tuple[np.ndarray, np.ndarray]:
    """LeapC-style palm (N, 4) and bone (N, 5, 4, 4) quaternions xyzw of pose vectors (N, 32).

    Rotations are in the array frame (a real Leap reports its own device
    frame; the finger angles depend only on rotations relative to the palm).
    Bones our hand model does not have (the 4-bone fingers' metacarpals) are
    given the palm's orientation.
    """
    pose = np.atleast_2d(pose)
    n = pose.shape[0]
    palm = Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE])
    _, local = hand.segment_frames_local(pose[:, FINGER_SLICE])
    local = local.as_matrix().reshape(n, 5, 3, 3, 3)
    if hand.side == "left":
        local = _MIRROR @ local @ _MIRROR
    palm_m = palm.as_matrix()[:, None, None]
    seg_to_leap = LEAP_TO_SEGMENT.inv().as_matrix()
    bones = np.empty((n, 5, 4, 4))
    palm_leap = Rotation.from_matrix(palm.as_matrix() @ seg_to_leap).as_quat()
    bones[:, :, :] = palm_leap[:, None, None, :]
    world = palm_m @ local @ seg_to_leap  # (n, 5, 3, 3, 3)
    quats = Rotation.from_matrix(world.reshape(-1, 3, 3)).as_quat().reshape(n, 5, 3, 4)
    for f in range(5):
        for s, b in enumerate(_segment_bones(f)):
            bones[:, f, b] = quats[:, f, s]
    return palm_leap, bones


#: LeapC bone indices of each finger's 3 segments (5, 3): :func:`_segment_bones` as an index array.
SEGMENT_BONES = np.array([_segment_bones(f) for f in range(5)])


def finger_angles_from_bones(palm: np.ndarray, bones: np.ndarray, hand: HandModel) -> np.ndarray:
    """The 25 finger angles (N, 25) degrees in (-180, 180] from LeapC palm (N, 4) and bone (N, 5, 4, 4) quaternions.

    The proximal joint's 3 angles are the Z-X-Y Euler angles of the
    proximal segment relative to its rest orientation in the palm; each hinge
    angle is the rotation of the child bone's long axis about the parent's
    x axis (the flexion a noisy, not exactly hinged, measurement implies).
    Vectorised over frames and fingers at once: scipy's Rotation costs ~50 us a
    call whatever its length, so one frame's five fingers one by one took 3.6 ms
    (a 110 Hz stream was then 40 % of a core) against 0.08 ms a frame in a batch.
    """
    palm = np.atleast_2d(palm)
    n = palm.shape[0]
    bones = np.asarray(bones).reshape(n, 5, 4, 4)
    to_seg = LEAP_TO_SEGMENT
    palm_seg = _unmirror(Rotation.from_quat(palm) * to_seg, hand.side)
    rest = Rotation.from_euler("ZXY", np.radians(hand.rest_zxy_deg))
    segments = bones[:, np.arange(5)[:, None], SEGMENT_BONES]  # (n, 5 fingers, 3 segments, 4)
    seg = _unmirror(Rotation.from_quat(segments.reshape(-1, 4)) * to_seg, hand.side)  # flat (frame, finger, segment)
    frame_of, finger_of = np.divmod(np.arange(5 * n), 5)  # (frame, finger) pairs, flat
    flat = 3 * np.arange(5 * n)
    proximal = rest[finger_of].inv() * palm_seg[frame_of].inv() * seg[flat]
    abd, neg_flex, twist = np.degrees(proximal.as_euler("ZXY")).T
    out = np.empty((5 * n, 5))
    out[:, 0], out[:, 1], out[:, 2] = -neg_flex, abd, twist
    for k in range(2):  # the two hinges: segment k to segment k + 1
        rel = (seg[flat + k].inv() * seg[flat + k + 1]).as_matrix()
        out[:, 3 + k] = -np.degrees(np.arctan2(rel[:, 2, 1], rel[:, 1, 1]))
    return wrap_degrees(out.reshape(n, N_FINGER_ANGLES))


def finger_angles_from_unity(euler_deg: np.ndarray) -> np.ndarray:
    """The paper's unwrap: Unity ``localEulerAngles`` (N, 25) in [0, 360) to (-180, 180] degrees."""
    euler_deg = np.asarray(euler_deg, dtype=float)
    if euler_deg.shape[-1] != N_FINGER_ANGLES:
        raise ValueError(f"expected {N_FINGER_ANGLES} Unity angles per frame, got shape {euler_deg.shape}")
    return wrap_degrees(euler_deg)


@dataclass
class LeapFrame:
    """One Leap frame: device time (s), whether the hand was tracked, its 25 finger angles (degrees),
    and when it arrived (host clock, s; NaN until a source stamps it)."""

    device_time_s: float
    tracked: bool
    finger_angles_deg: np.ndarray | None
    arrival_s: float = float("nan")
    frame_id: int | None = None


def encode_frame(
    frame_id: int,
    timestamp_us: int,
    hand_side: str,
    tracked: bool,
    fmt: str,
    angles_deg: np.ndarray | None = None,
    palm: np.ndarray | None = None,
    bones: np.ndarray | None = None,
) -> bytes:
    """A JSON datagram as the emulated Leap service sends it (``hands`` is empty while the hand is lost); a
    tracked frame needs ``angles_deg`` (``unity``) or ``palm`` and ``bones`` (``leapc``)."""
    hands = []
    if tracked:
        if fmt == "unity":
            if angles_deg is None:
                raise ValueError("a tracked unity-format Leap frame needs its finger angles (angles_deg)")
            hands.append({"type": hand_side, "local_euler_deg": np.round(to_leap_degrees(angles_deg), 4).tolist()})
        else:
            if palm is None or bones is None:
                raise ValueError(f"a tracked {fmt}-format Leap frame needs its palm and bone rotations (palm, bones)")
            hands.append(
                {
                    "type": hand_side,
                    "palm": {"orientation": np.round(palm, 7).tolist()},
                    "digits": [{"bones": [{"rotation": np.round(q, 7).tolist()} for q in digit]} for digit in bones],
                }
            )
    return json.dumps(
        {"id": frame_id, "timestamp": timestamp_us, "format": fmt, "hands": hands}, separators=(",", ":")
    ).encode()


def _parse_frame(data: bytes | dict, hand: HandModel) -> tuple[LeapFrame, tuple[np.ndarray, np.ndarray] | None]:
    """One JSON frame parsed, and for a tracked LeapC hand its palm (4,) and bone (5, 4, 4) quaternions, whose
    angles :func:`_with_angles` computes for many frames at once; raises ValueError naming what is wrong."""
    msg = json.loads(data) if isinstance(data, (bytes, str)) else data
    if "timestamp" not in msg or "hands" not in msg:
        raise ValueError("Leap frame without 'timestamp' or 'hands'")
    t = float(msg["timestamp"]) * 1e-6
    frame_id = int(msg["id"]) if "id" in msg else None
    mine = [h for h in msg["hands"] if h.get("type") == hand.side]
    if not mine:
        return LeapFrame(t, False, None, frame_id=frame_id), None
    h = mine[0]
    if "local_euler_deg" in h:
        angles = finger_angles_from_unity(np.asarray(h["local_euler_deg"], dtype=float)[None])[0]
        return LeapFrame(t, True, angles, frame_id=frame_id), None
    if "digits" in h:
        bones = np.array([[b["rotation"] for b in d["bones"]] for d in h["digits"]], dtype=float)
        if bones.shape != (5, 4, 4):
            raise ValueError(f"Leap frame: expected 5 digits x 4 bones x 4 quaternion values, got {bones.shape}")
        palm = np.asarray(h["palm"]["orientation"], dtype=float)
        if palm.shape != (4,):
            raise ValueError(f"Leap frame: expected a palm quaternion of 4 values, got shape {palm.shape}")
        used = np.vstack([palm, bones[np.arange(5)[:, None], SEGMENT_BONES].reshape(-1, 4)])
        norms = np.linalg.norm(used, axis=1)
        if not np.all(np.isfinite(norms) & (norms > 0)):  # checked here: in a batch it would refuse every frame
            raise ValueError("Leap frame: a palm or bone quaternion is zero or not finite")
        return LeapFrame(t, True, None, frame_id=frame_id), (palm, bones)
    raise ValueError("Leap hand without 'local_euler_deg' or 'digits'")


def _with_angles(
    parsed: list[tuple[LeapFrame, tuple[np.ndarray, np.ndarray] | None]], hand: HandModel
) -> list[LeapFrame]:
    """The parsed frames with their LeapC hands' finger angles, computed in one vectorised call; a frame whose
    rotations give no finite angles is untracked (its angles None)."""
    pending = [k for k, (_, quats) in enumerate(parsed) if quats is not None]
    if pending:
        palm = np.array([parsed[k][1][0] for k in pending])  # type: ignore[index]
        bones = np.array([parsed[k][1][1] for k in pending])  # type: ignore[index]
        for k, angles in zip(pending, finger_angles_from_bones(palm, bones, hand)):
            parsed[k][0].finger_angles_deg = angles
    frames = [frame for frame, _ in parsed]
    for frame in frames:
        if frame.tracked and (frame.finger_angles_deg is None or not np.all(np.isfinite(frame.finger_angles_deg))):
            frame.tracked, frame.finger_angles_deg = False, None
    return frames


def decode_frame(data: bytes | dict, hand: HandModel) -> LeapFrame:
    """Parse one JSON frame (datagram bytes or a parsed log entry); raises ValueError naming what is wrong."""
    return _with_angles([_parse_frame(data, hand)], hand)[0]


def decode_frames(items: Sequence[bytes | dict], hand: HandModel) -> tuple[list[LeapFrame | None], int]:
    """:func:`decode_frame` over many frames, the bone rotations converted in one call (a busy recording PC fell
    seconds behind a 110 Hz stream one frame at a time). Returns a frame per item (None where it was malformed:
    a datagram of the stream is counted and skipped, not fatal) and the number malformed."""
    parsed: list = []
    where: list[int | None] = []
    for item in items:
        try:
            parsed.append(_parse_frame(item, hand))
            where.append(len(parsed) - 1)
        except (ValueError, KeyError, TypeError):
            where.append(None)
    frames = _with_angles(parsed, hand)
    return [None if k is None else frames[k] for k in where], where.count(None)


class LeapSource:
    """Interface of a Leap Motion source: ``read(timeout_s)`` returns the frames that arrived."""

    counters: dict

    def read(self, timeout_s: float) -> list[LeapFrame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


#: The most datagrams one read of the emulated source decodes: about 2 s of a 110 Hz stream.
MAX_READ = 256


class EmulatedLeapSource(LeapSource):
    """Frames of :mod:`maghand.record.emulators` ``leap``: JSON datagrams on a localhost UDP port."""

    def __init__(self, port: int, hand: HandModel, host: str = "127.0.0.1", clock=time.monotonic):
        self.hand, self.clock = hand, clock
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, port))
        enable_kernel_timestamps(self.sock)  # arrivals from the kernel's stamps: a busy machine wakes us late
        self.port = self.sock.getsockname()[1]
        self.counters = {"frames": 0, "malformed": 0}

    def read(self, timeout_s: float) -> list[LeapFrame]:
        """The frames that arrived within ``timeout_s`` (at most MAX_READ: a backlog is handed on in parts, not
        held until it is read to the end), decoded together."""
        self.sock.settimeout(timeout_s)
        datagrams: list[bytes] = []
        arrivals: list[float] = []
        try:
            while len(datagrams) < MAX_READ:
                data, _, age = recv_with_age(self.sock)
                datagrams.append(data)
                arrivals.append(self.clock() - age)
                self.sock.settimeout(0.0)
        except (BlockingIOError, socket.timeout):
            pass
        decoded, malformed = decode_frames(datagrams, self.hand)
        self.counters["malformed"] += malformed
        frames = []
        for frame, arrival in zip(decoded, arrivals):
            if frame is not None:
                frame.arrival_s = arrival
                frames.append(frame)
        self.counters["frames"] += len(frames)
        return frames

    def close(self) -> None:
        self.sock.close()


class LeapUnavailable(MaghandError, RuntimeError):
    """The Leap source asked for cannot be opened: the Ultraleap bindings are missing, or the spec is not one."""


class UltraleapSource(LeapSource):
    """A real Leap Motion controller through the Ultraleap Python bindings (``import leap``), if installed.

    The bindings (github.com/ultraleap/leapc-python-bindings) ship builds for
    particular Python versions only, so they are optional: this class raises
    a clear error where they are missing. Tracking events arrive on the
    bindings' thread and are queued here.
    """

    def __init__(self, hand: HandModel, clock=time.monotonic):
        try:
            import leap  # noqa: F401 - optional dependency
        except ImportError as err:
            raise LeapUnavailable(
                "the Ultraleap Python bindings ('leap') are not installed; use --leap emulated:PORT "
                "or install leapc-python-bindings"
            ) from err
        import queue

        self.hand, self.clock = hand, clock
        self.counters = {"frames": 0, "malformed": 0}
        self._queue: queue.Queue = queue.Queue()
        deliver = self._deliver

        class Listener(leap.Listener):
            def on_tracking_event(self, event):
                deliver(event)

        self._connection = leap.Connection()
        self._connection.add_listener(Listener())
        self._context = self._connection.open()
        self._context.__enter__()

    def _deliver(self, event) -> None:
        """Queue a tracking event as a frame message with its arrival on this source's clock (the listener's
        thread: only copied here; the rotations are converted by read, many frames at once)."""
        self._queue.put((self._message(event), self.clock()))

    @staticmethod
    def _message(event) -> dict:
        """A tracking event as the emulated service's JSON frame (:func:`encode_frame`'s ``leapc`` format)."""
        hands = [
            {
                "type": "left" if str(h.type).lower().endswith("left") else "right",
                "palm": {
                    "orientation": [
                        h.palm.orientation.x,
                        h.palm.orientation.y,
                        h.palm.orientation.z,
                        h.palm.orientation.w,
                    ]
                },
                "digits": [
                    {"bones": [{"rotation": [b.rotation.x, b.rotation.y, b.rotation.z, b.rotation.w]} for b in d.bones]}
                    for d in h.digits
                ],
            }
            for h in event.hands
        ]
        message = {"timestamp": event.timestamp, "hands": hands}
        frame_id = getattr(event, "tracking_frame_id", None)
        return message if frame_id is None else {**message, "id": frame_id}

    def read(self, timeout_s: float) -> list[LeapFrame]:
        import queue

        queued: list[tuple[dict, float]] = []
        deadline = time.monotonic() + timeout_s
        while len(queued) < MAX_READ:
            try:
                queued.append(self._queue.get(timeout=max(deadline - time.monotonic(), 0) if not queued else 0))
            except queue.Empty:
                break
        decoded, malformed = decode_frames([message for message, _ in queued], self.hand)
        self.counters["malformed"] += malformed
        frames = []
        for frame, (_, arrival) in zip(decoded, queued):
            if frame is not None:
                frame.arrival_s = arrival
                frames.append(frame)
        self.counters["frames"] += len(frames)
        return frames

    def close(self) -> None:
        self._context.__exit__(None, None, None)


def open_leap(spec: str, hand: HandModel, clock=time.monotonic) -> LeapSource:
    """``emulated:PORT`` (the emulator's datagrams) or ``ultraleap`` (the real device); ``clock`` stamps arrivals."""
    if spec == "ultraleap":
        return UltraleapSource(hand, clock)
    kind, _, port = spec.partition(":")
    if kind != "emulated" or not port.isdigit() or int(port) > 65535:
        raise LeapUnavailable(f"--leap must be 'ultraleap' or 'emulated:PORT' (PORT 0-65535), got {spec!r}")
    return EmulatedLeapSource(int(port), hand, clock=clock)


__all__ = [
    "BONES",
    "LeapFrame",
    "LeapSource",
    "EmulatedLeapSource",
    "UltraleapSource",
    "open_leap",
    "bones_from_pose",
    "finger_angles_from_bones",
    "finger_angles_from_unity",
    "encode_frame",
    "decode_frame",
    "decode_frames",
]
