"""The simulated world the three emulators observe: one hand motion, as a function of time.

Every emulator process builds the same :class:`World` from the same
protocol, duration and seed, and samples it at its own instants (IM3D at
30+ Hz, OptiTrack at ~120 Hz, Leap at ~110 Hz), measured from a common start
instant on this host's monotonic clock (``--start-at``). Motion is generated
at ``MOTION_RATE_HZ`` and read between samples with cubic splines (positions,
angles) and scipy's Slerp (palm orientation) — a different interpolant from
the recorder's linear one, so a test of the recorder against the world is
not a test of one formula against itself.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, POSE_SIZE, canonical_quaternions
from maghand.forward.hand import HandModel
from maghand.sim.motion import generate

MOTION_RATE_HZ = 240.0


class World:
    """True hand pose at any time of a simulated session (right or left hand, paper or free motion).

    Args:
        protocol: "paper" or "free" (maghand.sim.motion).
        duration_s: session length, s (poses after it hold the last one).
        seed: motion seed.
        hand: "right" or "left" (the left hand is the mirror image of the right one's motion).
    """

    def __init__(self, protocol: str = "paper", duration_s: float = 20.0, seed: int = 0, hand: str = "right"):
        from maghand.sim.symmetry import condition, transform_pose

        self.protocol, self.duration_s, self.seed, self.side = protocol, duration_s, seed, hand
        n = int(np.ceil(duration_s * MOTION_RATE_HZ)) + 2
        pose = generate(protocol, n, np.random.default_rng(seed), HandModel("right"), MOTION_RATE_HZ)
        g = condition(hand, "-y")
        if g.mirror or g.quarters:
            pose = transform_pose(pose, g)
        self.hand = HandModel(hand)
        self.times = np.arange(n) / MOTION_RATE_HZ
        self._position = CubicSpline(self.times, pose[:, PALM_POSITION_SLICE])
        self._fingers = CubicSpline(self.times, pose[:, FINGER_SLICE])
        self._rotation = Slerp(self.times, Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE]))

    def pose(self, t_s: np.ndarray) -> np.ndarray:
        """True pose vectors (N, 32) at session times ``t_s`` (N,) s."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=float)), 0.0, self.times[-1])
        out = np.empty((t.size, POSE_SIZE))
        out[:, PALM_POSITION_SLICE] = self._position(t)
        out[:, PALM_QUATERNION_SLICE] = canonical_quaternions(self._rotation(t).as_quat())
        out[:, FINGER_SLICE] = self._fingers(t)
        return out
