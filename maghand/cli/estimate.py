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
``--lag N`` (refined, offline only) smooths the refined trajectory over 2 N + 1 frames centred on each frame.
The output is written under a temporary name and renamed into place; the input is never written over.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from maghand import logs
from maghand.config import command_parser
from maghand.io.outputs import OutputError, check_output
from maghand.io.recording import Recording, RecordingError, load, save
from maghand.live.adapter import ESTIMATORS, FieldCheck, LiveEstimator
from maghand.live.offline import estimate_recording

log = logging.getLogger("maghand.estimate")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument("--recording", type=Path, required=True, help="input recording (.h5)")
    parser.add_argument("--out", type=Path, required=True, help="output recording (.h5); never the input")
    parser.add_argument("--model", type=Path, default=None, help="exported run (default models/general)")
    parser.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="refined",
        help="refined: the network's pose fitted to the voltages by the physics; net: the network alone",
    )
    parser.add_argument(
        "--hand",
        choices=("right", "left", "auto"),
        default=None,
        help="the hand's side (default: the recording's 'hand' attribute; auto: both tried)",
    )
    parser.add_argument("--device", type=Path, default=None, help="device profile: correct every frame first")
    parser.add_argument("--free-gains", action="store_true", help="refined: fit the 7 marker gains with the pose")
    parser.add_argument(
        "--hand-scale",
        type=float,
        default=None,
        help="refined: hand size relative to the default hand (default: chosen over the first frames)",
    )
    parser.add_argument("--lag", type=int, default=0, help="refined: fixed-lag smoothing over 2 lag + 1 frames")
    parser.add_argument("--noise-v", type=float, default=None, help="noise sigma per channel, V (default 40 dB's)")
    parser.add_argument(
        "--residual-threshold",
        type=float,
        default=None,
        help="residual above which a frame is 'field distortion' and not valid (the adapter's default)",
    )
    parser.add_argument(
        "--runtime",
        choices=("auto", "litert", "onnx", "tf"),
        default="litert",
        help="the network's runtime (default litert, the adapter's usual choice)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out (never the input)")
    logs.add_arguments(parser)
    return parser


def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    if args.model is None:
        from maghand.net.estimator import default_run

        args.model = default_run("general")
    if args.lag < 0:
        parser.error(f"--lag must be 0 or more, got {args.lag}")
    try:
        check_output(args.out, (args.recording, args.device, args.model / "metadata.json"), args.overwrite)
    except OutputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from maghand.forward.device import DeviceProfileError
    from maghand.net.estimator import ModelError

    try:
        rec = load(args.recording)
        side = args.hand or rec.attrs.get("hand")
        side = side if side in ("right", "left") else "auto"
        live = LiveEstimator(
            {side: args.model},
            device=args.device,
            runtime=args.runtime,
            estimator=args.estimator,
            free_gains=args.free_gains,
            hand_scale=args.hand_scale,
            field_check=FieldCheck(True, args.noise_v, args.residual_threshold),
        )
    except (RecordingError, ModelError, DeviceProfileError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if live.n_markers != rec.n_markers:
        print(
            f"error: {args.recording}: {rec.n_markers} marker channels, the run {args.model} reads {live.n_markers}",
            file=sys.stderr,
        )
        return 2
    start = time.perf_counter()
    out = estimate_recording(rec, live, args.lag if args.estimator == "refined" else 0)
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
    log.info(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
