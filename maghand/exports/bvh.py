"""A recording's poses as BVH (Biovision Hierarchy): the hand model's skeleton and its joint rotations per frame.

The hierarchy is the kinematic hand of maghand.forward.hand: a root ``palm`` at the palm frame's origin with
position and rotation channels, and per finger a chain ``{finger}_proximal`` (at the MCP joint; the thumb's
CMC) -> ``{finger}_intermediate`` -> ``{finger}_distal`` -> End Site (the fingertip). Each joint's OFFSET is its
bone in the parent's frame (constant: the model's bones are rigid); each joint's rotation is its segment's
orientation relative to the parent segment, as three Euler angles in degrees, channel order ``Zrotation
Xrotation Yrotation`` (the BVH reading: the local rotation is Rz · Rx · Ry applied to column vectors, the
hand model's own intrinsic Z-X-Y convention). So a reader's forward kinematics, ``world = parent_world ·
T(offset) · R(channels)``, gives exactly the joint centres of ``HandModel.forward``.

Lengths are centimetres (the unit most BVH tools assume; Blender's importer scales them). A left hand is the
mirror image of the right (x -> -x in the palm frame): its offsets are mirrored and its rotations conjugated
by the mirror, so it is a proper right-handed skeleton a tool can retarget. BVH has no "missing" value: a frame
without a valid pose holds the last valid one (maghand.exports.held); the CSV and C3D exports keep the gaps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.exports import held
from maghand.forward.hand import HandModel
from maghand.io.outputs import write_text_atomically
from maghand.pose import FINGER_SLICE, FINGERS, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE

#: BVH lengths per metre.
UNITS_PER_M = 100.0
#: The Euler order of every rotation channel (scipy's intrinsic notation; BVH's "Zrotation Xrotation Yrotation").
EULER_ORDER = "ZXY"
SEGMENTS = ("proximal", "intermediate", "distal")
#: The mirror of the palm frame that makes a left hand of the right (maghand.forward.hand).
MIRROR = np.diag([-1.0, 1.0, 1.0])


def joint_names() -> list[str]:
    """The BVH joints in the order of their channels in a motion line: ``palm``, then each finger's three."""
    return ["palm"] + [f"{finger}_{segment}" for finger in FINGERS for segment in SEGMENTS]


def local_rotations(hand: HandModel, poses: np.ndarray) -> np.ndarray:
    """Each joint's rotation relative to its parent, (N, 16, 3, 3): the palm's in the array frame, then per finger
    the proximal segment's in the palm frame and each distal segment's in the one before it."""
    n = poses.shape[0]
    _, rotations = hand.segment_frames_local(poses[:, FINGER_SLICE])
    segment = rotations.as_matrix().reshape(n, 5, 3, 3, 3)  # frame, finger, segment: the right hand's geometry
    if hand.side == "left":  # the mirror conjugates each rotation: M R M is the left hand's proper rotation
        segment = MIRROR @ segment @ MIRROR
    local = np.empty((n, 16, 3, 3))
    local[:, 0] = Rotation.from_quat(poses[:, PALM_QUATERNION_SLICE]).as_matrix()
    parent = np.broadcast_to(np.eye(3), (n, 5, 3, 3))
    for s in range(3):  # relative to the segment before it (the palm for the proximal one)
        local[:, 1 + s : 16 : 3] = np.swapaxes(parent, -1, -2) @ segment[:, :, s]
        parent = segment[:, :, s]
    return local


def offsets_m(hand: HandModel) -> np.ndarray:
    """Each finger's OFFSETs, (5, 4, 3) m: the proximal joint in the palm frame, then each bone along its
    segment's +y (the last one the End Site at the fingertip)."""
    out = np.zeros((5, 4, 3))
    out[:, 0] = hand.finger_bases @ (MIRROR if hand.side == "left" else np.eye(3))
    out[:, 1:, 1] = hand.bone_lengths
    return out


def hierarchy(hand: HandModel) -> str:
    """The HIERARCHY section of the hand's skeleton."""
    offsets = offsets_m(hand) * UNITS_PER_M
    rotation = "Zrotation Xrotation Yrotation"
    lines = [
        "HIERARCHY",
        "ROOT palm",
        "{",
        "\tOFFSET 0.000000 0.000000 0.000000",
        f"\tCHANNELS 6 Xposition Yposition Zposition {rotation}",
    ]
    for f, finger in enumerate(FINGERS):
        for s, segment in enumerate(SEGMENTS):
            indent = "\t" * (s + 1)
            lines += [
                f"{indent}JOINT {finger}_{segment}",
                f"{indent}{{",
                f"{indent}\tOFFSET " + " ".join(f"{v:.6f}" for v in offsets[f, s]),
                f"{indent}\tCHANNELS 3 {rotation}",
            ]
        indent = "\t" * 4
        lines += [
            f"{indent}End Site",
            f"{indent}{{",
            f"{indent}\tOFFSET " + " ".join(f"{v:.6f}" for v in offsets[f, 3]),
            f"{indent}}}",
        ]
        lines += ["\t" * s + "}" for s in range(3, 0, -1)]
    lines.append("}")
    return "\n".join(lines)


def euler_zxy_deg(matrices: np.ndarray) -> np.ndarray:
    """Euler angles (..., 3) degrees (Z, X, Y) of rotation matrices (..., 3, 3) with R = Rz · Rx · Ry.

    Closed form: sin x = R[2,1], and z, y from the rest of the row and column (atan2, so full range). At gimbal
    lock (x = ±90°, a finger flexed at a right angle) z and y turn about one axis; y is set to 0 and z takes the
    whole turn, a decomposition that gives the same matrix (scipy's as_euler does the same but warns each time)."""
    r = np.asarray(matrices, dtype=float)
    cos_x = np.hypot(r[..., 2, 0], r[..., 2, 2])
    x = np.arctan2(r[..., 2, 1], cos_x)
    locked = cos_x < 1e-9
    z = np.where(locked, np.arctan2(r[..., 1, 0], r[..., 0, 0]), np.arctan2(-r[..., 0, 1], r[..., 1, 1]))
    y = np.where(locked, 0.0, np.arctan2(-r[..., 2, 0], r[..., 2, 2]))
    return np.degrees(np.stack([z, x, y], axis=-1))


def motion(hand: HandModel, poses: np.ndarray, frame_time_s: float) -> str:
    """The MOTION section: one line per frame, the palm's position (cm) and every joint's Euler angles (degrees)."""
    local = local_rotations(hand, poses)
    euler = euler_zxy_deg(local).reshape(len(poses), -1)
    values = np.hstack([poses[:, PALM_POSITION_SLICE] * UNITS_PER_M, euler])
    rows = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in values)
    return f"MOTION\nFrames: {len(poses)}\nFrame Time: {frame_time_s:.8f}\n{rows}"


def write_bvh(path: str | Path, poses: np.ndarray, valid: np.ndarray, hand: HandModel, frame_time_s: float) -> Path:
    """Write pose vectors (N, 32) of ``hand`` as a BVH file, one frame each ``frame_time_s`` s, under a temporary
    name renamed into place; frames that are not ``valid`` (N,) hold the last valid pose."""
    poses = held(poses, valid)
    return write_text_atomically(path, hierarchy(hand) + "\n" + motion(hand, poses, frame_time_s) + "\n")
