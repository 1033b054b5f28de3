"""Calibration without a rig: how well a unit is calibrated from unlabelled free motion, and what it buys.

    python reproduce/selfcal.py                          # 3 units, 30 / 60 / 120 s, and the adaptation run
    python reproduce/selfcal.py --parts adaptation       # only the adaptation (keeps the calibration results)
    python reproduce/selfcal.py --units 1 --durations 60 --held-out-frames 300
    python reproduce/selfcal.py --calibration-protocol calibration   # the motion a guided calibration asks for

Each simulated unit is drawn as issue 37 says (:func:`draw_unit`: coil gains uniform +-3 %, marker gains +-10 %,
an in-phase background of 1-3 noise sigmas per channel, the markers' resonance with Q 50-200 and mutual coupling
between them, a per-session drift of 1 noise sigma a minute RMS) and worn by a hand 0.92-1.08 times the default
size. The unit records free motion (30 frames/s; ``--calibration-protocol calibration``: the tilted, low, wide
motion a guided calibration asks for, maghand.sim.motion.CALIBRATION_MOTION) with no ground truth for each of
--durations; ``maghand calibrate``'s
route without truth fits a profile from it (maghand.classical.selfcal). For comparison the 60 s recording is also
calibrated with its (noisy optical) ground truth (maghand.classical.calibrate). Then a held-out free-motion
session of the same unit and hand is estimated, frame by frame as the adapter does (the hand's size chosen by the
live estimator), by the refined estimator and by the
generalist alone (models/general, --estimator net), under each condition: the nominal (ideal) unit, the unit
uncalibrated, calibrated with truth, calibrated without truth from each duration; scored against the exact pose.
The distortion flag's false alarms are the clean held-out frames whose refined residual exceeds the calibrated
threshold (maghand.live.plausibility.DISTORTION_THRESHOLD); its detection, the frames of a second held-out session
(the hand holding a steel mug, DISTORTING) whose refined palm is off by more than FAILED_PALM_M that it flags,
with the unit calibrated without truth from the longest duration.

The adaptation run: a unit whose physics the training simulator does not model — its coil array
``--pitch-error`` (1.5 %) larger than nominal while its recordings state the nominal layout — records
``--adaptation-seconds`` of free motion without truth; ``reproduce/train.py --config configs/adapt.yaml
--recording`` fine-tunes the generalist on it (refined-fit labels mixed into the stream). The generalist before
and after is scored on a held-out session of that unit, and on every row of the evaluation suite
(maghand.net.suite, the nominal unit). Writes results/selfcal/: metrics.json, README.md, selfcal.png.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import in_range, positive_float, positive_int, seed

import argparse
import json
import logging
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from maghand import logs
from maghand.io.outputs import replaced_atomically
from maghand.report import HEADLINE, MEASURES, medians, table, write_report

if TYPE_CHECKING:
    from maghand.forward.device import DeviceProfile

log = logging.getLogger("maghand.selfcal")

ESTIMATORS = ("refined", "net")


#: Issue 37's draw of units and hands: background (noise sigmas), the markers' Q (log-uniform), the hand's size.
BACKGROUND_SIGMAS = (1.0, 3.0)
QUALITY_FACTORS = (50.0, 200.0)
HAND_SCALES = (0.92, 1.08)
#: How the README names each calibration protocol.
PROTOCOL_WORDS = {"free": "free motion", "calibration": "tilted, low, wide motion (the calibration protocol)"}
#: The object of the detection session: a steel mug of 25 mm radius held under the palm (reproduce/distortion.py's).
DISTORTING = ("steel", 0.025)
#: A frame whose refined palm is this far off is a failed one the flag should catch, m (reproduce/distortion.py's).
FAILED_PALM_M = 0.005


def draw_unit(rng: np.random.Generator, sigma_v: float) -> tuple[DeviceProfile, float]:
    """A unit of the documented spread (maghand.sim.units: gains, a quadrature background of 20 sigmas) with its
    in-phase background, Q and coupling and a drift of 1 sigma a minute, and the size of the hand that wears it
    (relative to the default), as issue 37 draws them."""
    from maghand.sim.units import planted_unit

    background = float(rng.uniform(*BACKGROUND_SIGMAS))
    quality = float(np.exp(rng.uniform(*np.log(QUALITY_FACTORS))))
    scale = float(rng.uniform(*HAND_SCALES))
    unit = planted_unit(
        rng, sigma_v, background, 20.0, drift_std_v_per_s=sigma_v / 60.0, quality_factor=quality, mutual_coupling=True
    )
    return unit, scale


def estimate(
    rec, run: Path, estimator: str, profile_path: Path | None, hindsight: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (N, 32), validity and residuals of a recording, as ``maghand estimate --device`` gives them (in
    ``hindsight``, its default: maghand.live.hindsight; else as the adapter, ``--as-live``)."""
    from maghand.live.offline import estimate_recording
    from maghand.live.estimate import LiveEstimator

    live = LiveEstimator({"right": run}, device=profile_path, runtime="litert", estimator=estimator)
    out = estimate_recording(rec, live, hindsight=hindsight and estimator == "refined")
    return out["pose"], out["valid"], out["residual"]


