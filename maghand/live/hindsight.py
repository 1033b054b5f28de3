"""Offline estimates in hindsight: a second pass of the refined estimator backward in time, the better-explained
pose kept frame by frame.

The live adapter can only use the frames before a pose. An offline estimate has them all, and the refined
estimator's weak moments are where its track has no past to go on: the start of a recording, the frames after a
lost track, a wrong basin it settled into (its residual at the noise floor, its palm centimetres off where the
hand is high above the array). Run backward, the same estimator reaches those frames with a track locked on the
frames after them. Per frame the pass that explains the voltages better is kept: the backward pass's pose where
its reduced chi-square is lower by more than REVERSE_MARGIN (a margin: on frames both passes track, the lower of
two equally good residuals is the noisier pose half the time). Measured on 18 simulated sessions of 300 frames
(benchmarks/bench_hindsight.py; AMD EPYC), the hand chosen first (maghand.live.chunked.choose_hand) in both:
forward alone / forward and backward, frames lost (palm > 10 mm) 6.2 / 3.7 % on average, the worst session 28 /
20 %, the palm's median error 1.14 / 1.03 mm (median over sessions); the adapter's pass 9.6 %, 40 %, 1.56 mm.
It doubles the offline estimate's work.

Backward, the frames keep increasing counters and device times (mirrored: the same gaps), so the 6-frame window,
the settling's clock and the tracking filter run as they do forward; the network reads windows of the motion
reversed, which it estimates about as well (a first version's backward pass alone, choosing its own hand: 1.25
mm over the same sessions).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Reduced chi-square (noise units) by which the backward pass must explain a frame better than the forward pass
#: for its pose to be kept (0.1: over the 18 sessions above with a first version's backward pass, 0.0 kept the
#: backward pose on half the well-tracked frames and left the palm median at 1.10 mm; 0.1-0.5 gave 1.08, 1.0 1.09).
REVERSE_MARGIN = 0.1

#: The per-frame arrays of an estimate (maghand.live.chunked.run_frames) chosen between the passes.
ARRAYS = ("pose", "valid", "residual", "position_std_m")


def reversed_frames(sequence: Any, device_us: Any, volts: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frames backward in time: sequence numbers and device times (us) mirrored so that both increase with
    the same gaps, voltages (N, M, 32) V in reverse order."""
    sequence, device_us = np.asarray(sequence, np.int64), np.asarray(device_us, np.int64)
    if not len(sequence):
        return sequence, device_us, np.asarray(volts)
    return sequence[0] + sequence[-1] - sequence[::-1], device_us[0] + device_us[-1] - device_us[::-1], volts[::-1]


def in_time_order(backward: dict[str, Any]) -> dict[str, Any]:
    """A backward pass's estimate (run_frames over :func:`reversed_frames`) with its frames in time order."""
    out = dict(backward)
    for key in ARRAYS:
        out[key] = np.asarray(backward[key])[::-1]
    out["records"] = list(backward["records"])[::-1]
    return out


def backward_wins(forward: dict[str, Any], backward: dict[str, Any]) -> np.ndarray:
    """Frames (bool, N) where the backward pass's reduced chi-square is finite and below the forward pass's (a
    non-finite one: no residual) by more than REVERSE_MARGIN."""
    ahead = np.asarray(forward["residual"], dtype=float)
    behind = np.asarray(backward["residual"], dtype=float)
    ahead = np.where(np.isfinite(ahead), ahead, np.inf)
    return np.isfinite(behind) & (behind < ahead - REVERSE_MARGIN)


def merge(forward: dict[str, Any], backward: dict[str, Any]) -> dict[str, Any]:
    """Each frame's estimate from the pass that explains it better (:func:`backward_wins`), both in time order and
    of the same frames; the records too (where kept: the fixed lag's poses are taken from them), the forward
    pass's hand, and ``backward_frames``: how many frames the backward pass gave."""
    wins = backward_wins(forward, backward)
    out = dict(forward)
    for key in ARRAYS:
        mask = wins[:, None] if np.ndim(forward[key]) == 2 else wins
        out[key] = np.where(mask, backward[key], forward[key])
    if forward["records"] and backward["records"]:
        out["records"] = [b if w else f for f, b, w in zip(forward["records"], backward["records"], wins)]
    out["backward_frames"] = int(wins.sum())
    return out
