"""Two hands at once: 14 markers (7 per hand, each with its own resonant frequency; IM3D tracks up to 15).

Markers are told apart by frequency, and the model neglects coupling between
markers, so each hand's 7 channels depend on that hand alone: estimation runs
one model per hand on its own channels (right: channels 0-6, left: 7-13).
The left hand's markers sit 7 kHz above the right hand's (107-197 kHz), on
the raw protocol's 1 kHz FFT bins and below its Nyquist limit. Note that
their resonance gain g(f) differs from the right hand's by about 3 %: a
left-hand model should be trained at the left hand's frequencies.

The hands do the paper's motion side by side: the right hand 110 mm to the
+x side, the left (mirror image, its own seed) 110 mm to the -x side, both
entering from the -y edge; :func:`min_hand_distance` checks that they never
interpenetrate (closer, the spread thumbs meet over the middle of the array;
at 110 mm the little fingers reach past the array edges).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from maghand.io.recording import Recording
from maghand.forward.hand import HandModel
from maghand.sim.motion import generate
from maghand.sim.simulator import Simulator, SimulatorConfig
from maghand.sim.symmetry import Symmetry, transform_pose

RIGHT_CHANNELS = slice(0, 7)
LEFT_CHANNELS = slice(7, 14)
LEFT_FREQUENCY_OFFSET_HZ = 7e3
HAND_OFFSET_M = 0.110
#: Closest approach (m) allowed between any joints of the two hands.
MIN_SEPARATION_M = 0.010


def hand_simulators(config: SimulatorConfig | None = None) -> dict[str, Simulator]:
    """A simulator per hand: the same tracker, each hand's own marker frequencies."""
    config = config or SimulatorConfig()
    left_freqs = tuple(f + LEFT_FREQUENCY_OFFSET_HZ for f in config.markers.frequencies_hz)
    left = replace(config, hand_side="left", markers=replace(config.markers, frequencies_hz=left_freqs))
    return {"right": Simulator(replace(config, hand_side="right")), "left": Simulator(left)}


def two_hand_poses(n_frames: int, seed: int, rate_hz: float = 30.0) -> dict[str, np.ndarray]:
    """True poses (N, 32) of both hands doing the paper's motion side by side."""
    rng = np.random.default_rng(seed)
    right_hand = HandModel("right")
    right = generate("paper", n_frames, rng, right_hand, rate_hz)
    left = transform_pose(generate("paper", n_frames, rng, right_hand, rate_hz), Symmetry(0, True))
    right[:, 0] += HAND_OFFSET_M
    left[:, 0] -= HAND_OFFSET_M
    return {"right": right, "left": left}


def min_hand_distance(poses: dict[str, np.ndarray]) -> np.ndarray:
    """Per frame, the smallest distance (m) between any joint or marker of the right and the left hand."""
    points = {}
    for side, pose in poses.items():
        kin = HandModel(side).forward(pose)
        points[side] = np.concatenate(
            [kin["joints"].reshape(len(pose), -1, 3), kin["marker_positions"], kin["palm"][:, None]], axis=1
        )
    diff = points["right"][:, :, None, :] - points["left"][:, None, :, :]
    return np.linalg.norm(diff, axis=-1).min(axis=(1, 2))


def simulate_two_hands(n_frames: int, seed: int, config: SimulatorConfig | None = None):
    """A two-hand session: combined voltages (N, 14, 32) V and one Recording per hand (its 7 channels)."""
    sims = hand_simulators(config)
    poses = two_hand_poses(n_frames, seed, sims["right"].config.rate_hz)
    if min_hand_distance(poses).min() < MIN_SEPARATION_M:
        raise RuntimeError("the two hands came too close; use another seed or a larger HAND_OFFSET_M")
    rng = np.random.default_rng(seed + 1)
    recs = {}
    for side, sim in sims.items():
        volts = sim.voltages(poses[side], rng=rng)
        pose, valid = sim.config.ground_truth.observe(poses[side], rng)
        attrs = {
            "marker_frequencies_hz": list(sim.tracker.markers.frequencies_hz),
            "coil_pitch_m": sim.layout.pitch,
            "coil_radius_m": sim.layout.radius,
            "source": "simulator",
            "hand": side,
            "seed": seed,
            "protocol": "paper-two-hands",
            "rate_hz": sim.config.rate_hz,
        }
        recs[side] = Recording(
            np.arange(n_frames) / sim.config.rate_hz, volts, pose, valid, pose_true=poses[side], attrs=attrs
        )
    combined = np.concatenate([recs["right"].voltages, recs["left"].voltages], axis=1)
    return combined, recs


__all__ = [
    "RIGHT_CHANNELS",
    "LEFT_CHANNELS",
    "hand_simulators",
    "simulate_two_hands",
    "two_hand_poses",
    "min_hand_distance",
]
