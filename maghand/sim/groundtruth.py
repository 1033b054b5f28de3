"""What the optical ground-truth systems would have recorded of a true pose.

OptiTrack (palm rigid body): sub-millimetre position noise, a fraction of a
degree of rotation noise, and dropouts in bursts when its markers are
occluded (the paper left those frames out of training). Leap Motion (finger
angles): a few degrees of temporally correlated noise. Both are configurable;
the defaults are typical published figures for a well set-up lab (OptiTrack
Motive: well under 1 mm; Leap Motion: a few degrees per joint angle).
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
    """

    position_std_m: float = 0.0002
    rotation_std_deg: float = 0.1
    finger_std_deg: float = 2.0
    finger_noise_timescale_frames: float = 2.0
    dropout_fraction: float = 0.03
    dropout_mean_frames: float = 6.0

    def to_dict(self) -> dict:
        return asdict(self)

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
