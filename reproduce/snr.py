"""Accuracy against SNR: the paper-protocol CNN, the two-step route, the direct fit and both bounds.

    python reproduce/snr.py                       # train what is missing (resumable), score, write results/snr/
    python reproduce/snr.py --train-only          # only the training phase (for a background run)
    python reproduce/snr.py --levels 34 40 46 --epochs 60 --classical-frames 60

For each reference SNR (dB, as ``simulator.snr_db``; the equivalent noise sigma
per channel in volts is written beside it) the paper's two sessions are
simulated with the same motion and noise seeds, so only the noise level
changes. A paper-protocol CNN is trained on each at a shortened schedule
(``--epochs``; the held-out loss of the full 400-epoch run is flat from about
epoch 40 on, see results/paper/history_*.csv), and scored on the evaluation
session against the exact simulated pose, beside the two-step route (marker
inverse + hand IK), the direct fit of the hand to the voltages, and the
Cramer-Rao bound of the palm for one frame and for the 6-frame window.
Writes results/snr/: metrics.json, README.md, error_vs_snr.png, and the
training histories under results/snr/training/.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import finite_float, non_negative_int, positive_int

import argparse
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from maghand import logs
from maghand.io.outputs import write_text_atomically
from maghand.report import MEASURES, PAPER_MEASURES, PAPER_MEDIANS, table, write_report
from maghand.report import medians as report_medians

ROOT = Path(__file__).resolve().parents[1]

log = logging.getLogger("maghand.snr")

DEFAULT_LEVELS_DB = (34.0, 40.0, 46.0, 52.0, 58.0)
DEFAULT_EPOCHS = 60


def run_name(snr_db: float) -> str:
    return f"snr_{snr_db:g}dB"


def level_config(snr_db: float, epochs: int, data_root: Path) -> dict:
    """The paper configuration at one SNR: its own data folder, the shortened schedule."""
    return {
        "base": "paper",
        "data": {"dir": str(data_root / f"{snr_db:g}dB")},
        "simulator": {"snr_db": float(snr_db)},
        "training": {"epochs": int(epochs)},
    }


def train_levels(levels, epochs: int, out: Path, models_dir: Path, data_root: Path, progress: int) -> None:
    """Train one paper-protocol run per level, each in its own process (resumable; finished runs are kept)."""
    configs = out / "configs"
    configs.mkdir(parents=True, exist_ok=True)
    for snr_db in levels:
        path = configs / f"{run_name(snr_db)}.yaml"
        write_text_atomically(path, yaml.safe_dump(level_config(snr_db, epochs, data_root), sort_keys=False))
        log.info(f"[{snr_db:g} dB] training {models_dir / run_name(snr_db)}")
        command = [
            sys.executable,
            str(ROOT / "reproduce" / "train.py"),
            "--config",
            str(path),
            "--run",
            run_name(snr_db),
            "--models-dir",
            str(models_dir),
            "--results-dir",
            str(out / "training"),
            "--progress",
            str(progress),
        ]
        subprocess.run(command, check=True)


@error_boundary("snr.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--levels", type=finite_float, nargs="+", default=list(DEFAULT_LEVELS_DB), help="reference SNRs, dB"
    )
    parser.add_argument("--epochs", type=positive_int, default=DEFAULT_EPOCHS, help="training epochs per level")
    parser.add_argument(
        "--classical-frames",
        type=non_negative_int,
        default=100,
        help="frames of the evaluation session (from its start) for the fits and the bounds",
    )
    parser.add_argument("--out", type=Path, default=Path("results/snr"))
    parser.add_argument("--models-dir", type=Path, default=Path("models/snr"))
    parser.add_argument("--data-root", type=Path, default=Path("data/snr"))
    parser.add_argument("--train-only", action="store_true", help="train the levels' runs and stop")
    parser.add_argument(
        "--reference-run",
        type=Path,
        default=Path("models/paper"),
        help="a full-schedule run at 40 dB scored beside the shortened one (convergence check)",
    )
    parser.add_argument("--progress", type=int, choices=(0, 1, 2), default=2)
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    if args.epochs < 1 or not args.levels:
        parser.error("--epochs must be positive and --levels non-empty")
    train_levels(args.levels, args.epochs, args.out, args.models_dir, args.data_root, args.progress)
    if args.train_only:
        return 0
    report = score_levels(
        args.levels, args.epochs, args.models_dir, args.classical_frames, reference_run=args.reference_run
    )
    args.out.mkdir(parents=True, exist_ok=True)
    from maghand import plots

    plots.plot_error_against_snr(report, PAPER_MEDIANS, PAPER_MEASURES, args.out / "error_vs_snr.png")
    histories = {level: read_histories(args.out / "training" / run_name(level)) for level in args.levels}
    plots.plot_sweep_histories(histories, args.out / "training_curves.png")
    write_report(args.out, report, readme(report))
    log.info(f"wrote {args.out}/")
    return 0


def read_histories(results_dir: Path) -> dict:
    import pandas as pd

    return {
        part: pd.read_csv(results_dir / f"history_{part}.csv")
        for part in ("palm", "fingers")
        if (results_dir / f"history_{part}.csv").exists()
    }


def medians(errors: dict) -> dict:
    """The paper's three medians of per-frame errors, and the number of frames they are over."""
    out = {k: {"median": value} for k, value in report_medians(errors, PAPER_MEASURES).items()}
    out["frames"] = int(len(errors["palm_position_m"]))
    return out


