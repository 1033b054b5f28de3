"""Does calibration to one unit pay? Errors before and after, against the nominal device.

    python reproduce/calibration_study.py                   # 3 units, writes results/calibration/
    python reproduce/calibration_study.py --units 1 --classical-frames 30

Each simulated unit has unknown gains (uniform +-3 % per coil, +-10 % per
marker) and a background of ``--background-sigmas`` noise sigmas per channel
(in phase; and ten times that in quadrature, which demodulation rejects). A
60 s calibration recording of free motion with recorded (noisy optical)
ground truth is simulated on the unit and fitted (maghand.classical.calibrate);
the paper's evaluation session is then simulated on the nominal device and on
the unit, and scored raw and corrected by the fitted profile, against the
exact pose: the paper run, the generalist (on every frame) and the two-step
route (on the first --classical-frames). Writes results/calibration/:
metrics.json, README.md.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import non_negative_float, non_negative_int, positive_float, positive_int, seed

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np

from maghand import logs
from maghand.report import HEADLINE, MEASURES, medians, table, write_report

if TYPE_CHECKING:
    from maghand.forward.device import DeviceProfile

log = logging.getLogger("maghand.calibration_study")

CONDITIONS = ("nominal device", "unit, raw", "unit, calibrated")


def random_unit(
    rng: np.random.Generator, sigma_v: float, background_sigmas: float, n_markers: int = 7
) -> DeviceProfile:
    """A unit of the documented spread (maghand.sim.units), its quadrature background ten times the in-phase one."""
    from maghand.sim.units import planted_unit

    return planted_unit(rng, sigma_v, background_sigmas, 10 * background_sigmas, n_markers)


@error_boundary("calibration_study.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--units", type=positive_int, default=3)
    parser.add_argument("--seed", type=seed, default=0)
    parser.add_argument("--background-sigmas", type=non_negative_float, default=2.0)
    parser.add_argument("--calibration-seconds", type=positive_float, default=60.0)
    parser.add_argument("--classical-frames", type=non_negative_int, default=100)
    parser.add_argument("--runs", nargs="+", default=["paper", "general"])
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--out", type=Path, default=Path("results/calibration"))
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)

    from maghand.config import load_config
    from maghand.net.estimator import load
    from maghand.sim.sessions import simulator_from_config

    config = load_config()
    nominal = simulator_from_config(config)
    estimators = {name: load(args.models_dir / name) for name in args.runs}
    rng = np.random.default_rng(args.seed)
    report = {
        "scored_against": "exact simulated pose",
        "units": [],
        "calibration_seconds": args.calibration_seconds,
        "background_sigmas": args.background_sigmas,
        "classical_frames": args.classical_frames,
    }
    for unit_index in range(args.units):
        unit = random_unit(rng, float(nominal.noise_std[0, 0]), args.background_sigmas)
        report["units"].append(study_unit(unit_index, unit, config, estimators, args))
    report["summary"] = summary(report)
    write_report(args.out, report, readme(report))
    log.info(f"wrote {args.out}/")
    return 0


def study_unit(index: int, unit, config: dict, estimators: dict, args) -> dict:
    """One unit calibrated from a recording with ground truth, and every estimator's medians on the paper's
    evaluation session on the nominal device, on the unit raw, and on the unit corrected by the fitted profile."""
    from maghand.classical.calibrate import apply_profile, calibrate
    from maghand.classical.ik import HandIK
    from maghand.classical.inverse import MarkerInverse
    from maghand.metrics import per_frame_errors
    from maghand.net.evaluation import predict_recording
    from maghand.sim.sessions import simulator_from_config

    nominal, data = simulator_from_config(config), config["data"]
    unit_sim = simulator_from_config(config)
    unit_sim.device = unit  # the unit's fixed imperfections, the nominal noise
    cal_rec = unit_sim.session("free", int(round(args.calibration_seconds * nominal.config.rate_hz)), seed=1000 + index)
    fitted, fit_report = calibrate(cal_rec, nominal, source=f"unit {index} calibration recording")
    unit_eval = unit_sim.session(data["protocol"], data["eval_frames"], data["eval_seed"])
    sessions = {
        "nominal device": nominal.session(data["protocol"], data["eval_frames"], data["eval_seed"]),
        "unit, raw": unit_eval,
        "unit, calibrated": apply_profile(unit_eval, fitted),
    }
    gains, true_gains = fitted.marker_gains[:, None] * fitted.coil_gains, unit.marker_gains[:, None] * unit.coil_gains
    entry = {
        "unit": index,
        "fit_report": fit_report,
        "gain_product_error_median": float(np.median(np.abs(gains / true_gains - 1))),
        "gain_product_spread_median": float(np.median(np.abs(true_gains - 1))),
        "estimators": {},
    }
    for name, estimator in estimators.items():
        entry["estimators"][f"CNN {name}"] = {
            cond: medians(per_frame_errors(predict_recording(estimator, rec), rec.pose_true))
            for cond, rec in sessions.items()
        }
    part = slice(0, args.classical_frames)
    if args.classical_frames:
        inverse, ik = MarkerInverse(nominal), HandIK(nominal.hand)
        entry["estimators"]["two-step"] = {
            cond: medians(
                per_frame_errors(ik.fit_session(inverse.fit_session(rec.voltages[part])), rec.pose_true[part])
            )
            for cond, rec in sessions.items()
        }
    for name, values in entry["estimators"].items():
        log.info(
            f"[unit {index}] {name}: "
            + "; ".join(f"{cond} {values[cond]['palm_position_m'] * 1e3:.3g} mm" for cond in CONDITIONS)
        )
    return entry


def summary(report: dict) -> dict:
    """Per estimator and measure: medians over units of each condition, and calibrated / nominal."""
    out = {}
    for name in report["units"][0]["estimators"]:
        out[name] = {}
        for measure in HEADLINE:
            values = {
                cond: float(np.median([u["estimators"][name][cond][measure] for u in report["units"]]))
                for cond in CONDITIONS
            }
            values["calibrated_over_nominal"] = values["unit, calibrated"] / values["nominal device"]
            values["raw_over_nominal"] = values["unit, raw"] / values["nominal device"]
            out[name][measure] = values
    return out


def readme(report: dict) -> str:
    lines = [
        "# Calibration to one unit",
        "",
        "Written by `reproduce/calibration_study.py`. Simulated units with unknown gains (uniform ±3 % per coil, "
        f"±10 % per marker) and a background of {report['background_sigmas']:g} noise sigmas per channel; each "
        f"calibrated from {report['calibration_seconds']:g} s of free motion with recorded (noisy optical) ground "
        "truth, then the paper's evaluation session scored on the nominal device, on the unit raw, and on the "
        "unit corrected by the fitted profile. Medians over the units of the per-session medians, against the "
        f"exact pose; the two-step route on the first {report['classical_frames']} frames.",
        "",
    ]
    rows = [
        [name, MEASURES[m].label, *(MEASURES[m].show(v[c]) for c in CONDITIONS), f"{v['calibrated_over_nominal']:.2f}"]
        for name, measures in report["summary"].items()
        for m, v in measures.items()
    ]
    lines += table(["estimator", "measure", *CONDITIONS, "calibrated / nominal"], rows)
    rows = [
        [
            u["unit"],
            f"{u['gain_product_error_median'] * 100:.2f} %",
            f"{u['gain_product_spread_median'] * 100:.2f} %",
            f"{u['fit_report']['residual_over_noise_median']:.2f}",
        ]
        for u in report["units"]
    ]
    lines += [
        "",
        *table(
            [
                "unit",
                "gain product error after fit (median)",
                "gain product spread before (median)",
                "residual / noise (median)",
            ],
            rows,
        ),
    ]
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
