"""Per-session variation of hand and device, and clips of windows simulated with it (the generalist's data).

A model that is to work on any person's hand and any unit of the tracker
must see, in training, the spread of both. :class:`Variation` states the
ranges; each clip draws one hand and one device from them:

- **hand**: right or left; size factor s (bone lengths, joint positions and
  marker offsets scaled by s); every marker's mounting shifted by a few mm
  and tilted by a few degrees (tape is never put on twice the same way).
- **device**: per-coil gain (uniform +-``coil_gain``), per-marker gain
  (uniform +-``marker_gain``: the markers' Q and tuning differ), white noise
  at a peak-coil SNR drawn in ``snr_db`` (the same reference as
  ``SimulatorConfig.snr_db``), a background offset per channel (what
  background subtraction leaves) that drifts linearly through the clip, a
  common excitation-current jitter per frame, and crosstalk: each marker's
  channel picks up a fraction of its frequency neighbours' signals.
- **frame rate**: drawn in ``rate_hz`` (the window's 6 frames span 50 to
  200 ms of motion).
- **objects** (``object_fraction`` of the clips; none by default): one
  conductive or magnetic object near the hand (maghand.sim.objects): a held
  sphere, a ring, a plate under the array or a sphere lying near the hand,
  of a random size and metal.

All draws come from one ``numpy.random.Generator``: a clip is reproducible
from its seed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.io.recording import history_windows
from maghand.forward.hand import HandModel, MarkerSite
from maghand.sim.motion import GeneralMotion, general_motion, keep_above_floor
from maghand.sim.objects import Plate, Ring, Sphere, clearance, object_signals
from maghand.sim.simulator import Simulator


@dataclass(frozen=True)
class Variation:
    """Ranges of the per-clip randomisation (SI units; angles in degrees; gains relative).

    Attributes:
        left_fraction: probability of a left hand.
        hand_scale: range of the hand size factor.
        mount_offset_m: standard deviation of each marker's mounting offset per axis, m.
        mount_tilt_deg: standard deviation of each marker's axis tilt, degrees.
        coil_gain, marker_gain: half-widths of the uniform relative gain errors.
        snr_db: range of the peak-coil SNR of the reference marker at 100 mm, dB (uniform in dB).
        background_sigmas: largest standard deviation of the per-channel background offset, in noise sigmas.
        drift_sigmas: largest standard deviation of the background's drift over one clip, in noise sigmas.
        excitation_jitter: largest relative standard deviation of the excitation current per frame.
        crosstalk: largest fraction of a frequency neighbour's signal picked up by a marker channel.
        rate_hz: range of the frame rate, Hz (log-uniform).
        object_fraction: probability that a clip has an object near the hand (random_objects).
    """

    left_fraction: float = 0.5
    hand_scale: tuple[float, float] = (0.88, 1.12)
    mount_offset_m: float = 0.0015
    mount_tilt_deg: float = 5.0
    coil_gain: float = 0.03
    marker_gain: float = 0.10
    snr_db: tuple[float, float] = (32.0, 52.0)
    background_sigmas: float = 2.0
    drift_sigmas: float = 1.0
    excitation_jitter: float = 0.002
    crosstalk: float = 0.01
    rate_hz: tuple[float, float] = (30.0, 120.0)
    object_fraction: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Variation":
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}  # a file's values
        return cls(**values)

    @classmethod
    def none(cls) -> "Variation":
        """No variation: the nominal right hand on the nominal device at 40 dB and 30 Hz."""
        return cls(
            left_fraction=0.0,
            hand_scale=(1.0, 1.0),
            mount_offset_m=0.0,
            mount_tilt_deg=0.0,
            coil_gain=0.0,
            marker_gain=0.0,
            snr_db=(40.0, 40.0),
            background_sigmas=0.0,
            drift_sigmas=0.0,
            excitation_jitter=0.0,
            crosstalk=0.0,
            rate_hz=(30.0, 30.0),
        )


def scaled_hand(side: str, scale: float, fingertip_mounting: str = "nail") -> HandModel:
    """A hand ``scale`` times the default size (bones, joint centres and marker offsets)."""
    return HandModel(side=side, fingertip_mounting=fingertip_mounting).scaled(scale)


def random_hand(rng: np.random.Generator, variation: Variation, fingertip_mounting: str = "nail") -> HandModel:
    """One person's hand with one mounting of the markers."""
    side = "left" if rng.uniform() < variation.left_fraction else "right"
    hand = scaled_hand(side, rng.uniform(*variation.hand_scale), fingertip_mounting)
    sites = hand.marker_sites
    offsets = rng.normal(0.0, variation.mount_offset_m, (len(sites), 3))
    tilts = Rotation.from_rotvec(np.radians(variation.mount_tilt_deg) * rng.standard_normal((len(sites), 3)))
    moved = [
        MarkerSite(s.finger, s.segment, tuple(np.asarray(s.offset) + d), tuple(t.apply(np.asarray(s.axis, float))))
        for s, d, t in zip(sites, offsets, tilts)
    ]
    return replace(hand, fingertip_sites=tuple(moved[:5]), palm_sites=tuple(moved[5:]))


