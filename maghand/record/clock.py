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

import time
from collections import deque


class HostClock:
    """This host's monotonic clock in seconds, shifted by ``offset_s`` (0 in use; tests emulate a second PC)."""

    def __init__(self, offset_s: float = 0.0):
        self.offset_s = offset_s

    def now(self) -> float:
        return time.monotonic() + self.offset_s


class DeviceClock:
    """Device timestamps (s) to host time (s) by the running minimum of arrival minus device time."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._history: deque[tuple[float, float]] = deque()  # (arrival, arrival - device), minimum kept in front
        self.offset_s: float | None = None

    def map(self, device_time_s: float, arrival_s: float) -> float:
        """Host time of a sample stamped ``device_time_s`` that arrived at host time ``arrival_s``."""
        lag = arrival_s - device_time_s
        while self._history and self._history[-1][1] >= lag:  # monotone deque: running minimum in O(1)
            self._history.pop()
        self._history.append((arrival_s, lag))
        while self._history[0][0] < arrival_s - self.window_s:
            self._history.popleft()
        self.offset_s = self._history[0][1]
        return device_time_s + self.offset_s


class StrictlyIncreasing:
    """Times of one stream (s), nudged by 1 us where a clock mapping would repeat or reverse a time
    (recordings and the interpolators need strictly increasing times)."""

    def __init__(self):
        self.last = float("-inf")

    def __call__(self, t: float) -> float:
        self.last = max(t, self.last + 1e-6)
        return self.last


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
