"""Simulate recording sessions: the paper's train/eval pair, or one session of any protocol.

    python reproduce/simulate.py --protocol paper --out data/paper
    python reproduce/simulate.py --protocol free --frames 20000 --out data/free
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from maghand.config import load_config  # noqa: E402
from maghand.synthesis import simulate_paper_sessions, simulate_to_file  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", choices=("paper", "free"), default="paper")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default data/<protocol>)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of one session; without it, 'paper' writes train.h5 and eval.h5 at the paper's sizes")
    parser.add_argument("--seed", type=int, default=None, help="session seed (with --frames)")
    parser.add_argument("--config", type=Path, default=Path("configs/paper.yaml"))
    args = parser.parse_args(argv)
    config = load_config(args.config)
    out = args.out or Path("data") / args.protocol
    start = time.perf_counter()
    if args.frames is None and args.protocol == "paper":
        paths = simulate_paper_sessions(config, out)
    else:
        frames = args.frames or 5120
        seed = args.seed if args.seed is not None else config["data"]["train_seed"]
        paths = [simulate_to_file(config, args.protocol, frames, seed, out / f"{args.protocol}_{seed}.h5",
                                  progress=True)]
    for path in paths:
        print(f"wrote {path}")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