#: Metals of the random objects: a held cup or can, a tool, a ring, a table.
HELD_METALS = ("aluminium", "copper", "stainless", "steel")
RING_METALS = ("gold", "copper", "stainless")
PLATE_METALS = ("aluminium", "steel")
#: Closest a drawn object may come to a marker, m (a marker cannot be inside metal).
OBJECT_CLEARANCE_M = 0.004


def random_objects(rng: np.random.Generator, hand: HandModel, pose: np.ndarray) -> tuple:
    """One object near the hand of a clip with poses ``pose`` (N, 32), or () if the draw would touch a marker.

    Kinds, equally likely: a sphere held under the palm (radius 15-40 mm), a ring on a finger, a plate 20-300 mm
    under the array (its direct term in the background or not), a sphere lying 40-150 mm from where the hand starts.
    """
    kind = rng.integers(4)
    obj: Sphere | Ring | Plate
    if kind == 0:
        radius = rng.uniform(0.015, 0.040)
        obj = Sphere(
            radius,
            str(rng.choice(HELD_METALS)),
            (rng.uniform(-0.01, 0.01), rng.uniform(0.03, 0.06), -(radius + rng.uniform(0.010, 0.025))),
            "palm",
        )
    elif kind == 1:
        obj = Ring(
            rng.uniform(0.008, 0.011),
            rng.uniform(0.0007, 0.0015),
            str(rng.choice(RING_METALS)),
            int(rng.integers(1, 5)),
            rng.uniform(0.2, 0.5),
        )
    elif kind == 2:
        obj = Plate(
            float(np.exp(rng.uniform(np.log(0.02), np.log(0.3)))),
            str(rng.choice(PLATE_METALS)),
            bool(rng.uniform() < 0.5),
        )
    else:
        radius = rng.uniform(0.010, 0.030)
        direction = rng.standard_normal(3)
        direction /= np.linalg.norm(direction)
        centre = pose[0, :3] + direction * rng.uniform(0.04, 0.15)
        centre[2] = max(centre[2], radius + 0.005)  # lying on or above the array
        obj = Sphere(radius, str(rng.choice(HELD_METALS)), tuple(centre))
    positions, _ = hand.marker_poses(pose)
    return (obj,) if clearance((obj,), hand, pose, positions).min() >= OBJECT_CLEARANCE_M else ()


@dataclass(frozen=True)
class DeviceDraw:
    """One device's imperfections (V where a voltage).

    Attributes:
        coil_gains: (32,) relative gains; marker_gains: (M,) relative gains.
        noise_std: white-noise sigma per channel, V.
        background: (M, 32) offset at the clip start, V; drift: (M, 32) change over the clip, V.
        excitation_jitter: relative sigma of the common excitation factor per frame.
        crosstalk: (M, M) mixing, identity plus the neighbours' leakage.
    """

    coil_gains: np.ndarray
    marker_gains: np.ndarray
    noise_std: float
    background: np.ndarray
    drift: np.ndarray
    excitation_jitter: float
    crosstalk: np.ndarray


