"""A recording's hand poses for animation and biomechanics tools: BVH, CSV, C3D.

    maghand export poses.h5 --bvh hand.bvh                          # the skeleton and its rotations (Blender, Unity)
    maghand export poses.h5 --csv hand.csv --c3d hand.c3d           # a table; markers and joint centres
    maghand export live.h5 --source estimate --bvh live.bvh         # what maghand live --record estimated

The poses are the recording's ``pose`` (its ground truth, or the estimate that ``maghand estimate`` wrote) or,
with ``--source estimate`` (or by default where no frame has a valid pose), the adapter's per-frame estimate.
Frame times and the rate are the device's clock where the recording has it (``extras/device_time_s``;
maghand.io.timeline), the recording's ``time`` otherwise. Formats and conventions: docs/export.md. Every file
is written under a temporary name and renamed into place; an existing file is replaced only with --overwrite,
and never the recording itself.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import sys
from pathlib import Path

import numpy as np

from maghand import logs
from maghand.cli.options import add_pose_source, in_range
from maghand.config import command_parser


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument("recording", type=Path, help="the recording (.h5, docs/recording-format.md)")
    parser.add_argument("--bvh", type=Path, default=None, help="write the skeleton and its motion as BVH")
    parser.add_argument("--csv", type=Path, default=None, help="write one column per pose value (with units)")
    parser.add_argument("--c3d", type=Path, default=None, help="write the markers and joint centres as C3D points")
    add_pose_source(parser)
    parser.add_argument(
        "--hand",
        choices=("right", "left"),
        default=None,
        help="the hand's side; of a two-hand recording, also which hand's estimate (default: the recording's "
        "'hand' attribute, its first hand's)",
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
    from maghand.exports import ExportError, poses_of
    from maghand.forward.hand import HandModel
    from maghand.io.outputs import check_outputs
    from maghand.io.recording import load
    from maghand.io.timeline import timeline

    given = check_outputs({"--bvh": args.bvh, "--csv": args.csv, "--c3d": args.c3d}, (args.recording,), args.overwrite)
    outputs = {option.lstrip("-"): path for option, path in given.items()}
    rec = load(args.recording)
    side = args.hand or rec.attrs.get("hand", "right")
    if side not in ("right", "left"):
        raise ExportError(f"{args.recording}: hand {side!r} is not one hand; give --hand right or --hand left")
    poses, valid, source = poses_of(rec, args.source, str(args.recording), hand=args.hand)
    frames = timeline(rec, str(args.recording))
    hand = HandModel(side).scaled(args.hand_scale) if args.hand_scale != 1.0 else HandModel(side)
    # the fixed-rate formats hold one frame per period of the device's clock: a lost frame is a gap there
    grid_poses, grid_valid = frames.on_grid(poses, np.nan), frames.on_grid(valid, False)
    if "bvh" in outputs:
        from maghand.exports.bvh import write_bvh

        write_bvh(outputs["bvh"], grid_poses, grid_valid, hand, frames.period_s)
    if "csv" in outputs:
        from maghand.exports.table import write_csv

        write_csv(outputs["csv"], frames.times_s, poses, valid)
    if "c3d" in outputs:
        from maghand.exports.c3d import write_c3d

        write_c3d(outputs["c3d"], grid_poses, grid_valid, hand, frames.rate_hz, source)
    print(
        f"{args.recording}: {rec.n_frames} frames of {source} ({int(valid.sum())} valid, {frames.rate_hz:.2f} "
        f"frames/s and {frames.duration_s:.3f} s by the {frames.source} clock, {side} hand) -> "
        + ", ".join(str(p) for p in outputs.values())
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
