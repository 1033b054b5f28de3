"""Motion protocols: seeded, smooth pose sequences (N, 32) within joint limits.

``paper``: the paper's training motion. The hand has entered over the array
from the -y edge (fingers toward +y) and holds still with a few mm and degrees
of natural drift, while the fingers open and close at natural, varying
speeds. The back of the hand is 120 mm above the array, not the digest's
"about 100 mm": a half-closed middle finger points straight down and reaches
about 90 mm below the back of the hand, so at 100 mm it would touch the array.

Both protocols keep every joint and marker at least ``FLOOR_M`` above the
array plane (the cover over the coils), lifting the palm smoothly where the
fingers would go lower.

``free``: independent finger motion and palm translation and rotation through
the working volume, for harder evaluations.

``general``: what a hand may do over the array, for the generalist model:
the palm anywhere in the working volume at any yaw and up to 45 degrees of
pitch and roll, fingers anywhere within their limits (a blend of the grasp
synergy and independent motion), slow and fast (palm up to 1 m/s), with
pauses; every timescale and blend drawn per session from the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d
from scipy.spatial.transform import Rotation
from scipy.special import ndtr

from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, POSE_SIZE, canonical_quaternions
from maghand.forward.hand import HandModel

PROTOCOLS = ("paper", "free", "general", "calibration")
#: Lowest height (m) a joint or marker may reach: the cover plate over the coils.
FLOOR_M = 0.015


def smooth_noise(rng: np.random.Generator, n_frames: int, n_channels: int, timescale_frames: float) -> np.ndarray:
    """Gaussian-filtered white noise (n_frames, n_channels) with unit standard deviation in expectation.

    Filtering white noise with a Gaussian of ``timescale_frames`` (frames)
    gives a smooth, stationary random process (scipy does the filtering). It
    is scaled by the filter's own gain, sqrt(sum of squared kernel weights),
    not by the sample's standard deviation, so a short session is a short
    stretch of the same process rather than one blown up to unit variance.
    """
    pad = int(4 * timescale_frames) + 1
    white = rng.standard_normal((n_frames + 2 * pad, n_channels))
    smooth = gaussian_filter1d(white, timescale_frames, axis=0, mode="wrap")[pad:-pad]
    impulse = np.zeros(2 * pad + 1)
    impulse[pad] = 1.0
    gain = np.sqrt(np.sum(gaussian_filter1d(impulse, timescale_frames, mode="constant") ** 2))
    return smooth / gain


@dataclass(frozen=True)
class PaperMotion:
    """Parameters of the ``paper`` protocol (SI units; angles in degrees).

    Attributes:
        palm_position: mean palm position in the array frame, m.
        position_drift: standard deviation of palm drift per axis, m.
        rotation_drift_deg: standard deviation of palm rotation drift per axis, degrees.
        drift_timescale_s: correlation time of the drift, s.
        period_range_s: range of one open-close cycle, s.
        finger_noise_deg: individual finger variation around the shared grip, degrees.
    """

    palm_position: tuple[float, float, float] = (0.0, -0.030, 0.120)
    position_drift: float = 0.003
    rotation_drift_deg: float = 2.0
    drift_timescale_s: float = 1.5
    period_range_s: tuple[float, float] = (1.2, 4.0)
    finger_noise_deg: float = 4.0


# Finger angles (degrees, the 25 of the pose vector) of the open and the
# closed hand of the paper's grasping motion.
OPEN_HAND_DEG = np.array(
    [[0, 10, 0, 5, 5], [5, 3, 0, 5, 3], [5, 0, 0, 5, 3], [5, -3, 0, 5, 3], [5, -6, 0, 5, 3]], dtype=float
).ravel()
CLOSED_HAND_DEG = np.array(
    [[25, 20, 5, 35, 35], [75, 0, 0, 90, 55], [80, 0, 0, 95, 55], [80, 0, 0, 95, 55], [80, 0, 0, 90, 50]],
    dtype=float,
).ravel()


def _palm_drift(rng, n, rate, base_position, position_std, rotation_std_deg, timescale_s):
    position = np.asarray(base_position) + position_std * smooth_noise(rng, n, 3, timescale_s * rate)
    rotvec = np.radians(rotation_std_deg) * smooth_noise(rng, n, 3, timescale_s * rate)
    return position, Rotation.from_rotvec(rotvec)


def paper_motion(
    n_frames: int, rng: np.random.Generator, hand: HandModel, rate_hz: float = 30.0, params: PaperMotion = PaperMotion()
) -> np.ndarray:
    """Pose vectors (n_frames, 32) of the paper's open-and-close motion at ``rate_hz``."""
    pose = np.zeros((n_frames, POSE_SIZE))
    position, rotation = _palm_drift(
        rng,
        n_frames,
        rate_hz,
        params.palm_position,
        params.position_drift,
        params.rotation_drift_deg,
        params.drift_timescale_s,
    )
    pose[:, PALM_POSITION_SLICE] = position
    pose[:, PALM_QUATERNION_SLICE] = canonical_quaternions(rotation.as_quat())

    # Cycle period wanders smoothly and log-uniformly through its range.
    lo, hi = np.log(params.period_range_s)
    wander = 0.5 * (1 + np.tanh(smooth_noise(rng, n_frames, 1, 2.0 * rate_hz)[:, 0]))
    period = np.exp(lo + (hi - lo) * wander)
    phase = rng.uniform(0, 2 * np.pi) + np.cumsum(2 * np.pi / (period * rate_hz))
    depth = 0.7 + 0.3 * 0.5 * (1 + np.tanh(smooth_noise(rng, n_frames, 1, 3.0 * rate_hz)[:, 0]))
    # Grip 0 (open) ... depth (closed); each finger lags or leads the shared grip a little and varies on its own.
    lag = rng.uniform(-0.15, 0.15, size=5)
    finger_grip = np.clip(
        np.stack([depth * 0.5 * (1 - np.cos(phase - lag_k)) for lag_k in lag], axis=1), 0.0, 1.0
    ).repeat(5, axis=1)
    angles = OPEN_HAND_DEG + finger_grip * (CLOSED_HAND_DEG - OPEN_HAND_DEG)
    angles += params.finger_noise_deg * smooth_noise(rng, n_frames, 25, 0.5 * rate_hz)
    pose[:, FINGER_SLICE] = hand.clip_to_limits(angles)
    return pose


