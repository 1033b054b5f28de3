"""Train the palm and fingers models and export the run.

    python reproduce/train.py                  # the paper protocol, 400 epochs, into models/paper-local/
    python reproduce/train.py --quick          # small data, few epochs: a smoke run of under a minute (run 'quick')
    python reproduce/train.py --epochs 50 --run short
    python reproduce/train.py --config configs/general.yaml   # the generalist, on simulated streams (general-local)
    python reproduce/train.py --config configs/adapt.yaml --recording REC.h5 --run unit1   # adapt it to one unit

Writes models/<run>/ (weights.h5, palm.keras, fingers.keras, savedmodel/, model.tflite, model.onnx,
metadata.json) and results/<run>/ (history CSVs, the configuration used); simulated sessions go to data/.
With --export weights the run keeps weights.h5 as a committed run does, and the SavedModel, model.tflite and
model.onnx are derived from it where the run is first served (maghand.net.derived; about 12 s saved per run).
Without --run the paper protocol trains into 'paper-local' and the generalist into 'general-local': the
committed reference runs models/paper and models/general (and results/paper, results/general) are never
written. An interrupted run resumes where it stopped when started again with the same --run. A finished
run (metadata.json and the weights.h5 whose hash it lists: the files a committed run keeps) is never
changed: the command says so and stops, unless --overwrite asks to retrain it; a committed reference is
retrained in place only with --overwrite --replace-reference.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import copy
import logging
import os
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import yaml

from maghand import logs
from maghand.cli import boundary
from maghand.cli.options import plain_name, positive_int
from maghand.config import ConfigError, load_config, run_kind
from maghand.errors import MaghandError
from maghand.io import recording
from maghand.net.run import LOCAL_RUNS, REFERENCE_RUNS, ModelError, finished
from maghand.io.outputs import write_text_atomically
from maghand.sim.sessions import ensure_paper_data

log = logging.getLogger("maghand.train")

QUICK = {"data": {"train_frames": 600, "eval_frames": 150}, "training": {"epochs": 4, "jit_compile": False}}


def quick_config(config: dict) -> dict:
    """The --quick variant: small sessions (in a 'quick' folder beside data.dir), few epochs, no XLA compile."""
    config = copy.deepcopy(config)
    for section, values in QUICK.items():
        config[section].update(values)
    config["data"]["dir"] = str(Path(config["data"]["dir"]).parent / "quick")
    return config


@error_boundary("train.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/paper.yaml"))
    parser.add_argument(
        "--run",
        type=plain_name,
        default=None,
        help="run name (default 'paper-local', 'general-local' for the generalist, 'quick' with --quick; "
        "'paper' is the committed reference)",
    )
    parser.add_argument("--epochs", type=positive_int, default=None)
    parser.add_argument("--quick", action="store_true", help="small data, few epochs, under a minute")
    parser.add_argument(
        "--data",
        type=Path,
        nargs="+",
        default=None,
        help="training recording(s) (default <data.dir>/train.h5); each is split 90/10 in time",
    )
    parser.add_argument(
        "--recording",
        type=Path,
        nargs="+",
        default=None,
        help="generalist: a unit's own recordings (no ground truth needed), labelled by the refined fit "
        "and mixed into the stream (configs/adapt.yaml)",
    )
    parser.add_argument(
        "--device",
        type=Path,
        default=None,
        help="with --recording: the unit's profile, applied to its frames before labelling and training",
    )
    parser.add_argument(
        "--augment",
        choices=("none", "rotations", "mirror", "d4"),
        default=None,
        help="expand the training windows by grid symmetries (maghand.sim.symmetry)",
    )
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--results-dir", type=Path, default=Path("results"))
    parser.add_argument(
        "--progress",
        type=int,
        choices=(0, 1, 2),
        default=None,
        help="Keras progress: 0 none, 1 bars, 2 one line per epoch (default: one bar over the epochs with an "
        "ETA on a terminal, a log line every tenth of the epochs in a pipe)",
    )
    parser.add_argument(
        "--cpu-devices",
        type=positive_int,
        default=1,
        help="with --strategy mirrored and no GPU: replicate on this many logical CPU devices (tests)",
    )
    parser.add_argument(
        "--export",
        choices=("all", "weights"),
        default="all",
        help="all: the SavedModel, model.tflite and model.onnx beside weights.h5 (default); weights: weights.h5 "
        "alone, the others derived on first use",
    )
    parser.add_argument("--overwrite", action="store_true", help="retrain a finished run in place")
    parser.add_argument(
        "--replace-reference",
        action="store_true",
        help="with --overwrite: allow retraining a committed reference run (paper, general) in place",
    )
    parser.add_argument(
        "--strategy",
        choices=("default", "mirrored", "multiworker"),
        default="default",
        help="tf.distribute strategy of the generalist (mirrored: this machine's GPUs; "
        "multiworker: machines named by TF_CONFIG)",
    )
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet)
    try:
        return run(args)
    except ValueError as err:  # a data set that does not fit the configuration (MaghandErrors: the boundary's)
        if isinstance(err, MaghandError):
            raise
        return boundary.report("train.py", err, argv)


def prepare_run_dirs(args, run_name: str) -> tuple[Path, Path] | None:
    """models/<run> and results/<run>; None (with a message) if the run is finished and --overwrite is not given.
    A committed reference run is retrained only with --overwrite --replace-reference (ConfigError otherwise)."""
    model_dir, results_dir = args.models_dir / run_name, args.results_dir / run_name
    for folder in (model_dir, results_dir):  # a plain name (argparse's check) that must not lead elsewhere either
        if folder.is_symlink():
            raise ConfigError(f"{folder}: --run names a symbolic link; give a run folder of its own")
    if args.replace_reference and not args.overwrite:
        raise ConfigError("--replace-reference applies with --overwrite only")
    try:
        done = finished(model_dir)
    except ModelError as err:
        if not args.overwrite:
            raise ModelError(f"{err} (an incomplete or altered run: --overwrite retrains it)") from None
        done = True
    if done:
        if not args.overwrite:
            log.info(
                f"{model_dir} already holds a finished run; nothing to train "
                f"(--run NAME trains a new run, --overwrite retrains this one)"
            )
            return None
        if run_name in REFERENCE_RUNS and not args.replace_reference:
            raise ConfigError(
                f"{model_dir} is the committed reference run '{run_name}'; --overwrite does not retrain it "
                f"(--run NAME trains a run of your own; --overwrite --replace-reference retrains the reference)"
            )
        import shutil

        for name in ("palm.keras", "fingers.keras", "metadata.json"):
            (model_dir / name).unlink(missing_ok=True)
        shutil.rmtree(model_dir / "savedmodel", ignore_errors=True)
    results_dir.mkdir(parents=True, exist_ok=True)
    own = "" if args.run else " (no --run given: a run of its own; --run paper names the committed reference)"
    log.info(f"training run '{run_name}' into {model_dir}/ and {results_dir}/{own}")
    return model_dir, results_dir


def run_name_of(args, kind: str) -> str:
    """--run, else 'quick' (quick_general) with --quick, else the protocol's local run (LOCAL_RUNS)."""
    if args.run:
        return args.run
    if args.quick:
        return "quick" if kind == "paper" else "quick_general"
    return LOCAL_RUNS[kind]


