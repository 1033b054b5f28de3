"""Clocks of the recorder: the host's monotonic clock, device clocks mapped onto it, and the offset between hosts.

- :class:`HostClock`: seconds of ``time.monotonic()``, plus a fixed offset
  that lets two processes on one machine behave like two PCs (tests).
- :class:`DeviceClock`: maps a device's own timestamps (IM3D frame time,
  Motive's frame timestamp, Leap's microseconds) onto the host clock. Frames
  arrive in bursts and late, never early, so ``arrival - device_time`` is
  the offset plus a delay >= the smallest delay; the lower envelope of the
  last ``window_s`` of arrivals estimates the offset (plus the minimum
  transport delay) and its drift.
- :class:`RoundTripOffset`: the offset of a remote (server) clock from the
  local one by the round-trip method: the client sends its time t0, the
  server answers with its time ts, the reply arrives at t1; then
  ``offset = ts - (t0 + t1) / 2`` with an error of at most ``(t1 - t0) / 2``
  (NTP's estimate, assuming symmetric paths). The exchange with the smallest
  round trip of the recent ones is used.
"""

from __future__ import annotations

import itertools
import logging
import socket
import struct
import sys
import time
from collections import deque
from typing import Generic, TypeVar

from maghand.io.streaming import StrictlyIncreasing

#: What a stream's samples carry through :class:`StreamClock` (a message, a frame).
Payload = TypeVar("Payload")

log = logging.getLogger(__name__)


class HostClock:
    """This host's monotonic clock in seconds, shifted by ``offset_s`` (0 in use; tests emulate a second PC)."""

    def __init__(self, offset_s: float = 0.0):
        self.offset_s = offset_s

    def now(self) -> float:
        return time.monotonic() + self.offset_s


