"""Real-time hand pose from an IM3D-style tracker on a serial port: ``maghand live``.

    maghand live --port /dev/ttyUSB0                                   # models/general, refined, JSON lines
    maghand live --port socket://127.0.0.1:7777 --udp 9870 --record live.h5
    maghand live --port /dev/ttyUSB0 --lsl maghand --web 8765          # Lab Streaming Layer and the browser view

Reads frames with pyserial (a device path or any pyserial URL), decodes them (maghand.io.protocol), demodulates
raw ADC blocks by FFT, keeps the 6-frame window (maghand.live.window), runs the run's model (LiteRT, ONNX Runtime
or TensorFlow: ``--runtime``, maghand.net.runtimes), finishes its pose by the physics (``--estimator refined``)
and emits each pose as a JSON line (stdout or ``--out``), optionally as a UDP datagram to a localhost port, as a
sample of a Lab Streaming Layer outlet (``--lsl``, maghand.live.lsl) and to the browser view (``--web``,
maghand.live.webview): the stages of maghand.live.session. Its options become one AdapterSettings
(maghand.live.settings), checked here before the port opens. docs/live-output.md.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import sys
from pathlib import Path

from maghand import logs
from maghand.cli.options import (
    DURATION,
    STATUS,
    add_options,
    host,
    in_range,
    non_negative_int,
    option,
    overwrite,
    port,
    positive_float,
    positive_int,
    residual,
    volts,
    volts_or_zero,
)
from maghand.live.plausibility import DISTORTION_THRESHOLD, MIN_SIGNAL_V, UNCALIBRATED_THRESHOLD
from maghand.live.settings import ESTIMATORS

EXAMPLES = """examples:
  maghand live --port /dev/ttyUSB0                                  # models/general, refined fit, JSON lines on stdout
  maghand live --port /dev/ttyUSB0 --out poses.jsonl --record session.h5
  maghand live --port socket://127.0.0.1:7777 --lsl maghand --web 8765   # LSL outlet, and the view at
                                                                         # http://127.0.0.1:8765/
  maghand emulate --socket 7777 &                                   # a simulated tracker to try it on