def scores(pose: np.ndarray, truth: np.ndarray) -> dict:
    """Median errors over the frames with a pose (an invalid frame is counted in ``valid_fraction`` instead)."""
    from maghand.metrics import per_frame_errors

    rows = np.all(np.isfinite(pose), axis=1) & np.all(np.isfinite(truth), axis=1)
    errors = per_frame_errors(pose[rows], truth[rows])
    return medians(errors, HEADLINE)


def one_unit(index: int, args, config, run: Path) -> dict:
    from maghand.cli.calibrate import calibrate_with_truth, calibrate_without_truth
    from maghand.live.plausibility import DISTORTION_THRESHOLD
    from maghand.sim.sessions import simulator_from_config
    from maghand.sim.variation import scaled_hand

    nominal = simulator_from_config(config)  # the nominal tracker, the default hand: what calibrate is told
    sigma = float(nominal.noise_std[0, 0])
    unit, scale = draw_unit(np.random.default_rng(args.seed + index), sigma)
    unit_sim = simulator_from_config(config)
    unit_sim.device = unit
    unit_sim.hand = scaled_hand("right", scale)
    nominal_unit = simulator_from_config(config)  # the same hand on the nominal unit
    nominal_unit.hand = scaled_hand("right", scale)
    rate = nominal.config.rate_hz
    entry = {
        "unit": index,
        "quality_factor": unit.quality_factor,
        "hand_scale": scale,
        "background_sigmas": float(np.std(unit.background_v) / sigma),
        "calibrations": {},
        "conditions": {},
    }
    profiles = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in args.durations:
            rec = unit_sim.session(
                args.calibration_protocol, int(seconds * rate), seed=10_000 + 100 * index + int(seconds)
            )
            profile, report = calibrate_without_truth(rec, nominal, f"unit {index}, {seconds:g} s", run)
            path = Path(tmp) / f"selfcal_{seconds:g}.json"
            profile.save(path, report)
            profiles[f"without truth, {seconds:g} s"] = path
            entry["calibrations"][f"without truth, {seconds:g} s"] = gain_errors(profile, unit, report, scale) | {
                "reduced_chi2": report["reduced_chi2"],
                "seconds_to_fit": report["start_poses_s"] + report["joint_fit_s"],
            }
            if seconds == 60:
                with_truth, truth_report = calibrate_with_truth(rec, nominal, f"unit {index}, 60 s with truth")
                path = Path(tmp) / "truth.json"
                with_truth.save(path)
                profiles["with truth, 60 s"] = path
                entry["calibrations"]["with truth, 60 s"] = gain_errors(with_truth, unit, truth_report, scale)
        held_seed = 20_000 + index
        held_unit = unit_sim.session("free", args.held_out_frames, seed=held_seed)
        held_nominal = nominal_unit.session("free", args.held_out_frames, seed=held_seed)
        conditions = {
            "nominal unit": (held_nominal, None),
            "uncalibrated": (held_unit, None),
            **{name: (held_unit, path) for name, path in profiles.items()},
        }
        for name, (rec, path) in conditions.items():
            entry["conditions"][name] = {}
            for estimator in ESTIMATORS:
                pose, valid, residual = estimate(rec, run, estimator, path, not args.as_live)
                result = scores(np.where(valid[:, None], pose, np.nan), rec.pose_true) | {
                    "valid_fraction": float(valid.mean())
                }
                if estimator == "refined":
                    finite = np.isfinite(residual)
                    result["false_alarms"] = float(np.mean(residual[finite] > DISTORTION_THRESHOLD))
                entry["conditions"][name][estimator] = result
            log.info(
                f"[unit {index}] {name}: refined {entry['conditions'][name]['refined']['palm_position_m'] * 1e3:.2f}"
                f" mm, net {entry['conditions'][name]['net']['palm_position_m'] * 1e3:.2f} mm, false alarms "
                f"{100 * entry['conditions'][name]['refined']['false_alarms']:.1f} %"
            )
        longest = f"without truth, {max(args.durations):g} s"
        entry["detection"] = detection(
            unit_sim, args.held_out_frames, held_seed, run, profiles[longest], not args.as_live
        ) | {"profile": longest}
        log.info(f"[unit {index}] detection: {entry['detection']}")
    return entry


