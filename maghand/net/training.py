"""Fitting the palm and fingers models, resumable checkpoints, histories, and the export of a run.

Test set: the paper holds out 10% of the training session as the test set it
plots. We hold out the *last* 10% of the session's valid frames in time
(``test_split: tail``). That is what Keras's own ``validation_split=0.1``
does (the paper used Keras), and unlike a random 10% of a smooth 30 Hz
sequence it leaves no test frame with a near-identical neighbour in training.
Frames whose ground truth is invalid are never targets, but their voltages
still serve as history for the frames after them.
"""

from __future__ import annotations

from maghand.errors import MaghandError
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import keras
import numpy as np
import pandas as pd

from maghand.io.recording import Recording, history_windows
from maghand.net.model import build_network, float32_twin, flops_per_window, with_denormalization
from maghand.net.preprocess import OutputScaler, Standardizer
from maghand.pose import FINGER_SLICE, PALM_SLICE
from maghand.io.outputs import replaced_atomically

log = logging.getLogger(__name__)

PARTS = {"palm": PALM_SLICE, "fingers": FINGER_SLICE}


class TrainingError(MaghandError, ValueError):
    """The data or configuration cannot be trained on; the message says why."""


class EpochProgress(keras.callbacks.Callback):
    """Progress over the epochs of one fit, with an ETA: a tqdm bar on a terminal (stderr), a log line every
    tenth of the epochs elsewhere (a pipe, a log file). A resumed fit counts from the epoch it resumes at."""

    def __init__(self, name: str):
        super().__init__()
        self.name, self.started, self.first = name, 0.0, 0
        self.bar: Any = None  # the tqdm bar, made at the first epoch

    def on_epoch_begin(self, epoch, logs=None):
        import sys
        import time

        from tqdm import tqdm

        if self.bar is None:
            total = int(self.params.get("epochs") or 0)
            self.first, self.started = epoch, time.monotonic()
            self.bar = tqdm(total=total, initial=epoch, desc=self.name, unit="epoch", disable=not sys.stderr.isatty())

    def on_epoch_end(self, epoch, logs=None):
        import time

        from tqdm import tqdm

        logs = logs or {}
        self.bar.set_postfix({k: f"{logs[k]:.4g}" for k in ("loss", "val_loss") if k in logs}, refresh=False)
        self.bar.update(1)
        total, done = self.bar.total, epoch + 1
        if self.bar.disable and total and (done == total or done % max(1, total // 10) == 0):
            elapsed = time.monotonic() - self.started
            left = elapsed / (done - self.first) * (total - done)
            losses = ", ".join(f"{k} {logs[k]:.4g}" for k in ("loss", "val_loss") if k in logs)
            log.info(f"[{self.name}] epoch {done}/{total}: {losses}; ETA {tqdm.format_interval(left)}")

    def on_train_end(self, logs=None):
        if self.bar is not None:
            self.bar.close()


def fit_verbosity(name: str, verbose: int | str) -> tuple[int | str, list]:
    """Keras' ``verbose`` and the callbacks for a progress setting: "epochs" is :class:`EpochProgress` (Keras
    silent); 0, 1, 2 or "auto" are Keras' own."""
    return (0, [EpochProgress(name)]) if verbose == "epochs" else (verbose, [])


@dataclass
class Split:
    """Training and test windows of one session."""

    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray


def split_sessions(recs: list[Recording], config: dict) -> Split:
    """Each recording split as :func:`split_session`, concatenated; then the training part augmented
    by ``training.augment`` (none, rotations, mirror, d4: see maghand.sim.symmetry). The test part is not
    augmented: it stays the held-out tail of the recorded sessions."""
    from maghand.sim.symmetry import augment_windows

    parts = [split_session(rec, config) for rec in recs]
    split = Split(*(np.concatenate([getattr(p, f) for p in parts]) for f in Split.__dataclass_fields__))
    group = config["training"].get("augment", "none")
    if group != "none":
        split.x_train, split.y_train = augment_windows(split.x_train, split.y_train, group)
    return split


def split_session(rec: Recording, config: dict) -> Split:
    """History windows (N, 6, M, 32) of the valid frames, split into training and test sets."""
    pre, train_cfg = config["preprocess"], config["training"]
    windows = history_windows(rec.voltages, pre["history"], pre["history_padding"])
    frames = np.flatnonzero(rec.valid)
    n_test = int(round(train_cfg["test_fraction"] * len(frames)))
    if len(frames) - n_test < 2:
        raise TrainingError(f"only {len(frames)} valid frames: too few to train on")
    if train_cfg.get("test_split", "tail") == "tail":
        train_frames, test_frames = frames[: len(frames) - n_test], frames[len(frames) - n_test :]
    elif train_cfg["test_split"] == "random":
        shuffled = np.random.default_rng(train_cfg["seed"]).permutation(frames)
        test_frames, train_frames = np.sort(shuffled[:n_test]), np.sort(shuffled[n_test:])
    else:
        raise TrainingError(f"unknown test_split {train_cfg['test_split']!r}; expected 'tail' or 'random'")
    return Split(windows[train_frames], rec.pose[train_frames], windows[test_frames], rec.pose[test_frames])


def check_recording(rec: Recording, config: dict, source: str) -> None:
    """Refuse recordings that do not fit the configured model (marker count)."""
    expected = config["model"].get("n_markers")
    if expected is not None and rec.n_markers != expected:
        raise TrainingError(
            f"{source}: {rec.n_markers} marker channels, but the configuration expects {expected} (model.n_markers)"
        )


def _history_path(results_dir: Path, part: str) -> Path:
    return results_dir / f"history_{part}.csv"


def read_history(results_dir: Path, part: str) -> pd.DataFrame | None:
    """Per-epoch history of one model (last row per epoch, in case a resumed run repeated one)."""
    path = _history_path(results_dir, part)
    if not path.exists():
        return None
    frame = pd.read_csv(path)
    return frame.drop_duplicates("epoch", keep="last").reset_index(drop=True)


def train_part(
    part: str, split: Split, config: dict, model_dir: Path, results_dir: Path, verbose: int | str = "auto"
) -> keras.Model:
    """Train one model (palm or fingers); returns it with de-normalization, in physical units. ``verbose``:
    Keras' (0, 1, 2, "auto") or "epochs" (:class:`EpochProgress`).

    Resumable: Keras BackupAndRestore keeps the state of the last finished
    epoch under ``model_dir/backup/<part>``; a part whose saved model and full
    history exist is loaded instead of retrained.
    """
    train_cfg, model_cfg = config["training"], config["model"]
    out_slice = PARTS[part]
    final_path = model_dir / f"{part}.keras"
    history = read_history(results_dir, part)
    backup = model_dir / "backup" / part
    if final_path.exists() and history is not None and len(history) >= train_cfg["epochs"]:
        log.info(f"[{part}] already trained ({len(history)} epochs): loading {final_path}")
        return keras.saving.load_model(final_path)
    if not backup.exists() and _history_path(results_dir, part).exists():
        _history_path(results_dir, part).unlink()  # a fresh start: drop the old history

    keras.utils.set_random_seed(train_cfg["seed"])
    targets_train, targets_test = part_targets(part, split)
    scaler = OutputScaler.fit(targets_train)
    shape = (out_slice.stop - out_slice.start, split.x_train.shape[2], config["preprocess"]["history"], part)
    network = compiled_part_network(config, shape, Standardizer.fit(split.x_train[:, -1]))
    results_dir.mkdir(parents=True, exist_ok=True)
    verbose, shown = fit_verbosity(part, verbose)
    callbacks = [
        keras.callbacks.BackupAndRestore(str(backup)),
        keras.callbacks.CSVLogger(str(_history_path(results_dir, part)), append=True),
        *shown,
    ]
    log.info(
        f"[{part}] training on {len(split.x_train)} windows, testing on {len(split.x_test)}; "
        f"{flops_per_window(network) / 1e6:.1f} MFLOP per window"
    )
    network.fit(
        split.x_train,
        scaler.transform(targets_train),
        validation_data=(split.x_test, scaler.transform(targets_test)),
        epochs=train_cfg["epochs"],
        batch_size=train_cfg["batch_size"],
        shuffle=True,
        callbacks=callbacks,
        verbose=verbose,
    )
    if train_cfg.get("precision", "float32") != "float32" or model_cfg.get("conv", "conv2d") != "conv2d":
        network = float32_twin(network, model_cfg, *shape)  # saved and exported in float32 with Conv2D layers
    model = with_denormalization(network, scaler.low, scaler.high)
    save_keras(model, final_path)
    drop_backup(model_dir, backup)
    return model


def part_targets(part: str, split: Split) -> tuple[np.ndarray, np.ndarray]:
    """The training and test targets of one part; the palm's quaternions in one continuous hemisphere (it
    matters under augmentation, whose rotations flip signs)."""
    out_slice = PARTS[part]
    targets = [split.y_train[:, out_slice], split.y_test[:, out_slice]]
    if part == "palm":
        from maghand.sim.symmetry import align_hemisphere

        targets = [np.concatenate([t[:, :3], align_hemisphere(t[:, 3:7])], axis=1) for t in targets]
    return targets[0], targets[1]


def compiled_part_network(config: dict, shape: tuple, standardizer: Standardizer) -> keras.Model:
    """One part's network (``shape``: outputs, markers, history, part name) in ``training.precision``, with the
    input statistics, compiled."""
    train_cfg = config["training"]
    precision = train_cfg.get("precision", "float32")
    if precision not in ("float32", "mixed_bfloat16"):
        raise ValueError(f"training.precision is {precision!r}; expected 'float32' or 'mixed_bfloat16'")
    keras.mixed_precision.set_global_policy(precision)  # the layers built next compute in this precision
    try:
        network = build_network(config["model"], *shape)
    finally:
        keras.mixed_precision.set_global_policy("float32")
    network.get_layer("standardize").set_statistics(standardizer.mean, standardizer.std)
    network.compile(
        optimizer=make_optimizer(train_cfg["optimizer"], train_cfg["learning_rate"]),
        loss=train_cfg["loss"],
        jit_compile=bool(train_cfg.get("jit_compile", False)),
    )
    return network


def save_keras(model: keras.Model, path: Path) -> None:
    """A Keras model written under a temporary name (``.keras`` suffix kept) and renamed into place."""
    with replaced_atomically(path) as partial:
        model.save(partial)


def drop_backup(model_dir: Path, backup: Path) -> None:
    """A finished run's BackupAndRestore folder removed (and ``backup/`` if nothing else is in it)."""
    shutil.rmtree(backup, ignore_errors=True)
    if (model_dir / "backup").exists() and not any((model_dir / "backup").iterdir()):
        (model_dir / "backup").rmdir()


def write_history(results_dir: Path) -> Path:
    """One CSV of both models' per-epoch train and test loss (the data of the paper's Fig. 4)."""
    columns = {}
    for part in PARTS:
        frame = read_history(results_dir, part)
        if frame is not None:
            columns[f"{part}_train_loss"] = frame.set_index("epoch")["loss"]
            columns[f"{part}_test_loss"] = frame.set_index("epoch")["val_loss"]
    table = pd.DataFrame(columns)
    table.index = table.index + 1
    table.index.name = "epoch"
    path = results_dir / "history.csv"
    with replaced_atomically(path) as partial:
        table.to_csv(partial)
    return path


def make_optimizer(name: str, learning_rate):
    """The optimizer named by ``training.optimizer``."""
    optimizers = {"adam": keras.optimizers.Adam, "adamw": keras.optimizers.AdamW, "sgd": keras.optimizers.SGD}
    if name not in optimizers:
        raise ValueError(f"unknown optimizer {name!r}; expected one of {sorted(optimizers)}")
    return optimizers[name](learning_rate)
