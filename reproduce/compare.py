"""The CNN against the classical IM3D route, the direct model fit, and the Cramer-Rao bound.

    python reproduce/compare.py [--run paper] [--frames N]

On the paper's evaluation session and on a 'free' session, scores against
the simulator's exact pose (the bound is a statement about the physics, not
about the optical ground truth): the exported CNN, the two-step classical
route (marker inverse + hand IK), the direct fit of the hand to the raw
voltages, and the CRLB at every true pose. Writes results/compare/:
metrics.json, README.md, cdf.png, crlb_map.png.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from maghand import logs  # noqa: E402
from maghand.classical.crlb import hand_bound, marker_bound_map  # noqa: E402
from maghand.classical.ik import DirectFit, HandIK  # noqa: E402
from maghand.classical.inverse import MarkerInverse  # noqa: E402
from maghand.config import load_config  # noqa: E402
from maghand.io import recording  # noqa: E402
from maghand.metrics import per_frame_errors  # noqa: E402
from maghand.net.evaluation import predict_recording  # noqa: E402
from maghand.sim.sessions import ensure_paper_data, simulator_from_config  # noqa: E402

MEASURES = {"palm_position_m": "palm position (mm)", "palm_rotation_deg": "palm rotation (deg)",
            "finger_angle_deg": "finger angles (deg)"}
SCALE = {"palm_position_m": 1e3, "palm_rotation_deg": 1.0, "finger_angle_deg": 1.0}


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def estimate_all(rec, run_dir: Path, sim) -> dict:
    """Estimates (N, 32) and frames/s of each estimator on one recording."""
    from maghand.net.estimator import load

    cnn = load(run_dir)
    out = {}
    pose, seconds = timed(lambda: predict_recording(cnn, rec))
    out["CNN"] = (pose, len(rec.voltages) / seconds)
    inverse, ik = MarkerInverse(sim), HandIK(sim.hand)
    fits, t1 = timed(lambda: inverse.fit_session(rec.voltages))
    pose, t2 = timed(lambda: ik.fit_session(fits))
    out["two-step (marker inverse + IK)"] = (pose, len(rec.voltages) / (t1 + t2))
    out["marker inverse alone"] = (None, len(rec.voltages) / t1)
    direct = DirectFit(sim)
    pose, seconds = timed(lambda: direct.fit_session(rec.voltages))
    out["direct fit to voltages"] = (pose, len(rec.voltages) / seconds)
    return out


def bounds(rec, sim) -> dict:
    per_frame = [hand_bound(p, sim) for p in rec.pose_true]
    return {"palm_position_m": np.array([b["palm_position_m"] for b in per_frame]),
            "palm_rotation_deg": np.array([b["palm_rotation_deg"] for b in per_frame]),
            "finger_angle_deg": np.array([b["finger_angle_deg"] for b in per_frame])}


def summarize(values) -> dict:
    v = np.asarray(values, dtype=float).ravel()
    finite = v[np.isfinite(v)]
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "finite_fraction": float(finite.size / v.size)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default="paper")
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--out", type=Path, default=Path("results/compare"))
    parser.add_argument("--frames", type=int, default=None, help="score only the first N frames of each session")
    parser.add_argument("--free-seed", type=int, default=3)
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    from maghand import plots

    config = load_config()
    sim = simulator_from_config(config)
    _, eval_path = ensure_paper_data(config)
    sessions = {"paper evaluation": recording.load(eval_path),
                "free": sim.session("free", config["data"]["eval_frames"], args.free_seed)}
    report = {"scored_against": "exact simulated pose", "sessions": {}}
    curves = {}
    for name, rec in sessions.items():
        if args.frames:
            rec = rec.subset(slice(0, args.frames))
        print(f"[{name}] {rec.n_frames} frames", flush=True)
        estimates = estimate_all(rec, args.models_dir / args.run, sim)
        entry = {"frames": rec.n_frames, "estimators": {}, "frames_per_second": {}}
        curves[name] = {}
        for est_name, (pose, fps) in estimates.items():
            entry["frames_per_second"][est_name] = fps
            if pose is None:
                continue
            errors = per_frame_errors(pose, rec.pose_true)
            entry["estimators"][est_name] = {k: summarize(errors[k]) for k in MEASURES}
            curves[name][est_name] = {k: errors[k] for k in MEASURES}
            print(f"  {est_name}: " + ", ".join(f"{k} {entry['estimators'][est_name][k]['median']:.4g}"
                                                 for k in MEASURES) + f"; {fps:.1f} frames/s", flush=True)
        bound = bounds(rec, sim)
        entry["bound"] = {k: summarize(bound[k]) for k in MEASURES}
        curves[name]["bound"] = bound
        report["sessions"][name] = entry
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "metrics.json").write_text(json.dumps(report, indent=2))
    plots.plot_comparison_cdfs(curves, MEASURES, SCALE, args.out / "cdf.png")
    x, z = np.linspace(-0.15, 0.15, 61), np.linspace(0.02, 0.25, 47)
    plots.plot_bound_map(x, z, marker_bound_map(x, z, marker=3, sim=sim), args.out / "crlb_map.png")
    (args.out / "README.md").write_text(readme(report))
    print(f"wrote {args.out}/")
    return 0


def readme(report: dict) -> str:
    lines = ["# CNN vs classical IM3D route vs Cramér–Rao bound", "",
             "Written by `reproduce/compare.py`. All errors against the simulator's exact pose; the bound is the "
             "CRLB of an unbiased estimator at each true pose from the simulator's noise level (an estimator "
             "with a prior, like a CNN trained on one motion, can go below it on that motion).", ""]
    for name, entry in report["sessions"].items():
        lines += [f"## {name} session ({entry['frames']} frames)", "",
                  "| estimator | " + " | ".join(f"{label} median / p90" for label in MEASURES.values()) + " | frames/s |",
                  "|---|" + "---|" * (len(MEASURES) + 1)]
        for est, values in entry["estimators"].items():
            cells = [f"{values[k]['median'] * SCALE[k]:.3g} / {values[k]['p90'] * SCALE[k]:.3g}" for k in MEASURES]
            lines.append(f"| {est} | " + " | ".join(cells) + f" | {entry['frames_per_second'][est]:.1f} |")
        b = entry["bound"]
        cells = [f"{b[k]['median'] * SCALE[k]:.3g} / {b[k]['p90'] * SCALE[k]:.3g}" for k in MEASURES]
        lines.append("| Cramér–Rao bound | " + " | ".join(cells) + " | |")
        inverse_fps = entry["frames_per_second"].get("marker inverse alone")
        if inverse_fps:
            lines += ["", f"Marker inverse alone (7 markers, 5 DOF each): {inverse_fps:.1f} frames/s."]
        lines.append("")
    lines += ["![CDFs](cdf.png)", "", "![Per-marker position bound](crlb_map.png)", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
