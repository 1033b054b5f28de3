"""The kinematic hand: pose vector, skeleton, forward kinematics, marker sites.

Palm frame (right hand): origin on the back of the hand where the optical
rigid body sits; +y toward the fingers, +z out of the back of the hand,
+x = y x z (toward the little finger). The left hand is the mirror image
x -> -x of the right in its own palm frame, which stays right-handed, so its
+x points toward the thumb. Finger angles keep their anatomical sense on both
hands: a left hand with the same 25 values is the exact mirror image of the
right hand. (Read as rotations about the left hand's own right-handed segment
axes, mirroring conjugates every joint rotation: flexion, about x, keeps its
sign; abduction about z and twist about y would change sign. The pose vector
stores the anatomical values, so under the mirror the 25 angles are unchanged
and only the palm position and orientation transform.)

Each finger is a chain of 3 segments (Leap Motion's proximal, intermediate,
distal bones; for the thumb: metacarpal, proximal, distal phalanx). Segment
frames: +y along the bone, +z dorsal, +x = y x z. The proximal joint has 3
DOF applied as intrinsic Z-X-Y rotations (abduction about +z, flexion about
-x, twist about +y); the two distal joints flex about -x. Positive flexion
curls the finger toward the palm.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.pose import FINGER_SLICE, FINGERS, N_FINGER_ANGLES, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, POSE_SIZE

# Approximate adult means after Buryanov & Kotiuk, "Proportions of hand
# segments", Int. J. Morphol. 28(3):755-758 (2010); thumb: metacarpal,
# proximal and distal phalanx.
DEFAULT_BONE_LENGTHS = np.array(
    [
        [0.046, 0.032, 0.023],  # thumb
        [0.040, 0.023, 0.016],  # index
        [0.045, 0.027, 0.018],  # middle
        [0.042, 0.026, 0.018],  # ring
        [0.033, 0.019, 0.016],  # little
    ]
)

# Joint centres of the proximal joints (MCP; thumb CMC) in the palm frame, m.
DEFAULT_FINGER_BASES = np.array(
    [
        [-0.020, -0.028, -0.020],
        [-0.022, 0.045, -0.012],
        [-0.003, 0.048, -0.012],
        [0.015, 0.044, -0.012],
        [0.031, 0.036, -0.012],
    ]
)

# Rest orientation of each proximal segment in the palm frame, intrinsic
# Z-X-Y degrees: fingers splay slightly; the thumb points forward and toward
# the thumb side, dips palmar and rolls so its nail faces sideways.
DEFAULT_REST_ZXY_DEG = np.array(
    [
        [40.0, -5.0, -50.0],
        [6.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [-6.0, 0.0, 0.0],
        [-14.0, 0.0, 0.0],
    ]
)

# Joint limits (degrees) for the 5 values of each finger, in FINGER_JOINTS
# order. Active ranges of motion after the AAOS reference values ("Joint
# Motion: Method of Measuring and Recording", 1965) and Hume et al., J. Hand
# Surg. 15A:240-243 (1990), rounded; twist is the small passive axial play.
DEFAULT_JOINT_LIMITS_DEG = np.array(
    [
        [[-20, 50], [-10, 60], [-20, 20], [-10, 60], [-15, 80]],  # thumb CMC, MCP, IP
        [[-20, 90], [-20, 20], [-10, 10], [0, 110], [-5, 80]],  # index
        [[-20, 90], [-15, 15], [-10, 10], [0, 110], [-5, 80]],  # middle
        [[-20, 90], [-15, 15], [-10, 10], [0, 110], [-5, 80]],  # ring
        [[-20, 90], [-20, 20], [-10, 10], [0, 110], [-5, 80]],  # little
    ],
    dtype=float,
).reshape(N_FINGER_ANGLES, 2)


@dataclass(frozen=True)
class MarkerSite:
    """Where a marker sits: a body segment, an offset and an axis in that segment's frame.

    Attributes:
        finger: index into FINGERS, or None for the palm.
        segment: 0, 1, 2 (proximal, intermediate, distal); ignored for the palm.
        offset: marker centre in the segment frame, m.
        axis: marker axis in the segment frame (normalised on use).
    """

    finger: int | None
    segment: int
    offset: tuple[float, float, float]
    axis: tuple[float, float, float]


def _fingertip_sites(bone_lengths: np.ndarray, mounting: str) -> list[MarkerSite]:
    """Markers 0-4 on the distal phalanges.

    ``"nail"`` (default): the marker stands on the nail, axis along the nail
    normal (+z of the distal segment). With the finger open the axis is
    vertical, along the mostly vertical excitation field, so it is seen
    strongly; it reaches the dead angle only when the distal segment has
    turned about 90 degrees in total. ``"along"``: the marker lies on the nail
    along the bone (+y), the natural taping, dark whenever the finger is flat.
    """
    sites = []
    for finger in range(len(FINGERS)):
        length = bone_lengths[finger, 2]
        if mounting == "nail":
            sites.append(MarkerSite(finger, 2, (0.0, 0.6 * length, 0.0135), (0.0, 0.0, 1.0)))
        elif mounting == "along":
            sites.append(MarkerSite(finger, 2, (0.0, 0.5 * length, 0.008), (0.0, 1.0, 0.0)))
        else:
            raise ValueError(f"unknown fingertip mounting {mounting!r}; expected 'nail' or 'along'")
    return sites


# Markers 5 and 6 on the back of the hand: 60 mm apart, each axis tilted
# 30 degrees from the back-of-hand normal in different directions, so that
# both see the vertical excitation and together fix the palm's 6 DOF.
DEFAULT_PALM_SITES = (
    MarkerSite(None, 0, (-0.020, -0.010, 0.0095), (-0.5, 0.0, 0.866)),
    MarkerSite(None, 0, (0.022, 0.030, 0.0095), (0.0, 0.5, 0.866)),
)


@dataclass(frozen=True)
class HandModel:
    """Skeleton, joint limits and marker sites of one hand.

    Attributes:
        side: "right" or "left" (the mirror image of the right).
        bone_lengths: (5, 3) m.
        finger_bases: (5, 3) proximal joint centres, palm frame, m (right hand).
        rest_zxy_deg: (5, 3) rest orientation of each proximal segment.
        joint_limits_deg: (25, 2) lower and upper limit of each finger angle.
        fingertip_mounting: "nail" or "along" (see :func:`_fingertip_sites`).
        palm_sites: the markers on the back of the hand.
        fingertip_sites: the five fingertip markers, overriding the sites
            that ``fingertip_mounting`` derives from the bone lengths (used to
            simulate a particular person's mounting; None = the default).
    """

    side: str = "right"
    bone_lengths: np.ndarray = field(default_factory=lambda: DEFAULT_BONE_LENGTHS.copy())
    finger_bases: np.ndarray = field(default_factory=lambda: DEFAULT_FINGER_BASES.copy())
    rest_zxy_deg: np.ndarray = field(default_factory=lambda: DEFAULT_REST_ZXY_DEG.copy())
    joint_limits_deg: np.ndarray = field(default_factory=lambda: DEFAULT_JOINT_LIMITS_DEG.copy())
    fingertip_mounting: str = "nail"
    palm_sites: tuple[MarkerSite, ...] = DEFAULT_PALM_SITES
    fingertip_sites: tuple[MarkerSite, ...] | None = None

    def __post_init__(self):
        if self.side not in ("right", "left"):
            raise ValueError(f"hand side must be 'right' or 'left', got {self.side!r}")

    @property
    def marker_sites(self) -> list[MarkerSite]:
        tips = self.fingertip_sites or _fingertip_sites(self.bone_lengths, self.fingertip_mounting)
        return list(tips) + list(self.palm_sites)

    @property
    def n_markers(self) -> int:
        return len(self.marker_sites)

    def clip_to_limits(self, finger_angles_deg: np.ndarray) -> np.ndarray:
        """Clip finger angles (..., 25) degrees to the joint limits."""
        return np.clip(finger_angles_deg, self.joint_limits_deg[:, 0], self.joint_limits_deg[:, 1])

    def segment_frames_local(self, finger_angles_deg: np.ndarray) -> tuple[np.ndarray, Rotation]:
        """Segment origins and orientations in the palm frame (right-hand geometry).

        Args:
            finger_angles_deg: (N, 25) degrees.
        Returns:
            origins (N, 5, 4, 3) m: proximal joint, two distal joints, tip;
            rotations: a Rotation of shape (N * 5 * 3,), index [(n * 5 + f) * 3 + s].
        """
        angles = np.radians(np.asarray(finger_angles_deg, dtype=float)).reshape(-1, 5, 5)
        n = angles.shape[0]
        rest = Rotation.from_euler("ZXY", np.radians(self.rest_zxy_deg))
        origins = np.empty((n, 5, 4, 3))
        quats = np.empty((n, 5, 3, 4))
        for f in range(5):  # five fingers, vectorised over frames
            flex, abd, twist, flex2, flex3 = (angles[:, f, k] for k in range(5))
            prox = rest[f] * Rotation.from_euler("ZXY", np.stack([abd, -flex, twist], axis=1))
            inter = prox * Rotation.from_euler("x", -flex2[:, None])
            dist = inter * Rotation.from_euler("x", -flex3[:, None])
            origins[:, f, 0] = self.finger_bases[f]
            for s, rot in enumerate((prox, inter, dist)):
                quats[:, f, s] = rot.as_quat()
                origins[:, f, s + 1] = origins[:, f, s] + rot.apply([0.0, self.bone_lengths[f, s], 0.0])
        return origins, Rotation.from_quat(quats.reshape(-1, 4))

    def _local_skeleton_and_markers(self, finger_angles_deg: np.ndarray):
        origins, rots = self.segment_frames_local(finger_angles_deg)
        n = origins.shape[0]
        sites = self.marker_sites
        pos = np.empty((n, len(sites), 3))
        ax = np.empty((n, len(sites), 3))
        rots = rots.as_quat().reshape(n, 5, 3, 4)
        for i, site in enumerate(sites):
            axis = np.asarray(site.axis, dtype=float) / np.linalg.norm(site.axis)
            if site.finger is None:
                pos[:, i] = site.offset
                ax[:, i] = axis
            else:
                rot = Rotation.from_quat(rots[:, site.finger, site.segment])
                pos[:, i] = origins[:, site.finger, site.segment] + rot.apply(site.offset)
                ax[:, i] = rot.apply(axis)
        if self.side == "left":
            mirror = np.array([-1.0, 1.0, 1.0])
            origins, pos, ax = origins * mirror, pos * mirror, ax * mirror
        return origins, pos, ax

    def forward(self, pose: np.ndarray) -> dict[str, np.ndarray]:
        """Forward kinematics of pose vectors (N, 32) into the array frame.

        Returns a dict with ``joints`` (N, 5, 4, 3) m (proximal joint, two
        distal joints, fingertip of each finger), ``palm`` (N, 3) m,
        ``marker_positions`` (N, M, 3) m and ``marker_axes`` (N, M, 3) unit.
        """
        pose = np.atleast_2d(np.asarray(pose, dtype=float))
        if pose.shape[-1] != POSE_SIZE:
            raise ValueError(f"pose vectors must have {POSE_SIZE} values, got shape {pose.shape}")
        palm_pos = pose[:, PALM_POSITION_SLICE]
        palm_rot = Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE])
        origins, pos, ax = self._local_skeleton_and_markers(pose[:, FINGER_SLICE])
        n = pose.shape[0]

        rot = palm_rot.as_matrix()

        def to_array(points, translate=True):
            out = np.einsum("nij,nkj->nki", rot, points.reshape(n, -1, 3))
            if translate:
                out = out + palm_pos[:, None, :]
            return out.reshape(points.shape)

        return {
            "joints": to_array(origins),
            "palm": palm_pos.copy(),
            "marker_positions": to_array(pos),
            "marker_axes": to_array(ax, translate=False),
        }

    def scaled(self, scale: float) -> "HandModel":
        """This hand ``scale`` times the default size: bones, joint centres and palm marker offsets (the fingertip
        sites follow the bone lengths); side and mounting kept."""
        base = HandModel(side=self.side, fingertip_mounting=self.fingertip_mounting)
        return HandModel(
            side=self.side,
            bone_lengths=base.bone_lengths * scale,
            finger_bases=base.finger_bases * scale,
            fingertip_mounting=self.fingertip_mounting,
            palm_sites=tuple(replace(s, offset=tuple(np.asarray(s.offset) * scale)) for s in base.palm_sites),
        )

    def marker_poses(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Marker positions (N, M, 3) m and unit axes (N, M, 3) for pose vectors (N, 32)."""
        out = self.forward(pose)
        return out["marker_positions"], out["marker_axes"]
