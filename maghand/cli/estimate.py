"""Hand poses for a recording, offline, by the live adapter's own code: the network, then the refined fit.

    maghand estimate --recording IN.h5 --out OUT.h5                      # models/general, refined
    maghand estimate --recording IN.h5 --out OUT.h5 --estimator net --model models/paper
    maghand estimate --recording IN.h5 --out OUT.h5 --device device.json --free-gains --lag 3

Every frame goes through maghand.live.adapter.LiveEstimator.estimate_frame, as a frame from the serial port
would (device correction, 6-frame window with the recorded sequence numbers, network, refined fit), so the
poses equal what the adapter emitted for the same frames. Writes a recording in the documented format
(docs/recording-format.md) whose ``pose`` is the estimate (NaN where it is not valid) and ``valid`` the
estimate's validity; ``extras/estimate`` holds every frame's estimate, ``extras/residual`` the fit's reduced
chi-square, ``extras/position_std_m`` the palm position's standard deviation (m), and ``extras/input_pose`` /
``extras/input_valid`` the input's own pose and flags; the voltages, ``pose_true`` and the attributes are kept.
``--lag N`` smooths the trajectory as the adapter's ``--lag N`` does (maghand.live.lag): the same poses.
The output is written under a temporary name and renamed into place; the input is never written over.
Where the input has ground truth (``pose_true``, or a valid ``pose``), the estimate's median errors are logged
(``maghand score OUT.h5`` gives the table, per-finger errors and a CDF figure).
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from maghand import logs
from maghand.config import command_parser
from maghand.io.outputs import check_output
from maghand.io.recording import Recording, load, save
from maghand.live.adapter import FieldCheck, LiveEstimator, estimator_options, model_options
from maghand.live.offline import estimate_recording

log = logging.getLogger("maghand.estimate")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument("--recording", type=Path, required=True, help="input recording (.h5)")
    parser.add_argument("--out", type=Path, required=True, help="output recording (.h5); never the input")
    model_options(parser, two_hands=False)  # the adapter's own declarations: one default each
    estimator_options(parser)
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out (never the input)")
    logs.add_arguments(parser)
    return parser


@error_boundary("maghand estimate")
def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    if args.model is None:
        from maghand.net.estimator import default_run

        args.model = default_run("general")
    from maghand.net.estimator import check_compatible

    check_output(args.out, (args.recording, args.device, args.model / "metadata.json"), args.overwrite)
    rec = load(args.recording)
    side = args.hand or rec.attrs.get("live_hand") or rec.attrs.get("hand")  # as the adapter did, if it made it
    side = side if side in ("right", "left") else "auto"
    live = LiveEstimator(
        {side: args.model},
        trust_model=args.trust_model,
        device=args.device,
        runtime=args.runtime,
        estimator=args.estimator,
        free_gains=args.free_gains,
        hand_scale=args.hand_scale,
        field_check=FieldCheck(args.field_check, args.noise_v, args.residual_threshold),
    )
    # a recording of another device (frequencies, coil pitch, markers) is not estimated (docs/model-contract.md)
    check_compatible(rec, live.metadata, args.recording)
    start = time.perf_counter()
    out = estimate_recording(rec, live, args.lag)
    seconds = time.perf_counter() - start
    pose = np.where(out["valid"][:, None], out["pose"], np.nan)
    attrs = {
        **rec.attrs,
        "hand": out["hand"] or rec.attrs.get("hand", "right"),
        "estimator": args.estimator,
        "estimated_from": str(args.recording),
        "model": str(args.model),
        "lag_frames": int(args.lag),
    }
    if args.device:
        attrs["device_profile"] = str(args.device)
    extras = {
        **rec.extras,
        "estimate": out["pose"],
        "residual": out["residual"],
        "position_std_m": out["position_std_m"],
        "input_pose": rec.pose,
        "input_valid": rec.valid,
    }
    save(Recording(rec.time, rec.voltages, pose, out["valid"], rec.pose_true, attrs, extras), args.out)
    from maghand.live.summary import percent

    valid = int(out["valid"].sum())
    residuals = out["residual"][np.isfinite(out["residual"])]
    log.info(
        f"{rec.n_frames} frames in {seconds:.1f} s ({rec.n_frames / max(seconds, 1e-9):.0f} frames/s), "
        f"{valid} valid ({percent(valid, rec.n_frames)})"
        + (f"; residual median {np.median(residuals):.2f}" if residuals.size else "")
    )
    log_score(rec, out, args.out)
    log.info(f"wrote {args.out}")
    return 0


def log_score(rec: Recording, out: dict, path: Path) -> None:
    """The estimate's median errors where the input has ground truth (maghand score tells more)."""
    from maghand.live.scoring import ScoreError, medians_line, score, truth_of

    try:
        truth, truth_valid, kind = truth_of(rec)
        report = score(out["pose"], out["valid"], truth, truth_valid)[0]
    except ScoreError:  # no truth, or no frame with a valid estimate: nothing to score
        return
    log.info(f"against the {kind} truth, {medians_line(report)} (maghand score {path} for more)")


if __name__ == "__main__":
    sys.exit(main())
