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

import json
import os
import platform
import shutil
from dataclasses import dataclass
from pathlib import Path

import keras
import numpy as np
import pandas as pd

from maghand import __version__
from maghand.dataset import Recording, history_windows
from maghand.hand import FINGER_SLICE, PALM_SLICE, POSE_NAMES
from maghand.layout import COIL_CELLS
from maghand.model import build_network, flops_per_window, with_denormalization
from maghand.preprocess import OutputScaler, Standardizer

PARTS = {"palm": PALM_SLICE, "fingers": FINGER_SLICE}


class TrainingError(ValueError):
    """The data or configuration cannot be trained on; the message says why."""


@dataclass
class Split:
    """Training and test windows of one session."""

    x_train: np.ndarray
    y_train: np.ndarray
    x_test: np.ndarray
    y_test: np.ndarray


def split_sessions(recs: list[Recording], config: dict) -> Split:
    """Each recording split as :func:`split_session`, concatenated; then the training part augmented
    by ``training.augment`` (none, rotations, mirror, d4: see maghand.augment). The test part is not
    augmented: it stays the held-out tail of the recorded sessions."""
    from maghand.augment import augment_windows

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
        train_frames, test_frames = frames[: len(frames) - n_test], frames[len(frames) - n_test:]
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
        raise TrainingError(f"{source}: {rec.n_markers} marker channels, but the configuration expects {expected} "
                            f"(model.n_markers)")


def _history_path(results_dir: Path, part: str) -> Path:
    return results_dir / f"history_{part}.csv"


def read_history(results_dir: Path, part: str) -> pd.DataFrame | None:
    """Per-epoch history of one model (last row per epoch, in case a resumed run repeated one)."""
    path = _history_path(results_dir, part)
    if not path.exists():
        return None
    frame = pd.read_csv(path)
    return frame.drop_duplicates("epoch", keep="last").reset_index(drop=True)