def score_levels(levels, epochs: int, models_dir: Path, classical_frames: int, reference_run: Path | None) -> dict:
    """Every estimator's medians at every level, on the evaluation session against the exact pose."""
    from maghand.classical.crlb import bounded_covariance, hand_fishers, paper_metric_bounds, window_covariances
    from maghand.classical.ik import DirectFit, HandIK
    from maghand.classical.inverse import MarkerInverse
    from maghand.io import recording
    from maghand.metrics import per_frame_errors
    from maghand.net.estimator import load
    from maghand.net.evaluation import predict_recording
    from maghand.sim.sessions import simulator_from_config

    part = slice(0, classical_frames)
    report = {
        "scored_against": "exact simulated pose",
        "session": "paper evaluation session (eval_seed, 498 frames)",
        "epochs": epochs,
        "classical_frames": classical_frames,
        "window_motion_model": "constant_velocity",
        "levels": [],
    }
    fishers_40 = None
    for snr_db in levels:
        cnn = load(models_dir / run_name(snr_db))
        config = cnn.metadata["config"]  # the level's own configuration: its data folder and noise level
        sim = simulator_from_config(config)
        rec = recording.load(Path(config["data"]["dir"]) / "eval.h5")
        truth = rec.pose_true
        entry = {"snr_db": float(snr_db), "noise_sigma_v": float(sim.noise_std[0, 0]), "estimators": {}}
        entry["estimators"]["cnn"] = medians(per_frame_errors(predict_recording(cnn, rec), truth))
        if reference_run is not None and abs(snr_db - 40.0) < 1e-9 and (reference_run / "metadata.json").exists():
            full = load(reference_run)
            entry["estimators"]["cnn_400_epochs"] = medians(per_frame_errors(predict_recording(full, rec), truth))
        volts = rec.voltages[part]
        two_step = HandIK(sim.hand).fit_session(MarkerInverse(sim).fit_session(volts))
        entry["estimators"]["two_step"] = medians(per_frame_errors(two_step, truth[part]))
        direct = DirectFit(sim).fit_session(volts)
        entry["estimators"]["direct_fit"] = medians(per_frame_errors(direct, truth[part]))
        if fishers_40 is None:
            # Fisher information scales as 1 / sigma^2 and nothing else in it depends on the noise: computed once
            # at 40 dB and scaled, the bound at every level is exact.
            sim_40 = simulator_from_config({"simulator": {**config["simulator"], "snr_db": 40.0}})
            fishers_40 = hand_fishers(truth[part], sim_40)
            sigma_40 = float(sim_40.noise_std[0, 0])
        fishers = fishers_40 * (sigma_40 / entry["noise_sigma_v"]) ** 2
        frame_cov = np.stack([bounded_covariance(f) for f in fishers])
        entry["estimators"]["bound_frame"] = as_estimator(paper_metric_bounds(frame_cov), len(fishers))
        entry["estimators"]["bound_window"] = as_estimator(
            paper_metric_bounds(window_covariances(fishers, motion="constant_velocity")), len(fishers)
        )
        entry["estimators"]["bound_window_static"] = as_estimator(
            paper_metric_bounds(window_covariances(fishers, motion="static")), len(fishers)
        )
        log.info(
            f"[{snr_db:g} dB] "
            + "; ".join(
                f"{name} {values['palm_position_m']['median'] * 1e3:.3g} mm"
                for name, values in entry["estimators"].items()
            )
        )
        report["levels"].append(entry)
    report["snr_reaching_paper"] = crossings(report)
    return report