@dataclass(frozen=True)
class FreeMotion:
    """Parameters of the ``free`` protocol (SI units; angles in degrees).

    Attributes:
        center: centre of the working volume, m.
        half_extent: half size of the volume the palm moves through, m.
        rotation_deg: standard deviation of roll, pitch, yaw of the palm, degrees.
        palm_timescale_s, finger_timescale_s: correlation times, s.
    """

    center: tuple[float, float, float] = (0.0, -0.020, 0.140)
    half_extent: tuple[float, float, float] = (0.050, 0.040, 0.030)
    rotation_deg: tuple[float, float, float] = (15.0, 15.0, 25.0)
    palm_timescale_s: float = 1.0
    finger_timescale_s: float = 0.5


#: The ``calibration`` protocol: free motion with the palm tilted twice as far, lower and over a wider area -- what a
#: guided calibration asks for where the free protocol leaves the palm markers' gains undetermined
#: (maghand.classical.coverage.PALM_MOTION).
CALIBRATION_MOTION = FreeMotion(
    center=(0.0, -0.020, 0.130), half_extent=(0.080, 0.070, 0.040), rotation_deg=(30, 30, 25)
)


def free_motion(
    n_frames: int, rng: np.random.Generator, hand: HandModel, rate_hz: float = 30.0, params: FreeMotion = FreeMotion()
) -> np.ndarray:
    """Pose vectors (n_frames, 32): free palm and independent finger motion."""
    pose = np.zeros((n_frames, POSE_SIZE))
    unit = np.tanh(0.8 * smooth_noise(rng, n_frames, 3, params.palm_timescale_s * rate_hz))
    pose[:, PALM_POSITION_SLICE] = np.asarray(params.center) + unit * np.asarray(params.half_extent)
    euler = np.asarray(params.rotation_deg) * smooth_noise(rng, n_frames, 3, params.palm_timescale_s * rate_hz)
    rotation = Rotation.from_euler("xyz", euler, degrees=True)
    pose[:, PALM_QUATERNION_SLICE] = canonical_quaternions(rotation.as_quat())
    lo, hi = hand.joint_limits_deg[:, 0], hand.joint_limits_deg[:, 1]
    unit = 0.5 * (1 + np.tanh(smooth_noise(rng, n_frames, 25, params.finger_timescale_s * rate_hz)))
    pose[:, FINGER_SLICE] = lo + unit * (hi - lo)
    return pose