"""

DEVICE_OPTIONS = (
    option("--port", required=True, help="serial device path or pyserial URL (socket://, loop://)"),
    option("--baud", type=positive_int, default=3_000_000, help="serial baud rate (docs/protocol.md)"),
    option(
        "--wait",
        action="store_true",
        help="wait for the device to appear instead of exiting with an error when it cannot be opened",
    ),
    option("--saturation-v", type=volts, default=None, help="reject demodulated values at or above (V)"),
    option(
        "--min-signal-v",
        type=volts_or_zero,
        default=MIN_SIGNAL_V,
        help="a frame whose largest |V| is below this (V) has no hand over the array: valid false",
    ),
    option(
        "--max-fill", type=non_negative_int, default=5, help="longest gap (frames) bridged by holding the last frame"
    ),
)

#: The model's options, declared here once for ``maghand live`` and ``maghand estimate`` (one hand: without
#: :data:`TWO_HANDS_OPTIONS`).
MODEL_OPTIONS = (
    option(
        "--model",
        type=Path,
        default=None,
        help="an exported run (default models/general: either hand, and both on a 14-marker device unless an "
        "output is shaped for one; models/paper is the paper's reproduction)",
    ),
    option(
        "--hand",
        choices=("right", "left", "auto"),
        default=None,
        help="the hand's side (default: a recording's 'hand' attribute, else the run's; auto, or a both-hands "
        "run: chosen from the voltages over the first frames)",
    ),
)
TWO_HANDS_OPTIONS = (
    option("--model-right", type=Path, default=None, help="two hands: the right hand's run (channels 0-6)"),
    option("--model-left", type=Path, default=None, help="two hands: the left hand's run (channels 7-13)"),
)
RUNTIME_OPTIONS = (
    option(
        "--trust-model",
        action="store_true",
        help="run the model's SavedModel graph (a program: only for runs you trust); by default the "
        "verified weights are read as data",
    ),
    option(
        "--runtime",
        choices=("auto", "litert", "onnx", "tf"),
        default="auto",
        help="inference runtime (auto: the fastest of LiteRT and ONNX Runtime the run has files for, "
        "timed at start-up; tf: the SavedModel / .keras route)",
    ),
    option(
        "--device",
        type=Path,
        default=None,
        help="device profile (maghand calibrate): the network reads frames corrected by it; the refined fit "
        "models the unit (gains, Q and coupling) on frames with its background removed",
    ),
)

#: The estimator's options, declared here once for ``maghand live`` and ``maghand estimate``.
ESTIMATOR_OPTIONS = (
    option(
        "--estimator",
        choices=ESTIMATORS,
        default="refined",
        help="refined (default): the network's pose fitted to the frame's voltages by the physics "
        "(residual and position_std_m per record); net: the network alone",
    ),
    option(
        "--free-gains",
        action="store_true",
        help="refined: fit the 7 marker gains with the pose (an uncalibrated unit's marker spread)",
    ),
    option(
        "--lag",
        type=non_negative_int,
        default=0,
        help="smooth each pose over the valid, consecutive frames within this many of it (refined: the tracking "
        "filter's fixed-lag RTS smoother; net: Savitzky-Golay; live: each pose leaves this many frames late; "
        "maghand.live.lag); default 0: none",
    ),
    option(
        "--hand-scale",
        type=in_range(float, 0.5, 2.0),
        default=None,
        help="refined: the user's hand size relative to the default hand (default: chosen from "
        "0.88-1.12 over the first 12 frames)",
    ),
    option(
        "--no-field-check",
        dest="field_check",
        action="store_false",
        help="net: skip the per-frame field-consistency check (no residual, no 'field distortion')",
    ),
    option(
        "--noise-v",
        type=volts,
        default=None,
        help="the unit's noise sigma per channel (V) that the residual is stated in "
        "(default: the nominal 40 dB tracker's, 82 uV)",
    ),
    option(
        "--residual-threshold",
        "--distortion-threshold",
        type=residual,
        default=None,
        help="residual above which a record reads 'field distortion' and is invalid (default "
        f"{DISTORTION_THRESHOLD} with --device, {UNCALIBRATED_THRESHOLD} without: an "
        "uncalibrated unit's gain spread alone raises the residual: calibrate for the tighter one)",
    ),
)

OUTPUT_OPTIONS = (
    option("--out", type=Path, default=None, help="JSON lines file (default stdout)"),
    option("--udp", type=port, default=None, help="also send each pose as a UDP datagram to this port"),
    option("--udp-host", type=host, default="127.0.0.1", help="UDP destination (default localhost)"),
    option(
        "--lsl",
        default=None,
        metavar="NAME",
        help="also stream the poses as a Lab Streaming Layer outlet of this name (type MoCap; docs/lsl.md)",
    ),
    option(
        "--lsl-scope",
        default="machine",
        choices=("machine", "link", "site", "organization", "global"),
        help="how far the LSL outlet can be discovered (default machine: this PC only; site: the "
        "local network, for LabRecorder on another PC)",
    ),
    option(
        "--web",
        type=port,
        default=None,
        metavar="PORT",
        help="serve the live 3D view in the browser on this port (docs/web-view.md)",
    ),
    option(
        "--web-host",
        type=host,
        default="127.0.0.1",
        help="interface the view listens on (default localhost only; 0.0.0.0 shares it on the network)",
    ),
    option("--record", type=Path, default=None, help="record what arrives to this .h5"),
    overwrite("--out or --record file"),
    option("--view", action="store_true", help="live 3D view of the estimated hand (a matplotlib window)"),
)

CALIBRATION_OPTIONS = (
    option(
        "--calibrate-out",
        type=Path,
        default=None,
        metavar="DEVICE_JSON",
        help="refine the unit's profile from this session's frames (no ground truth) and write "
        "it here every --calibrate-every s and at exit; never over another unit's file",
    ),
    option("--unit", default=None, help="the unit's name in the profile (default: the port)"),
    option("--calibrate-every", type=positive_float, default=30.0, help="s of device time between fits"),
    option("--adapt", action="store_true", help="apply the improving profile to the live poses (with --calibrate-out)"),
    option(
        "--adapt-time-constant",
        type=positive_float,
        default=30.0,
        help="s of device time in which the correction moves 63 %% of the way to a new fit",
    ),
)

SESSION_OPTIONS = (
    DURATION,
    option("--max-poses", type=positive_int, default=None, help="stop after this many poses"),
    STATUS.but(default=0.0, help="log a status line (frames, poses, lost, rejected) every N s (0: off)"),
    option(
        "--status-format",
        choices=("text", "json"),
        default="text",
        help="the --status line as readable text, or as the counters' JSON (docs/live-output.md)",
    ),
)


def model_options(parser: argparse.ArgumentParser, two_hands: bool = True) -> None:
    """The model's options (``maghand estimate``: one hand, no ``--model-right`` / ``--model-left``)."""
    add_options(parser, (*MODEL_OPTIONS, *(TWO_HANDS_OPTIONS if two_hands else ()), *RUNTIME_OPTIONS), "the model")