def as_estimator(bound: dict, frames: int) -> dict:
    out = {k: {"median": bound[k]} for k in PAPER_MEASURES}
    out["palm_position_m"]["sqrt_trace_median"] = bound["palm_position_sqrt_trace_m"]
    out["frames"] = frames
    return out


def crossings(report: dict) -> dict:
    """The SNR (dB) at which each estimator's median reaches the paper's, by log-linear interpolation between
    levels; None where it does not within the swept range."""
    levels = report["levels"]
    names = sorted({n for lv in levels for n in lv["estimators"]})
    out = {}
    for name in names:
        out[name] = {}
        for measure, target in PAPER_MEDIANS.items():
            pts = [
                (lv["snr_db"], lv["estimators"][name][measure]["median"]) for lv in levels if name in lv["estimators"]
            ]
            out[name][measure] = crossing_snr([p[0] for p in pts], [p[1] for p in pts], target)
    return out


def crossing_snr(snr_db, values, target: float) -> float | None:
    """First SNR at which ``values`` (errors, falling with SNR) reach ``target``; None if never in range."""
    order = np.argsort(snr_db)
    x, y = np.asarray(snr_db, float)[order], np.asarray(values, float)[order]
    if len(x) and y[0] <= target:
        return float(x[0])
    for k in range(len(x) - 1):
        if y[k] > target >= y[k + 1] and np.isfinite(y[k]) and y[k + 1] > 0:
            t = (np.log(target) - np.log(y[k])) / (np.log(y[k + 1]) - np.log(y[k]))
            return float(x[k] + t * (x[k + 1] - x[k]))
    return None


LABELS = {
    "cnn": "paper-protocol CNN",
    "cnn_400_epochs": "CNN, full 400 epochs (models/paper)",
    "two_step": "two-step (marker inverse + IK)",
    "direct_fit": "direct fit to voltages",
    "bound_frame": "Cramér–Rao bound, one frame",
    "bound_window": "bound, 6-frame window (constant velocity)",
    "bound_window_static": "bound, 6-frame window (still hand)",
}


def readme(report: dict) -> str:
    lines = [
        "# Accuracy against SNR",
        "",
        "Written by `reproduce/snr.py`. The paper's evaluation session (same motion and noise seed at every "
        "level, only the noise sigma changes) scored against the exact simulated pose. The CNN is the paper "
        f"protocol trained on the paper's training session at each level for {report['epochs']} epochs "
        "(the shortened schedule; `training_curves.png` shows the held-out losses); the two-step route, the "
        f"direct fit and the bounds on the first {report['classical_frames']} frames. Medians, as the paper "
        "reports them. The bound of a frame and of the CNN's 6-frame window (the pose at the window's end, "
        "the hand moving at constant velocity over it; and a still hand) are expected medians at the "
        "Cramér–Rao bound (maghand.classical.crlb.paper_metric_bounds).",
        "",
    ]
    names = [n for n in LABELS if n in report["levels"][0]["estimators"] or n == "cnn_400_epochs"]
    for measure in PAPER_MEASURES:
        rows = [
            [
                f"{lv['snr_db']:g}",
                f"{lv['noise_sigma_v'] * 1e6:.1f}",
                *(
                    MEASURES[measure].show(lv["estimators"][n][measure]["median"]) if n in lv["estimators"] else None
                    for n in names
                ),
            ]
            for lv in report["levels"]
        ]
        lines += [
            f"## {MEASURES[measure].label}",
            "",
            *table(["SNR (dB)", "σ (µV)", *(LABELS[n] for n in names)], rows),
            "",
        ]
    rows = [
        [
            LABELS.get(name, name),
            *("not in range" if values[m] is None else f"{values[m]:.1f} dB" for m in PAPER_MEASURES),
        ]
        for name, values in report["snr_reaching_paper"].items()
    ]
    lines += [
        "## SNR at which each reaches the paper's medians",
        "",
        *table(["estimator", "palm position", "palm rotation", "finger angles"], rows),
        "",
        "![error against SNR](error_vs_snr.png)",
        "",
        "![held-out loss per level](training_curves.png)",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
