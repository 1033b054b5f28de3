"""Fixed-lag smoothing of consecutive poses: a local polynomial through the poses within ``lag`` frames of each.

The one computation behind the adapter's ``--lag`` and ``maghand estimate --lag`` (maghand.live.lag, which also
decides which frames form a run) and :func:`maghand.classical.refined.smooth_poses`. Each pose is the value at its
frame of a least-squares polynomial (scipy's Savitzky-Golay weights) through the window of poses around it,
quadratic over 4 frames or more, a line over 3; a window of one or two frames leaves the pose as it is. Positions,
finger angles and quaternion components (put in the frame's hemisphere first, renormalised after) alike.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

#: Where a pose vector's quaternion is (maghand.pose).
QUATERNION = slice(3, 7)


@lru_cache(maxsize=256)
def _weights(size: int, position: int) -> np.ndarray:
    """Weights (size,) that give a least-squares polynomial's value at ``position`` of ``size`` equally spaced
    samples (quadratic from 4 samples, linear for 3)."""
    from scipy.signal import savgol_coeffs

    return savgol_coeffs(size, 2 if size >= 4 else 1, pos=position, use="dot")


def smoothed_pose(window: np.ndarray, position: int) -> np.ndarray:
    """The smoothed pose (32,) at row ``position`` of consecutive poses ``window`` (W, 32); the pose itself where
    W < 3."""
    window = np.asarray(window, dtype=float)
    if len(window) < 3:
        return window[position].copy()
    values = window.copy()
    signs = np.where(values[:, QUATERNION] @ values[position, QUATERNION] < 0, -1.0, 1.0)
    values[:, QUATERNION] *= signs[:, None]  # one hemisphere: q and -q are the same rotation
    out = _weights(len(window), position) @ values
    q = out[QUATERNION] / np.linalg.norm(out[QUATERNION])
    out[QUATERNION] = -q if q[3] < 0 else q
    return out


def smooth_trajectory(poses: np.ndarray, lag: int) -> np.ndarray:
    """Every pose (N, 32) of one run smoothed over the frames within ``lag`` of it (the window cut at the ends)."""
    poses = np.asarray(poses, dtype=float)
    if lag <= 0:
        return poses.copy()
    n = len(poses)
    return np.array(
        [smoothed_pose(poses[max(0, k - lag) : k + lag + 1], k - max(0, k - lag)) for k in range(n)]
    ).reshape(poses.shape)