class DeviceClock:
    """Device timestamps (s) to host time (s) by the lower envelope of arrival minus device time.

    A sample stamped ``d`` by the device arrives at ``offset + drift * d + d + delay``, the delay never below
    the smallest transport delay and often far above it when the receiving process waits for a CPU. The
    fastest samples therefore lie on a line in (device time, arrival - device time); everything else lies
    above it. Kept: the fastest sample of each ``bucket_s`` of device time over the last ``window_s`` (20 s:
    long enough that a few fast arrivals are found however busy the machine is). The mapping is the line that
    lies below all of them and is closest to them on average: the edge of their lower convex hull under their
    mean time (Moon, Skelly and Towsley, "Estimation and removal of clock skew from network delay
    measurements", INFOCOM 1999). Unlike a running minimum over a short window, it follows the devices'
    40-80 ppm drift without needing a fast sample in every short window. Until ``min_buckets`` buckets exist
    it is the minimum so far (no drift).

    A device clock that jumps (reset to zero, a glitch of +1000 s) changes ``arrival - device_time`` by far
    more than any latency, from one sample to the next: a change beyond ``jump_s`` from both the previous
    sample's and the envelope's re-anchors the mapping at once (the history is dropped), is counted in
    ``jumps`` and logged. A backlog that grows a little with every sample is no jump, however large it grows. ``uncertainty_s`` is how far the mapping of the newest
    sample would move without the two fastest samples the envelope rests on (s): large when the window held
    only those two fast arrivals. A constant smallest transport delay is not observable and is not in it.

    The envelope's slope is held within ``max_drift`` (1e-3: 1000 ppm, ten times a poor crystal's): a receiver
    that falls ever further behind (a backlog growing for the whole window on a starved machine) also makes a
    rising lower envelope, and read as drift it would carry the backlog into every mapped time. Held, the line
    rests on the fastest arrival at that slope.
    """

    def __init__(
        self,
        window_s: float = 20.0,
        jump_s: float = 1.0,
        name: str = "device",
        bucket_s: float = 0.5,
        min_buckets: int = 4,
        max_drift: float = 1e-3,
    ):
        self.window_s = window_s
        self.jump_s = jump_s
        self.name = name
        self.bucket_s = bucket_s
        self.min_buckets = min_buckets
        self.max_drift = max_drift
        self._buckets: deque[list[float]] = deque()  # [bucket index, device time, lag] of each bucket's fastest
        self._line = (0.0, 0.0, 0.0)  # (x0, lag at x0, slope): the envelope, kept as a point and a slope
        self.offset_s: float | None = None
        self._last_lag: float | None = None  # the previous sample's arrival - device time (s)
        self.uncertainty_s: float | None = None
        self.jumps = 0

    def offset_at(self, device_time_s: float) -> float:
        """arrival - device time (s) of the fastest possible sample stamped ``device_time_s``: the envelope."""
        x0, y0, slope = self._line
        return y0 + slope * (device_time_s - x0)

    def map(self, device_time_s: float, arrival_s: float) -> float:
        """Host time of a sample stamped ``device_time_s`` that arrived at host time ``arrival_s``."""
        lag = arrival_s - device_time_s
        last, self._last_lag = self._last_lag, lag
        if (
            self.offset_s is not None
            and last is not None
            and abs(lag - last) > self.jump_s
            and abs(lag - self.offset_at(device_time_s)) > self.jump_s
        ):
            self.jumps += 1
            log.warning(
                f"{self.name} clock jumped by {self.offset_at(device_time_s) - lag:+.3f} s; mapping re-anchored"
            )
            self._buckets.clear()
        index = int(device_time_s // self.bucket_s)
        buckets = self._buckets
        if buckets and buckets[-1][0] == index:
            if lag < buckets[-1][2]:
                buckets[-1][1:] = [device_time_s, lag]
                self._fit()
        else:
            buckets.append([index, device_time_s, lag])
            while buckets[0][1] < device_time_s - self.window_s:
                buckets.popleft()
            self._fit()
        self.offset_s = self.offset_at(device_time_s)
        return device_time_s + self.offset_s

    def _fit(self) -> None:
        """The envelope of the buckets' fastest samples, and its uncertainty: how far the envelope at the newest
        sample moves when the two samples it rests on are left out (a few dozen points: the hull in plain Python
        is cheaper than building arrays for it)."""
        points = [(b[1], b[2]) for b in self._buckets]
        if len(points) < self.min_buckets:
            x, y = min(points, key=lambda p: p[1])
            self._line, self.uncertainty_s = (x, y, 0.0), None
            return
        self._line, support = _envelope(points, self.max_drift)
        others = [p for p in points if p not in support]
        if not others:  # every bucket is one the envelope rests on (min_buckets 2): nothing to move it
            self.uncertainty_s = None
            return
        newest = points[-1][0]
        line, _ = _envelope(others, self.max_drift)
        self.uncertainty_s = abs(_at(line, newest) - _at(self._line, newest))


def _at(line: tuple, x: float) -> float:
    x0, y0, slope = line
    return y0 + slope * (x - x0)


def _envelope(points: list, max_slope: float = float("inf")) -> tuple[tuple, tuple]:
    """The line (x0, y0, slope) below all ``points`` (sorted by x) closest to them on average (the lower hull's
    edge under their mean x), and the points it rests on; a slope beyond ``max_slope`` is held at it, the line
    then resting on the one point lowest at that slope."""
    line, support = _hull_edge(points)
    if abs(line[2]) <= max_slope:
        return line, support
    slope = max_slope if line[2] > 0 else -max_slope
    lowest = min(points, key=lambda p: p[1] - slope * p[0])
    return (lowest[0], lowest[1], slope), (lowest,)


def _hull_edge(points: list) -> tuple[tuple, tuple]:
    """The lower convex hull's edge under the points' mean x (the line below all, closest on average)."""
    hull: list[tuple[float, float]] = []  # lower hull, Andrew's monotone chain
    for p in points:
        while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0:
            hull.pop()
        hull.append(p)
    if len(hull) == 1:
        return (*hull[0], 0.0), (hull[0],)
    mean_x = sum(p[0] for p in points) / len(points)
    a, b = next(((a, b) for a, b in zip(hull, hull[1:]) if a[0] <= mean_x <= b[0]), (hull[0], hull[1]))
    return (a[0], a[1], (b[1] - a[1]) / (b[0] - a[0])), (a, b)


def _cross(o, a, b) -> float:
    """z of (a - o) x (b - o): positive when o, a, b turn counter-clockwise."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


class StreamClock(Generic[Payload]):
    """One stream's device times onto the host clock: :class:`DeviceClock`, strictly increasing, and a
    hindsight start.

    A running minimum knows nothing at the first sample, so the first ones
    would carry their own excess latency (3.6 ms on the first IM3D frame of
    one loopback run). The first ``hold_s`` of samples are therefore held
    back and mapped with the offset learned over that time; from then on each
    sample is mapped as it arrives. ``hold_s`` stays below the client's
    staleness limit (0.25 s), so held samples still reach their frames.
    ``push`` returns the (host time, payload) pairs now ready.
    """

    def __init__(self, hold_s: float = 0.15, window_s: float = 20.0) -> None:
        self.hold_s = hold_s
        self.mapper = DeviceClock(window_s)
        self.increasing = StrictlyIncreasing()
        self._held: list[tuple[float, Payload]] | None = []
        self._first_arrival: float | None = None

    def push(self, device_time_s: float, arrival_s: float, payload: Payload) -> list[tuple[float, Payload]]:
        t = self.mapper.map(device_time_s, arrival_s)
        if self._held is None:
            return [(self.increasing(t), payload)]
        if self._first_arrival is None:
            self._first_arrival = arrival_s
        self._held.append((device_time_s, payload))
        if arrival_s - self._first_arrival < self.hold_s:
            return []
        return self.release()

    def release(self) -> list[tuple[float, Payload]]:
        """End the hold now (also when a stream stops inside it): the held samples, mapped."""
        held, self._held = self._held or [], None
        return [(self.increasing(d + self.mapper.offset_at(d)), p) for d, p in held]


class RoundTripOffset:
    """Offset (s) of a remote clock from the local one, from ping/pong exchanges."""

    def __init__(self, keep: int = 32):
        self._samples: deque[tuple[float, float]] = deque(maxlen=keep)  # (round trip, offset)

    def add(self, t0_local: float, t_remote: float, t1_local: float) -> None:
        self._samples.append((t1_local - t0_local, t_remote - 0.5 * (t0_local + t1_local)))

    @property
    def ready(self) -> bool:
        return bool(self._samples)

    @property
    def offset_s(self) -> float:
        """remote time = local time + offset_s (the exchange with the smallest round trip)."""
        return min(self._samples)[1]

    @property
    def uncertainty_s(self) -> float:
        """Half the smallest round trip: a bound on the offset's error for symmetric paths."""
        return 0.5 * min(self._samples)[0]


#: Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS; Python's socket module does not export it): the kernel stamps
#: each datagram with CLOCK_REALTIME when it arrives, before any process is scheduled to read it.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def enable_kernel_timestamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram on arrival (Linux); False where it cannot (then arrivals are stamped
    when read, and a busy machine's scheduling delay lands in them)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        return True
    except OSError:
        return False


def recv_with_age(sock: socket.socket, bufsize: int = 65536) -> tuple[bytes, object, float]:
    """One datagram, its sender and how long it waited in the kernel (s, 0 without a kernel time stamp): the
    arrival on any host clock is then ``clock() - age`` (the age is measured on CLOCK_REALTIME at both ends, so
    the offset between the real-time and monotonic clocks cancels)."""
    data, ancillary, _, addr = sock.recvmsg(bufsize, 64)
    now = time.time()
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            seconds, nanoseconds = struct.unpack("qq", payload[:16])
            return data, addr, max(now - (seconds + nanoseconds * 1e-9), 0.0)
    return data, addr, 0.0


#: The order of reads over every KernelStampedSocket (1, 2, ...).
_READ_ORDER = itertools.count(1)


class KernelStampedSocket:
    """A UDP socket whose ``recvfrom`` records each datagram's arrival on ``clock`` from the kernel's time stamp
    (``last_arrival``, s), for a library that reads the socket itself (natnet); everything else is the socket's."""

    def __init__(self, sock: socket.socket, clock=time.monotonic):
        self._sock, self._clock = sock, clock
        self.stamped = enable_kernel_timestamps(sock)
        self.last_arrival = float("nan")
        self.read_count = 0  # a global order of reads over all wrapped sockets: which one read last

    def recvfrom(self, bufsize: int, *flags):
        data, addr, age = recv_with_age(self._sock, bufsize)
        self.last_arrival = self._clock() - age
        self.read_count = next(_READ_ORDER)
        return data, addr

    def __getattr__(self, name):
        return getattr(self._sock, name)
