"""Calibrate to one tracker unit, or correct a recording with a calibration.

    maghand calibrate --recording REC.h5 --out device.json                # fit a device profile
    maghand calibrate --recording live.h5 --out device.json --no-truth    # no optical rig: no ground truth
    maghand calibrate --apply device.json --recording IN.h5 --out OUT.h5  # a corrected copy of a recording
    maghand calibrate --recording REC.h5 --out device.json --quality-factor 80   # the markers' Q known
    maghand calibrate --recording REC.h5 --out device.json --hand-scale 1.05     # the hand's size measured
    maghand calibrate --live /dev/ttyACM0 --out device.json   # guided: asks for motion until all is determined

With ground truth (what the recorder writes) the gains and background are fitted on the optical poses
(maghand.classical.calibrate), then jointly with the poses of --frames frames started from them (the optical
poses' own error biases the first fit). Without it (a recording with no valid pose, e.g. ``maghand live --record``, or
``--no-truth``) the network's poses refined by the physics with free marker gains start a joint fit of the
poses of --frames frames and the unit's parameters (maghand.classical.selfcal; docs/calibration.md says how
long and varied the motion must be). Either way the hand moves freely over the whole array, up and down:
60 s is enough, 10 s (300 frames) is the least accepted. Every report states the motion's coverage (what it
determines, maghand.classical.coverage) and a warning names what it leaves undetermined; ``--live`` tracks the
tracker at PORT, records the session (``--record``) and says what motion the undetermined parameters need
until none is left (maghand.live.guide), then fits the recording. The calibrating hand's size is fitted with the unit
(a marker's gain trades against where it sits on the finger) unless --hand-scale tells it; the report states it
with its standard error, and the profile is the unit's alone. The profile holds per-coil gains,
per-marker gains and the in-phase background per channel, with one-sigma
uncertainties and a fit report. Use it with
``--apply`` (a corrected copy of a recording), the live adapter's
``--device device.json`` (every frame corrected before the model), or as
``simulator.device_profile`` of a training configuration (train for the unit).
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import json
import logging
import sys
from pathlib import Path

from maghand import logs
from maghand.cli.options import in_range, in_range_or
from maghand.config import command_parser

log = logging.getLogger("maghand.calibrate")

#: Without truth, the rate (frames/s) at which a recording's start poses are estimated.
START_RATE_HZ = 30.0
#: --live: the longest session, s (a guided calibration usually ends within one to two minutes).
MAX_DURATION_S = 300.0
#: --live: the serial port's baud rate, bit/s (maghand live's default).
BAUD = 3_000_000


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    given = parser.add_mutually_exclusive_group(required=True)
    given.add_argument("--recording", type=Path, help="recording (.h5), with or without ground truth")
    given.add_argument(
        "--live",
        metavar="PORT",
        default=None,
        help="a guided calibration: track the tracker at PORT (a serial device or pyserial URL), say which "
        "parameters the motion has not yet determined and what motion determines them, stop once all are (or at "
        "--max-duration), then fit the session's recording (--record) without truth",
    )
    parser.add_argument("--out", type=Path, required=True, help="device profile (.json), or with --apply a .h5")
    parser.add_argument(
        "--apply",
        type=Path,
        default=None,
        metavar="DEVICE_JSON",
        help="correct --recording with this profile and write --out",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out (never an input)")
    parser.add_argument(
        "--config",
        default="paper",
        help="configuration whose simulator section is the nominal tracker (default: paper)",
    )
    parser.add_argument(
        "--no-truth",
        action="store_true",
        help="ignore the recording's pose: calibrate from the voltages alone (automatic when the "
        "recording has no valid pose)",
    )
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        help="without truth: the run whose poses start the fit (default models/general)",
    )
    parser.add_argument(
        "--frames",
        type=in_range(int, 50),
        default=None,
        help="frames fitted jointly with the unit (default 240)",
    )
    parser.add_argument(
        "--quality-factor",
        type=quality_factor,
        default="auto",
        metavar="Q",
        help="the markers' quality factor: auto (fitted with the unit, default), none (no resonance modelled), or "
        f"the markers' own from their data sheet ({QUALITY_LOW:g}-{QUALITY_HIGH:g}: held)",
    )
    parser.add_argument(
        "--hand-scale",
        type=hand_scale,
        default=None,
        metavar="S",
        help="the calibrating hand's size relative to the default hand: fit (fitted with the unit, default; the "
        f"report states it) or a measured size ({SCALE_LOW:g}-{SCALE_HIGH:g}: held)",
    )
    live = parser.add_argument_group("with --live")
    live.add_argument(
        "--record",
        type=Path,
        default=None,
        help="where the live session is recorded (default: --out with the suffix .h5); kept whatever the fit says",
    )
    live.add_argument(
        "--max-duration",
        type=in_range(float, 10.0),
        default=MAX_DURATION_S,
        metavar="S",
        help=f"end the session after S seconds even if a parameter is undetermined (default {MAX_DURATION_S:g})",
    )
    live.add_argument(
        "--web",
        type=in_range(int, 0, 65535),
        default=None,
        metavar="PORT",
        help="also serve the browser view on this port of localhost, the guide's prompt under the hand",
    )
    live.add_argument("--baud", type=in_range(int, 1), default=BAUD, help=f"serial baud rate (default {BAUD})")
    logs.add_arguments(parser)
    return parser


#: The quality factors --quality-factor accepts (an LC marker's Q; "none" is 0, the plain physics) besides auto.
QUALITY_LOW, QUALITY_HIGH = 5.0, 10000.0
#: --quality-factor: "auto" (fitted), "none" (0.0) or a number within QUALITY_LOW-QUALITY_HIGH.
quality_factor = in_range_or({"auto": "auto", "none": 0.0}, float, QUALITY_LOW, QUALITY_HIGH)

#: The hand sizes --hand-scale accepts (relative to the default hand; maghand live's --hand-scale range) besides fit.
SCALE_LOW, SCALE_HIGH = 0.5, 2.0
#: --hand-scale: "fit" (None: fitted with the unit) or a size within SCALE_LOW-SCALE_HIGH.
hand_scale = in_range_or({"fit": None}, float, SCALE_LOW, SCALE_HIGH)


def told_or_fitted(model, quality: str | float) -> tuple:
    """The model and whether self_calibrate fits the markers' quality factor: ``quality`` "auto" fits it (from the
    model's), a number is told to the model (0: none modelled) and held."""
    from maghand.classical.selfcal import told_quality

    if quality == "auto":
        return model, True
    return told_quality(model, float(quality)), False


