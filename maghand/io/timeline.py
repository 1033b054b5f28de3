"""A recording's frame times and frame rate: the device's own clock where the recording has it, the host's if not.

A host sees frames arrive in bursts (a serial or socket link hands them over in chunks), so rates and durations
taken from arrival times are off by percents (a 120 Hz device read as 122.6 frames/s). The live adapter records
each frame's device time (``extras/device_time_s``, docs/recording-format.md); where those are finite and
strictly increasing, frame times are the first frame's time plus device-time steps, and each frame has its slot
on a regular grid: its count on the device's frame counter (``extras/sequence``) or, without one, its device time
on the grid of the median step; lost frames leave empty slots. The period is the median step between consecutive
frames, or the device-time span over the slots where that would drift by more than half a frame: slots x period
is the device's duration within a frame. Otherwise (recordings of other tools, a device that restarted
mid-session) the recording's ``time`` is used with its mean step, one slot per frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from maghand.errors import MaghandError

log = logging.getLogger(__name__)

DEVICE_TIME = "device_time_s"
#: The device's frame counter wraps here (docs/protocol.md).
SEQUENCE_MODULUS = 2**32


class TimelineError(MaghandError, ValueError):
    """Frame times that give no frame rate (fewer than two frames, or no increasing time)."""


@dataclass(frozen=True)
class Timeline:
    """Frame times and the regular grid a fixed-rate format writes them on.

    Attributes:
        times_s: (N,) each frame's time from the session start, s: the recording's ``time``, or its first frame's
            time plus the device-time steps since that frame.
        period_s: the frame period, s.
        slots: (N,) each frame's index on the grid of ``period_s`` (0 for the first; gaps where frames were lost).
        source: ``"device"`` (extras/device_time_s) or ``"host"`` (the recording's time).
    """

    times_s: np.ndarray
    period_s: float
    slots: np.ndarray
    source: str

    @property
    def rate_hz(self) -> float:
        """Frames per second of the grid, 1/s."""
        return 1.0 / self.period_s

    @property
    def n_slots(self) -> int:
        """Frames on the grid from the first to the last (lost ones included)."""
        return int(self.slots[-1]) + 1

    @property
    def duration_s(self) -> float:
        """The session's length on the grid, s: slots x period (each frame lasts one period)."""
        return self.n_slots * self.period_s

    def on_grid(self, values: np.ndarray, fill) -> np.ndarray:
        """Per-frame ``values`` (N, ...) placed on the grid (n_slots, ...), empty slots holding ``fill``."""
        values = np.asarray(values)
        out = np.full((self.n_slots, *values.shape[1:]), fill, dtype=np.result_type(values, np.asarray(fill)))
        out[self.slots] = values
        return out


def regular(times_s: np.ndarray) -> tuple[float, np.ndarray] | None:
    """The period (s) and slots (N,) of frame times stamped by one steady clock, or None if they are not: the
    median step, refined to the span over its whole number of steps; None where two frames fall in one slot."""
    times = np.asarray(times_s, dtype=float)
    steps = np.diff(times)
    if times.size < 2 or not np.all(np.isfinite(times)) or np.any(steps <= 0):
        return None
    span = times[-1] - times[0]
    period = span / max(int(round(span / float(np.median(steps)))), 1)
    slots = np.round((times - times[0]) / period).astype(np.int64)
    if np.any(np.diff(slots) <= 0):
        return None
    return float(period), slots


def counted_slots(sequence: np.ndarray) -> np.ndarray | None:
    """Slots (N,) from a device's frame counter (wrapping at 2^32): each frame's count since the first; None if
    the counter repeats or runs back (a device that restarted)."""
    steps = np.mod(np.diff(np.asarray(sequence, dtype=np.int64)), SEQUENCE_MODULUS)
    if np.any(steps == 0) or np.any(steps >= SEQUENCE_MODULUS // 2):
        return None
    return np.r_[0, np.cumsum(steps)]


def device_period(device_s: np.ndarray, slots: np.ndarray) -> float:
    """The frame period (s) of device times on their slots: the median step between consecutive slots (the
    device's nominal period: a late stamp moves a mean, not the median), unless the slots at that period would
    drift more than half a frame from the device's span over the session (a clock whose steps alternate, 8333 and
    8334 us); then the span over the slots."""
    steps = np.diff(device_s)[np.diff(slots) == 1]
    span = float(device_s[-1] - device_s[0])
    if steps.size:
        median = float(np.median(steps))
        if abs(slots[-1] * median - span) <= 0.5 * median:
            return median
    return span / float(slots[-1])


def timeline(rec, name: str = "recording") -> Timeline:
    """The frame times, period and grid of a recording (maghand.io.recording.Recording): device time where it
    has usable device times, else its ``time``. On the device's clock the slots are its frame counter's
    (``extras/sequence``) where it has one, else the device times on their median step's grid, else one per
    frame (stamps too irregular for a grid); the period is :func:`device_period`'s."""
    device = rec.extras.get(DEVICE_TIME)
    if device is not None and rec.n_frames >= 2:
        device = np.asarray(device, dtype=float)
        if np.all(np.isfinite(device)) and np.all(np.diff(device) > 0):
            slots = counted_slots(rec.extras["sequence"]) if "sequence" in rec.extras else None
            if slots is None:
                grid = regular(device)
                slots = grid[1] if grid is not None else np.arange(device.size)
            period = device_period(device, slots)
            return Timeline(float(rec.time[0]) + device - device[0], period, slots, "device")
        log.info(f"{name}: its device times do not increase (the device restarted?): host times used")
    times = np.asarray(rec.time, dtype=float)
    if times.size < 2 or not times[-1] > times[0]:
        raise TimelineError(f"{name}: fewer than two frames with increasing times: no frame rate")
    period = float((times[-1] - times[0]) / (times.size - 1))
    return Timeline(times, period, np.arange(times.size), "host")
