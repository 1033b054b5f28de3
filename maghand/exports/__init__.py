"""A recording's poses in the formats of the tools people use: BVH (animation: Blender, MotionBuilder, Unity),
CSV (any table tool; pandas) and C3D (biomechanics: Visual3D, OpenSim, Mokka; ezc3d).

Each writer takes pose vectors (N, 32) in the pose contract (maghand.pose: palm position m in the array frame,
quaternion xyzw, 25 finger angles in degrees) and the hand they belong to, and writes a new file under a
temporary name renamed into place. ``maghand export`` is the command (maghand.cli.export).
"""

from __future__ import annotations

from maghand.errors import MaghandError
import numpy as np

from maghand.io.recording import Recording

SOURCES = ("pose", "estimate")


class ExportError(MaghandError, ValueError):
    """A recording that cannot be exported as asked; the message names the recording and why."""


def poses_of(rec: Recording, source: str = "pose", name: str = "recording") -> tuple[np.ndarray, np.ndarray]:
    """The pose vectors (N, 32) and their validity (N,) that an export writes: the recording's ``pose`` (ground
    truth, or what ``maghand estimate`` wrote) or, with ``source="estimate"``, the adapter's ``extras/estimate``
    (one hand: its first 32 values); a frame is valid where its pose is valid and finite."""
    if source == "pose":
        poses, valid = rec.pose, rec.valid
    elif source == "estimate":
        if "estimate" not in rec.extras:
            raise ExportError(
                f"{name}: no extras/estimate (a recording of maghand live --record or maghand "
                "estimate has one); use --source pose"
            )
        poses = np.asarray(rec.extras["estimate"], dtype=float)[:, :32]
        valid = np.ones(rec.n_frames, bool)
    else:
        raise ExportError(f"unknown pose source {source!r}; expected one of {SOURCES}")
    valid = np.asarray(valid, bool) & np.all(np.isfinite(poses), axis=1)
    if not valid.any():
        raise ExportError(f"{name}: no frame has a valid {source} to export")
    return poses, valid


def frame_rate_hz(time_s: np.ndarray) -> float:
    """The nominal frame rate of frame times (N,) s: one over their median step, 1/s (the formats hold one rate)."""
    steps = np.diff(np.asarray(time_s, dtype=float))
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if steps.size == 0:
        raise ExportError("the recording has fewer than two frames with increasing times: no frame rate")
    return float(1.0 / np.median(steps))


def held(poses: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Pose vectors (N, 32) with every invalid frame holding the last valid pose before it (the first valid one
    before that): for formats with no "missing" value (BVH)."""
    index = np.where(valid, np.arange(len(valid)), -1)
    index = np.maximum.accumulate(index)
    index[index < 0] = int(np.flatnonzero(valid)[0])
    return np.asarray(poses, dtype=float)[index]
