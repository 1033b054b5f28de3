"""The 8 symmetries of the square coil grid acting on recordings: the paper's proposed augmentation, made exact.

An element g = (quarters, mirror) maps array-frame points by x -> R_k M^m x:
first the mirror M: x -> -x (if ``mirror``), then a rotation by k * 90 degrees
about +z. Its action on a recording:

- **voltages**: coil channels are permuted by the grid permutation
  (``maghand.layout.grid_permutation``) with no sign change: every field
  involved is axisymmetric and the marker moment follows the excitation, so
  the flux m . b_j is invariant (tested in tests/test_physics.py).
- **palm position**: p -> S p, with S = R_k M^m.
- **palm orientation**: a rotation keeps the hand: R -> S R. A mirror turns a
  right hand into a left hand (and back): R -> S R P, with P = diag(-1, 1, 1)
  the mirror of the palm frame, because the left hand is defined as the
  right hand's mirror image in its own palm frame (maghand.forward.hand). S R P is a
  proper rotation.
- **finger angles**: unchanged. With maghand's definition of the left hand
  (anatomical angles: the same 25 values give the exact mirror image), the
  mirror keeps flexion, abduction and twist alike. (Angles written as
  right-hand-rule rotations about the left hand's own axes would instead flip
  abduction and twist; maghand does not use that convention.)
- the recording's ``hand`` attribute flips under a mirror.

tests/test_augment.py proves it against the simulator for all 8 elements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.io.recording import Recording
from maghand.layout import grid_permutation
from maghand.pose import PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, canonical_quaternions

MIRROR = np.diag([-1.0, 1.0, 1.0])
#: Entry edges: the hand comes in from this edge of the array (fingers pointing inward).
EDGES = {"-y": 0, "+x": 1, "+y": 2, "-x": 3}


@dataclass(frozen=True)
class Symmetry:
    """One element of the dihedral group D4 of the square grid."""

    quarters: int = 0
    mirror: bool = False

    def __post_init__(self):
        object.__setattr__(self, "quarters", self.quarters % 4)

    @property
    def matrix(self) -> np.ndarray:
        """S (3, 3) acting on array-frame points."""
        rot = Rotation.from_euler("z", 90 * self.quarters, degrees=True).as_matrix()
        return rot @ MIRROR if self.mirror else rot

    @property
    def name(self) -> str:
        return f"rot{90 * self.quarters}" + ("_mirror" if self.mirror else "")

    def compose(self, other: "Symmetry") -> "Symmetry":
        """self after other: R_a M^a R_b M^b = R_(a + (-1)^a b) M^(a xor b)."""
        sign = -1 if self.mirror else 1
        return Symmetry(self.quarters + sign * other.quarters, self.mirror != other.mirror)

    def inverse(self) -> "Symmetry":
        return self if self.mirror else Symmetry(-self.quarters, False)

    @property
    def permutation(self) -> np.ndarray:
        return grid_permutation(self.quarters, self.mirror)


GROUPS = {
    "none": [Symmetry()],
    "rotations": [Symmetry(k) for k in range(4)],
    "mirror": [Symmetry(0), Symmetry(0, True)],
    "d4": [Symmetry(k, m) for m in (False, True) for k in range(4)],
}


def condition(hand: str, edge: str) -> Symmetry:
    """The element that carries the paper's condition (right hand, -y edge) to ``hand`` entering from ``edge``."""
    if edge not in EDGES:
        raise ValueError(f"unknown entry edge {edge!r}; expected one of {list(EDGES)}")
    if hand not in ("right", "left"):
        raise ValueError(f"hand must be 'right' or 'left', got {hand!r}")
    return Symmetry(EDGES[edge], hand == "left")


def transform_voltages(voltages: np.ndarray, g: Symmetry) -> np.ndarray:
    """Voltages (..., 32) with coil channels carried by g: out[..., perm[k]] = in[..., k]."""
    out = np.empty_like(voltages)
    out[..., g.permutation] = voltages
    return out


def transform_pose(pose: np.ndarray, g: Symmetry) -> np.ndarray:
    """Pose vectors (N, 32) carried by g (rows with NaN, invalid ground truth, stay NaN)."""
    pose = np.array(pose, dtype=float, copy=True)
    ok = np.all(np.isfinite(pose), axis=1)
    s = g.matrix
    pose[ok, PALM_POSITION_SLICE] = pose[ok, PALM_POSITION_SLICE] @ s.T
    rot = Rotation.from_quat(pose[ok, PALM_QUATERNION_SLICE]).as_matrix()
    rot = s @ rot @ MIRROR if g.mirror else s @ rot
    pose[ok, PALM_QUATERNION_SLICE] = canonical_quaternions(Rotation.from_matrix(rot).as_quat())
    return pose


def flip_hand(hand: str, g: Symmetry) -> str:
    return {"right": "left", "left": "right"}[hand] if g.mirror else hand


def transform_recording(rec: Recording, g: Symmetry) -> Recording:
    """A recording carried by g: same length, dtypes and valid flags."""
    attrs = dict(rec.attrs)
    attrs["hand"] = flip_hand(rec.attrs.get("hand", "right"), g)
    attrs["augmentation"] = g.name
    return Recording(
        rec.time.copy(),
        transform_voltages(rec.voltages, g),
        transform_pose(rec.pose, g),
        rec.valid.copy(),
        None if rec.pose_true is None else transform_pose(rec.pose_true, g),
        attrs,
        dict(rec.extras),
    )  # finger angles, and so their raw Leap form, are unchanged by g


def augment_windows(windows: np.ndarray, targets: np.ndarray, group: str) -> tuple[np.ndarray, np.ndarray]:
    """Training windows (N, T, M, 32) and targets (N, 32) expanded by every element of ``group``."""
    if group not in GROUPS:
        raise ValueError(f"unknown augmentation {group!r}; expected one of {list(GROUPS)}")
    xs, ys = [], []
    for g in GROUPS[group]:
        xs.append(transform_voltages(windows, g))
        ys.append(transform_pose(targets, g))
    return np.concatenate(xs), np.concatenate(ys)


#: Quaternion hemisphere for training targets: q . HEMISPHERE >= 0. Unlike w >= 0, no nominal
#: orientation of the 8 conditions (yaw 0, 90, 180, 270 degrees) is near its boundary, so
#: targets stay continuous under augmentation; the exported model still outputs w >= 0.
HEMISPHERE = np.array([0.1, 0.2, 0.3, 1.0]) / np.linalg.norm([0.1, 0.2, 0.3, 1.0])


def align_hemisphere(quats: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) flipped into the half-space q . HEMISPHERE >= 0."""
    q = np.asarray(quats, dtype=float)
    return np.where((q @ HEMISPHERE)[..., None] < 0, -q, q)
