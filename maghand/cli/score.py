"""The paper's metrics of a recording's estimate against its ground truth: a table, per-finger errors, a CDF figure.

    maghand score poses.h5                          # the estimate maghand estimate wrote, against the truth in it
    maghand score session.h5 --plot cdf.png         # a recording without an estimate: estimated now (models/general)
    maghand score poses.h5 --json > score.json      # the same numbers as JSON (SI units: m, degrees), for scripts
    maghand score session.h5 --estimate-from estimator --model models/paper --estimator net --truth recorded

The estimate (``--estimate-from``, default auto) is the file's own (``extras/estimate``: maghand estimate's
output, with its validity, or maghand live --record's) or, where the file has none, one made now by
``maghand estimate``'s code and defaults. The truth (``--truth``, default auto) is the exact simulated pose
``pose_true`` where the file has it, else the recorded pose where valid (for maghand estimate's output, its
input's). Scored: the frames with a valid truth and a valid estimate (``--include-invalid``: every finite
estimate). Errors as in the paper and maghand.metrics: palm position (mm), palm rotation (the paper's quaternion
distance |q - p|, and the geodesic angle in degrees), finger angles (degrees, all 25 and per finger); median and
p90, the median over frames with a full 6-frame history, and the paper's median.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from maghand import logs
from maghand.cli.boundary import error_boundary
from maghand.cli.options import add_hand_choice, figure_path
from maghand.config import command_parser

log = logging.getLogger("maghand.score")

ESTIMATE_FROM = ("auto", "recording", "estimator")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from maghand.live.scoring import TRUTHS

    parser = command_parser(__doc__, prog)
    parser.add_argument("recording", type=Path, help="the recording (.h5) with ground truth")
    parser.add_argument(
        "--estimate-from",
        choices=ESTIMATE_FROM,
        default="auto",
        help="the file's extras/estimate (recording), one made now (estimator), or the first there is "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--truth",
        choices=TRUTHS,
        default="auto",
        help="exact: pose_true (simulated); recorded: the recorded pose; auto: exact where the file has it "
        "(default: %(default)s)",
    )
    parser.add_argument(
        "--model", type=Path, default=None, help="estimator: the exported run (default: models/general)"
    )
    parser.add_argument(
        "--estimator",
        choices=("refined", "net"),
        default="refined",
        help="estimator: refined (network, then the physics fit) or net (default: %(default)s)",
    )
    parser.add_argument(
        "--include-invalid",
        action="store_true",
        help="also score frames whose estimate is not valid (default: only valid ones)",
    )
    parser.add_argument(
        "--plot", type=figure_path, default=None, help="write the error CDFs as a figure (.png, .pdf or .svg)"
    )
    add_hand_choice(parser, "score")
    parser.add_argument("--json", action="store_true", help="print the score as JSON (SI units) instead of tables")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --plot file")
    logs.add_arguments(parser)
    return parser


@error_boundary("maghand score")
def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    from maghand.errors import MaghandError
    from maghand.io.outputs import check_output
    from maghand.io.recording import load
    from maghand.live.scoring import medians_line, recorded_estimate, score, tables, truth_of

    if args.plot is not None:
        check_output(args.plot, (args.recording,), args.overwrite, "--plot")
    rec = load(args.recording)
    truth, truth_valid, kind = truth_of(rec, args.truth, str(args.recording))
    held = None if args.estimate_from == "estimator" else recorded_estimate(rec, args.hand, str(args.recording))
    if held is None and args.estimate_from == "recording":
        raise MaghandError(
            f"{args.recording}: no extras/estimate (maghand estimate writes one); give --estimate-from estimator"
        )
    if held is None:
        from maghand.live.api import estimate

        log.info(f"{args.recording}: estimating its {rec.n_frames} frames ({args.estimator}) to score them")
        made = estimate(rec, args.model, args.estimator)
        held, source = (made.pose, made.valid), f"estimated now ({args.estimator})"
    else:
        source = "extras/estimate"
        if args.model is not None or args.estimator != "refined":
            log.warning(
                f"{args.recording}: its own estimate is scored; --model and --estimator apply with "
                "--estimate-from estimator"
            )
    report, frames, errors = score(*held, truth, truth_valid, args.include_invalid)
    report["recording"] = str(args.recording)
    report["estimate"] = source
    report["truth"] = kind
    if args.plot is not None:
        from maghand.plots import plot_error_cdfs

        plot_error_cdfs(errors, args.plot, f"{args.recording.name}: errors of the estimate ({kind} truth)")
    counts = report["frames"]
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"{args.recording}: {source} against the {kind} truth, {counts['scored']} frames scored "
            f"({counts['with_truth']} with truth, {counts['estimate_valid']} of them with a valid estimate, "
            f"of {counts['total']})"
        )
        print("\n".join(tables(report)))
        print(medians_line(report))
    if args.plot is not None:
        log.info(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