def train_part(part: str, split: Split, config: dict, model_dir: Path, results_dir: Path,
               verbose: int | str = "auto") -> keras.Model:
    """Train one model (palm or fingers); returns it with de-normalization, in physical units.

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
        print(f"[{part}] already trained ({len(history)} epochs): loading {final_path}")
        return keras.saving.load_model(final_path)
    if not backup.exists() and _history_path(results_dir, part).exists():
        _history_path(results_dir, part).unlink()  # a fresh start: drop the old history

    keras.utils.set_random_seed(train_cfg["seed"])
    targets_train, targets_test = split.y_train[:, out_slice], split.y_test[:, out_slice]
    if part == "palm":  # one continuous hemisphere for the quaternion targets (matters under augmentation)
        from maghand.augment import align_hemisphere

        targets_train = np.concatenate([targets_train[:, :3], align_hemisphere(targets_train[:, 3:7])], axis=1)
        targets_test = np.concatenate([targets_test[:, :3], align_hemisphere(targets_test[:, 3:7])], axis=1)
    scaler = OutputScaler.fit(targets_train)
    standardizer = Standardizer.fit(split.x_train[:, -1])
    network = build_network(model_cfg, out_slice.stop - out_slice.start, split.x_train.shape[2],
                            config["preprocess"]["history"], part)
    network.get_layer("standardize").set_statistics(standardizer.mean, standardizer.std)
    network.compile(optimizer=keras.optimizers.Adam(train_cfg["learning_rate"]), loss=train_cfg["loss"],
                    jit_compile=bool(train_cfg.get("jit_compile", False)))
    results_dir.mkdir(parents=True, exist_ok=True)
    callbacks = [
        keras.callbacks.BackupAndRestore(str(backup)),
        keras.callbacks.CSVLogger(str(_history_path(results_dir, part)), append=True),
    ]
    print(f"[{part}] training on {len(split.x_train)} windows, testing on {len(split.x_test)}; "
          f"{flops_per_window(network) / 1e6:.1f} MFLOP per window", flush=True)
    network.fit(split.x_train, scaler.transform(targets_train),
                validation_data=(split.x_test, scaler.transform(targets_test)),
                epochs=train_cfg["epochs"], batch_size=train_cfg["batch_size"], shuffle=True,
                callbacks=callbacks, verbose=verbose)
    model = with_denormalization(network, scaler.low, scaler.high)
    model_dir.mkdir(parents=True, exist_ok=True)
    model.save(final_path)
    shutil.rmtree(backup, ignore_errors=True)
    if (model_dir / "backup").exists() and not any((model_dir / "backup").iterdir()):
        (model_dir / "backup").rmdir()
    return model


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
    table.to_csv(path)
    return path


def export_savedmodel(palm: keras.Model, fingers: keras.Model, path: Path) -> Path:
    """One TF SavedModel with both networks and all pre- and post-processing.

    Endpoint ``serve``: input ``voltages`` float32 (batch, 6, M, 32) raw volts,
    oldest frame first; outputs ``palm_position`` (batch, 3) m,
    ``palm_quaternion`` (batch, 4) unit-norm xyzw with w >= 0, and
    ``finger_angles`` (batch, 25) degrees.

    The endpoint is XLA-compiled (``jit_compile=True``); the loading TensorFlow
    needs XLA, which the standard CPU and GPU wheels include.
    Written with ``tf.saved_model.save`` on a small ``tf.Module`` rather than
    ``keras.export.ExportArchive``: the latter stores every weight twice on
    the TensorFlow backend (keras-team/keras#23553), doubling the artifact.
    """
    import tensorflow as tf

    window = tf.TensorSpec(shape=(None, *palm.input.shape[1:]), dtype=tf.float32, name="voltages")

    class HandPoseModule(tf.Module):
        def __init__(self):
            super().__init__(name="maghand")
            self.palm, self.fingers = palm, fingers

        # XLA: 1.9 ms instead of 2.4 ms per window, 3,700 instead of 1,600 windows/s batched
        # (benchmarks/bench_infer.py); each new batch size compiles once.
        @tf.function(input_signature=[window], jit_compile=True)
        @tf.autograph.experimental.do_not_convert  # plain tensor ops; no Python control flow to convert
        def serve(self, voltages):
            palm_out = self.palm(voltages, training=False)
            quaternion = palm_out[:, 3:7] / tf.norm(palm_out[:, 3:7], axis=1, keepdims=True)
            quaternion = tf.where(quaternion[:, 3:4] < 0, -quaternion, quaternion)
            return {"palm_position": palm_out[:, 0:3], "palm_quaternion": quaternion,
                    "finger_angles": self.fingers(voltages, training=False)}

    module = HandPoseModule()
    if path.exists():
        shutil.rmtree(path)
    tf.saved_model.save(module, str(path), signatures={"serving_default": module.serve})
    return path


def export_run(model_dir: Path) -> Path:
    """Re-export ``model_dir/savedmodel`` from the run's ``palm.keras`` and ``fingers.keras``."""
    import maghand.layers  # noqa: F401  (registers the custom layers)

    palm = keras.saving.load_model(model_dir / "palm.keras")
    fingers = keras.saving.load_model(model_dir / "fingers.keras")
    return export_savedmodel(palm, fingers, model_dir / "savedmodel")


def package_versions() -> dict:
    import h5py
    import magpylib
    import scipy
    import tensorflow as tf

    return {"maghand": __version__, "python": platform.python_version(), "tensorflow": tf.__version__,
            "keras": keras.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "magpylib": magpylib.__version__, "h5py": h5py.__version__}


def write_metadata(model_dir: Path, recs: list[Recording], split: Split, config: dict, data_paths: list[str]) -> Path:
    """metadata.json: what a downstream tool needs to feed the model and trust its output."""
    import hashlib

    history = config["preprocess"]["history"]
    first = recs[0]
    fingerprints = [rec.fingerprint() for rec in recs]
    hands = sorted({rec.attrs.get("hand", "right") for rec in recs})
    augment = config["training"].get("augment", "none")
    metadata = {
        "format": "maghand-run/1",
        "input_shape": [history + 1, first.n_markers, 32],
        "input": "raw demodulated coil voltages in V, frames oldest first (t-5 ... t)",
        "history_padding": config["preprocess"]["history_padding"],
        "marker_frequencies_hz": first.attrs.get("marker_frequencies_hz"),
        "coil_layout": {"pitch_m": first.attrs.get("coil_pitch_m"), "radius_m": first.attrs.get("coil_radius_m"),
                        "coil_cells_row_col": COIL_CELLS.tolist(),
                        "order": "row by row along +y, columns along +x, corners skipped"},
        "hand": hands[0] if len(hands) == 1 and augment in ("none", "rotations") else "both",
        "pose_names": list(POSE_NAMES),
        "outputs": {"palm_position": "m, array frame", "palm_quaternion": "xyzw, w >= 0",
                    "finger_angles": "degrees, pose_names[7:]"},
        "training_data": {
            "path": data_paths[0] if len(data_paths) == 1 else data_paths,
            "fingerprint_sha256": fingerprints[0] if len(recs) == 1
            else hashlib.sha256("".join(fingerprints).encode()).hexdigest(),
            "recordings": [{"path": p, "fingerprint_sha256": f, "frames": r.n_frames, "hand": r.attrs.get("hand"),
                            "entry_edge": r.attrs.get("entry_edge", "-y"), "seed": r.attrs.get("seed")}
                           for p, f, r in zip(data_paths, fingerprints, recs)],
            "augmentation": augment,
            "train_windows": int(len(split.x_train)), "test_windows": int(len(split.x_test)),
            "source": first.attrs.get("source"),
        },
        "config": config,
        "versions": package_versions(),
    }
    path = model_dir / "metadata.json"
    path.write_text(json.dumps(metadata, indent=2, default=_json_default))
    return path


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return str(value)
    raise TypeError(f"cannot serialize {type(value)}")
