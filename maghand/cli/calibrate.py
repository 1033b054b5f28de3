"""Calibrate to one tracker unit, or correct a recording with a calibration.

    maghand calibrate --recording REC.h5 --out device.json                # fit a device profile
    maghand calibrate --apply device.json --recording IN.h5 --out OUT.h5  # a corrected copy of a recording

Fitting needs a recording with ground truth (what the recorder writes), of
the hand moving freely over the whole array: 60 s is enough, 10 s (300
valid frames) is the least accepted. The profile holds per-coil gains,
per-marker gains and the in-phase background per channel, with one-sigma
uncertainties and a fit report (maghand.classical.calibrate). Use it with
``--apply`` (a corrected copy of a recording), the live adapter's
``--device device.json`` (every frame corrected before the model), or as
``simulator.device_profile`` of a training configuration (train for the unit).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from maghand import logs

log = logging.getLogger("maghand.calibrate")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parts = __doc__.split("\n\n")
    parser = argparse.ArgumentParser(prog=prog, description=parts[0],
                                     epilog="examples:\n" + parts[1] + "\n\n" + "\n\n".join(parts[2:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", type=Path, required=True, help="recording (.h5) with ground truth")
    parser.add_argument("--out", type=Path, required=True, help="device profile (.json), or with --apply a .h5")
    parser.add_argument("--apply", type=Path, default=None, metavar="DEVICE_JSON",
                        help="correct --recording with this profile and write --out")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out (never an input)")
    parser.add_argument("--config", default="paper",
                        help="configuration whose simulator section is the nominal tracker (default: paper)")
    logs.add_arguments(parser)
    return parser


def main(argv=None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    logs.configure(args.verbose, args.quiet)
    from maghand.classical.calibrate import CalibrationError, apply_profile, calibrate
    from maghand.config import ConfigError, load_config
    from maghand.forward.device import DeviceProfile, DeviceProfileError
    from maghand.forward.model import ForwardModel, reference_peak_v
    from maghand.io import recording
    from maghand.io.outputs import OutputError, check_output
    from maghand.io.recording import RecordingError
    from maghand.sim.sessions import simulator_from_config

    try:
        check_output(args.out, (args.recording, args.apply), args.overwrite)
        rec = recording.load(args.recording)
        if args.apply is not None:
            profile = DeviceProfile.load(args.apply, n_markers=rec.n_markers)
            profile.check_plausible(reference_peak_v(ForwardModel.for_layout(
                rec.attrs["marker_frequencies_hz"], rec.attrs["coil_pitch_m"], rec.attrs["coil_radius_m"]).tracker),
                str(args.apply))
            recording.save(apply_profile(rec, profile), args.out)
            log.info(f"wrote {args.out} ({rec.n_frames} frames corrected by {args.apply})")
            return 0
        sim = simulator_from_config(load_config(args.config))
        profile, report = calibrate(rec, sim, source=str(args.recording))
        profile.save(args.out, report)
        log.info(json.dumps(report, indent=1))
        log.info(f"wrote {args.out}")
        return 0
    except (RecordingError, CalibrationError, DeviceProfileError, ConfigError, OutputError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
