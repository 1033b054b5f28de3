"""The evaluation suite every estimator is scored on: fixed simulated sessions, none of them seen in training.

- ``paper evaluation``: the paper protocol's evaluation session (configs/paper.yaml ``data``);
- ``free``: the free protocol (palm and fingers moving through the working volume);
- the 8 hand and entry-edge conditions (paper motion, each hand from each edge);
- a hand-size sweep: the free protocol with the hand scaled 0.88 and 1.12 (1.0 is ``free``);
- an SNR sweep: the paper evaluation motion at other reference SNRs;
- an uncalibrated unit: the free protocol on a unit with +-3 % coil and +-10 % marker gains and a hand 8 % larger.

Sessions are simulated into ``data/suite/`` the first time and read from there afterwards;
their seeds differ from every training seed (paper training seed 1, generalist stream seeds
``[seed, shard, batch]`` with seed 0, validation ``[0, 1000003]``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from maghand.forward.device import DeviceSpread
from maghand.io import recording
from maghand.io.recording import Recording
from maghand.sim.sessions import CONDITIONS, condition_sessions, ensure_paper_data, simulator_from_config
from maghand.sim.simulator import Simulator
from maghand.sim.variation import scaled_hand

FREE_SEED = 3
HAND_SCALES = (0.88, 1.12)
SNR_LEVELS_DB = (34.0, 40.0, 46.0, 52.0)
#: The uncalibrated unit of the suite: gain spreads (relative sigma), its seed, and the user's hand size.
UNIT_SPREAD = DeviceSpread(coil_gain_std=0.03, marker_gain_std=0.10)
UNIT_SEED = 5
UNIT_HAND_SCALE = 1.08
GROUPS = ("paper", "free", "conditions", "hand_size", "snr", "unit")
SUITE_DIR = Path("data/suite")


def _cached(path: Path, make) -> Recording:
    if not path.exists():
        recording.save(make(), path)
    return recording.load(path)


def suite_sessions(config: dict, groups=GROUPS, out: Path = SUITE_DIR) -> dict[str, Recording]:
    """Name -> Recording of the evaluation suite (``config``: the paper configuration, for its sessions)."""
    frames, eval_seed = config["data"]["eval_frames"], config["data"]["eval_seed"]
    sim = simulator_from_config(config)
    sessions = {}
    if "paper" in groups:
        sessions["paper evaluation"] = recording.load(ensure_paper_data(config)[1])
    if "free" in groups:
        sessions["free"] = _cached(out / "free.h5", lambda: sim.session("free", frames, FREE_SEED))
    if "conditions" in groups:
        paths = condition_sessions(config, out, frames, eval_seed + 100, "condition")
        for (side, edge), path in zip(CONDITIONS, paths):
            sessions[f"{side} {edge}"] = recording.load(path)
    if "hand_size" in groups:
        for scale in HAND_SCALES:
            hand = scaled_hand("right", scale, sim.hand.fingertip_mounting)
            sessions[f"hand x{scale:.2f}"] = _cached(
                out / f"free_hand_{scale:.2f}.h5",
                lambda h=hand: Simulator(sim.config, hand=h).session("free", frames, FREE_SEED),
            )
    if "snr" in groups:
        for snr in SNR_LEVELS_DB:
            noisy = Simulator(replace(sim.config, snr_db=snr))
            sessions[f"snr {snr:.0f} dB"] = _cached(
                out / f"paper_eval_snr{snr:.0f}.h5",
                lambda s=noisy: s.session(config["data"]["protocol"], frames, eval_seed),
            )
    if "unit" in groups:
        unit = Simulator(
            replace(sim.config, device=UNIT_SPREAD, device_seed=UNIT_SEED),
            hand=scaled_hand("right", UNIT_HAND_SCALE, sim.hand.fingertip_mounting),
        )
        sessions[f"unit ±3/10 %, hand x{UNIT_HAND_SCALE:.2f}"] = _cached(
            out / "free_unit.h5", lambda: unit.session("free", frames, FREE_SEED)
        )
    return sessions
