"""A recording's frames through the live estimator, offline: the poses the adapter would have emitted for them.

``maghand estimate`` writes them to a recording; calibration without truth (``maghand calibrate``) takes them as
the joint fit's starts; adaptation (maghand.live.labels) as labels.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from maghand.io.recording import Recording
from maghand.live.estimate import LiveEstimator
from maghand.live.chunked import DECIDE_FRAMES, Carried, choose_hand, run_frames
from maghand.live.hindsight import in_time_order, merge, reversed_frames
from maghand.live.lag import record_pose


def estimate_recording(rec: Recording, live: LiveEstimator, lag: int = 0, hindsight: bool = False) -> dict[str, Any]:
    """Per-frame estimates (N, 32), validity (N,), residuals (N,) and position deviations (N,) m of a recording,
    frame by frame through the live estimator (one hand); with ``lag`` frames the poses the adapter's
    ``--lag`` emits for the same frames (maghand.live.lag.FixedLag). With ``hindsight``, where the hand's side or
    size is not given, they are chosen over the recording's first frames first (maghand.live.chunked.choose_hand)
    and the recording is estimated for that hand from its first frame, then backward from its last, each frame's
    better-explained pose kept (maghand.live.hindsight; ``maghand estimate``'s default, the same poses); without
    it, as the adapter, which chooses while it estimates and sees no frame after a pose."""
    n = rec.n_frames
    sequence = np.asarray(rec.extras.get("sequence", np.arange(n)), dtype=np.int64)
    device_us = np.round(np.asarray(rec.extras.get("device_time_s", rec.time)) * 1e6).astype(np.int64)
    if not hindsight:
        return apply_lag(run_frames(live, sequence, device_us, rec.voltages, lag=lag), lag)
    first = slice(0, DECIDE_FRAMES)
    choice = choose_hand(live, sequence[first], device_us[first], rec.voltages[first], final=True)
    if live.hands[0].refined is None:  # the network alone: no choice, nothing tracked to run backward
        return apply_lag(run_frames(live, sequence, device_us, rec.voltages, lag=lag), lag)
    passes = []
    for counters, times, volts in (
        (sequence, device_us, rec.voltages),
        reversed_frames(sequence, device_us, rec.voltages),
    ):
        with hand_as_chosen(live, choice):  # each pass with its trackers as new
            passes.append(run_frames(live, counters, times, volts, lag=lag))
    return apply_lag(merge(passes[0], in_time_order(passes[1])), lag)


@contextmanager
def hand_as_chosen(live: LiveEstimator, choice: Carried | None) -> Iterator[None]:
    """The block's frames estimated for the hand chosen (HandEstimator.hand_known), or with ``live`` as it is
    where nothing was chosen; the first hand reset before either."""
    if choice is None:
        live.hands[0].reset()
        yield
        return
    with live.hands[0].hand_known(choice.side, choice.hand_scale):
        yield


def apply_lag(out: dict[str, Any], lag: int) -> dict[str, Any]:
    """``out`` (of maghand.live.chunked.run_frames with ``lag``) with the poses the adapter's ``--lag`` emits:
    those of its lagged records (maghand.live.lag); the records dropped."""
    records = out.pop("records")
    if lag > 0:
        for k, record in enumerate(records):
            if record["lag_frames"]:
                out["pose"][k] = record_pose(record)
    return out
