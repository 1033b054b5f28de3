"""A recording's poses in the formats of the tools people use: BVH (animation: Blender, MotionBuilder, Unity),
CSV (any table tool; pandas) and C3D (biomechanics: Visual3D, OpenSim, Mokka; ezc3d).

Each writer takes pose vectors (N, 32) in the pose contract (maghand.pose: palm position m in the array frame,
quaternion xyzw, 25 finger angles in degrees) and the hand they belong to, and writes a new file under a
temporary name renamed into place. ``maghand export`` is the command (maghand.cli.export).
"""

from __future__ import annotations

import logging

import numpy as np

from maghand.errors import MaghandError

from maghand.io.recording import Recording, hand_index
from maghand.pose import POSE_SIZE

log = logging.getLogger(__name__)

SOURCES = ("pose", "estimate")


class ExportError(MaghandError, ValueError):
    """A recording that cannot be exported as asked; the message names the recording and why."""


def poses_of(
    rec: Recording, source: str | None = None, name: str = "recording", verb: str = "export", hand: str | None = None
) -> tuple[np.ndarray, np.ndarray, str]:
    """The pose vectors (N, 32), their validity (N,) and the source that a command ``verb``s: the recording's
    ``pose`` (ground truth, or what ``maghand estimate`` wrote) or, with ``source="estimate"``, the adapter's
    ``extras/estimate`` (the 32 values of ``hand`` in a two-hand recording, maghand.io.recording.hand_index, by
    default the first; valid where ``extras/estimate_valid`` says so, if recorded, and finite). ``source=None``: the pose, or the estimate where no frame has a valid pose (a recording of
    ``maghand live --record``). A frame is valid where its pose is valid and finite."""
    has_estimate = "estimate" in rec.extras
    if source is None:
        source = "pose" if _finite_valid(rec.pose, rec.valid).any() or not has_estimate else "estimate"
        if source == "estimate":
            log.info(f"{name}: no frame has a valid pose (a recording of maghand live): the adapter's estimate")
    if source == "pose":
        poses, valid = rec.pose, rec.valid
    elif source == "estimate":
        if not has_estimate:
            raise ExportError(
                f"{name}: no extras/estimate (a recording of maghand live --record or maghand "
                "estimate has one); use --source pose"
            )
        k = hand_index(rec, hand, name)
        poses = np.asarray(rec.extras["estimate"], dtype=float)[:, k * POSE_SIZE : (k + 1) * POSE_SIZE]
        valid = np.ones(rec.n_frames, bool)
        if "estimate_valid" in rec.extras:
            flags = np.asarray(rec.extras["estimate_valid"])
            valid = flags.reshape(rec.n_frames, -1)[:, k] > 0
    else:
        raise ExportError(f"unknown pose source {source!r}; expected one of {SOURCES}")
    valid = _finite_valid(poses, valid)
    if not valid.any():
        hint = (
            "; the recording has the adapter's estimate: give --source estimate"
            if has_estimate and source != "estimate"
            else ""
        )
        raise ExportError(f"{name}: no frame has a valid {source} to {verb}{hint}")
    return poses, valid, source


def _finite_valid(poses: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.asarray(valid, bool) & np.all(np.isfinite(poses), axis=1)


def held(poses: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Pose vectors (N, 32) with every invalid frame holding the last valid pose before it (the first valid one
    before that): for formats with no "missing" value (BVH)."""
    index = np.where(valid, np.arange(len(valid)), -1)
    index = np.maximum.accumulate(index)
    index[index < 0] = int(np.flatnonzero(valid)[0])
    return np.asarray(poses, dtype=float)[index]
