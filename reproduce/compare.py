"""The CNNs against the classical IM3D route, the direct model fit, and the Cramer-Rao bound, on the evaluation suite.

    python reproduce/compare.py                               # models/paper and models/general on the whole suite
    python reproduce/compare.py --runs paper --groups paper free --classical-frames 100

Scores against the simulator's exact pose (the bound is a statement about the
physics, not about the optical ground truth), on the sessions of
maghand.net.suite: the paper evaluation session, the free session, the 8 hand
and edge conditions, a hand-size sweep and an SNR sweep. Every run in --runs is
scored on every frame, and the refined estimator (the generalist's pose fitted to the voltages,
maghand.classical.refined: live, with a fixed lag, with free marker gains) on every frame; the two-step classical route (marker inverse + hand IK),
the direct fit of the hand to the raw voltages and the CRLB (at the true pose)
on the first --classical-frames frames of each session (they run at 5-15
frames/s). Writes results/compare/: metrics.json, README.md, cdf.png, crlb_map.png.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import non_negative_int

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import logging

import numpy as np

from maghand import logs
from maghand.classical.crlb import (
    bounded_covariance,
    hand_fishers,
    marker_bound_map,
    paper_metric_bounds,
    trace_bounds,
    window_covariances,
)
from maghand.classical.ik import DirectFit, HandIK
from maghand.classical.inverse import MarkerInverse
from maghand.config import load_config
from maghand.metrics import per_frame_errors
from maghand.net.evaluation import predict_recording
from maghand.net.suite import GROUPS
from maghand.sim.sessions import simulator_from_config
from maghand.io.outputs import write_text_atomically
from maghand.report import HEADLINE, MEASURES, cells, table, write_report
from maghand.report import summarize as report_summarize

log = logging.getLogger("maghand.compare")

#: What each estimator's summary of each measure holds (maghand.report.STATISTICS).
STATISTICS = ("median", "p90", "finite_fraction")


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


#: Lag (frames) of the offline refined column: the trajectory smoothed over 2 lag + 1 frames.
OFFLINE_LAG = 3


def refined_all(rec, start: np.ndarray, sim) -> dict:
    """The refined estimator from the generalist's poses on every frame: live (lag 0; the side from the recording,
    the hand size chosen over the first frames, the nominal unit), offline with OFFLINE_LAG, and with free marker
    gains."""
    from maghand.classical.refined import refined_estimator

    model = sim.forward_model(nominal_device=True)
    side = rec.attrs.get("hand")
    out = {}
    for name, settings in (("refined", {}), ("refined, free gains", {"free_gains": True})):
        estimator = refined_estimator(model, side if side in ("right", "left") else None, **settings)
        # one pass gives both: the live poses and the fixed-lag smoothed ones (maghand.classical.refined)
        fit, seconds = timed(lambda: estimator.fit_session(rec.voltages, start, lag=OFFLINE_LAG))
        out[name] = (fit["live_pose"], slice(None), len(rec.voltages) / seconds)
        if name == "refined":
            out[f"refined, lag {OFFLINE_LAG}"] = (fit["pose"], slice(None), len(rec.voltages) / seconds)
    return out


def estimate_all(rec, run_dirs: dict[str, Path], sim, classical_frames: int | None) -> dict:
    """Estimates (N, 32) or None, the frames they cover, and frames/s of each estimator on one recording."""
    from maghand.net.estimator import load

    out = {}
    for name, run_dir in run_dirs.items():
        cnn = load(run_dir)
        pose, seconds = timed(lambda: predict_recording(cnn, rec))
        out[f"CNN {name}"] = (pose, slice(None), len(rec.voltages) / seconds)
    if "CNN general" in out:
        out.update(refined_all(rec, out["CNN general"][0], sim))
    if classical_frames == 0:
        return out
    part = slice(0, classical_frames)
    volts = rec.voltages[part]
    inverse, ik = MarkerInverse(sim), HandIK(sim.hand)
    fits, t1 = timed(lambda: inverse.fit_session(volts))
    pose, t2 = timed(lambda: ik.fit_session(fits))
    out["two-step (marker inverse + IK)"] = (pose, part, len(volts) / (t1 + t2))
    out["marker inverse alone"] = (None, part, len(volts) / t1)
    direct = DirectFit(sim)
    pose, seconds = timed(lambda: direct.fit_session(volts))
    out["direct fit to voltages"] = (pose, part, len(volts) / seconds)
    return out


def bounds(rec, sim) -> tuple[dict, dict]:
    """Per-frame sqrt-trace bounds (maghand.classical.crlb.trace_bounds), and the bound in the paper's metric
    (expected session medians) for one frame and for the 6-frame window (hand at constant velocity)."""
    fishers = hand_fishers(rec.pose_true, sim)
    frame = np.stack([bounded_covariance(f) for f in fishers])
    per_frame = trace_bounds(frame)
    paper_metric = {
        "frame": paper_metric_bounds(frame),
        "window": paper_metric_bounds(window_covariances(fishers, motion="constant_velocity")),
    }
    return per_frame, paper_metric


def summarize(values) -> dict:
    return report_summarize(values, STATISTICS)


def score_session(name: str, rec, runs: dict, config: dict, classical_frames: int) -> tuple[dict, dict]:
    """One suite session: every estimator's summaries (and on the classical fits' frames), its frames/s, the
    bound; and the per-frame errors for the CDFs."""
    # The classical fits and the bound assume the nominal tracker and a right hand, at the noise level the
    # session was simulated with (the SNR sweep's sessions carry theirs).
    snr_db = rec.attrs["simulator_config"]["snr_db"]
    sim = simulator_from_config({"simulator": {**config["simulator"], "snr_db": snr_db}})
    log.info(f"[{name}] {rec.n_frames} frames")
    entry, curves = {"frames": rec.n_frames, "estimators": {}, "frames_per_second": {}}, {}
    for est_name, (pose, part, fps) in estimate_all(rec, runs, sim, classical_frames).items():
        entry["frames_per_second"][est_name] = fps
        if pose is None:
            continue
        truth = rec.pose_true[part]
        errors = per_frame_errors(pose, truth)
        entry["estimators"][est_name] = {k: summarize(errors[k]) for k in HEADLINE}
        entry["estimators"][est_name]["frames"] = int(len(truth))
        if part == slice(None) and classical_frames:  # also on the classical fits' frames, side by side
            same = per_frame_errors(pose[:classical_frames], rec.pose_true[:classical_frames])
            entry.setdefault("on_classical_frames", {})[est_name] = {k: summarize(same[k]) for k in HEADLINE}
        curves[est_name] = {k: errors[k] for k in HEADLINE}
        log.info(
            f"  {est_name}: {cells(entry['estimators'][est_name])} (palm mm / rotation ° / fingers °); "
            f"{fps:.1f} frames/s"
        )
    if classical_frames:
        bound, entry["bound_paper_metric"] = bounds(rec.subset(slice(0, classical_frames)), sim)
        entry["bound"] = {k: summarize(bound[k]) for k in HEADLINE}
        curves["bound"] = bound
    return entry, curves


def write_outputs(report: dict, curves: dict, config: dict, out: Path) -> None:
    """results/compare/: the CDFs, the bound map, metrics.json, README.md and summary.md."""
    from maghand import plots

    out.mkdir(parents=True, exist_ok=True)
    main_curves = {k: v for k, v in curves.items() if k in ("paper evaluation", "free")}
    if main_curves:
        plots.plot_comparison_cdfs(main_curves, out / "cdf.png")
    if report["classical_frames"]:
        x, z = np.linspace(-0.15, 0.15, 61), np.linspace(0.02, 0.25, 47)
        plots.plot_bound_map(
            x, z, marker_bound_map(x, z, marker=3, model=simulator_from_config(config)), out / "crlb_map.png"
        )
    write_report(out, report, readme(report))
    write_text_atomically(out / "summary.md", summary(report))


@error_boundary("compare.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", default=["paper", "general"], help="exported runs to score")
    parser.add_argument("--groups", nargs="+", default=list(GROUPS), choices=list(GROUPS))
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--out", type=Path, default=Path("results/compare"))
    parser.add_argument(
        "--classical-frames",
        type=non_negative_int,
        default=120,
        help="frames of each session (from its start) for the classical fits and the bound; 0: none",
    )
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    from maghand.net.suite import suite_sessions

    config = load_config()
    runs = {name: args.models_dir / name for name in args.runs if (args.models_dir / name / "metadata.json").exists()}
    for missing in sorted(set(args.runs) - set(runs)):
        log.warning(f"{args.models_dir / missing}: no exported run; left out")
    report = {"scored_against": "exact simulated pose", "classical_frames": args.classical_frames, "sessions": {}}
    curves = {}
    for name, rec in suite_sessions(config, args.groups).items():
        report["sessions"][name], curves[name] = score_session(name, rec, runs, config, args.classical_frames)
    write_outputs(report, curves, config, args.out)
    log.info(f"wrote {args.out}/")
    return 0


#: The summary's columns: estimator names of metrics.json (those a session lacks are left empty).
SUMMARY_COLUMNS = (
    "CNN general",
    "refined",
    f"refined, lag {OFFLINE_LAG}",
    "refined, free gains",
    "direct fit to voltages",
)


def summary(report: dict) -> str:
    """Markdown: one row per session, medians palm mm / rotation deg / fingers deg of the main estimators, the
    palm p90 of the refined one, and the palm bound in the paper's metric (one frame / the 6-frame window)."""
    palm = MEASURES["palm_position_m"]
    rows = []
    for name, entry in report["sessions"].items():
        estimators, refined, pm = (
            entry["estimators"],
            entry["estimators"].get("refined"),
            entry.get("bound_paper_metric"),
        )
        rows.append(
            [
                name,
                *(cells(estimators[e]) if e in estimators else None for e in SUMMARY_COLUMNS),
                None if refined is None else palm.show(refined["palm_position_m"]["p90"]),
                None
                if pm is None
                else f"{palm.show(pm['frame']['palm_position_m'])} / {palm.show(pm['window']['palm_position_m'])}",
            ]
        )
    lines = table(["session", *SUMMARY_COLUMNS, "refined palm p90 mm", "palm bound, frame / window (mm)"], rows)
    same_columns = (f"refined, lag {OFFLINE_LAG}", "direct fit to voltages", "two-step (marker inverse + IK)")
    rows = []
    for name, entry in report["sessions"].items():
        same = entry.get("on_classical_frames", {})
        values = [
            same.get(e) or (entry["estimators"].get(e) if "refined" not in e else None)
            for e in ("refined", *same_columns)
        ]
        rows.append([name, *(None if v is None else cells(v) for v in values)])
    lines += [
        "",
        "On the same frames (the classical fits' first frames of each session):",
        "",
        *table([f"session (first {report['classical_frames']} frames)", "refined", *same_columns], rows),
        "",
        "Against the 6-frame window bound (median error / the bound's expected median, on the bound's frames):",
        "",
        *table(
            [f"session (first {report['classical_frames']} frames)", *RATIO_COLUMNS],
            [[name, *window_ratios(entry)] for name, entry in report["sessions"].items()],
        ),
    ]
    return "\n".join(lines) + "\n"