def detection(unit_sim, frames: int, seed: int, run: Path, profile_path: Path, hindsight: bool) -> dict:
    """The distortion flag on a held-out session of the unit (``unit_sim``: its device and hand) holding the
    DISTORTING object, estimated with the calibrated profile (in ``hindsight`` or not, as :func:`estimate`): the failed frames (refined palm off by more than
    FAILED_PALM_M) and the share of them flagged, and the share of all frames flagged."""
    from dataclasses import replace

    from maghand.live.plausibility import DISTORTION_THRESHOLD
    from maghand.metrics import per_frame_errors
    from maghand.sim.objects import held_sphere
    from maghand.sim.simulator import Simulator

    metal, radius = DISTORTING
    holding = Simulator(replace(unit_sim.config, objects=(held_sphere(radius, metal),)))
    holding.device, holding.hand = unit_sim.device, unit_sim.hand
    rec = holding.session("free", frames, seed=seed)
    pose, valid, residual = estimate(rec, run, "refined", profile_path, hindsight)
    flagged = ~(residual <= DISTORTION_THRESHOLD)  # a frame with no residual (no fit) counts as flagged
    rows = np.all(np.isfinite(pose), axis=1)
    palm = np.full(len(pose), np.inf)  # a frame with no pose has failed
    palm[rows] = per_frame_errors(pose[rows], rec.pose_true[rows])["palm_position_m"]
    failed = palm > FAILED_PALM_M
    return {
        "failed_frames": int(failed.sum()),
        "detected": float(np.mean(flagged[failed])) if failed.any() else None,
        "flagged": float(np.mean(flagged)),
    }


