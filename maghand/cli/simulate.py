"""Simulate recording sessions: the paper's train/eval pair, or one session of any protocol.

maghand simulate --protocol paper --out data/paper        # the paper's train.h5 and eval.h5
maghand simulate --protocol free --frames 20000 --out data/free
maghand simulate --conditions --frames 5120 --seed 1000 --out data/all8   # every hand and edge
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from maghand import logs
from maghand.config import command_parser, load_config
from maghand.sim.motion import PROTOCOLS


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument(
        "--protocol", choices=PROTOCOLS, default="paper", help="the motion protocol (docs/simulator.md)"
    )
    parser.add_argument("--out", type=Path, default=None, help="output folder (default data/<protocol>)")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="frames of one session; without it, 'paper' writes train.h5 and eval.h5 at the paper's sizes",
    )
    parser.add_argument("--seed", type=int, default=None, help="session seed (with --frames)")
    parser.add_argument(
        "--config",
        type=Path,
        default=Path("configs/paper.yaml"),
        help="the configuration whose data section gives the sizes, seeds and simulator settings",
    )
    parser.add_argument("--hand", choices=("right", "left"), default="right", help="the simulated hand")
    parser.add_argument(
        "--edge",
        choices=("-y", "+x", "+y", "-x"),
        default="-y",
        help="the array edge the hand enters from (default -y, the paper's)",
    )
    parser.add_argument(
        "--conditions",
        action="store_true",
        help="write one session per hand and edge (8) into --out, of --frames frames each",
    )
    logs.add_arguments(parser)
    return parser


def main(argv=None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    from maghand.sim.sessions import condition_sessions, simulate_paper_sessions, simulate_to_file

    config = load_config(args.config)
    out = args.out or Path("data") / args.protocol
    start = time.perf_counter()
    if args.conditions:
        frames = args.frames or config["data"]["eval_frames"]
        seed = args.seed if args.seed is not None else config["data"]["eval_seed"] + 100
        paths = condition_sessions(config, out, frames, seed, "session")
    elif args.frames is None and args.protocol == "paper" and (args.hand, args.edge) == ("right", "-y"):
        paths = simulate_paper_sessions(config, out)
    else:
        frames = args.frames or 5120
        seed = args.seed if args.seed is not None else config["data"]["train_seed"]
        suffix = "" if (args.hand, args.edge) == ("right", "-y") else f"_{args.hand}_{args.edge}"
        paths = [
            simulate_to_file(
                config,
                args.protocol,
                frames,
                seed,
                out / f"{args.protocol}_{seed}{suffix}.h5",
                progress=True,
                hand=args.hand,
                edge=args.edge,
            )
        ]
    for path in paths:
        print(f"wrote {path}")
    print(f"done in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
