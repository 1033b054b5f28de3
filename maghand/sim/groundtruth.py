"""What the optical ground-truth systems would have recorded of a true pose.

OptiTrack (palm rigid body): sub-millimetre position noise, a fraction of a
degree of rotation noise, and dropouts in bursts when its markers are
occluded (the paper left those frames out of training). Leap Motion (finger
angles): a few degrees of temporally correlated noise. Both are configurable;
the defaults are typical published figures for a well set-up lab (OptiTrack
Motive: well under 1 mm; Leap Motion: a few degrees per joint angle).

Occlusion (``occlusion``, off by default so the paper's sessions stay as
they were): each camera sees a point if the straight line to it misses every
occluder, here the held objects (spheres in the palm frame) and the palm itself
(a disc in the palm plane: curled fingertips hide behind it). Leap Motion
loses a finger whose tip it cannot see; OptiTrack loses the palm's rigid body
when fewer than three of its markers are seen by at least two cameras. A
frame either system loses is invalid, as in the paper (such frames were left
out); which fingers and which frames were lost is recorded as extras.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.angles import wrap_degrees
from maghand.pose import (
    FINGER_SLICE,
    N_FINGER_ANGLES,
    PALM_POSITION_SLICE,
    PALM_QUATERNION_SLICE,
    canonical_quaternions,
)
from maghand.sim.motion import smooth_noise

#: The OptiTrack rigid body's markers on the back of the hand, palm frame, m (4 reflective balls on a plate).
RIGID_BODY_MARKERS_M = np.array(
    [[-0.030, -0.020, 0.025], [0.030, -0.020, 0.025], [-0.020, 0.030, 0.025], [0.025, 0.025, 0.030]]
)


@dataclass(frozen=True)
class GroundTruthModel:
    """Noise and dropout of the optical ground truth.

    Attributes:
        position_std_m: OptiTrack palm position noise per axis, m.
        rotation_std_deg: OptiTrack palm rotation noise per axis, degrees.
        finger_std_deg: Leap Motion finger-angle noise, degrees.
        finger_noise_timescale_frames: correlation time of the Leap noise, frames.
        dropout_fraction: long-run fraction of frames the optical system loses.
        dropout_mean_frames: mean length of a dropout burst, frames.
        occlusion: whether lines of sight are traced (the module docstring).
        leap_position_m: the Leap Motion sensor, array frame, m (above the hand, looking down).
        optitrack_cameras_m: the OptiTrack cameras, array frame, m.
        palm_disc_radius_m: radius of the palm's occluding disc, m.
    """

    position_std_m: float = 0.0002
    rotation_std_deg: float = 0.1
    finger_std_deg: float = 2.0
    finger_noise_timescale_frames: float = 2.0
    dropout_fraction: float = 0.03
    dropout_mean_frames: float = 6.0
    occlusion: bool = False
    leap_position_m: tuple[float, float, float] = (0.0, -0.20, 0.50)
    optitrack_cameras_m: tuple[tuple[float, float, float], ...] = (
        (1.2, 1.2, 1.8),
        (-1.2, 1.2, 1.8),
        (1.2, -1.2, 1.8),
        (-1.2, -1.2, 1.8),
    )
    palm_disc_radius_m: float = 0.040

    def to_dict(self) -> dict:
        return asdict(self)

    def occlusion_losses(self, hand, pose_true: np.ndarray, objects=()) -> tuple[np.ndarray, np.ndarray]:
        """Fingers Leap Motion cannot see (N, 5) bool and frames OptiTrack loses the palm (N,) bool."""
        from maghand.sim.objects import Sphere, object_from_dict

        pose_true = np.atleast_2d(pose_true)
        rot = Rotation.from_quat(pose_true[:, PALM_QUATERNION_SLICE]).as_matrix()
        palm = pose_true[:, PALM_POSITION_SLICE]
        spheres = [o for o in map(object_from_dict, objects) if isinstance(o, Sphere) and o.anchor == "palm"]
        centres = [palm + np.einsum("nij,j->ni", rot, np.asarray(o.position_m, float)) for o in spheres]

        def hidden(points: np.ndarray, camera) -> np.ndarray:
            """(N, K) points hidden from one camera (array frame, m) by a held sphere or the palm disc."""
            camera = np.asarray(camera, dtype=float)
            seg = points - camera  # camera -> point
            blocked = np.zeros(points.shape[:2], dtype=bool)
            for centre, obj in zip(centres, spheres):
                t = np.clip(
                    np.einsum("nkc,nkc->nk", centre[:, None] - camera, seg) / np.einsum("nkc,nkc->nk", seg, seg),
                    0.0,
                    1.0,
                )
                closest = camera + t[..., None] * seg
                blocked |= np.linalg.norm(closest - centre[:, None], axis=-1) < obj.radius_m
            normal = rot[:, :, 2]  # palm-frame z: the back of the hand
            height_cam = np.einsum("nc,nc->n", camera - palm, normal)[:, None]
            height_pt = np.einsum("nkc,nc->nk", points - palm[:, None], normal)
            crosses = height_cam * height_pt < 0  # the point is on the far side of the palm
            t = height_cam / np.where(crosses, height_cam - height_pt, 1.0)
            hit = camera + t[..., None] * seg
            blocked |= crosses & (np.linalg.norm(hit - palm[:, None], axis=-1) < self.palm_disc_radius_m)
            return blocked

        tips = hand.forward(pose_true)["joints"][:, :, 3]  # (N, 5, 3)
        leap_hidden = hidden(tips, self.leap_position_m)
        body = palm[:, None] + np.einsum("nij,kj->nki", rot, RIGID_BODY_MARKERS_M)
        seen_by = sum((~hidden(body, camera)).astype(int) for camera in self.optitrack_cameras_m)
        optitrack_lost = np.sum(seen_by >= 2, axis=1) < 3
        return leap_hidden, optitrack_lost

    def dropouts(self, n_frames: int, rng: np.random.Generator) -> np.ndarray:
        """Valid flags (n_frames,) from a two-state (Gilbert) Markov chain of bursty losses."""
        if self.dropout_fraction <= 0:
            return np.ones(n_frames, dtype=bool)
        p_recover = 1.0 / self.dropout_mean_frames
        p_lose = p_recover * self.dropout_fraction / (1 - self.dropout_fraction)
        draws = rng.random(n_frames)
        valid = np.empty(n_frames, dtype=bool)
        state = draws[0] >= self.dropout_fraction
        for k in range(n_frames):  # a Markov chain is sequential by nature
            if k:
                state = draws[k] >= p_lose if state else draws[k] < p_recover
            valid[k] = state
        return valid

    def observe(self, pose_true: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Recorded pose (N, 32), NaN where the frame is invalid, and valid flags (N,)."""
        n = pose_true.shape[0]
        pose = np.array(pose_true, dtype=float)
        pose[:, PALM_POSITION_SLICE] += self.position_std_m * rng.standard_normal((n, 3))
        jitter = Rotation.from_rotvec(np.radians(self.rotation_std_deg) * rng.standard_normal((n, 3)))
        rotated = jitter * Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE])
        pose[:, PALM_QUATERNION_SLICE] = canonical_quaternions(rotated.as_quat())
        noise = smooth_noise(rng, n, N_FINGER_ANGLES, self.finger_noise_timescale_frames)
        pose[:, FINGER_SLICE] = wrap_degrees(pose[:, FINGER_SLICE] + self.finger_std_deg * noise)
        valid = self.dropouts(n, rng)
        pose[~valid] = np.nan
        return pose, valid
