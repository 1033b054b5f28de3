"""A recording's frames through the live estimator, offline: the poses the adapter would have emitted for them.

``maghand estimate`` writes them to a recording; calibration without truth (``maghand calibrate``) takes them as
the joint fit's starts; adaptation (maghand.live.labels) as labels.
"""

from __future__ import annotations

import time

from typing import Any

import numpy as np

from maghand.io.recording import Recording
from maghand.live.adapter import LiveEstimator
from maghand.live.lag import FixedLag, record_pose


def estimate_recording(rec: Recording, live: LiveEstimator, lag: int = 0) -> dict[str, Any]:
    """Per-frame estimates (N, 32), validity (N,), residuals (N,) and position deviations (N,) m of a recording,
    frame by frame through the live estimator (one hand); with ``lag`` frames the poses the adapter's
    ``--lag`` emits for the same frames (maghand.live.lag.FixedLag)."""
    n = rec.n_frames
    sequence = np.asarray(rec.extras.get("sequence", np.arange(n)), dtype=np.int64)
    device_us = np.round(np.asarray(rec.extras.get("device_time_s", rec.time)) * 1e6).astype(np.int64)
    out: dict[str, Any] = {
        "pose": np.full((n, 32), np.nan),
        "valid": np.zeros(n, bool),
        "residual": np.full(n, np.nan),
        "position_std_m": np.full(n, np.nan),
    }
    sides, records = [], []
    from maghand.logs import progress

    for k in progress(range(n), "estimating"):
        frame_records, estimate, _ = live.estimate_frame(
            int(sequence[k]), int(device_us[k]), rec.voltages[k].astype(float), time.monotonic()
        )
        record = frame_records[0]
        out["pose"][k] = estimate[:32]
        out["valid"][k] = record["valid"]
        out["residual"][k] = np.nan if record["residual"] is None else record["residual"]
        out["position_std_m"][k] = np.nan if record["position_std_m"] is None else record["position_std_m"]
        sides.append(record["hand"])
        records.append(record)
    if lag > 0:  # the adapter's own fixed lag (maghand.live.lag), over the records it would have emitted
        lagger = FixedLag(lag)
        emitted = [frame[0] for record in records for frame in lagger.push([record])] + [
            frame[0] for frame in lagger.flush()
        ]
        for k, record in enumerate(emitted):
            if record["lag_frames"]:
                out["pose"][k] = record_pose(record)
    out["hand"] = sides[-1] if sides else None
    return out
