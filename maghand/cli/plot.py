"""A session over time as a figure: palm position, chosen finger angles, valid, residual, position std, latency.

    maghand plot poses.h5 --out session.png                      # maghand estimate's output, its truth dashed
    maghand plot live.h5 --out live.png --source estimate        # what maghand live --record estimated
    maghand plot poses.h5 --out fingers.png --angles thumb_proximal_flexion,index_distal_flexion

The poses (``--source``, default auto) are the recording's estimate (``extras/estimate``, with maghand estimate's
validity) where it has one, else its ``pose``. The ground truth, where the file has one (``pose_true``, else the
recorded pose of maghand estimate's input), is drawn dashed; frames that are not valid are shaded. The residual
(``extras/residual``), the palm position's standard deviation (``extras/position_std_m``) and the latency
(``extras/latency_ms`` or ``latency_s``) get a panel each where the recording holds them. Times are the device's
(``extras/device_time_s``) where recorded, else the recording's ``time``, from the first frame. The figure is
written under a temporary name and renamed into place.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from maghand import logs
from maghand.cli.boundary import error_boundary
from maghand.cli.options import add_hand_choice, figure_path
from maghand.config import command_parser

#: The finger angles shown unless told otherwise (names of maghand.pose.FINGER_NAMES).
DEFAULT_ANGLES = ("thumb_proximal_flexion", "index_proximal_flexion", "middle_proximal_flexion")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument("recording", type=Path, help="the recording (.h5, docs/recording-format.md)")
    parser.add_argument("--out", type=figure_path, required=True, help="the figure to write (.png, .pdf or .svg)")
    parser.add_argument(
        "--source",
        choices=("auto", "pose", "estimate"),
        default="auto",
        help="the poses: the recording's pose, its extras/estimate, or the estimate where there is one "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--angles",
        default=",".join(DEFAULT_ANGLES),
        help="finger angles to draw, comma-separated names of the pose vector (default: %(default)s)",
    )
    add_hand_choice(parser, "draw")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    logs.add_arguments(parser)
    return parser


@error_boundary("maghand plot")
def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    from maghand.pose import FINGER_NAMES

    angles = [a.strip() for a in args.angles.split(",") if a.strip()]
    unknown = [a for a in angles if a not in FINGER_NAMES]
    if unknown or not angles:
        parser.error(f"--angles: unknown {', '.join(unknown) or 'nothing given'}; names are {', '.join(FINGER_NAMES)}")
    import numpy as np

    from maghand.errors import MaghandError
    from maghand.io.outputs import check_output
    from maghand.io.recording import load
    from maghand.live.scoring import recorded_estimate, truth_of

    check_output(args.out, (args.recording,), args.overwrite)
    rec = load(args.recording)
    held = None if args.source == "pose" else recorded_estimate(rec, args.hand, str(args.recording))
    if held is None and args.source == "estimate":
        raise MaghandError(f"{args.recording}: no extras/estimate (maghand estimate writes one); use --source pose")
    pose, valid = held if held is not None else (rec.pose, rec.valid)
    if rec.n_frames < 2:
        raise MaghandError(f"{args.recording}: {rec.n_frames} frame(s); a session over time needs two or more")
    try:
        truth = truth_of(rec, "auto")[0] if held is not None or rec.pose_true is not None else None
    except MaghandError:
        truth = None  # nothing to draw beside the poses
    time_s = np.asarray(rec.extras.get("device_time_s", rec.time), dtype=float)
    series = {key: rec.extras.get(key) for key in ("residual", "position_std_m", "latency_ms")}
    if series["latency_ms"] is None and "latency_s" in rec.extras:
        series["latency_ms"] = np.asarray(rec.extras["latency_s"], dtype=float) * 1e3
    from maghand.plots import plot_session

    source = "extras/estimate" if held is not None else "pose"
    plot_session(
        time_s - time_s[0],
        pose,
        valid,
        args.out,
        f"{args.recording.name}: {source}, {rec.n_frames} frames, {int(valid.sum())} valid",
        angles=angles,
        truth=truth,
        **series,
    )
    print(f"{args.recording}: {rec.n_frames} frames ({source}) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
