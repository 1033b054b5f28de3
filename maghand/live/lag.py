"""Fixed-lag smoothing of pose trajectories: one implementation for the adapter (``maghand live --lag``) and the
offline estimate (``maghand estimate --lag``), so that both give the same poses on the same frames.

A frame's pose is replaced by the value at that frame of a local polynomial (maghand.classical.smoothing: scipy's
Savitzky-Golay weights, least squares) through the poses of its *run* within ``lag`` frames of it: a run is a
stretch of valid, consecutive frames of one hand (an invalid frame or a sequence gap, bridged or not, ends it).
Inside a run the window is the 2 lag + 1 frames centred on the frame; near a run's start or end (the session's
edges included) it is cut to the frames of the run, so a frame's pose never depends on more than ``lag`` frames
after it and the adapter can emit it ``lag`` frames late (earlier when the run ends). The polynomial is quadratic over 4 frames or
more, linear over 3 (lag 1: the mean of the three); a window of one or two frames leaves the pose as it is.
Positions, finger angles and quaternion components (put in the frame's hemisphere first, renormalised after)
are smoothed alike. ``lag_frames`` in each record: ``lag`` where its pose is smoothed, 0 where it is its own.

Where the estimate stage gives a record the refined tracking filter's states (its posterior and the prediction it
was fitted with, :data:`FilterStates`; they travel beside the records, never in them), the record's pose is
instead the filter's fixed-lag Rauch-Tung-Striebel smoothed pose (maghand.classical.filter.smooth) from the
frames of its run up to ``lag`` after it, which stops earlier where the track restarted or the hand-selecting
estimator switched hypotheses (``lag_frames`` 0 where no later frame was used): what ``refine_session``'s lag gives
the filter. The network alone and the frame-by-frame refined fit have no states: Savitzky-Golay as above. A
change between records with and without states ends the run.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from maghand.classical import filter as track
from maghand.classical.filter import TrackState
from maghand.classical.smoothing import smooth_trajectory, smoothed_pose
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE

__all__ = ["FilterStates", "FixedLag", "record_pose", "smooth_trajectory", "smoothed_pose"]

#: A frame's tracking-filter states: its posterior and the prediction it was fitted with (None: the track started).
FilterStates = tuple[TrackState, TrackState | None]


def record_pose(record: dict) -> np.ndarray:
    """The pose vector (32,) of a record (docs/live-output.md), NaN where a value is None."""
    values = record["palm_position"] or [None] * 3
    values = values + (record["palm_quaternion"] or [None] * 4) + (record["finger_angles"] or [None] * 25)
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def _usable(record: dict, pose: np.ndarray) -> bool:
    return bool(record["valid"]) and bool(np.all(np.isfinite(pose)))


class _Run:
    """One hand's current run: its records (the decided ones kept as context for the next), and its poses."""

    def __init__(self) -> None:
        self.items: deque = deque()  # (record, pose, frame, slot, states)
        self.undecided = 0
        self.filtered = False  # whether its records carry the filter's states


class FixedLag:
    """Delays and smooths the records of each hand (records are dicts of docs/live-output.md).

    ``push`` takes one frame's records (one per hand, always in the same order) and returns the frames that are
    complete: each is the list of one frame's records, in arrival order, every hand's record decided."""

    def __init__(self, lag: int) -> None:
        if lag < 0:
            raise ValueError(f"lag must be 0 or more frames, got {lag}")
        self.lag = int(lag)
        self._runs: dict[int, _Run] = {}  # by the record's place in its frame: a hand's side may change early on
        self._frames: deque[list] = deque()

    def push(self, records: list[dict], states: Sequence[FilterStates | None] | None = None) -> list[list[dict]]:
        """The frames ready to leave after this one arrived (oldest first; none, this one, or several); ``states``:
        each record's filter states, or None (the module's docstring)."""
        if self.lag == 0:
            return [[{**r, "lag_frames": 0} for r in records]]
        frame: list = [None] * len(records)
        self._frames.append(frame)
        for slot, record in enumerate(records):
            run = self._runs.setdefault(slot, _Run())
            pose = record_pose(record)
            own = None if states is None else states[slot]
            if not _usable(record, pose) or record["gap_before"] != 0 or run.filtered != (own is not None):
                self._end(run)  # the run ends before this frame
            if _usable(record, pose):
                run.filtered = own is not None
                run.items.append((record, pose, frame, slot, own))
                run.undecided += 1
                while run.undecided and len(run.items) - run.undecided + self.lag < len(run.items):
                    self._decide(run, len(run.items) - run.undecided)
                while len(run.items) - run.undecided > self.lag:  # context enough for the next window
                    run.items.popleft()
            else:
                frame[slot] = {**record, "lag_frames": 0}
        return self._complete()

    def flush(self) -> list[list[dict]]:
        """The frames still waiting (the stream ended): their runs end here."""
        for run in self._runs.values():
            self._end(run)
        return self._complete()

    def _complete(self) -> list[list[dict]]:
        out = []
        while self._frames and all(r is not None for r in self._frames[0]):
            out.append(self._frames.popleft())
        return out

    def _end(self, run: _Run) -> None:
        while run.undecided:
            self._decide(run, len(run.items) - run.undecided)
        run.items.clear()

    def _decide(self, run: _Run, index: int) -> None:
        """Fix the record at ``index`` of its run: smoothed over the run's frames within ``lag`` of it."""
        record, _, frame, slot, _ = run.items[index]
        run.undecided -= 1
        if run.filtered:
            smoothed = self._rts(list(run.items)[index : index + self.lag + 1])
        else:
            start = max(0, index - self.lag)
            window = np.array([item[1] for item in list(run.items)[start : index + self.lag + 1]])
            smoothed = smoothed_pose(window, index - start) if len(window) >= 3 else None
        if smoothed is None:
            frame[slot] = {**record, "lag_frames": 0}
            return
        frame[slot] = {
            **record,
            "lag_frames": self.lag,
            "palm_position": [round(float(v), 6) for v in smoothed[PALM_POSITION_SLICE]],
            "palm_quaternion": [round(float(v), 6) for v in smoothed[PALM_QUATERNION_SLICE]],
            "finger_angles": [round(float(v), 3) for v in smoothed[FINGER_SLICE]],
        }

    def _rts(self, items: list) -> np.ndarray | None:
        """The filter's fixed-lag smoothed pose (32,) of the first of ``items`` (its run's frames up to ``lag``
        after it), or None where the next frame was not predicted from it (the pose is its own)."""
        states = [item[4] for item in items]
        if len(states) < 2 or states[1][1] is None or not track.predicted_from(states[0][0], states[1][1]):
            return None
        return track.smooth([s[0] for s in states], [s[1] for s in states], self.lag)[0]