@dataclass(frozen=True)
class GeneralMotion:
    """Parameters of the ``general`` protocol (SI units; angles in degrees).

    Each marginal is uniform over its range (a smooth Gaussian process pushed
    through the normal CDF), so short clips start anywhere in the volume.

    Attributes:
        x_range, y_range: palm position range in the array plane, m.
        z_range: palm height range before the floor lift, m (the lift puts the
            lowest joint at ``floor_m``; heights above ``z_range[1]`` never occur).
        tilt_deg: largest pitch and roll of the palm, degrees.
        palm_timescale_s, finger_timescale_s: ranges of the correlation time,
            drawn log-uniformly per session, s.
        max_palm_speed: palm speed limit, m/s (motion is slowed where exceeded).
        pause_fraction: largest fraction of a session spent in pauses.
        floor_m: lowest joint height, m.
    """

    x_range: tuple[float, float] = (-0.100, 0.100)
    y_range: tuple[float, float] = (-0.100, 0.100)
    z_range: tuple[float, float] = (0.030, 0.200)
    tilt_deg: float = 45.0
    palm_timescale_s: tuple[float, float] = (0.1, 3.0)
    finger_timescale_s: tuple[float, float] = (0.12, 2.0)
    max_palm_speed: float = 1.0
    pause_fraction: float = 0.3
    floor_m: float = 0.010


def _uniform_process(rng, n, channels, timescale_frames):
    """Smooth process (n, channels) with a uniform [0, 1] marginal."""
    return ndtr(smooth_noise(rng, n, channels, timescale_frames))


def _log_uniform(rng, bounds):
    return float(np.exp(rng.uniform(np.log(bounds[0]), np.log(bounds[1]))))


def _time_warp(rng, n, rate_hz, pause_fraction):
    """Monotone warped frame times (n,): the motion slows to a halt during pauses."""
    if pause_fraction <= 0:
        return np.arange(n, dtype=float)
    gate = smooth_noise(rng, n, 1, rng.uniform(0.3, 1.5) * rate_hz)[:, 0]
    threshold = np.quantile(gate, rng.uniform(0, pause_fraction)) if n > 1 else -np.inf
    speed = np.clip((gate - threshold) * 4.0, 0.0, 1.0)
    return np.concatenate([[0.0], np.cumsum(speed[1:])])