def coverage_report(model, poses, fit_scale: bool, fit_quality: bool, source: str, frames: int) -> dict:
    """The coverage of a recording's motion (maghand.classical.coverage) for a joint fit of ``frames`` frames, for
    its report; each parameter it leaves undetermined logged as a warning with the motion that determines it (the
    fit still runs, its stated uncertainty of that parameter large)."""
    from maghand.classical.coverage import predicted_coverage

    coverage = predicted_coverage(model, poses, fit_scale, fit_quality, frames)
    missing = coverage.undetermined()
    if missing:
        log.warning(
            f"{source}: the motion leaves {', '.join(missing)} undetermined (predicted standard errors above the "
            f"targets); for a better calibration, record again with this motion: {'; '.join(coverage.prompts())}"
        )
    return coverage.as_report()


def calibrate_with_truth(
    rec, sim, source: str, frames: int | None = None, quality: str | float = "auto", scale: float | None = None
):
    """The profile and report of a recording with ground truth: the closed form of every channel against the
    optical poses (maghand.classical.calibrate), then the joint fit of the unit and the poses of ``frames``
    frames (maghand.classical.selfcal) started from the optical poses, where the recording allows one (else the
    closed form stands, and the report says why). The optical pose's own error reaches the closed form through
    the forward model (multiplicative, largest near the array) and biases its gains and background: measured on
    a unit of issue 37's draw (60 s at 30 frames/s), gain products 2.7 % off and the background 1.9 noise sigmas
    RMS, every frame of a later session flagged as distorted; the joint fit from the same poses 0.5 % and
    0.3 sigma, 97.7 % of the frames valid. Both fit the recording's own hand side (``hand`` attribute); the
    markers' quality factor as ``quality`` says (:func:`told_or_fitted`), the hand's size as ``scale`` does
    (None: fitted by the joint fit; the closed form is at the size told, or the default)."""
    import numpy as np

    from maghand.classical.calibrate import CalibrationError, calibrate
    from maghand.classical.handsize import scaled_model
    from maghand.classical.selfcal import DEFAULT_FRAMES, self_calibrate
    from maghand.forward.model import forward_of

    side = rec.attrs.get("hand")
    model = forward_of(sim)
    model = scaled_model(model, side if side in ("right", "left") else "right", 1.0 if scale is None else scale)
    model, fit_quality = told_or_fitted(model, quality)
    closed, closed_report = calibrate(rec, model, source=source)
    optical = np.where((rec.valid & np.all(np.isfinite(rec.pose), axis=1))[:, None], rec.pose, np.nan)
    try:
        joint = self_calibrate(
            rec.voltages,
            optical,
            model,
            frames=frames or DEFAULT_FRAMES,
            source=source,
            fit_quality=fit_quality,
            hand_scale=scale,
        )
    except CalibrationError as err:
        log.warning(f"the closed-form profile against the optical poses is kept: no joint fit ({err})")
        closed_report["method"] = "closed form against the optical poses (no joint fit: see joint_fit_refused)"
        closed_report["joint_fit_refused"] = str(err)
        return closed, closed_report
    report = dict(joint.report)
    report["coverage"] = coverage_report(model, optical, scale is None, fit_quality, source, frames or DEFAULT_FRAMES)
    report["method"] = "joint fit of poses and unit parameters, started from the optical poses"
    report["frames"] = int(rec.n_frames)
    report["frames_used"] = closed_report["frames_used"]
    report["closed_form"] = {
        key: closed_report[key]
        for key in ("residual_over_noise_median", "marker_gain_range", "coil_gain_range", "marker_gain_se_median")
    }
    return joint.profile, report


