"""A recording's hand poses for animation and biomechanics tools: BVH, CSV, C3D.

    maghand export poses.h5 --bvh hand.bvh                          # the skeleton and its rotations (Blender, Unity)
    maghand export poses.h5 --csv hand.csv --c3d hand.c3d           # a table; markers and joint centres
    maghand export live.h5 --source estimate --bvh live.bvh         # what maghand live --record estimated

The poses are the recording's ``pose`` (its ground truth, or the estimate that ``maghand estimate`` wrote) or,
with ``--source estimate``, the adapter's per-frame estimate. Formats and conventions: docs/export.md. Every file
is written under a temporary name and renamed into place; an existing file is replaced only with --overwrite,
and never the recording itself.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import sys
from pathlib import Path

from maghand import logs
from maghand.cli.options import in_range
from maghand.config import command_parser


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument("recording", type=Path, help="the recording (.h5, docs/recording-format.md)")
    parser.add_argument("--bvh", type=Path, default=None, help="write the skeleton and its motion as BVH")
    parser.add_argument("--csv", type=Path, default=None, help="write one column per pose value (with units)")
    parser.add_argument("--c3d", type=Path, default=None, help="write the markers and joint centres as C3D points")
    parser.add_argument(
        "--source",
        choices=("pose", "estimate"),
        default="pose",
        help="which poses: the recording's pose (default) or the adapter's extras/estimate",
    )
    parser.add_argument(
        "--hand",
        choices=("right", "left"),
        default=None,
        help="the hand's side (default: the recording's 'hand' attribute)",
    )
    parser.add_argument(
        "--hand-scale",
        type=in_range(float, 0.5, 2.0),
        default=1.0,
        help="the hand's size relative to the default hand (bone lengths of the skeleton)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files (never the input)")
    logs.add_arguments(parser)
    return parser


@error_boundary("maghand export")
def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    if not (args.bvh or args.csv or args.c3d):
        parser.error("give at least one of --bvh, --csv, --c3d")
    from maghand.exports import ExportError, frame_rate_hz, poses_of
    from maghand.forward.hand import HandModel
    from maghand.io.outputs import check_outputs
    from maghand.io.recording import load

    given = check_outputs({"--bvh": args.bvh, "--csv": args.csv, "--c3d": args.c3d}, (args.recording,), args.overwrite)
    outputs = {option.lstrip("-"): path for option, path in given.items()}
    rec = load(args.recording)
    side = args.hand or rec.attrs.get("hand", "right")
    if side not in ("right", "left"):
        raise ExportError(f"{args.recording}: hand {side!r} is not one hand; give --hand right or --hand left")
    poses, valid = poses_of(rec, args.source, str(args.recording))
    rate = frame_rate_hz(rec.time)
    hand = HandModel(side).scaled(args.hand_scale) if args.hand_scale != 1.0 else HandModel(side)
    if "bvh" in outputs:
        from maghand.exports.bvh import write_bvh

        write_bvh(outputs["bvh"], poses, valid, hand, 1.0 / rate)
    if "csv" in outputs:
        from maghand.exports.table import write_csv

        write_csv(outputs["csv"], rec.time, poses, valid)
    if "c3d" in outputs:
        from maghand.exports.c3d import write_c3d

        write_c3d(outputs["c3d"], poses, valid, hand, rate, args.source)
    print(
        f"{args.recording}: {rec.n_frames} frames ({int(valid.sum())} valid, {rate:.1f} frames/s, {side} hand) -> "
        + ", ".join(str(p) for p in outputs.values())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
