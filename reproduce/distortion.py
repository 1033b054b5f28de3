"""The paper's headline claim, measured: held objects, occlusion and metal near the hand, and the distortion flag.

    python reproduce/distortion.py                       # every condition; about 15 minutes on 2 cores
    python reproduce/distortion.py --frames 300 --classical-frames 60      # a quicker pass

Every condition is the paper's grasping motion (the motion the paper run was
trained on) with the same seed, so motion and noise are identical and only the
object differs; clean sessions of the paper, free and general motions are the
negatives of the flag. Scored against the exact simulated pose: the generalist
(models/general), the paper run (models/paper), any further run in --runs
(the objects-trained variant and its control, when they exist), and the
two-step classical route on the first --classical-frames frames. The optical
ground truth traces lines of sight (maghand.sim.groundtruth) to count what
Leap Motion and OptiTrack would lose. The field-consistency score
(maghand.live.consistency, started from the generalist's pose as in the
adapter) is computed for every frame; its threshold comes from separate clean
calibration sessions. Writes results/distortion/: metrics.json, README.md,
errors.png, optical.png, roc.png.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import non_negative_int, positive_int

import argparse
import logging
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np

from maghand import logs
from maghand import report
from maghand.live.plausibility import DISTORTION_THRESHOLD, UNCALIBRATED_THRESHOLD
from maghand.metrics import per_frame_errors, roc_curve
from maghand.report import table, write_report
from maghand.sim.groundtruth import GroundTruthModel
from maghand.sim.objects import Plate, Ring, Sphere, clearance, held_sphere, object_to_dict
from maghand.sim.simulator import Simulator, SimulatorConfig

log = logging.getLogger("maghand.distortion")

#: Seeds: every object condition shares the first (same motion and noise); the others are clean negatives.
OBJECT_SEED = 301
CLEAN_TEST = (("paper", 302), ("paper", 303), ("free", 304), ("general", 305))
CLEAN_CALIBRATION = (("paper", 311), ("free", 312), ("general", 313))
#: Random units (maghand.forward.device profiles) whose clean sessions test the flag on imperfect hardware.
UNITS, UNIT_SEED = 3, 321
#: A palm error this large is a failed frame, m.
FAILED_PALM_M = 0.005
#: The paper motion's mean palm position (maghand.sim.motion.PaperMotion), m: a tool lies beside it, on the +x side.
PALM_M = np.array([0.0, -0.030, 0.120])


def condition(name: str, group: str, value: float, unit: str, *objects: object) -> dict:
    """One object condition: its name, group (a line of the plots), the varied value in ``unit``, the objects."""
    return {"name": name, "group": group, "value": value, "unit": unit, "objects": objects}


def conditions() -> list[dict]:
    """Every object condition, in the order of the report (a data table: one line a condition kind)."""
    mm = 1e3
    out = [condition("no object", "none", 0, "")]
    for metal, thing in (("plastic", "plastic cup"), ("aluminium", "aluminium cup"), ("steel", "steel mug")):
        radii = (0.015, 0.025) if metal == "steel" else (0.015, 0.025, 0.032)
        out += [
            condition(f"{thing} r={r * mm:.0f} mm", f"held {thing}", r * mm, "radius mm", held_sphere(r, metal))
            for r in radii
        ]
    out += [
        condition(f"gold ring on the {finger}", "ring", k, "finger", Ring(finger=k))
        for k, finger in ((1, "index finger"), (3, "ring finger"))
    ]
    for metal, distances in (("aluminium", (0.02, 0.05, 0.1, 0.2)), ("steel", (0.05, 0.1, 0.2))):
        out += [
            condition(
                f"{metal} plate {d * mm:.0f} mm under the array",
                f"{metal} plate (in background)",
                d * mm,
                "distance mm",
                Plate(d, metal),
            )
            for d in distances
        ]
    out += [
        condition(
            f"steel plate {d * mm:.0f} mm, brought in after the background",
            "steel plate (not in background)",
            d * mm,
            "distance mm",
            Plate(d, "steel", in_background=False),
        )
        for d in (0.1, 0.2)
    ]
    out += [
        condition(
            f"steel tool {d * mm:.0f} mm from the palm",
            "steel tool (r=15 mm)",
            d * mm,
            "distance mm",
            Sphere(0.015, "steel", tuple(PALM_M + (d, 0.0, 0.0))),
        )
        for d in (0.08, 0.11, 0.15)
    ]
    return out


def session(protocol: str, seed: int, frames: int, objects=()):
    sim = Simulator(SimulatorConfig(objects=tuple(objects), ground_truth=GroundTruthModel(occlusion=True)))
    return sim, sim.session(protocol, frames, seed)


def flag_scores(rec, start_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Field-consistency scores (N,) of a session, started from ``start_poses`` as the adapter does, and the time
    each frame's check took (N,) s."""
    from maghand.live.consistency import FieldConsistency

    check = FieldConsistency()
    scores, seconds = np.empty(rec.n_frames), np.empty(rec.n_frames)
    for k, (volts, pose) in enumerate(zip(rec.voltages, start_poses)):
        started = time.perf_counter()
        scores[k] = check.check(volts, pose).score
        seconds[k] = time.perf_counter() - started
    return scores, seconds