def calibrate_without_truth(
    rec,
    sim,
    source: str,
    run=None,
    frames: int | None = None,
    quality: str | float = "auto",
    scale: float | None = None,
):
    """The profile and report of a recording with no ground truth: start poses by the live estimator (``run``'s
    network, default models/general, refined with free marker gains), then the joint fit of ``frames`` frames
    (maghand.classical.selfcal), the markers' quality factor as ``quality`` says (:func:`told_or_fitted`), the
    hand's size as ``scale`` does (None: fitted with the unit; a number also tells the start poses' estimator).
    ``sim``: the nominal tracker (a Simulator or ForwardModel)."""
    import time

    import numpy as np

    from maghand.classical.selfcal import DEFAULT_FRAMES, self_calibrate
    from maghand.live.offline import estimate_recording
    from maghand.forward.model import forward_of
    from maghand.io.recording import Recording
    from maghand.live.estimate import LiveEstimator
    from maghand.io.recording import check_compatible
    from maghand.net.run import default_run

    side = rec.attrs.get("hand")
    side = side if side in ("right", "left") else "auto"
    start = time.perf_counter()
    live = LiveEstimator({side: run or default_run("general")}, runtime="litert", free_gains=True, hand_scale=scale)
    check_compatible(rec, live.metadata, source)  # a recording of another device: RecordingError
    # The start poses of a fast recording are estimated at about START_RATE_HZ: the joint fit uses a few hundred
    # frames, and every fourth frame of a 120 frames/s stream is as good a start as each one, at a quarter the cost.
    steps = np.diff(rec.time)
    every = max(1, int(round(1.0 / (np.median(steps[steps > 0]) * START_RATE_HZ)))) if rec.n_frames > 1 else 1
    picked = np.arange(0, rec.n_frames, every)
    thinned = Recording(
        rec.time[picked],
        rec.voltages[picked],
        rec.pose[picked],
        rec.valid[picked],
        attrs=rec.attrs,
        extras={
            "sequence": np.arange(picked.size),
            "device_time_s": np.asarray(rec.extras.get("device_time_s", rec.time))[picked],
        },
    )
    starts = estimate_recording(thinned, live)
    estimated = time.perf_counter() - start
    side = starts["hand"] if starts["hand"] in ("right", "left") else "right"
    model = forward_of(sim)
    model, fit_quality = told_or_fitted(model.with_hand(type(model.hand)(side)), quality)
    poses = np.full((rec.n_frames, 32), np.nan)
    poses[picked] = np.where(starts["valid"][:, None], starts["pose"], np.nan)
    coverage = coverage_report(model, poses, scale is None, fit_quality, source, frames or DEFAULT_FRAMES)
    result = self_calibrate(
        rec.voltages,
        poses,
        model,
        frames=frames or DEFAULT_FRAMES,
        source=source,
        fit_quality=fit_quality,
        hand_scale=scale,
    )
    result.report.update(
        {
            "coverage": coverage,
            "hand": side,
            "start_poses_s": round(estimated, 2),
            "joint_fit_s": round(time.perf_counter() - start - estimated, 2),
            "start_poses_valid": int(starts["valid"].sum()),
            "start_poses_every": int(every),
            "frames": int(rec.n_frames),
        }
    )
    return result.profile, result.report


