"""A recording's frames through the live estimator, offline: the poses the adapter would have emitted for them.

``maghand estimate`` writes them to a recording; calibration without truth (``maghand calibrate``) takes them as
the joint fit's starts; adaptation (maghand.live.labels) as labels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from maghand.io.recording import Recording
from maghand.live.estimate import LiveEstimator
from maghand.live.chunked import DECIDE_FRAMES, choose_hand, run_frames
from maghand.live.lag import record_pose


def estimate_recording(rec: Recording, live: LiveEstimator, lag: int = 0, hindsight: bool = False) -> dict[str, Any]:
    """Per-frame estimates (N, 32), validity (N,), residuals (N,) and position deviations (N,) m of a recording,
    frame by frame through the live estimator (one hand); with ``lag`` frames the poses the adapter's
    ``--lag`` emits for the same frames (maghand.live.lag.FixedLag). With ``hindsight``, where the hand's side or
    size is not given, they are chosen over the recording's first frames first (maghand.live.chunked.choose_hand)
    and the recording is estimated for that hand from its first frame (``maghand estimate``'s default, the same
    poses); without it, as the adapter, which chooses while it estimates."""
    n = rec.n_frames
    sequence = np.asarray(rec.extras.get("sequence", np.arange(n)), dtype=np.int64)
    device_us = np.round(np.asarray(rec.extras.get("device_time_s", rec.time)) * 1e6).astype(np.int64)
    first = slice(0, DECIDE_FRAMES)
    choice = (
        choose_hand(live, sequence[first], device_us[first], rec.voltages[first], final=True) if hindsight else None
    )
    if choice is None:
        return apply_lag(run_frames(live, sequence, device_us, rec.voltages, lag=lag), lag)
    with live.hands[0].hand_known(choice.side, choice.hand_scale):
        return apply_lag(run_frames(live, sequence, device_us, rec.voltages, lag=lag), lag)


def apply_lag(out: dict[str, Any], lag: int) -> dict[str, Any]:
    """``out`` (of maghand.live.chunked.run_frames with ``lag``) with the poses the adapter's ``--lag`` emits:
    those of its lagged records (maghand.live.lag); the records dropped."""
    records = out.pop("records")
    if lag > 0:
        for k, record in enumerate(records):
            if record["lag_frames"]:
                out["pose"][k] = record_pose(record)
    return out
