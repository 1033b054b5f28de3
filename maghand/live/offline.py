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


def estimate_recording(rec: Recording, live: LiveEstimator, lag: int = 0) -> dict[str, Any]:
    """Per-frame estimates (N, 32), validity (N,), residuals (N,) and position deviations (N,) m of a recording,
    frame by frame through the live estimator (one hand)."""
    n = rec.n_frames
    sequence = np.asarray(rec.extras.get("sequence", np.arange(n)), dtype=np.int64)
    device_us = np.round(np.asarray(rec.extras.get("device_time_s", rec.time)) * 1e6).astype(np.int64)
    out: dict[str, Any] = {
        "pose": np.full((n, 32), np.nan),
        "valid": np.zeros(n, bool),
        "residual": np.full(n, np.nan),
        "position_std_m": np.full(n, np.nan),
    }
    sides = []
    from maghand.progress import progress

    for k in progress(range(n), "estimating"):
        records, estimate, _ = live.estimate_frame(
            int(sequence[k]), int(device_us[k]), rec.voltages[k].astype(float), time.monotonic()
        )
        record = records[0]
        out["pose"][k] = estimate[:32]
        out["valid"][k] = record["valid"]
        out["residual"][k] = np.nan if record["residual"] is None else record["residual"]
        out["position_std_m"][k] = np.nan if record["position_std_m"] is None else record["position_std_m"]
        sides.append(record["hand"])
    if lag > 0:  # smooth each run of consecutive valid frames on its own
        from maghand.classical.refined import smooth_poses

        edges = np.flatnonzero(np.diff(np.r_[0, out["valid"].astype(int), 0]))
        for start, stop in zip(edges[::2], edges[1::2]):
            out["pose"][start:stop] = smooth_poses(out["pose"][start:stop], lag)
    out["hand"] = sides[-1] if sides else None
    return out
