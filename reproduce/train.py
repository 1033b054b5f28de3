"""Train the paper's palm and fingers models and export the run.

    python reproduce/train.py                  # the paper protocol, 400 epochs (simulates data/paper/ if missing)
    python reproduce/train.py --quick          # small data, few epochs: a smoke run of under a minute
    python reproduce/train.py --epochs 50 --run short

Writes models/<run>/ (palm.keras, fingers.keras, savedmodel/, metadata.json)
and results/<run>/ (history CSVs, the configuration used). An interrupted run
resumes where it stopped when started again with the same --run.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import yaml  # noqa: E402

from maghand import dataset  # noqa: E402
from maghand.config import ConfigError, load_config  # noqa: E402
from maghand.dataset import RecordingError  # noqa: E402
from maghand.synthesis import ensure_paper_data  # noqa: E402

QUICK = {"data": {"train_frames": 600, "eval_frames": 150}, "training": {"epochs": 4, "jit_compile": False}}


def quick_config(config: dict) -> dict:
    """The --quick variant: small sessions (in a 'quick' folder beside data.dir), few epochs, no XLA compile."""
    config = copy.deepcopy(config)
    for section, values in QUICK.items():
        config[section].update(values)
    config["data"]["dir"] = str(Path(config["data"]["dir"]).parent / "quick")
    return config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/paper.yaml"))
    parser.add_argument("--run", default=None, help="run name (default 'paper', or 'quick' with --quick)")
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="small data, few epochs, under a minute")
    parser.add_argument("--data", type=Path, nargs="+", default=None,
                        help="training recording(s) (default <data.dir>/train.h5); each is split 90/10 in time")
    parser.add_argument("--augment", choices=("none", "rotations", "mirror", "d4"), default=None,
                        help="expand the training windows by grid symmetries (maghand.augment)")
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--results-dir", type=Path, default=Path("results"))
    parser.add_argument("--verbose", type=int, choices=(0, 1, 2), default=None,
                        help="Keras progress: 1 bars, 2 one line per epoch (default: bars on a terminal)")
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (RecordingError, ConfigError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def run(args) -> int:
    config = load_config(args.config)
    if args.quick:
        config = quick_config(config)
    if args.epochs is not None:
        config["training"]["epochs"] = args.epochs
    if args.augment is not None:
        config["training"]["augment"] = args.augment
    run_name = args.run or ("quick" if args.quick else "paper")
    data_paths = [ensure_paper_data(config)[0]] if args.data is None else list(args.data)
    recs = [dataset.load(path) for path in data_paths]

    from maghand import training  # imports TensorFlow: after the cheap checks

    for rec, path in zip(recs, data_paths):
        training.check_recording(rec, config, str(path))
    split = training.split_sessions(recs, config)
    model_dir, results_dir = args.models_dir / run_name, args.results_dir / run_name
    results_dir.mkdir(parents=True, exist_ok=True)
    (results_dir / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    models = {part: training.train_part(part, split, config, model_dir, results_dir,
                                                verbose="auto" if args.verbose is None else args.verbose) for part in training.PARTS}
    history = training.write_history(results_dir)
    saved = training.export_savedmodel(models["palm"], models["fingers"], model_dir / "savedmodel")
    meta = training.write_metadata(model_dir, recs, split, config, [str(p) for p in data_paths])
    (results_dir / "data_fingerprint.txt").write_text(
        "".join(f"{path}\t{rec.fingerprint()}\n" for path, rec in zip(data_paths, recs)))
    print(f"history: {history}\nSavedModel: {saved}\nmetadata: {meta}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
