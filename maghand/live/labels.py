"""A unit's own recordings as training windows: each frame labelled by the refined fit where the physics explains it.

The self-supervised step of adaptation (as in SPIN, Kolotouros et al., ICCV 2019: a fit labels real data for the
network that started it): every frame of a recording goes through the live estimator (the run's network, then the
refined fit, with the unit's profile if one is given); a frame whose fit is valid and whose residual is at most
``max_residual`` (noise units), or among the ``residual_quantile`` best-explained frames of the recording, gives
one window — its own and the ``history`` frames before it, consecutive, as
the network sees them — labelled with the refined pose. ``reproduce/train.py --recording`` mixes these windows
into the simulated stream (maghand.net.generalist).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maghand.io.recording import Recording


def labelled_windows(
    rec: Recording,
    run: str | Path,
    max_residual: float,
    history: int,
    device: str | Path | None = None,
    free_gains: bool = True,
    residual_quantile: float | None = None,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Windows (K, history + 1, M, 32) float32 V (corrected by ``device`` if given), their labels (K, 32) and a
    summary: frames, frames with a fit, frames kept, the residual quantiles."""
    from maghand.live.offline import estimate_recording
    from maghand.live.estimate import LiveEstimator

    side = rec.attrs.get("hand")
    live = LiveEstimator(
        {side if side in ("right", "left") else "auto": run}, device=device, runtime="litert", free_gains=free_gains
    )
    if live.n_markers != rec.n_markers:
        raise ValueError(
            f"{rec.attrs.get('source', 'recording')}: {rec.n_markers} marker channels, the run reads {live.n_markers}"
        )
    fit = estimate_recording(rec, live)
    volts = rec.voltages if live.device is None else live.device.correct(rec.voltages)
    sequence = np.asarray(rec.extras.get("sequence", np.arange(rec.n_frames)), dtype=np.int64)
    residual = fit["residual"]
    finite = residual[np.isfinite(residual) & fit["valid"]]
    limit = max_residual
    if residual_quantile is not None and finite.size:  # a unit the physics does not quite describe
        limit = max(limit, float(np.quantile(finite, residual_quantile)))
    good = fit["valid"] & np.isfinite(residual) & (residual <= limit)
    # a window needs its history: the frames before it consecutive on the link (no gap, no restart)
    frame = np.arange(rec.n_frames)
    broken = np.r_[True, np.diff(sequence) != 1]  # a run starts at the first frame and after every gap or restart
    run_length = frame - np.maximum.accumulate(np.where(broken, frame, 0))  # frames before it in its run
    kept = np.flatnonzero(good & (run_length >= history))
    index = kept[:, None] + np.arange(-history, 1)[None, :]
    windows = np.asarray(volts, dtype=np.float32)[index]
    summary = {
        "frames": int(rec.n_frames),
        "frames_fitted": int(fit["valid"].sum()),
        "windows": int(kept.size),
        "residual_limit": float(limit),
        "hand": fit["hand"],
        "residual_median": float(np.median(finite)) if finite.size else None,
        "residual_p90": float(np.percentile(finite, 90)) if finite.size else None,
    }
    return windows, fit["pose"][kept], summary
