"""Synthesis of recordings to disk: the paper's two sessions, or any protocol in chunks."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

from maghand.io import recording
from maghand.forward.device import spread_from_dict
from maghand.sim.objects import object_from_dict
from maghand.sim.simulator import Simulator, SimulatorConfig

log = logging.getLogger(__name__)

#: Frames simulated per chunk for long sessions (bounds memory; progress bar steps).
SESSION_CHUNK = 20_000


def simulator_from_config(config: dict, hand: str | None = None) -> Simulator:
    """The Simulator described by a configuration's ``simulator`` section (``hand`` overrides its hand side)."""
    overrides = dict(config.get("simulator") or {})
    overrides["device"] = spread_from_dict(overrides.get("device"))
    overrides["objects"] = tuple(object_from_dict(o) for o in overrides.get("objects") or ())
    if hand is not None:
        overrides["hand_side"] = hand
    return Simulator(replace(SimulatorConfig(), **overrides))


def simulate_to_file(
    config: dict,
    protocol: str,
    n_frames: int,
    seed: int,
    path: Path,
    progress: bool = False,
    hand: str | None = None,
    edge: str = "-y",
) -> Path:
    """Simulate one session and write it as HDF5.

    Motion is generated for the whole session at once (it is cheap and must
    be continuous); the physics runs in chunks of SESSION_CHUNK frames with a
    progress bar for long sessions.
    """
    sim = simulator_from_config(config, hand)
    if n_frames <= SESSION_CHUNK or not progress:
        return recording.save(sim.session(protocol, n_frames, seed, edge=edge), path)
    from tqdm import tqdm

    with tqdm(total=n_frames, unit="frame", desc=protocol) as bar:
        rec = sim.session(protocol, n_frames, seed, chunk_frames=SESSION_CHUNK, on_chunk=bar.update, edge=edge)
    return recording.save(rec, path)


def simulate_paper_sessions(config: dict, out: Path) -> list[Path]:
    """Write the paper's training (train.h5) and evaluation (eval.h5) sessions into ``out``."""
    data = config["data"]
    return [
        simulate_to_file(config, data["protocol"], data["train_frames"], data["train_seed"], Path(out) / "train.h5"),
        simulate_to_file(config, data["protocol"], data["eval_frames"], data["eval_seed"], Path(out) / "eval.h5"),
    ]


def ensure_paper_data(config: dict) -> tuple[Path, Path]:
    """Paths of train.h5 and eval.h5 of the configured data folder, simulating them where missing."""
    out = Path(config["data"]["dir"])
    train, evaluation = out / "train.h5", out / "eval.h5"
    if not (train.exists() and evaluation.exists()):
        log.info(f"simulating the paper's sessions into {out}/ ...")
        simulate_paper_sessions(config, out)
    return train, evaluation


#: The 8 conditions of the symmetry study: each hand entering from each edge.
CONDITIONS = [(hand, edge) for hand in ("right", "left") for edge in ("-y", "+x", "+y", "-x")]


def condition_sessions(config: dict, out: Path, n_frames: int, seed: int, kind: str) -> list[Path]:
    """One session per condition, ``<kind>_<hand>_<edge>.h5`` in ``out``, seeds seed, seed + 1, ..."""
    paths = []
    for k, (hand, edge) in enumerate(CONDITIONS):
        path = Path(out) / f"{kind}_{hand}_{edge.replace('+', 'p').replace('-', 'm')}.h5"
        if not path.exists():
            simulate_to_file(config, config["data"]["protocol"], n_frames, seed + k, path, hand=hand, edge=edge)
        paths.append(path)
    return paths