def gain_errors(profile, unit, report: dict, hand_scale: float) -> dict:
    """Median relative error of the fitted gain products against the unit's, and of no calibration; each gain's
    and the hand size's error in its stated standard errors (the gains in the fit's gauge: coil gains of
    geometric mean 1), the fraction within 3 of them, and the quality factor and hand size fitted."""
    fitted = profile.marker_gains[:, None] * profile.coil_gains[None, :]
    truth = unit.marker_gains[:, None] * unit.coil_gains[None, :]
    geo = float(np.exp(np.mean(np.log(unit.coil_gains))))
    errors = np.r_[profile.coil_gains - unit.coil_gains / geo, profile.marker_gains - unit.marker_gains * geo]
    se = np.r_[
        np.asarray(profile.uncertainty.get("coil_gains", np.full(32, np.nan)), dtype=float),
        np.asarray(profile.uncertainty.get("marker_gains", np.full(unit.marker_gains.size, np.nan)), dtype=float),
    ]
    if report.get("hand_scale_se"):
        errors, se = np.r_[errors, report["hand_scale"] - hand_scale], np.r_[se, report["hand_scale_se"]]
    z = np.abs(errors) / se
    return {
        "gain_product_error": float(np.median(np.abs(fitted / truth - 1))),
        "uncalibrated_gain_product_error": float(np.median(np.abs(1 / truth - 1))),
        "within_3_se": float(np.mean(z[np.isfinite(z)] <= 3)) if np.isfinite(z).any() else None,
        "parameters_with_se": int(np.isfinite(z).sum()),
        "quality_factor": float(profile.quality_factor),
        "hand_scale": report.get("hand_scale"),
        "hand_scale_se": report.get("hand_scale_se"),
    }