#: The ratio table's columns: (estimator, measure) of metrics.json, palm position and finger angles (the bound's
#: rotation is a quaternion distance, not comparable with an angle's median without a model of its spread).
RATIO_MEASURES = ("palm_position_m", "finger_angle_deg")
RATIO_ESTIMATORS = ("refined", f"refined, lag {OFFLINE_LAG}")
#: (estimator, measure) of each column, in order.
RATIO_CELLS = tuple((estimator, measure) for estimator in RATIO_ESTIMATORS for measure in RATIO_MEASURES)
RATIO_COLUMNS = tuple(f"{estimator}: {MEASURES[measure].label}" for estimator, measure in RATIO_CELLS)


def window_ratios(entry: dict) -> list[str | None]:
    """The refined estimators' medians (live, lagged) over the bound's frames divided by the 6-frame window
    bound's expected median, palm position and finger angles; None where the session has no bound."""
    window = (entry.get("bound_paper_metric") or {}).get("window")
    same = entry.get("on_classical_frames", {})
    out: list[str | None] = []
    for estimator, measure in RATIO_CELLS:
        scored = same.get(estimator, {}).get(measure)
        out.append(None if window is None or scored is None else f"{scored['median'] / window[measure]:.2f}x")
    return out


def readme(report: dict) -> str:
    lines = [
        "# CNN vs classical IM3D route vs Cramér–Rao bound",
        "",
        "Written by `reproduce/compare.py`. All errors against the simulator's exact pose; the bound is the "
        "CRLB of an unbiased estimator at each true pose from the simulator's noise level (an estimator "
        "with a prior, like a CNN trained on one motion, can go below it on that motion).",
        "",
    ]
    for name, entry in report["sessions"].items():
        rows = [
            [
                est,
                *(f"{MEASURES[k].show(v[k]['median'])} / {MEASURES[k].show(v[k]['p90'])}" for k in HEADLINE),
                f"{entry['frames_per_second'][est]:.1f}",
            ]
            for est, v in entry["estimators"].items()
        ]
        if "bound" in entry:
            b = entry["bound"]
            rows.append(
                [
                    "Cramér–Rao bound (per frame √trace)",
                    *(f"{MEASURES[k].show(b[k]['median'])} / {MEASURES[k].show(b[k]['p90'])}" for k in HEADLINE),
                    None,
                ]
            )
            for label, key in (("one frame", "frame"), ("6-frame window, constant velocity", "window")):
                pm = entry["bound_paper_metric"][key]
                rows.append(
                    [
                        f"bound in the paper's metric, {label} (expected median)",
                        MEASURES["palm_position_m"].show(pm["palm_position_m"]),
                        f"quat. dist. {pm['palm_rotation_quat']:.3g}",
                        f"{pm['finger_angle_deg']:.3g}",
                        None,
                    ]
                )
        lines += [
            f"## {name} ({entry['frames']} frames; classical fits and bound on the first {report['classical_frames']})",
            "",
            *table(["estimator", *(f"{MEASURES[k].label} median / p90" for k in HEADLINE), "frames/s"], rows),
        ]
        inverse_fps = entry["frames_per_second"].get("marker inverse alone")
        if inverse_fps:
            lines += ["", f"Marker inverse alone (7 markers, 5 DOF each): {inverse_fps:.1f} frames/s."]
        lines.append("")
    lines += ["![CDFs of the paper and free sessions](cdf.png)", "", "![Per-marker position bound](crlb_map.png)", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
