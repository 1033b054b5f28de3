"""Clocks of the recorder: the host's monotonic clock, device clocks mapped onto it, and the offset between hosts.

- :class:`HostClock`: seconds of ``time.monotonic()``, plus a fixed offset
  that lets two processes on one machine behave like two PCs (tests).
- :class:`DeviceClock`: maps a device's own timestamps (IM3D frame time,
  Motive's frame timestamp, Leap's microseconds) onto the host clock. Frames
  arrive in bursts and late, never early, so ``arrival - device_time`` is
  the offset plus a delay >= the smallest delay; the running minimum over
  the last ``window_s`` of arrivals estimates the offset (plus the minimum
  transport delay) and follows slow drift.
- :class:`RoundTripOffset`: the offset of a remote (server) clock from the
  local one by the round-trip method: the client sends its time t0, the
  server answers with its time ts, the reply arrives at t1; then
  ``offset = ts - (t0 + t1) / 2`` with an error of at most ``(t1 - t0) / 2``
  (NTP's estimate, assuming symmetric paths). The exchange with the smallest
  round trip of the recent ones is used.
"""

from __future__ import annotations

import logging
import time
from collections import deque

from maghand.io.streaming import StrictlyIncreasing

log = logging.getLogger(__name__)


class HostClock:
    """This host's monotonic clock in seconds, shifted by ``offset_s`` (0 in use; tests emulate a second PC)."""

    def __init__(self, offset_s: float = 0.0):
        self.offset_s = offset_s

    def now(self) -> float:
        return time.monotonic() + self.offset_s


class DeviceClock:
    """Device timestamps (s) to host time (s) by the running minimum of arrival minus device time.

    A device clock that jumps (reset to zero, a glitch of +1000 s) changes
    ``arrival - device_time`` by far more than any latency: a change beyond
    ``jump_s`` re-anchors the mapping at once (the history is dropped), is
    counted in ``jumps`` and logged, instead of mapping the next ``window_s``
    of samples with the old offset.
    """

    def __init__(self, window_s: float = 2.0, jump_s: float = 1.0, name: str = "device"):
        self.window_s = window_s
        self.jump_s = jump_s
        self.name = name
        self._history: deque[tuple[float, float]] = deque()  # (arrival, arrival - device), minimum kept in front
        self.offset_s: float | None = None
        self.jumps = 0

    def map(self, device_time_s: float, arrival_s: float) -> float:
        """Host time of a sample stamped ``device_time_s`` that arrived at host time ``arrival_s``."""
        lag = arrival_s - device_time_s
        if self.offset_s is not None and abs(lag - self.offset_s) > self.jump_s:
            self.jumps += 1
            log.warning(f"{self.name} clock jumped by {self.offset_s - lag:+.3f} s; mapping re-anchored")
            self._history.clear()
        while self._history and self._history[-1][1] >= lag:  # monotone deque: running minimum in O(1)
            self._history.pop()
        self._history.append((arrival_s, lag))
        while self._history[0][0] < arrival_s - self.window_s:
            self._history.popleft()
        self.offset_s = self._history[0][1]
        return device_time_s + self.offset_s


class StreamClock:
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

    def __init__(self, hold_s: float = 0.15, window_s: float = 2.0):
        self.hold_s = hold_s
        self.mapper = DeviceClock(window_s)
        self.increasing = StrictlyIncreasing()
        self._held: list[tuple[float, object]] | None = []
        self._first_arrival: float | None = None

    def push(self, device_time_s: float, arrival_s: float, payload) -> list[tuple[float, object]]:
        t = self.mapper.map(device_time_s, arrival_s)
        if self._held is None:
            return [(self.increasing(t), payload)]
        if self._first_arrival is None:
            self._first_arrival = arrival_s
        self._held.append((device_time_s, payload))
        if arrival_s - self._first_arrival < self.hold_s:
            return []
        return self.release()

    def release(self) -> list[tuple[float, object]]:
        """End the hold now (also when a stream stops inside it): the held samples, mapped."""
        held, self._held = self._held or [], None
        return [(self.increasing(d + self.mapper.offset_s), p) for d, p in held]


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
