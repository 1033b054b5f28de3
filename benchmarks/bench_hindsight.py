"""The offline estimate in hindsight against the adapter's pass: the hand chosen first, forward and backward.

    python benchmarks/bench_hindsight.py [--model models/general] [--frames 300] [--seeds 600 618]

Simulates one session per seed that no test uses (the protocol free, general or paper by the seed, both sides,
a hand 0.92-1.08 of the default and an entry edge drawn from the seed), estimates it with ``maghand.estimate``
twice, ``hindsight=False`` (the adapter's pass, ``maghand estimate --as-live``: the first seconds estimated while
side and size are chosen, no frame after a pose seen) and ``hindsight=True`` (``maghand estimate``'s default: the
hand chosen over the first frames first, the recording estimated as that hand forward and backward, each frame's
better-explained pose kept: maghand.live.hindsight), and prints per session and as medians over sessions the palm
position's median error (mm) over the first 100 frames and over the session, the finger angles' (degrees) and the
share of frames whose palm is more than 10 mm off (lost, %), and the mean share lost.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from _common import cpu_model  # benchmarks/ is the script's folder

from maghand.forward.hand import HandModel
from maghand.live.api import Tracker
from maghand.sim.simulator import Simulator
from maghand.sim.variation import scaled_hand

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = ("free", "general", "paper")
SCALES = (0.92, 0.96, 1.0, 1.04, 1.08)
EDGES = ("-y", "+x", "+y", "-x")
#: Palm error (m) above which a frame counts as lost (issue 36's measure).
LOST_M = 0.010


def session(seed: int, frames: int):
    """The seed's session: its protocol, side, hand size and edge, and the simulated recording."""
    rng = np.random.default_rng(seed)
    protocol, side = PROTOCOLS[seed % 3], ("right", "left")[(seed // 3) % 2]
    scale, edge = float(rng.choice(SCALES)), str(rng.choice(EDGES))
    hand = scaled_hand(side, scale, HandModel(side).fingertip_mounting)
    return (protocol, side, scale, edge), Simulator(hand=hand).session(protocol, frames, seed=seed, edge=edge)


def errors(pose: np.ndarray, truth: np.ndarray) -> tuple[float, float, float, float]:
    """Palm median (mm) over the first 100 frames and all, finger angles' median (degrees), lost (%)."""
    palm = np.linalg.norm(pose[:, :3] - truth[:, :3], axis=1)
    fingers = np.mean(np.abs(pose[:, 7:] - truth[:, 7:]), axis=1)
    lost = 100 * float(np.mean(~(palm <= LOST_M)))  # a NaN pose is lost too
    return 1e3 * float(np.nanmedian(palm[:100])), 1e3 * float(np.nanmedian(palm)), float(np.nanmedian(fingers)), lost


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "general")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--seeds", type=int, nargs=2, default=[600, 618], help="first and one past the last")
    parser.add_argument("--runtime", default="litert")
    args = parser.parse_args(argv)
    print(f"model {args.model}; {args.frames} frames a session; {cpu_model()}")
    tracker = Tracker(args.model, runtime=args.runtime, hand="auto")
    rows = []
    header = "palm first 100 / all mm, fingers deg, lost %"
    print(f"{'seed':>4s} {'protocol':>8s} {'side':>5s} {'size':>5s} {'edge':>4s}   live: {header}   hindsight: same")
    for seed in range(*args.seeds):
        (protocol, side, scale, edge), rec = session(seed, args.frames)
        row = [errors(tracker.estimate(rec, hindsight=h).pose, rec.pose_true) for h in (False, True)]
        rows.append(np.ravel(row))
        live, hind = ("{:6.2f} {:6.2f} {:6.2f} {:5.1f}".format(*r) for r in row)
        print(f"{seed:4d} {protocol:>8s} {side:>5s} {scale:5.2f} {edge:>4s}   {live}   {hind}", flush=True)
    medians = np.median(rows, axis=0)
    print(
        "median over sessions   live: {:6.2f} {:6.2f} {:6.2f} {:5.1f}   hindsight: {:6.2f} {:6.2f} {:6.2f} {:5.1f}".format(
            *medians
        )
    )
    means = np.mean(rows, axis=0)
    print(
        f"mean lost %: live {means[3]:.2f}, hindsight {means[7]:.2f}; worst: {max(r[3] for r in rows):.1f}, {max(r[7] for r in rows):.1f}"
    )
    better = sum(r[5] < r[1] for r in rows)
    print(f"hindsight's session palm median lower on {better} of {len(rows)} sessions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