def adaptation(args, config) -> dict:
    """The adaptation run on the mismatched unit: recorded, adapted, scored before and after."""
    import subprocess
    from dataclasses import replace as replaced

    from maghand.config import load_config
    from maghand.io.recording import Recording, save
    from maghand.net.estimator import load
    from maghand.net.evaluation import predict_recording
    from maghand.net.suite import suite_sessions
    from maghand.sim.sessions import simulator_from_config
    from maghand.sim.simulator import Simulator
    from maghand.sim.units import without_truth

    nominal = simulator_from_config(config)
    layout = nominal.config.coils
    larger = replaced(layout, pitch=layout.pitch * (1 + args.pitch_error))
    unit = Simulator(replaced(nominal.config, coils=larger))
    rate = nominal.config.rate_hz

    def as_nominal(rec):  # what such a unit's recording says: the nominal layout
        return Recording(
            rec.time,
            rec.voltages,
            rec.pose,
            rec.valid,
            rec.pose_true,
            {**rec.attrs, "coil_pitch_m": layout.pitch},
            rec.extras,
        )

    out = {
        "unit": f"coil array {100 * args.pitch_error:g} % larger than nominal (pitch "
        f"{larger.pitch * 1e3:.2f} mm, stated {layout.pitch * 1e3:.2f} mm)",
        "adaptation_seconds": args.adaptation_seconds,
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rec = unit.session("free", int(args.adaptation_seconds * rate), seed=30_000)
        save(without_truth(rec, coil_pitch_m=layout.pitch), tmp / "unit.h5")
        command = [
            sys.executable,
            "reproduce/train.py",
            "--config",
            str(args.adapt_config),
            "--recording",
            str(tmp / "unit.h5"),
            "--run",
            "adapted",
            "--models-dir",
            str(tmp / "models"),
            "--results-dir",
            str(tmp / "results"),
            "--progress",
            "0",
            "--quiet",
        ]
        subprocess.run(command, check=True)
        adapted_meta = json.loads((tmp / "models" / "adapted" / "metadata.json").read_text())
        out["labels"] = adapted_meta["training_data"]["adapted_on"][0]
        out["adapt_config"] = {"path": str(args.adapt_config), "training": load_config(args.adapt_config)["training"]}
        before, after = load(args.run), load(tmp / "models" / "adapted")
        held = as_nominal(unit.session("free", args.held_out_frames, seed=30_001))
        out["held_out"] = {
            name: scores(predict_recording(net, held), held.pose_true)
            for name, net in (("before", before), ("after", after))
        }
        rows = {}
        for name, rec in suite_sessions(config).items():
            truth = rec.pose_true if rec.pose_true is not None else rec.pose
            rows[name] = {
                label: scores(predict_recording(net, rec), truth)
                for label, net in (("before", before), ("after", after))
            }
        out["suite"] = rows
    out["held_out_palm_change"] = (
        out["held_out"]["after"]["palm_position_m"] / out["held_out"]["before"]["palm_position_m"] - 1
    )
    out["suite_worst_ratio"] = max(r["after"][k] / r["before"][k] for r in out["suite"].values() for k in HEADLINE)
    log.info(
        f"adaptation: held-out palm {out['held_out']['before']['palm_position_m'] * 1e3:.2f} -> "
        f"{out['held_out']['after']['palm_position_m'] * 1e3:.2f} mm; worst suite ratio "
        f"{out['suite_worst_ratio']:.2f}"
    )
    return out


def summary(units: list[dict]) -> dict:
    """Medians over units, per condition and estimator, and each condition's ratio to the nominal unit."""
    out = {}
    for name in units[0]["conditions"]:
        out[name] = {}
        for estimator in ESTIMATORS:
            values = {
                key: float(np.median([u["conditions"][name][estimator][key] for u in units]))
                for key in units[0]["conditions"][name][estimator]
            }
            nominal = {
                key: float(np.median([u["conditions"]["nominal unit"][estimator][key] for u in units]))
                for key in HEADLINE
            }
            values["over_nominal"] = {key: values[key] / nominal[key] for key in HEADLINE}
            values["worst_over_nominal"] = {  # the worst unit's own ratio to its hand on the nominal unit
                key: float(
                    max(
                        u["conditions"][name][estimator][key] / u["conditions"]["nominal unit"][estimator][key]
                        for u in units
                    )
                )
                for key in HEADLINE
            }
            out[name][estimator] = values
    out["gains"] = {
        name: float(np.median([u["calibrations"][name]["gain_product_error"] for u in units]))
        for name in units[0]["calibrations"]
    }
    out["gains"]["uncalibrated"] = float(
        np.median([next(iter(u["calibrations"].values()))["uncalibrated_gain_product_error"] for u in units])
    )
    detected = [u["detection"]["detected"] for u in units if u.get("detection", {}).get("detected") is not None]
    if detected:
        out["detection"] = {
            "median": float(np.median(detected)),
            "worst": float(np.min(detected)),
            "units": len(detected),
            "failed_frames": int(sum(u["detection"]["failed_frames"] for u in units if "detection" in u)),
        }
    out["within_3_se"] = {  # over every unit's parameters with a stated standard error
        name: float(
            sum(u["calibrations"][name]["within_3_se"] * u["calibrations"][name]["parameters_with_se"] for u in units)
            / sum(u["calibrations"][name]["parameters_with_se"] for u in units)
        )
        for name in units[0]["calibrations"]
        if all(u["calibrations"][name]["within_3_se"] is not None for u in units)
    }
    return out


def readme(report: dict) -> str:
    s = report["summary"]
    lines = [
        "# Calibration without a rig",
        "",
        "Written by `reproduce/selfcal.py` from `metrics.json`. "
        f"{len(report['units'])} simulated units (coils ±3 %, markers ±10 %, background 1–3 σ, Q 50–200 with mutual "
        "coupling, drift 1 σ a minute), each worn by a hand 0.92–1.08 times the default size, each calibrated from "
        f"unlabelled {PROTOCOL_WORDS[report.get('calibration_protocol', 'free')]} (`maghand calibrate` without "
        "truth) and, for comparison, from 60 s with ground "
        f"truth; then a held-out free-motion session of {report['held_out_frames']} frames of the same unit and "
        "hand estimated as "
        + (
            "`maghand estimate` does by default (in hindsight: the hand chosen first, forward and backward)"
            if report.get("held_out_estimate") == "hindsight"
            else "the adapter does"
        )
        + ". Medians over units of the per-session medians, against the exact "
        "pose; ×nominal = the condition over the same hand on the nominal unit (the worst unit's own ratio after "
        "the slash).",
        "",
    ]
    rows = []
    for name, per in s.items():
        if name in ("gains", "within_3_se", "detection"):
            continue
        for estimator in ESTIMATORS:
            v = per[estimator]
            rows.append(
                [
                    name,
                    estimator,
                    *(f"{v[k] * MEASURES[k].scale:.2f}" for k in HEADLINE),
                    *(f"{v['over_nominal'][k]:.2f} / {v['worst_over_nominal'][k]:.2f}" for k in HEADLINE),
                    f"{100 * v['false_alarms']:.1f} %" if "false_alarms" in v else "—",
                ]
            )
    lines += table(
        [
            "condition",
            "estimator",
            *(MEASURES[k].label for k in HEADLINE),
            *(f"{MEASURES[k].name} ×nominal, median / worst" for k in HEADLINE),
            "residual > 3",
        ],
        rows,
    )
    lines += [
        "",
        *table(
            ["calibration", "gain product error (median over channels and units)", "gains and hand size within 3 SE"],
            [
                [
                    name,
                    f"{100 * value:.2f} %",
                    f"{100 * s['within_3_se'][name]:.1f} %" if name in s.get("within_3_se", {}) else "—",
                ]
                for name, value in s["gains"].items()
            ],
        ),
        "",
        *table(
            ["unit", "Q", "hand", "calibration", "Q fitted", "hand fitted (± SE)"],
            [
                [
                    str(u["unit"]),
                    f"{u['quality_factor']:.0f}",
                    f"{u['hand_scale']:.3f}",
                    name,
                    f"{c['quality_factor']:.0f}",
                    f"{c['hand_scale']:.3f} ± {c['hand_scale_se']:.3f}" if c.get("hand_scale_se") else "—",
                ]
                for u in report["units"]
                for name, c in u["calibrations"].items()
            ],
        ),
    ]
    d = s.get("detection")
    if d:
        lines += [
            "",
            f"The distortion flag (residual > 3) on a held-out session of each unit holding a {DISTORTING[0]} mug of "
            f"{DISTORTING[1] * 1e3:.0f} mm radius, with the unit calibrated without truth: of the frames whose refined "
            f"palm is off by more than {FAILED_PALM_M * 1e3:.0f} mm ({d['failed_frames']} over {d['units']} units), "
            f"{100 * d['median']:.1f} % flagged (median over units; worst unit {100 * d['worst']:.1f} %).",
        ]
    lines += ["", "![palm error against the calibration recording's length](selfcal.png)", ""]
    a = report.get("adaptation")
    if a:
        lines += [
            "## Adaptation to a unit the simulator does not model",
            "",
            f"Unit: {a['unit']}. {a['adaptation_seconds']:g} s of its free motion, unlabelled: "
            f"{a['labels']['windows']} windows labelled by the refined fit (residual limit "
            f"{a['labels']['residual_limit']:.2f}, the recording's median {a['labels']['residual_median']:.2f}); "
            f"`reproduce/train.py --config {a['adapt_config']['path']} --recording` from models/general "
            f"(learning rate {a['adapt_config']['training']['learning_rate']:g}, "
            f"{a['adapt_config']['training']['epochs']} epochs, recorded share "
            f"{a['adapt_config']['training']['recorded_fraction']:g} of every batch). The generalist "
            "alone (no refined fit) before and after:",
            "",
        ]
        rows = {"held-out, the unit": a["held_out"], **{f"suite: {k}": v for k, v in a["suite"].items()}}
        lines += table(
            [
                "session",
                *(f"{MEASURES[k].name} {when} ({MEASURES[k].unit})" for k in HEADLINE for when in ("before", "after")),
            ],
            [
                [name, *(f"{v[when][k] * MEASURES[k].scale:.2f}" for k in HEADLINE for when in ("before", "after"))]
                for name, v in rows.items()
            ],
        )
        lines += [
            "",
            f"Held-out palm error changed by {100 * a['held_out_palm_change']:+.1f} %; the worst suite row "
            f"after / before: {a['suite_worst_ratio']:.2f}.",
            "",
        ]
    return "\n".join(lines)


def figure(report: dict, path: Path) -> None:
    from maghand.plots import new_figure

    s = report["summary"]
    fig, ax = new_figure(figsize=(6, 3.6))
    durations = report["durations_s"]
    for estimator, color in zip(ESTIMATORS, ("tab:blue", "tab:orange")):
        values = [s[f"without truth, {d:g} s"][estimator]["palm_position_m"] * 1e3 for d in durations]
        ax.plot(durations, values, "o-", color=color, label=f"{estimator}: without truth")
        for name, style in (("nominal unit", ":"), ("uncalibrated", "--"), ("with truth, 60 s", "-.")):
            if name in s:
                ax.axhline(
                    s[name][estimator]["palm_position_m"] * 1e3,
                    color=color,
                    linestyle=style,
                    linewidth=1,
                    label=f"{estimator}: {name}",
                )
    ax.set(xlabel="unlabelled calibration recording (s)", ylabel="held-out palm error, median (mm)", xscale="log")
    ax.set_xticks(durations, [f"{d:g}" for d in durations])
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    with replaced_atomically(path) as partial:
        fig.savefig(partial, dpi=120)


@error_boundary("selfcal.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--units", type=positive_int, default=3)
    parser.add_argument("--seed", type=seed, default=0)
    parser.add_argument("--durations", type=positive_float, nargs="+", default=[30.0, 60.0, 120.0], help="s")
    parser.add_argument("--held-out-frames", type=positive_int, default=600)
    parser.add_argument(
        "--calibration-protocol",
        choices=("free", "calibration"),
        default="free",
        help="the calibration recordings' motion: the free protocol (issue 37's), or the calibration protocol "
        "(what a guided calibration asks for); the held-out sessions are free motion either way",
    )
    parser.add_argument("--run", type=Path, default=Path("models/general"))
    parser.add_argument("--out", type=Path, default=Path("results/selfcal"))
    parser.add_argument(
        "--parts",
        nargs="+",
        choices=("calibration", "adaptation"),
        default=["calibration", "adaptation"],
        help="what to run (the other part is kept)",
    )
    parser.add_argument(
        "--pitch-error", type=in_range(float, -0.5, 0.5), default=0.015, help="the mismatched unit's coil pitch error"
    )
    parser.add_argument("--adaptation-seconds", type=positive_float, default=120.0)
    parser.add_argument(
        "--as-live",
        action="store_true",
        help="estimate the held-out sessions as the adapter does (maghand estimate --as-live), not in hindsight",
    )
    parser.add_argument(
        "--adapt-config",
        type=Path,
        default=Path("configs/adapt.yaml"),
        help="the adaptation's configuration (default the shipped one)",
    )
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    from maghand.config import load_config

    config = load_config()
    previous = json.loads((args.out / "metrics.json").read_text()) if (args.out / "metrics.json").exists() else {}
    report = {key: previous[key] for key in previous if key != "adaptation"} if "calibration" not in args.parts else {}
    if "calibration" in args.parts:
        units = [one_unit(k, args, config, args.run) for k in range(args.units)]
        report.update(
            {
                "scored_against": "exact simulated pose",
                "durations_s": list(args.durations),
                "held_out_frames": args.held_out_frames,
                "calibration_protocol": args.calibration_protocol,
                "held_out_estimate": "as live" if args.as_live else "hindsight",
                "seed": args.seed,
                "run": str(args.run),
                "units": units,
                "summary": summary(units),
            }
        )
    if not report:
        parser.error(f"{args.out}/metrics.json holds no calibration results: run --parts calibration first")
    report["adaptation"] = adaptation(args, config) if "adaptation" in args.parts else previous.get("adaptation")
    args.out.mkdir(parents=True, exist_ok=True)
    write_report(args.out, report, readme(report))
    figure(report, args.out / "selfcal.png")
    log.info(f"wrote {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