def estimator_options(parser: argparse.ArgumentParser) -> None:
    """The estimator's options and its checks."""
    add_options(parser, ESTIMATOR_OPTIONS, "the estimator and its checks")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from maghand.config import help_formatter

    parser = argparse.ArgumentParser(
        prog=prog,
        description=(__doc__ or "").split("\n\n")[0],
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    add_options(parser, DEVICE_OPTIONS, "the tracker and its frames")
    model_options(parser)
    estimator_options(parser)
    add_options(parser, OUTPUT_OPTIONS, "outputs")
    add_options(parser, CALIBRATION_OPTIONS, "calibration while tracking (docs/calibration.md)")
    add_options(parser, SESSION_OPTIONS, "when the session ends")
    logs.add_arguments(parser)
    return parser


def check_options(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """What the options' types cannot check, refused before the port opens (a mistyped ``--port`` must not have
    emptied last session's files): the combinations, the outputs, the calibration file's unit."""
    from maghand.io.outputs import check_outputs

    if args.model is None and args.model_right is None and args.model_left is None:
        from maghand.net.run import default_run

        args.model = default_run("general")
    if args.calibrate_out is not None and (args.estimator != "refined" or args.model_right or args.model_left):
        parser.error("--calibrate-out needs one hand and --estimator refined (its residual picks the frames)")
    if args.adapt and args.calibrate_out is None:
        parser.error("--adapt needs --calibrate-out")
    inputs = (args.device, args.model, args.model_right, args.model_left)
    check_outputs({"--out": args.out, "--record": args.record}, inputs, args.overwrite)
    if args.calibrate_out is not None:
        from maghand.live.autocal import check_calibration_output

        others = [("--out", args.out), ("--record", args.record)]
        check_calibration_output(args.calibrate_out, args.unit or args.port, others)
    models = [m for m in (args.model, args.model_right, args.model_left) if m is not None]
    if args.model is not None and len(models) > 1:
        parser.error("give --model, or --model-right and/or --model-left")
    if args.hand is not None and args.model is None:
        parser.error("--hand is the side of --model; --model-right and --model-left name their sides")


@error_boundary("maghand live")
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from maghand.config import settings_from
    from maghand.live.settings import AdapterSettings

    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, "adapter")  # TensorFlow only if the tf runtime is opened
    check_options(parser, args)
    settings = settings_from(AdapterSettings, args)
    from maghand.live import session

    if settings.view:
        from maghand.live.view import run_with_view

        return run_with_view(settings, session.run)
    return session.run(settings)  # a bad run or profile is named before any frame is read, by the error boundary


if __name__ == "__main__":
    sys.exit(main())
