"""A recording's poses as C3D points: the 7 markers and the hand's joint centres per frame (ezc3d).

Points are in millimetres (C3D's usual unit, ``POINT:UNITS``) in the array frame; labels are maghand.pose's
``MARKER_NAMES`` then ``palm`` and ``JOINT_POINT_NAMES``. A frame without a valid pose has every point's
residual set to -1, C3D's mark of a point not seen (readers show a gap). The group ``MAGHAND`` holds the hand's
side and the pose source.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maghand.forward.hand import HandModel
from maghand.io.outputs import OutputWriteError, replaced_atomically
from maghand.pose import JOINT_POINT_NAMES, MARKER_NAMES

MM_PER_M = 1000.0


def point_labels() -> list[str]:
    """Labels of the C3D points, in order: the markers, the palm origin, the joint centres."""
    return list(MARKER_NAMES) + ["palm"] + list(JOINT_POINT_NAMES)


def hand_points_m(hand: HandModel, poses: np.ndarray) -> np.ndarray:
    """Positions (N, 28, 3) m in the array frame of the points of :func:`point_labels` for poses (N, 32)."""
    out = hand.forward(poses)
    n = poses.shape[0]
    return np.concatenate([out["marker_positions"], out["palm"][:, None], out["joints"].reshape(n, -1, 3)], axis=1)


def write_c3d(
    path: str | Path, poses: np.ndarray, valid: np.ndarray, hand: HandModel, rate_hz: float, source: str = "pose"
) -> Path:
    """Write pose vectors (N, 32) of ``hand`` as a C3D file at ``rate_hz`` frames/s under a temporary name
    renamed into place; invalid frames (``valid`` false) are written as unseen points."""
    import ezc3d

    valid = np.asarray(valid, bool)
    safe = np.where(valid[:, None], np.asarray(poses, dtype=float), _REST_POSE)  # kinematics of a finite pose
    points = hand_points_m(hand, safe) * MM_PER_M  # (N, P, 3)
    n, p = points.shape[:2]
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [float(rate_hz)]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(point_labels())
    c3d["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.ones((4, p, n))
    data[:3] = np.transpose(points, (2, 1, 0))
    c3d["data"]["points"] = data
    residuals = np.where(valid[None, None, :], 0.0, -1.0) * np.ones((1, p, 1))
    c3d["data"]["meta_points"]["residuals"] = residuals
    c3d.add_parameter("MAGHAND", "HAND", hand.side)
    c3d.add_parameter("MAGHAND", "POSE_SOURCE", source)
    with replaced_atomically(path, verify=lambda partial: check_c3d_size(partial, n, p)) as partial:
        c3d.write(str(partial))  # ezc3d ignores write errors: the size is checked before the rename
    return Path(path)


#: Bytes of a C3D block; the header's word 9 (bytes 16-17) is the 1-based block where the point data start.
C3D_BLOCK = 512


def check_c3d_size(path: Path, frames: int, points: int) -> None:
    """Raise OutputWriteError unless the C3D file at ``path`` holds its header, parameters and all ``frames``
    frames of ``points`` float points (x, y, z, residual: 16 bytes each): a full disk leaves it short, and a
    short C3D file crashes readers."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        header = f.read(18)
    data_start = int.from_bytes(header[16:18], "little") if len(header) == 18 else 0
    expected = (data_start - 1) * C3D_BLOCK + frames * points * 16
    if data_start < 2 or size < expected:
        raise OutputWriteError(f"the C3D writer stopped short ({size} bytes of {expected}): is the disk full?")


#: A finite pose (the hand flat 0.1 m above the array) computed for invalid frames, whose points are then marked
#: unseen: forward kinematics of NaN would raise in scipy.
_REST_POSE = np.r_[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, np.zeros(25)]
