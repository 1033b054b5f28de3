"""The pose vector: its 32 names, the slices of its parts, and the quaternion convention.

One place for the contract every part shares (recordings, models, the live
output): palm position x, y, z in m (array frame), palm quaternion x, y, z, w
(scalar last, w >= 0), then 25 finger angles in degrees, 5 per finger.
"""

from __future__ import annotations

import numpy as np

FINGERS = ("thumb", "index", "middle", "ring", "little")
FINGER_JOINTS = (
    "proximal_flexion",
    "proximal_abduction",
    "proximal_twist",
    "intermediate_flexion",
    "distal_flexion",
)
PALM_NAMES: tuple[str, ...] = ("palm_x", "palm_y", "palm_z", "palm_qx", "palm_qy", "palm_qz", "palm_qw")
FINGER_NAMES = tuple(f"{finger}_{joint}" for finger in FINGERS for joint in FINGER_JOINTS)
#: The 32 names of the pose vector, in order (palm 0-6, fingers 7-31; docs/recording-format.md).
POSE_NAMES = PALM_NAMES + FINGER_NAMES
POSE_SIZE = len(POSE_NAMES)
JOINTS_PER_FINGER = len(FINGER_JOINTS)
N_FINGER_ANGLES = len(FINGER_NAMES)
#: Index of the first finger angle; finger f's angles are FINGER_START + JOINTS_PER_FINGER * f + (0..4).
FINGER_START = len(PALM_NAMES)
PALM_SLICE = slice(0, FINGER_START)
PALM_POSITION_SLICE = slice(0, 3)
PALM_QUATERNION_SLICE = slice(3, FINGER_START)
FINGER_SLICE = slice(FINGER_START, POSE_SIZE)

#: The fit parameters of a pose (maghand.classical, maghand.forward.kernels): palm position (3, m), a rotation
#: vector applied on the left of the pose's own palm orientation (3, rad; the Jacobian is taken at zero), the 25
#: finger angles (degrees, the pose's own). The palm position is PALM_POSITION_SLICE of both vectors.
N_PARAMS = POSE_SIZE - 1
PARAM_FINGER_START = FINGER_START - 1
PARAM_PALM_SLICE = slice(0, PARAM_FINGER_START)
PARAM_ROTATION_SLICE = slice(3, PARAM_FINGER_START)
PARAM_FINGER_SLICE = slice(PARAM_FINGER_START, N_PARAMS)

#: The joint centres of each finger that forward kinematics gives (maghand.forward.hand.HandModel.forward's
#: ``joints``, (N, 5, 4, 3)): the proximal joint (MCP; the thumb's CMC), the two distal joints, the fingertip.
FINGER_POINTS = ("proximal_joint", "intermediate_joint", "distal_joint", "tip")
JOINT_POINT_NAMES = tuple(f"{finger}_{point}" for finger in FINGERS for point in FINGER_POINTS)
#: The 7 markers in channel order: one on each fingertip's nail, two on the back of the hand.
MARKER_NAMES = tuple(f"{finger}_marker" for finger in FINGERS) + ("palm_marker_a", "palm_marker_b")


def canonical_quaternions(quats: np.ndarray) -> np.ndarray:
    """Normalise quaternions (..., 4) xyzw and put them in the hemisphere w >= 0, in float64 whatever the input."""
    q = np.asarray(quats, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)  # w, the last component, kept as an axis to broadcast
