"""The adapter's fixed-lag smoother: each hand's records delayed by ``lag`` frames, their pose smoothed.

A record leaves ``lag`` frames after its frame arrived (the first ``lag`` of a stream with the first window), its pose replaced by the centre of a local quadratic
(maghand.classical.refined.smooth_poses) through the 2 lag + 1 valid, consecutive poses around it: the
trajectory's noise falls, the latency grows by lag frame periods. A record whose window holds an invalid pose
or a gap keeps its own pose; at a window restart (a gap longer than the adapter's --max-fill) and at the end of
the stream the waiting records leave unsmoothed. ``lag_frames`` in each record says which it was (0: its own).
"""

from __future__ import annotations

from collections import deque

import numpy as np


def _pose(record: dict) -> np.ndarray:
    values = record["palm_position"] + record["palm_quaternion"] + record["finger_angles"]
    return np.array([np.nan if v is None else v for v in values], dtype=float)


class FixedLag:
    """Delays and smooths the records of each hand (records are dicts of docs/live-output.md)."""

    def __init__(self, lag: int, max_fill: int = 5):
        if lag < 0:
            raise ValueError(f"lag must be 0 or more frames, got {lag}")
        self.lag = int(lag)
        self.max_fill = max_fill
        self._buffers: dict[str, deque] = {}
        self._sent: dict[int, int] = {}  # per buffer: how many of its first records have already left

    def push(self, records: list[dict]) -> list[dict]:
        """The records ready to leave after this frame's (one per hand at most, in arrival order)."""
        if self.lag == 0:
            return [{**r, "lag_frames": 0} for r in records]
        out = []
        for record in records:
            buffer = self._buffers.setdefault(record["hand"], deque())
            if record["gap_before"] > self.max_fill:  # the window restarted: what waits leaves as it is
                out += self._drain(buffer)
            buffer.append(record)
            if len(buffer) == 2 * self.lag + 1:
                if self._sent.get(id(buffer), 0) == 0:  # the first window: its first frames leave as they are
                    out += [{**r, "lag_frames": 0} for r in list(buffer)[: self.lag]]
                out.append(self._centre(buffer))
                self._sent[id(buffer)] = self.lag
                buffer.popleft()
        return out

    def _drain(self, buffer: deque) -> list[dict]:
        """The records of a buffer that have not left yet, unsmoothed; the buffer emptied."""
        sent = self._sent.pop(id(buffer), 0)
        out = [{**r, "lag_frames": 0} for r in list(buffer)[sent:]]
        buffer.clear()
        return out

    def _centre(self, buffer: deque) -> dict:
        centre = buffer[self.lag]
        usable = all(r["valid"] for r in buffer) and all(r["gap_before"] == 0 for r in list(buffer)[1:])
        if not usable:
            return {**centre, "lag_frames": 0}
        poses = np.array([_pose(r) for r in buffer])
        from maghand.classical.refined import smooth_poses  # imported when smoothing: the adapter starts light

        smoothed = smooth_poses(poses, self.lag)[self.lag]
        return {
            **centre,
            "lag_frames": self.lag,
            "palm_position": [round(float(v), 6) for v in smoothed[:3]],
            "palm_quaternion": [round(float(v), 6) for v in smoothed[3:7]],
            "finger_angles": [round(float(v), 3) for v in smoothed[7:]],
        }

    def flush(self) -> list[dict]:
        """The records still waiting (the stream ended), unsmoothed; the first ``lag`` of each hand have
        already left."""
        out = []
        for buffer in self._buffers.values():
            out += self._drain(buffer)
        return out
