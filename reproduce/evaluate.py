"""Evaluate a trained run on the evaluation session: the paper's Fig. 4, Fig. 5 and its three medians.

    python reproduce/evaluate.py                 # the newest finished run trained here (else the reference 'paper')
    python reproduce/evaluate.py --run paper     # the committed reference: reproduces results/paper/
    python reproduce/evaluate.py --run quick     # a run by name

Predicts with the run's verified weights (weights.h5; nothing is derived) and writes results/<run>/:
metrics.json, errors.csv, README.md, fig4_loss.png, fig5_errors.png (the paper's medians marked, and the
committed reference run's curves beside those of any other run), skeletons.png. Numbers are rounded to a
fixed number of significant digits and PNGs carry no version or date, so that re-scoring a run on the same
data writes the same bytes; where the scores agree with the folder's files within the float noise between CPUs
(1 µm, 0.001°: maghand.net.evaluation.REPRODUCED_WITHIN) but not to the byte, the files are kept as they are.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from maghand import logs
from maghand.cli import boundary
from maghand.cli.boundary import error_boundary
from maghand.cli.options import plain_name
from maghand.errors import MaghandError
from maghand.net.run import newest

log = logging.getLogger("maghand.evaluate")
#: The committed reference run drawn beside any other in Fig. 4 and 5.
REFERENCE = "paper"


def reference_results(args) -> Path | None:
    """results/paper of --results-dir, else of this checkout; None when scoring the reference itself."""
    if args.run == REFERENCE:
        return None
    for folder in (args.results_dir / REFERENCE, Path(__file__).resolve().parents[1] / "results" / REFERENCE):
        if (folder / "errors.csv").exists():
            return folder
    return None


@error_boundary("evaluate.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--run",
        type=plain_name,
        default=None,
        help="run name (default: the finished run trained last in --models-dir, else 'paper', the reference)",
    )
    parser.add_argument(
        "--data",
        type=Path,
        default=None,
        help="evaluation recording (default: <data.dir of the run's config>/eval.h5, simulated if missing)",
    )
    parser.add_argument(
        "--truth",
        choices=("recorded", "exact"),
        default="recorded",
        help="score against the recorded ground truth (as the paper did) or the simulator's exact pose",
    )
    parser.add_argument(
        "--conditions",
        action="store_true",
        help="instead: score the run on all 8 conditions (each hand from each edge)",
    )
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--results-dir", type=Path, default=Path("results"))
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    if args.run is None:
        args.run = newest(args.models_dir)
        log.info(f"scoring run '{args.run}' ({args.models_dir / args.run}; --run NAME scores another)")
    try:
        from maghand.net.evaluation import evaluate_conditions, evaluate_run

        if args.conditions:
            path = evaluate_conditions(args.models_dir / args.run, args.results_dir / args.run)
            table = json.loads(path.read_text())["medians"]
            print(f"wrote {path}")
            for name, row in table.items():
                print(
                    f"  {name:10s} palm {row['palm_position_m'] * 1e3:7.2f} mm  {row['palm_rotation_deg']:6.2f} deg  "
                    f"fingers {row['finger_angle_deg']:6.2f} deg"
                )
            return 0
        out = evaluate_run(
            args.models_dir / args.run, args.results_dir / args.run, args.data, args.truth, reference_results(args)
        )
    except ValueError as err:  # data that do not fit the run (MaghandErrors and OSErrors: the boundary's)
        if isinstance(err, MaghandError):
            raise
        return boundary.report("evaluate.py", err, argv)
    summary = json.loads((out / "metrics.json").read_text())
    print(f"results in {out}/")
    for key in ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg"):
        print(f"  {key:20s} median {summary[key]['median']:.4g}  p90 {summary[key]['p90']:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