def general_motion(
    n_frames: int,
    rng: np.random.Generator,
    hand: HandModel,
    rate_hz: float = 30.0,
    params: GeneralMotion = GeneralMotion(),
) -> np.ndarray:
    """Pose vectors (n_frames, 32) of the ``general`` protocol (before the floor lift)."""
    n = n_frames
    pose = np.zeros((n, POSE_SIZE))
    palm_tau = _log_uniform(rng, params.palm_timescale_s) * rate_hz
    finger_tau = _log_uniform(rng, params.finger_timescale_s) * rate_hz
    # The processes are drawn on a regular grid and read at warped times (pauses), by linear interpolation.
    warp = _time_warp(rng, n, rate_hz, params.pause_fraction)
    grid = np.arange(n, dtype=float)

    def read(values):
        return np.stack([np.interp(warp, grid, values[:, k]) for k in range(values.shape[1])], axis=1)

    lo = np.array([params.x_range[0], params.y_range[0], params.z_range[0]])
    hi = np.array([params.x_range[1], params.y_range[1], params.z_range[1]])
    position = read(lo + _uniform_process(rng, n, 3, palm_tau) * (hi - lo))
    # Speed limit: slow the whole session down where the palm would exceed it (a uniform time scaling).
    if n > 1:
        speed = np.linalg.norm(np.diff(position, axis=0), axis=1) * rate_hz
        factor = max(1.0, float(speed.max()) / params.max_palm_speed)
        if factor > 1.0:
            slow = np.arange(n) / factor
            position = np.stack([np.interp(slow, grid, position[:, k]) for k in range(3)], axis=1)
            warp = np.interp(slow, grid, warp)
    pose[:, PALM_POSITION_SLICE] = position

    yaw = rng.uniform(0, 360) + 90.0 * smooth_noise(rng, n, 1, palm_tau)[:, 0]
    tilt = params.tilt_deg * (2 * _uniform_process(rng, n, 2, palm_tau) - 1)
    euler = read(np.column_stack([yaw, tilt]))
    rotation = Rotation.from_euler("ZXY", euler, degrees=True)  # yaw about z, pitch about x, roll about y
    pose[:, PALM_QUATERNION_SLICE] = canonical_quaternions(rotation.as_quat())

    # Fingers: a per-session blend of the grasp synergy and independent motion within the joint limits.
    limits_lo, limits_hi = hand.joint_limits_deg[:, 0], hand.joint_limits_deg[:, 1]
    independent = limits_lo + _uniform_process(rng, n, 25, finger_tau) * (limits_hi - limits_lo)
    grip = _uniform_process(rng, n, 1, finger_tau)
    lag = np.clip(grip + 0.15 * (2 * _uniform_process(rng, n, 5, finger_tau) - 1), 0, 1).repeat(5, axis=1)
    synergy = OPEN_HAND_DEG + lag * (CLOSED_HAND_DEG - OPEN_HAND_DEG)
    blend = rng.uniform(0.0, 1.0)
    pose[:, FINGER_SLICE] = hand.clip_to_limits(read(blend * synergy + (1 - blend) * independent))
    return pose


def keep_above_floor(pose: np.ndarray, hand: HandModel, rate_hz: float, floor: float = FLOOR_M) -> np.ndarray:
    """Lift the palm (z) smoothly wherever a joint or marker would sink below ``floor`` (m).

    The needed lift per frame is spread over about half a second with a
    running maximum and a Gaussian filter, so motion stays smooth; a few
    passes settle the small residuals that the smoothing leaves.
    """
    pose = pose.copy()
    width = max(int(0.5 * rate_hz), 1)
    for _ in range(4):
        kin = hand.forward(pose)
        lowest = np.minimum(kin["joints"][..., 2].min(axis=(1, 2)), kin["marker_positions"][..., 2].min(axis=1))
        deficit = np.clip(floor - lowest, 0.0, None)
        if not deficit.any():
            break
        lift = gaussian_filter1d(maximum_filter1d(deficit + 0.002 * (deficit > 0), 2 * width + 1), width / 2)
        pose[:, 2] += np.maximum(lift, deficit)
    return pose


def generate(
    protocol: str, n_frames: int, rng: np.random.Generator, hand: HandModel, rate_hz: float = 30.0
) -> np.ndarray:
    """Pose vectors (n_frames, 32) of the named protocol."""
    if protocol == "paper":
        return keep_above_floor(paper_motion(n_frames, rng, hand, rate_hz), hand, rate_hz)
    if protocol == "free":
        return keep_above_floor(free_motion(n_frames, rng, hand, rate_hz), hand, rate_hz)
    if protocol == "calibration":
        return keep_above_floor(free_motion(n_frames, rng, hand, rate_hz, CALIBRATION_MOTION), hand, rate_hz)
    if protocol == "general":
        return keep_above_floor(general_motion(n_frames, rng, hand, rate_hz), hand, rate_hz, GeneralMotion().floor_m)
    raise ValueError(f"unknown motion protocol {protocol!r}; expected one of {PROTOCOLS}")