def unit_clean_scores(k: int, frames: int, generalist) -> dict[str, np.ndarray]:
    """Scores of a clean free-motion session on random unit ``k`` (the calibration study's spread), as measured and
    corrected by the unit's own profile."""
    import tempfile

    from calibration_study import random_unit
    from maghand.net.evaluation import predict_recording

    unit = random_unit(np.random.default_rng([UNIT_SEED, k]), float(Simulator().noise_std[0, 0]), 2.0)
    with tempfile.TemporaryDirectory() as tmp:
        profile = unit.save(Path(tmp) / "unit.json")
        rec = Simulator(SimulatorConfig(device_profile=str(profile))).session("free", frames, UNIT_SEED + k)
    out = {"uncalibrated": flag_scores(rec, predict_recording(generalist, rec))[0]}
    rec.voltages = unit.correct(rec.voltages).astype(np.float32)
    out["corrected"] = flag_scores(rec, predict_recording(generalist, rec))[0]
    return out


def two_step(rec, frames: int) -> np.ndarray:
    from maghand.classical.ik import HandIK
    from maghand.classical.inverse import MarkerInverse

    sim = Simulator()
    return HandIK(sim.hand).fit_session(MarkerInverse(sim).fit_session(rec.voltages[:frames]))


def medians(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """The paper's three medians (m, quaternion distance, degrees), the fraction of failed frames, the frames."""
    errors = per_frame_errors(estimate, truth)
    return {
        **report.medians(errors, report.PAPER_MEASURES),
        "failed_fraction": float(np.mean(errors["palm_position_m"] > FAILED_PALM_M)),
        "frames": int(len(truth)),
    }


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--runs",
        nargs="+",
        default=["general", "paper", "general_objects", "general_finetune"],
        help="exported runs to score (missing ones are left out)",
    )
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--frames", type=positive_int, default=600, help="frames of each session (30 Hz)")
    parser.add_argument(
        "--classical-frames", type=non_negative_int, default=120, help="frames of the two-step route; 0: none"
    )
    parser.add_argument("--out", type=Path, default=Path("results/distortion"))
    logs.add_arguments(parser)
    return parser.parse_args(argv)


