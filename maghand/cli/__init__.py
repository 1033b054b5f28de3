"""``maghand``: one command for what a user runs, each task a subcommand.

    maghand live --port /dev/ttyUSB0 --lsl maghand --web 8765     # track a hand, stream it, watch it
    maghand record client --server 192.168.1.10:9876 --out s.h5   # record a session with ground truth
    maghand estimate --recording s.h5 --out poses.h5              # poses for a recording, offline
    maghand score poses.h5 --plot cdf.png                         # how good the estimate is, against the truth
    maghand plot poses.h5 --out session.png                       # the session over time, as a figure
    maghand calibrate --recording s.h5 --out device.json          # fit a unit's gains and background
    maghand simulate --protocol free --frames 2000 --out data/free
    maghand view poses.h5                                         # replay a recording in the browser
    maghand export poses.h5 --bvh hand.bvh --csv hand.csv --c3d hand.c3d
    maghand emulate --socket 7777                                 # a simulated tracker to try it all on

Each subcommand lives in its own module and is imported only when it runs, so that ``maghand SUBCOMMAND --help``
answers without loading TensorFlow or the compiled forward model. The paper's scripts stay where the design card
puts them: ``python reproduce/train.py`` and ``python reproduce/evaluate.py``.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import importlib
import sys

#: Subcommand -> (module with ``main(argv, prog)``, one line of what it does): a data table.
COMMANDS = {
    "live": ("maghand.cli.live", "track a hand from a tracker on a serial port: JSON lines, UDP, LSL, web view"),
    "record": ("maghand.cli.record", "the two-PC recorder: server, client (+ LSL streams), import"),
    "estimate": ("maghand.cli.estimate", "hand poses for a recording, offline, by the live adapter's code"),
    "score": ("maghand.cli.score", "the paper's metrics of a recording's estimate against its ground truth"),
    "plot": ("maghand.cli.plot", "a session over time as a figure: palm, finger angles, valid, residual"),
    "calibrate": ("maghand.cli.calibrate", "fit a unit's device profile from a recording, or apply one"),
    "simulate": ("maghand.cli.simulate", "simulate recording sessions (the paper's, free motion, general)"),
    "view": ("maghand.cli.view", "replay a recording in the browser view, with a time slider"),
    "export": ("maghand.cli.export", "a recording's poses as BVH (animation), CSV or C3D (biomechanics)"),
    "emulate": ("maghand.cli.emulate", "a simulated IM3D tracker on a pseudo-terminal or a local socket"),
}


def build_parser() -> argparse.ArgumentParser:
    from maghand import __version__

    parser = argparse.ArgumentParser(
        prog="maghand",
        description=__doc__.split("\n\n")[0],
        epilog="examples:\n"
        + __doc__.split("\n\n")[1]
        + "\n\n'maghand SUBCOMMAND --help' shows each one's options and examples.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"maghand {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)
    for name, (_, summary) in COMMANDS.items():
        # the subcommand's own parser reads its options: here they are passed on untouched
        command = sub.add_parser(name, help=summary, add_help=False)
        command.add_argument("options", nargs=argparse.REMAINDER)
    return parser


@error_boundary("maghand")
def main(argv=None) -> int:
    """Run one subcommand; its exit code (2: bad options or input)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv[:1])
    module, _ = COMMANDS[args.command]
    return importlib.import_module(module).main(argv[1:], prog=f"maghand {args.command}")


if __name__ == "__main__":
    sys.exit(main())
