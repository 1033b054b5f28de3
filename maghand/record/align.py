"""Aligning asynchronous sources to the IM3D frame times: interpolation within a gap limit.

Each source (OptiTrack palm, Leap Motion fingers) delivers samples at its own
rate and times, some of them flagged invalid (occlusion) and some missing
(lost packets). For every IM3D frame time t the aligner takes the last
sample at or before t and the first one after it (what pandas'
``merge_asof`` finds with ``direction="backward"`` and ``"forward"``; here
:func:`numpy.searchsorted` on the sorted times does the same in one
vectorised step) and

- interpolates between them if both are valid and no more than
  ``max_gap_s`` apart: positions linearly, quaternions on the sphere
  (:class:`scipy.spatial.transform.Slerp`), angles along the shorter way
  round (unwrapped, interpolated, wrapped back into (-180, 180]);
- marks the frame invalid otherwise: a source missing (no sample on one
  side), stale (the bracket is wider than ``max_gap_s``: lost packets) or
  invalid (either bracketing sample flagged invalid).

A sample exactly at t is used as is. ``gap_s`` reports the distance from t
to the nearer bracketing sample (the status line's "alignment error").

The same code aligns live streams (:mod:`maghand.record.client`) and
imported logs (:mod:`maghand.record.importers`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from maghand.angles import wrap_degrees
from maghand.pose import FINGER_SLICE, PALM_QUATERNION_SLICE, PALM_SLICE, POSE_SIZE, canonical_quaternions


@dataclass(frozen=True)
class Columns:
    """How a source's value columns interpolate: index arrays into its (S, D) values.

    Attributes:
        linear: columns interpolated linearly (positions, m).
        quaternion: 4 consecutive columns holding an xyzw quaternion, or None.
        angles_deg: columns holding angles in degrees, interpolated the shorter way round.
    """

    linear: tuple[int, ...] = ()
    quaternion: int | None = None
    angles_deg: tuple[int, ...] = ()


@dataclass
class Aligned:
    """One source aligned to frame times.

    Attributes:
        values: (N, D) interpolated values, NaN where invalid.
        valid: (N,) True where the frame has a valid bracket within the gap limit.
        gap_s: (N,) distance from each frame time to the nearer bracketing sample, s (inf if none).
    """

    values: np.ndarray
    valid: np.ndarray
    gap_s: np.ndarray


def align(
    frame_times: np.ndarray,
    sample_times: np.ndarray,
    values: np.ndarray,
    sample_valid: np.ndarray,
    columns: Columns,
    max_gap_s: float,
) -> Aligned:
    """Align samples (times s, values (S, D), valid (S,)) to ``frame_times`` (N,) s.

    Times must be on one clock and sorted ascending (samples may repeat a
    time only if they are identical).
    """
    frame_times = np.asarray(frame_times, dtype=float)
    sample_times = np.asarray(sample_times, dtype=float)
    values = np.asarray(values, dtype=float)
    values = values[:, None] if values.ndim == 1 else values
    sample_valid = np.asarray(sample_valid, dtype=bool)
    n, width = frame_times.shape[0], values.shape[1]
    out = np.full((n, width), np.nan)
    if sample_times.size == 0 or n == 0:
        return Aligned(out, np.zeros(n, bool), np.full(n, np.inf))
    if np.any(np.diff(sample_times) < 0):
        raise ValueError("sample times must be sorted ascending")
    before = np.searchsorted(sample_times, frame_times, side="right") - 1  # last sample <= t
    after = np.minimum(before + 1, len(sample_times) - 1)
    exact = (before >= 0) & (sample_times[np.clip(before, 0, None)] == frame_times)
    after = np.where(exact, before, after)
    has_before = before >= 0
    has_after = exact | (before + 1 < len(sample_times))
    b, a = np.clip(before, 0, None), after
    gap = np.where(has_before & has_after, sample_times[a] - sample_times[b], np.inf)
    valid = has_before & has_after & sample_valid[b] & sample_valid[a] & (gap <= max_gap_s)
    nearest = np.minimum(
        np.where(has_before, frame_times - sample_times[b], np.inf),
        np.where(has_after, sample_times[a] - frame_times, np.inf),
    )
    good = sample_valid & np.all(np.isfinite(values), axis=1)
    valid &= good[b] & good[a]
    if valid.any():
        out[valid] = _interpolate(sample_times[good], values[good], frame_times[valid], columns)
    return Aligned(out, valid, nearest)


def _interpolate(times: np.ndarray, values: np.ndarray, query: np.ndarray, columns: Columns) -> np.ndarray:
    """Interpolate valid samples at query times that lie within [times[0], times[-1]]."""
    out = np.full((query.size, values.shape[1]), np.nan)
    for c in columns.linear:
        out[:, c] = np.interp(query, times, values[:, c])
    if columns.angles_deg:
        idx = list(columns.angles_deg)
        unwrapped = np.unwrap(values[:, idx], period=360.0, axis=0)
        out[:, idx] = wrap_degrees(np.stack([np.interp(query, times, unwrapped[:, k]) for k in range(len(idx))], 1))
    if columns.quaternion is not None:
        q = slice(columns.quaternion, columns.quaternion + 4)
        if times.size == 1:
            out[:, q] = values[0, q]
        else:
            out[:, q] = Slerp(times, Rotation.from_quat(values[:, q]))(query).as_quat()
    return out


#: The OptiTrack palm sample (x, y, z m; qx, qy, qz, qw) and the Leap sample (25 angles, degrees).
PALM_COLUMNS = Columns(linear=(0, 1, 2), quaternion=3)
FINGER_COLUMNS = Columns(angles_deg=tuple(range(25)))


def merge_pose(
    frame_times: np.ndarray,
    palm: tuple[np.ndarray, np.ndarray, np.ndarray],
    fingers: tuple[np.ndarray, np.ndarray, np.ndarray],
    palm_gap_s: float,
    finger_gap_s: float,
) -> tuple[np.ndarray, np.ndarray, Aligned, Aligned]:
    """Pose vectors (N, 32) and valid flags (N,) at ``frame_times`` from the two ground-truth sources.

    Args:
        palm: OptiTrack (times s, values (S, 7), valid (S,)) on the frames' clock.
        fingers: Leap (times s, values (S, 25) degrees, valid (S,)) on the frames' clock.
    Returns:
        pose (NaN where a source is invalid), valid (both sources valid), and each source's Aligned.
    """
    opti = align(frame_times, *palm, PALM_COLUMNS, palm_gap_s)
    leap = align(frame_times, *fingers, FINGER_COLUMNS, finger_gap_s)
    pose = np.full((len(frame_times), POSE_SIZE), np.nan)
    pose[opti.valid, PALM_SLICE] = opti.values[opti.valid]
    pose[opti.valid, PALM_QUATERNION_SLICE] = canonical_quaternions(opti.values[opti.valid, 3:7])
    pose[leap.valid, FINGER_SLICE] = leap.values[leap.valid]
    return pose, opti.valid & leap.valid, opti, leap