def guided_session(args, sim) -> dict:
    """``--live``: a live session at ``args.live`` recorded to ``args.record`` (main makes it --out with .h5 where
    not given), its poses guiding the user (maghand.live.guide) until every parameter is determined or
    ``--max-duration``; what the guide saw (for the report). CalibrationError where the
    session ended with an error (its exit code)."""
    import contextlib
    import os
    import signal
    import time

    from maghand.classical.calibrate import CalibrationError
    from maghand.forward.model import forward_of
    from maghand.live.guide import CalibrationGuide
    from maghand.live.session import run
    from maghand.live.settings import AdapterSettings

    model = forward_of(sim)
    guide = CalibrationGuide(
        lambda side: told_or_fitted(model.with_hand(type(model.hand)(side)), args.quality_factor)[0],
        fit_scale=args.hand_scale is None,
        fit_quality=args.quality_factor == "auto",
    )
    settings = AdapterSettings(
        args.live,
        baud=args.baud,
        record=args.record,
        overwrite=args.overwrite,
        free_gains=True,
        hand_scale=args.hand_scale,
        model=args.model,
        duration=args.max_duration,
        web=args.web,
    )
    log.info(f"calibration: move the hand freely over the whole array, up and down; recording to {args.record}")
    start = time.monotonic()
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    guide.start()
    try:
        # the session's poses go to its recording and the guide, not to the terminal (its stdout by default)
        with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
            code = run(settings, on_pose=guide.on_pose, stop_event=guide.done)  # Ctrl-C ends it: then the fit
    finally:
        guide.close()
        for sig, handler in handlers.items():  # the session's own (a Ctrl-C during the fit interrupts the fit)
            signal.signal(sig, handler)
    if code != 0:
        raise CalibrationError(f"{args.live}: the live session ended with exit code {code}; nothing was fitted")
    if not guide.done.is_set():
        coverage = guide.check()  # the last poses too
        missing = coverage.undetermined() if coverage is not None else ["every parameter"]
        log.warning(
            f"calibration: --max-duration ({args.max_duration:g} s) reached with {', '.join(missing) or 'nothing'} "
            f"undetermined{'; ' + guide.reason if guide.reason else ''}: fitting what {args.record} holds"
        )
    return {
        "port": args.live,
        "session_s": round(time.monotonic() - start, 1),
        "complete": guide.done.is_set(),
        "frames_kept": guide.frames(),
    }


@error_boundary("maghand calibrate")
def main(argv=None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    logs.configure(args.verbose, args.quiet)
    import numpy as np

    from maghand.classical.calibrate import CalibrationError, apply_profile
    from maghand.config import load_config
    from maghand.forward.device import DeviceProfile
    from maghand.forward.model import ForwardModel, reference_peak_v
    from maghand.io import recording
    from maghand.io.outputs import check_output, check_outputs
    from maghand.sim.sessions import simulator_from_config

    if args.apply is not None and args.live is not None:
        raise CalibrationError("--apply corrects a --recording; it does not apply to --live")
    check_output(args.out, (args.recording, args.apply), args.overwrite)
    guided = None
    if args.live is not None:
        args.record = args.record if args.record is not None else args.out.with_suffix(".h5")
        check_outputs({"--out": args.out, "--record": args.record}, (), args.overwrite)
        guided = guided_session(args, simulator_from_config(load_config(args.config)))
        args.recording, args.no_truth = args.record, True
    elif args.record is not None or args.max_duration != MAX_DURATION_S or args.baud != BAUD or args.web is not None:
        raise CalibrationError("--record, --max-duration, --baud and --web apply to --live only")
    rec = recording.load(args.recording)
    if args.apply is not None:
        profile = DeviceProfile.load(args.apply, n_markers=rec.n_markers)
        profile.check_plausible(
            reference_peak_v(
                ForwardModel.for_layout(
                    rec.attrs["marker_frequencies_hz"], rec.attrs["coil_pitch_m"], rec.attrs["coil_radius_m"]
                ).tracker
            ),
            str(args.apply),
        )
        recording.save(apply_profile(rec, profile), args.out)
        log.info(f"wrote {args.out} ({rec.n_frames} frames corrected by {args.apply})")
        return 0
    sim = simulator_from_config(load_config(args.config))
    truth = bool(np.any(rec.valid & np.all(np.isfinite(rec.pose), axis=1)))
    if args.no_truth or not truth:
        if not np.all(np.isfinite(rec.voltages)):
            bad = int(np.sum(~np.all(np.isfinite(rec.voltages), axis=(1, 2))))
            raise CalibrationError(
                f"{args.recording}: {bad} frames hold non-finite voltages; calibration needs clean frames"
            )
        profile, report = calibrate_without_truth(
            rec, sim, str(args.recording), args.model, args.frames, args.quality_factor, args.hand_scale
        )
    else:
        profile, report = calibrate_with_truth(
            rec, sim, str(args.recording), args.frames, args.quality_factor, args.hand_scale
        )
    if guided is not None:
        report["guided"] = guided
    profile.save(args.out, report)
    log.info(json.dumps(report, indent=1))
    log.info(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
