"""Pose parameters for fitting: the 32-value pose vector as 31 free parameters, and batched Jacobians.

Parameters: palm position (3, m), a small rotation vector (3, rad) applied on
the left of a reference palm orientation, and the 25 finger angles (degrees).
The reference is re-centred on every fit, so the rotation vector stays small.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.pose import (
    FINGER_SLICE,
    PALM_POSITION_SLICE,
    PALM_QUATERNION_SLICE,
    PARAM_FINGER_SLICE,
    PARAM_ROTATION_SLICE,
    POSE_SIZE,
    canonical_quaternions,
)

#: Finite-difference steps of the parameters: 1 um, 1e-5 rad, 1e-3 degrees.
STEPS = np.r_[np.full(3, 1e-6), np.full(3, 1e-5), np.full(25, 1e-3)]


def params_to_pose(params: np.ndarray, reference: Rotation) -> np.ndarray:
    """Pose vectors (K, 32) from parameters (K, 31) about one reference palm orientation."""
    params = np.atleast_2d(params)
    pose = np.empty((params.shape[0], POSE_SIZE))
    pose[:, PALM_POSITION_SLICE] = params[:, PALM_POSITION_SLICE]
    pose[:, PALM_QUATERNION_SLICE] = canonical_quaternions(
        (Rotation.from_rotvec(params[:, PARAM_ROTATION_SLICE]) * reference).as_quat()
    )
    pose[:, FINGER_SLICE] = params[:, PARAM_FINGER_SLICE]
    return pose


def pose_to_params(pose: np.ndarray) -> tuple[np.ndarray, Rotation]:
    """Parameters (31,) of one pose vector (32,), with its own orientation as the reference."""
    return np.r_[pose[PALM_POSITION_SLICE], np.zeros(3), pose[FINGER_SLICE]], Rotation.from_quat(
        pose[PALM_QUATERNION_SLICE]
    )


def central_jacobian(batch_fun, params: np.ndarray, steps: np.ndarray = STEPS) -> np.ndarray:
    """Jacobian (R, P) of batch_fun at params (P,) by central differences, in ONE batched call.

    ``batch_fun`` maps (K, P) parameter rows to (K, R) outputs; evaluating the
    2P shifted points together keeps it vectorised (kinematics and fields are).
    """
    shifts = np.diag(steps)
    rows = np.concatenate([params + shifts, params - shifts])
    out = batch_fun(rows)
    p = len(params)
    return ((out[:p] - out[p:]) / (2 * steps[:, None])).T