def run_dirs(args: argparse.Namespace, config: dict, kind: str) -> tuple[Path, Path] | None:
    """The run's folders (:func:`prepare_run_dirs`) for the run ``args`` name (default: ``kind``'s), with --epochs
    applied to ``config``; None where the run is finished."""
    if args.epochs is not None:
        config["training"]["epochs"] = args.epochs
    return prepare_run_dirs(args, run_name_of(args, kind))


def run(args) -> int:
    config = load_config(args.config)
    if run_kind(config, args.config or "paper") == "general":
        return run_general(args, config)
    if args.quick:
        config = quick_config(config)
    if args.augment is not None:
        config["training"]["augment"] = args.augment
    dirs = run_dirs(args, config, "paper")
    if dirs is None:
        return 0
    model_dir, results_dir = dirs
    data_paths = [ensure_paper_data(config)[0]] if args.data is None else list(args.data)
    recs = [recording.load(path) for path in data_paths]

    logs.import_tensorflow_quietly()  # after the cheap checks
    from maghand.net import export, training

    for rec, path in zip(recs, data_paths):
        training.check_recording(rec, config, str(path))
    split = training.split_sessions(recs, config)
    write_text_atomically(results_dir / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    models = {
        part: training.train_part(part, split, config, model_dir, results_dir, verbose=progress(args))
        for part in training.PARTS
    }
    history = training.write_history(results_dir)
    exported = export.export_run(models["palm"], models["fingers"], model_dir, args.export == "all")
    hands = sorted({rec.attrs.get("hand", "right") for rec in recs})
    augment = config["training"].get("augment", "none")
    first = recs[0]
    meta = export.write_metadata(
        model_dir,
        config,
        n_markers=first.n_markers,
        marker_frequencies_hz=first.attrs["marker_frequencies_hz"],
        coil_pitch_m=first.attrs["coil_pitch_m"],
        coil_radius_m=first.attrs["coil_radius_m"],
        hand=hands[0] if len(hands) == 1 and augment in ("none", "rotations") else "both",
        training_data=export.recordings_summary(recs, split, config, [str(p) for p in data_paths]),
    )
    write_text_atomically(
        results_dir / "data_fingerprint.txt",
        "".join(f"{path}\t{rec.fingerprint()}\n" for path, rec in zip(data_paths, recs)),
    )
    log.info(f"history: {history}\nexported: {', '.join(p.name for p in exported)}\nmetadata: {meta}")
    return 0


def labelled_recordings(args, config: dict):
    """The unit's recordings as labelled windows (maghand.live.labels), pooled, and what each gave (for the
    metadata); a recording that gives none is an error naming it."""
    import numpy as np

    from maghand.live.labels import labelled_windows

    windows, poses, adapted_on = [], [], []
    for path in args.recording:
        rec = recording.load(path)
        x, y, info = labelled_windows(
            rec,
            config["training"]["initial_run"],
            float(config["training"]["label_max_residual"]),
            config["preprocess"]["history"],
            args.device,
            residual_quantile=config["training"].get("label_residual_quantile"),
        )
        if len(x) == 0:
            raise ValueError(
                f"{path}: no frame the refined fit explains (residual at most "
                f"{config['training']['label_max_residual']}): nothing to adapt to"
            )
        log.info(
            f"{path}: {info['windows']} labelled windows of {info['frames']} frames (residual median "
            f"{info['residual_median']:.2f})"
        )
        windows.append(x)
        poses.append(y)
        adapted_on.append(
            {
                "path": str(path),
                "fingerprint": rec.fingerprint(),
                **info,
                "device_profile": None if args.device is None else str(args.device),
            }
        )
    return (np.concatenate(windows), np.concatenate(poses)), adapted_on


def progress(args):
    """Keras' verbosity from --progress, or "epochs" (maghand.net.training.EpochProgress) by default."""
    return "epochs" if args.progress is None else args.progress


def run_general(args, config: dict) -> int:
    """The generalist: trained on simulated streams (configs/general.yaml), exported like the paper run."""
    if args.data is not None or args.augment is not None:
        raise ConfigError(
            f"{args.config}: the generalist trains on simulated streams; --data and --augment do not apply"
        )
    if args.recording and not (config["training"].get("recorded_fraction") and config["training"].get("initial_run")):
        raise ConfigError(
            f"{args.config}: --recording needs training.recorded_fraction and training.initial_run (configs/adapt.yaml)"
        )
    if args.device is not None and not args.recording:
        raise ConfigError("--device applies to --recording only")
    if args.quick:
        config["training"].update(epochs=2, jit_compile=False, warmup_batches=5)
        config["stream"].update(batches_per_epoch=8, validation_clips=4, windows_per_clip=16)
    dirs = run_dirs(args, config, "general")
    if dirs is None:
        return 0
    model_dir, results_dir = dirs
    write_text_atomically(results_dir / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    recorded, adapted_on = labelled_recordings(args, config) if args.recording else (None, None)
    logs.import_tensorflow_quietly()
    from maghand.net import export, generalist
    from maghand.net.estimator import load

    initial = config["training"].get("initial_run")
    initial_models = load(Path(initial)).keras_models if initial else None  # verified against its metadata.json
    palm, fingers, summary = generalist.train_general(
        config,
        model_dir,
        results_dir,
        args.strategy,
        progress(args),
        args.cpu_devices,
        recorded=recorded,
        initial_models=initial_models,
    )
    if adapted_on is not None:
        summary["adapted_on"] = adapted_on
    exported = export.export_run(palm, fingers, model_dir, args.export == "all")
    source = generalist.clip_simulator(config)
    sim = source.simulator
    meta = export.write_metadata(
        model_dir,
        config,
        n_markers=sim.n_markers,
        marker_frequencies_hz=sim.tracker.markers.frequencies_hz,
        coil_pitch_m=sim.layout.pitch,
        coil_radius_m=sim.layout.radius,
        hand="both",
        training_data={
            "source": "simulator stream",
            "protocol": "general",
            "seed": config["training"]["seed"],
            "variation": config["variation"],
            **summary,
        },
    )
    log.info(
        f"history: {results_dir / 'history_general.csv'}\nexported: {', '.join(p.name for p in exported)}\n"
        f"metadata: {meta}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