@error_boundary("distortion.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    from maghand.net.estimator import load

    runs = {
        name: load(args.models_dir / name) for name in args.runs if (args.models_dir / name / "metadata.json").exists()
    }
    if "general" not in runs:
        raise SystemExit(f"error: {args.models_dir / 'general'}: the generalist is needed (the flag starts from it)")
    report = {
        "scored_against": "exact simulated pose",
        "protocol": "paper",
        "frames": args.frames,
        "classical_frames": args.classical_frames,
        "failed_palm_m": FAILED_PALM_M,
    }
    report["conditions"], positives, object_cost = score_conditions(runs, args.frames, args.classical_frames)
    report["clean_sessions"], negatives, calibration, clean_cost = score_clean_sessions(runs, args.frames)
    report["units"] = score_units(runs["general"], args.frames)
    report["flag"], curves = flag_report(positives, negatives, calibration, np.concatenate(object_cost + clean_cost))
    report["cpu"] = logs.cpu_model()
    write_outputs(report, curves, args.out)
    log.info(f"wrote {args.out}/")
    return 0


def score_conditions(runs: dict, frames: int, classical_frames: int) -> tuple[list, dict, list]:
    """Every object condition scored: its entries, the flag's scores of the frames that failed or shifted per
    estimator, and the flag's per-frame cost (s)."""
    from maghand.net.evaluation import predict_recording

    entries, positives, cost, clean = [], {}, [], None
    for cond in conditions():
        sim, rec = session("paper", OBJECT_SEED, frames, cond["objects"])
        positions, _ = sim.marker_poses(rec.pose_true)
        entry = {k: cond[k] for k in ("name", "group", "value", "unit")}
        entry["objects"] = [object_to_dict(o) for o in cond["objects"]]
        entry["clearance_min_mm"] = float(clearance(cond["objects"], sim.hand, rec.pose_true, positions).min() * 1e3)
        entry["optical"] = optical_losses(rec)
        poses = {f"CNN {name}": predict_recording(est, rec) for name, est in runs.items()}
        if classical_frames:
            poses["two-step (marker inverse + IK)"] = two_step(rec, classical_frames)
        entry["estimators"] = {name: medians(pose, rec.pose_true[: len(pose)]) for name, pose in poses.items()}
        clean = clean or poses  # the first condition has no object: the same motion and noise without it
        scores, seconds = flag_scores(rec, poses["CNN general"])
        cost.append(seconds)
        entry["field_residual_median"] = float(np.median(scores))
        entry["flagged_fraction"] = float(np.mean(scores > DISTORTION_THRESHOLD))
        if cond["objects"]:
            for name, pose in poses.items():
                n = len(pose)
                failed = np.linalg.norm(pose[:, :3] - rec.pose_true[:n, :3], axis=1) > FAILED_PALM_M
                shifted = np.linalg.norm(pose[:, :3] - clean[name][:n, :3], axis=1) > FAILED_PALM_M
                bucket = positives.setdefault(name, {"failed": [], "shifted": []})
                bucket["failed"].append(scores[:n][failed])
                bucket["shifted"].append(scores[:n][shifted])
        entries.append(entry)
        log.info(
            f"[{cond['name']}] clearance {entry['clearance_min_mm']:.1f} mm; optical lost "
            f"{entry['optical']['either_lost_fraction']:.2f}; "
            + "; ".join(f"{k} {v['palm_position_m'] * 1e3:.2f} mm" for k, v in entry["estimators"].items())
            + f"; flagged {entry['flagged_fraction']:.2f}"
        )
    return entries, positives, cost


def optical_losses(rec) -> dict:
    """The fractions of frames Leap Motion (a fingertip hidden) and OptiTrack (the rigid body hidden) lose."""
    hidden, lost = rec.extras["leap_fingers_hidden"], rec.extras["optitrack_lost"]
    return {
        "leap_lost_fraction": float(hidden.any(axis=1).mean()),
        "leap_finger_hidden_fraction": hidden.mean(axis=0).round(4).tolist(),
        "optitrack_lost_fraction": float(lost.mean()),
        "either_lost_fraction": float(1 - rec.valid.mean()),
    }


def score_clean_sessions(runs: dict, frames: int) -> tuple[list, np.ndarray, np.ndarray, list]:
    """The clean sessions' entries, the flag's scores on the test (negatives) and calibration sessions, its cost (s)."""
    from maghand.net.evaluation import predict_recording

    entries, scores_of, cost = [], {"test": [], "calibration": []}, []
    for use, sessions in (("test", CLEAN_TEST), ("calibration", CLEAN_CALIBRATION)):
        for protocol, seed in sessions:
            _, rec = session(protocol, seed, frames)
            poses = {f"CNN {name}": predict_recording(est, rec) for name, est in runs.items()}
            scores, seconds = flag_scores(rec, poses["CNN general"])
            scores_of[use].append(scores)
            cost.append(seconds)
            entries.append(
                {
                    "protocol": protocol,
                    "seed": seed,
                    "use": use,
                    "field_residual_median": float(np.median(scores)),
                    "flagged_fraction": float(np.mean(scores > DISTORTION_THRESHOLD)),
                    "estimators": {n: medians(p, rec.pose_true) for n, p in poses.items()},
                }
            )
    return entries, np.concatenate(scores_of["test"]), np.concatenate(scores_of["calibration"]), cost


def score_units(generalist, frames: int) -> list[dict]:
    """The flag on real units: clean free motion on each random unit, uncalibrated and corrected by its profile."""
    units = []
    for k in range(UNITS):
        scores = unit_clean_scores(k, frames, generalist)
        units.append(
            {
                "unit": k,
                **{f"{kind}_field_residual_median": float(np.median(v)) for kind, v in scores.items()},
                "uncalibrated_flagged_at_uncalibrated_threshold": float(
                    np.mean(scores["uncalibrated"] > UNCALIBRATED_THRESHOLD)
                ),
                "uncalibrated_flagged_at_calibrated_threshold": float(
                    np.mean(scores["uncalibrated"] > DISTORTION_THRESHOLD)
                ),
                "corrected_flagged_at_calibrated_threshold": float(np.mean(scores["corrected"] > DISTORTION_THRESHOLD)),
            }
        )
    return units


def flag_report(positives: dict, negatives: np.ndarray, calibration: np.ndarray, cost_s: np.ndarray) -> tuple:
    """The flag's thresholds, false alarms, cost (ms) and detection per estimator, and the ROC curves to plot."""
    cost = cost_s * 1e3
    flag = {
        "threshold": DISTORTION_THRESHOLD,
        "uncalibrated_threshold": UNCALIBRATED_THRESHOLD,
        "calibration_percentiles": {f"p{p}": float(np.percentile(calibration, p)) for p in (50, 98, 99, 99.5)},
        "false_alarm_rate": float(np.mean(negatives > DISTORTION_THRESHOLD)),
        "false_alarm_rate_at_uncalibrated_threshold": float(np.mean(negatives > UNCALIBRATED_THRESHOLD)),
        "clean_frames": int(negatives.size),
        "cost_ms": {
            "median": float(np.median(cost)),
            "p99": float(np.percentile(cost, 99)),
            "mean": float(np.mean(cost)),
        },
        "detection": {},
    }
    curves = {}
    for name, bucket in positives.items():
        flag["detection"][name] = {}
        for kind in ("failed", "shifted"):
            scores = np.concatenate(bucket[kind])
            fpr, tpr, auc = roc_curve(scores, negatives)
            flag["detection"][name][kind] = detection(scores, fpr, tpr, auc)
            curves[f"{name}: {kind}"] = (fpr, tpr)
    return flag, curves


def detection(positives: np.ndarray, fpr: np.ndarray, tpr: np.ndarray, auc: float) -> dict:
    """How many positive frames the flag catches at its thresholds and at 2 % false alarms (None: no positives)."""
    if not positives.size:
        return {
            "frames": 0,
            "detected_at_threshold": None,
            "detected_at_uncalibrated_threshold": None,
            "detected_at_2pct_false_alarms": None,
            "auc": auc,
        }
    return {
        "frames": int(positives.size),
        "detected_at_threshold": float(np.mean(positives > DISTORTION_THRESHOLD)),
        "detected_at_uncalibrated_threshold": float(np.mean(positives > UNCALIBRATED_THRESHOLD)),
        "detected_at_2pct_false_alarms": float(tpr[np.searchsorted(fpr, 0.02, side="right") - 1]),
        "auc": auc,
    }


def write_outputs(report: dict, curves: dict, out: Path) -> None:
    from maghand import plots

    out.mkdir(parents=True, exist_ok=True)
    plots.plot_distortion_errors(report, out / "errors.png")
    plots.plot_optical_losses(report, out / "optical.png")
    plots.plot_roc(curves, DISTORTION_THRESHOLD, out / "roc.png")
    write_report(out, report, readme(report))


def readme(report: dict) -> str:
    """results/distortion/README.md: one section per table of metrics.json."""
    lines = [
        "# Held objects, occlusion and metal near the hand",
        "",
        "Written by `reproduce/distortion.py` (the physics: `docs/simulator.md`, sections 5 and 6). The paper's "
        f"grasping motion, {report['frames']} frames at 30 Hz, the same motion and noise in every row; errors "
        "against the exact simulated pose, medians (the two-step route on the first "
        f"{report['classical_frames']} frames). 'failed' is the fraction of frames with a palm error above "
        f"{report['failed_palm_m'] * 1e3:.0f} mm. 'optical lost' is the fraction of frames Leap Motion (a "
        "fingertip hidden) or OptiTrack (the rigid body hidden) would lose, from traced lines of sight. "
        "`discussion.md` says what it means.",
        "",
    ]
    lines += condition_tables(report) + flag_section(report) + unit_table(report) + clean_table(report)
    return "\n".join(lines) + "\n"


def palm_and_failed(stats: dict) -> str:
    """ "1.47 / 0.00": the median palm error (mm) and the fraction of failed frames."""
    return f"{stats['palm_position_m'] * 1e3:.2f} / {stats['failed_fraction']:.2f}"


def condition_tables(report: dict) -> list[str]:
    names = list(report["conditions"][0]["estimators"])
    rows = [
        [
            c["name"],
            "—" if not np.isfinite(c["clearance_min_mm"]) else f"{c['clearance_min_mm']:.0f}",
            f"{c['optical']['either_lost_fraction']:.2f}",
            *(palm_and_failed(c["estimators"][n]) for n in names),
            f"{c['field_residual_median']:.1f}",
            f"{c['flagged_fraction']:.2f}",
        ]
        for c in report["conditions"]
    ]
    lines = [
        "## Palm position (median mm / failed fraction)",
        "",
        *table(
            ["condition", "marker clearance (mm)", "optical lost", *names, "field residual (median)", "flagged"], rows
        ),
    ]
    rows = [
        [
            c["name"],
            *(
                f"{c['estimators'][n]['palm_rotation_quat']:.4f} / {c['estimators'][n]['finger_angle_deg']:.2f}"
                for n in names
            ),
        ]
        for c in report["conditions"]
    ]
    return lines + [
        "",
        "## Palm rotation (quaternion distance) and finger angles (°), medians",
        "",
        *table(["condition", *names], rows),
    ]


def flag_section(report: dict) -> list[str]:
    f = report["flag"]

    def detected(d):
        if not d["frames"]:
            return ["0", "—", "—", "—"]
        return [
            d["frames"],
            f"{d['detected_at_threshold']:.3f}",
            f"{d['detected_at_2pct_false_alarms']:.3f}",
            f"{d['auc']:.3f}",
        ]

    lines = [
        "",
        "## The distortion flag",
        "",
        f"Threshold {f['threshold']} (reduced χ² in noise units; calibration clean sessions: 98th percentile "
        f"{f['calibration_percentiles']['p98']:.2f}, 99th {f['calibration_percentiles']['p99']:.2f}). "
        f"False alarms on {f['clean_frames']} frames of clean test sessions (paper, free and general motion): "
        f"**{f['false_alarm_rate']:.3f}**. Cost per frame: median {f['cost_ms']['median']:.2f} ms, p99 "
        f"{f['cost_ms']['p99']:.2f} ms ({report['cpu']}).",
        "",
        "Detection among the object sessions' frames: *failed* — the estimator's palm error above "
        f"{report['failed_palm_m'] * 1e3:.0f} mm (it counts frames the estimator gets wrong without any object "
        f"too); *shifted* — the object moved the estimator's palm estimate by more than "
        f"{report['failed_palm_m'] * 1e3:.0f} mm against the same frame without it.",
        "",
        *table(
            [
                "estimator",
                "frames failed",
                "detected at threshold",
                "detected at 2 % false alarms",
                "AUC",
                "frames shifted",
                "detected at threshold",
                "at 2 % false alarms",
                "AUC",
            ],
            [[name, *detected(d["failed"]), *detected(d["shifted"])] for name, d in f["detection"].items()],
        ),
    ]
    return lines + [
        "",
        f"Without a device profile the adapter's default threshold is {f['uncalibrated_threshold']}: "
        "clean frames of the nominal unit above it "
        f"{f['false_alarm_rate_at_uncalibrated_threshold']:.3f}; detected at it: "
        + ", ".join(
            f"{name} {d['shifted']['detected_at_uncalibrated_threshold']:.3f} of the shifted frames"
            for name, d in f["detection"].items()
            if d["shifted"]["frames"]
        )
        + ".",
    ]


def unit_table(report: dict) -> list[str]:
    rows = [
        [
            u["unit"],
            f"{u['uncalibrated_field_residual_median']:.2f}",
            f"{u['uncalibrated_flagged_at_uncalibrated_threshold']:.3f}",
            f"{u['uncalibrated_flagged_at_calibrated_threshold']:.3f}",
            f"{u['corrected_field_residual_median']:.2f}",
            f"{u['corrected_flagged_at_calibrated_threshold']:.3f}",
        ]
        for u in report["units"]
    ]
    return [
        "",
        "Clean free motion on random units (coil gains ±3 %, marker gains ±10 %, background 2 σ in phase and "
        "20 σ in quadrature), as measured and corrected by the unit's own profile:",
        "",
        *table(
            [
                "unit",
                "residual uncalibrated",
                "flagged at the uncalibrated threshold",
                "flagged at the calibrated threshold",
                "residual corrected",
                "corrected: flagged at the calibrated threshold",
            ],
            rows,
        ),
    ]


def clean_table(report: dict) -> list[str]:
    names = list(report["clean_sessions"][0]["estimators"])
    rows = [
        [
            s["protocol"],
            s["seed"],
            s["use"],
            f"{s['field_residual_median']:.2f}",
            f"{s['flagged_fraction']:.3f}",
            *(palm_and_failed(s["estimators"][n]) for n in names),
        ]
        for s in report["clean_sessions"]
    ]
    return [
        "",
        "Clean sessions (no object; palm median mm / failed fraction of each CNN):",
        "",
        *table(["protocol", "seed", "use", "field residual (median)", "flagged", *names], rows),
    ]


if __name__ == "__main__":
    sys.exit(main())