def random_device(
    rng: np.random.Generator, variation: Variation, sigma_at_40db: float, n_markers: int, n_coils: int = 32
) -> DeviceDraw:
    """One device drawn from the variation's ranges; ``sigma_at_40db`` (V) fixes the SNR reference."""
    sigma = sigma_at_40db * 10 ** ((40.0 - rng.uniform(*variation.snr_db)) / 20)
    leak = np.zeros((n_markers, n_markers))
    if variation.crosstalk > 0 and n_markers > 1:
        # Markers sit in frequency order; a channel sees its two frequency neighbours through their resonance tails.
        k = np.arange(n_markers - 1)
        leak[k, k + 1] = rng.uniform(0, variation.crosstalk, n_markers - 1)
        leak[k + 1, k] = rng.uniform(0, variation.crosstalk, n_markers - 1)
    return DeviceDraw(
        coil_gains=1.0 + rng.uniform(-variation.coil_gain, variation.coil_gain, n_coils),
        marker_gains=1.0 + rng.uniform(-variation.marker_gain, variation.marker_gain, n_markers),
        noise_std=sigma,
        background=sigma * rng.uniform(0, variation.background_sigmas) * rng.standard_normal((n_markers, n_coils)),
        drift=sigma * rng.uniform(0, variation.drift_sigmas) * rng.standard_normal((n_markers, n_coils)),
        excitation_jitter=rng.uniform(0, variation.excitation_jitter),
        crosstalk=np.eye(n_markers) + leak,
    )


def apply_device(clean: np.ndarray, device: DeviceDraw, rng: np.random.Generator) -> np.ndarray:
    """Measured voltages (N, M, 32) V of one clip from noise-free ones (N, M, 32) V on ``device``."""
    n = clean.shape[0]
    v = np.einsum("ik,nkj->nij", device.crosstalk, clean * device.marker_gains[:, None]) * device.coil_gains
    v = v * (1.0 + device.excitation_jitter * rng.standard_normal((n, 1, 1)))
    ramp = np.linspace(0.0, 1.0, n)[:, None, None]
    v = v + device.background + ramp * device.drift
    return v + device.noise_std * rng.standard_normal(v.shape)


class ClipSimulator:
    """Short clips of the ``general`` motion, each with its own hand and device, as training windows.

    Args:
        simulator: the nominal tracker (its physics, marker frequencies and 40 dB sigma).
        variation: ranges of the per-clip randomisation.
        history: previous frames per window (5: windows of 6 frames).
        motion: parameters of the general protocol.
    """

    def __init__(
        self,
        simulator: Simulator | None = None,
        variation: Variation = Variation(),
        history: int = 5,
        motion: GeneralMotion = GeneralMotion(),
    ):
        self.simulator = simulator or Simulator()
        self.variation = variation
        self.history = history
        self.motion = motion
        self.sigma_at_40db = float(self.simulator.with_changes(snr_db=40.0).noise_std[0, 0])

    def clips(self, rng: np.random.Generator, n_clips: int, windows_per_clip: int) -> tuple[np.ndarray, np.ndarray]:
        """Windows (n_clips * windows_per_clip, history + 1, M, 32) float32 V and exact poses (…, 32).

        Each clip is ``history + windows_per_clip`` frames; its windows are the
        full ones (no start-of-session padding). The physics runs once for all
        clips (vectorised); the loop over clips only draws hands, motion and devices.
        """
        frames = self.history + windows_per_clip
        positions, axes, poses, devices, scenes = [], [], [], [], []
        for _ in range(n_clips):
            hand = random_hand(rng, self.variation, self.simulator.hand.fingertip_mounting)
            rate = float(np.exp(rng.uniform(*np.log(self.variation.rate_hz))))
            pose = keep_above_floor(
                general_motion(frames, rng, hand, rate, self.motion), hand, rate, self.motion.floor_m
            )
            pos, ax = hand.marker_poses(pose)
            positions.append(pos)
            axes.append(ax)
            poses.append(pose)
            devices.append(random_device(rng, self.variation, self.sigma_at_40db, self.simulator.n_markers))
            # No draw at all without objects: the stream of a configuration without them stays as it was.
            with_object = self.variation.object_fraction > 0 and rng.uniform() < self.variation.object_fraction
            scenes.append((hand, random_objects(rng, hand, pose) if with_object else ()))
        clean = self.simulator.marker_voltages(np.concatenate(positions), np.concatenate(axes))
        windows, targets = [], []
        for k, device in enumerate(devices):
            part = clean[k * frames : (k + 1) * frames]
            hand, objects = scenes[k]
            if objects:  # the in-phase change the object makes (this device model has no phase error)
                part = (
                    part + object_signals(objects, self.simulator.tracker, hand, poses[k], positions[k], axes[k]).real
                )
            volts = apply_device(part, device, rng).astype(np.float32)
            windows.append(history_windows(volts, self.history)[self.history :])
            targets.append(poses[k][self.history :])
        return np.concatenate(windows), np.concatenate(targets)
