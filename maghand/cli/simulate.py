"""Simulate recording sessions: the paper's train/eval pair, or one session of any protocol.

maghand simulate --protocol paper --out data/paper        # the paper's train.h5 and eval.h5
maghand simulate --protocol free --frames 20000 --out data/free
maghand simulate --conditions --frames 5120 --seed 1000 --out data/all8   # every hand and edge
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import sys
import time
from pathlib import Path

from maghand import logs
from maghand.cli.options import positive_int, seed
from maghand.config import command_parser, load_config
from maghand.io.outputs import check_directory, check_output
from maghand.sim.motion import PROTOCOLS


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument(
        "--protocol", choices=PROTOCOLS, default="paper", help="the motion protocol (docs/simulator.md)"
    )
    parser.add_argument("--out", type=Path, default=None, help="output folder (default data/<protocol>)")
    parser.add_argument(
        "--frames",
        type=positive_int,
        default=None,
        help="frames of one session; without it, 'paper' writes train.h5 and eval.h5 at the paper's sizes",
    )
    parser.add_argument("--seed", type=seed, default=None, help="session seed (with --frames)")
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
        help="write one session per hand and edge (8) into --out, of --frames frames each (those there are kept)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing session files in --out")
    logs.add_arguments(parser)
    return parser


@error_boundary("maghand simulate")
def main(argv=None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    from maghand.sim.sessions import condition_sessions, simulate_paper_sessions, simulate_to_file

    config = load_config(args.config)
    out = args.out or Path("data") / args.protocol
    paper = args.frames is None and args.protocol == "paper" and (args.hand, args.edge) == ("right", "-y")
    if not args.conditions:
        first = args.seed if args.seed is not None else config["data"]["train_seed"]
        suffix = "" if (args.hand, args.edge) == ("right", "-y") else f"_{args.hand}_{args.edge}"
        names = ("train.h5", "eval.h5") if paper else (f"{args.protocol}_{first}{suffix}.h5",)
        for name in names:  # before any frame is simulated: an existing session is replaced only when asked
            check_output(out / name, (args.config,), args.overwrite)
    else:
        check_directory(out / "session.h5")
    start = time.perf_counter()
    if args.conditions:
        frames = args.frames or config["data"]["eval_frames"]
        first = args.seed if args.seed is not None else config["data"]["eval_seed"] + 100
        paths = condition_sessions(config, out, frames, first, "session")
    elif paper:
        paths = simulate_paper_sessions(config, out)
    else:
        frames = args.frames or 5120
        paths = [
            simulate_to_file(
                config,
                args.protocol,
                frames,
                first,
                out / names[0],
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
