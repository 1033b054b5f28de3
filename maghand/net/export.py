"""Exporting a run: the SavedModel with all pre- and post-processing inside, and metadata.json."""

from __future__ import annotations

import json
import os
import platform
import shutil
from pathlib import Path

import keras
import numpy as np

from maghand import __version__
from maghand.io.recording import Recording
from maghand.layout import COIL_CELLS
from maghand.pose import POSE_NAMES
from maghand.io.outputs import replaced_atomically, write_text_atomically
from maghand.net.run import RUN_FORMAT, WEIGHTS_FILE, file_hashes


def serving_function(palm: keras.Model, fingers: keras.Model, jit_compile: bool = True):
    """The ``serve`` graph: raw windows float32 (batch, 6, M, 32) V -> the three named outputs.

    Shared by the export and by the safe loader (maghand.net.estimator), so a
    run served from its .keras files computes exactly what its SavedModel does;
    the LiteRT and ONNX files are converted from it (``jit_compile=False``).
    XLA-compiled: 1.9 ms instead of 2.4 ms per window, 3,700 instead of 1,600
    windows/s batched (benchmarks/bench_infer.py); each new batch size compiles once.
    """
    import tensorflow as tf

    window = tf.TensorSpec(shape=(None, *palm.input.shape[1:]), dtype=tf.float32, name="voltages")

    @tf.function(input_signature=[window], jit_compile=jit_compile)
    @tf.autograph.experimental.do_not_convert  # plain tensor ops; no Python control flow to convert
    def serve(voltages):
        palm_out = palm(voltages, training=False)
        quaternion = palm_out[:, 3:7] / tf.norm(palm_out[:, 3:7], axis=1, keepdims=True)
        quaternion = tf.where(quaternion[:, 3:4] < 0, -quaternion, quaternion)
        return {
            "palm_position": palm_out[:, 0:3],
            "palm_quaternion": quaternion,
            "finger_angles": fingers(voltages, training=False),
        }

    return serve


def export_savedmodel(palm: keras.Model, fingers: keras.Model, path: Path) -> Path:
    """One TF SavedModel with both networks and all pre- and post-processing.

    Endpoint ``serve``: input ``voltages`` float32 (batch, 6, M, 32) raw volts,
    oldest frame first; outputs ``palm_position`` (batch, 3) m,
    ``palm_quaternion`` (batch, 4) unit-norm xyzw with w >= 0, and
    ``finger_angles`` (batch, 25) degrees (docs/model-contract.md).

    The endpoint is XLA-compiled (``jit_compile=True``); the loading TensorFlow
    needs XLA, which the standard CPU and GPU wheels include.
    Written with ``tf.saved_model.save`` on a small ``tf.Module`` rather than
    ``keras.export.ExportArchive``: the latter stores every weight twice on
    the TensorFlow backend (keras-team/keras#23553), doubling the artifact.
    """
    import tensorflow as tf

    class HandPoseModule(tf.Module):
        def __init__(self):
            super().__init__(name="maghand")
            self.palm, self.fingers = palm, fingers
            self.serve = serving_function(palm, fingers)

    module = HandPoseModule()
    if path.exists():
        shutil.rmtree(path)
    tf.saved_model.save(module, str(path), signatures={"serving_default": module.serve})
    return path


#: ONNX operator set of model.onnx (ONNX Runtime 1.17 and later read it).
ONNX_OPSET = 17


def export_portable(palm: keras.Model, fingers: keras.Model, model_dir: Path) -> list[Path]:
    """``model.tflite`` (LiteRT, builtin ops only) and ``model.onnx`` (opset 17) beside the SavedModel.

    Both hold the whole ``serve`` graph (both networks, the quaternion's
    normalisation and sign), with the SavedModel's input and outputs by name;
    neither format can perform I/O, so they are safe to run from anywhere.
    Both convert the un-compiled graph: LiteRT with its converter, ONNX with tf2onnx.
    """
    import tensorflow as tf
    import tf2onnx

    serve = serving_function(palm, fingers, jit_compile=False)
    # From the concrete function with a Keras model as the trackable object: that path freezes every captured
    # weight into the file (from a SavedModel of the same graph, or with a tf.Module owning both models, the
    # converter left them as uninitialised resources: NaN outputs). The outputs are then named Identity*; the
    # runtime tells them apart by their sizes (3, 4, 25).
    converter = tf.lite.TFLiteConverter.from_concrete_functions([serve.get_concrete_function()], palm)
    converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS]
    tflite = model_dir / "model.tflite"
    with replaced_atomically(tflite) as partial:
        partial.write_bytes(converter.convert())
    onnx = model_dir / "model.onnx"
    with replaced_atomically(onnx) as partial:
        tf2onnx.convert.from_function(
            serve, input_signature=serve.input_signature, opset=ONNX_OPSET, output_path=str(partial)
        )
    return [tflite, onnx]


def export_run(palm: keras.Model, fingers: keras.Model, model_dir: Path, portable: bool = True) -> list[Path]:
    """Every file a run serves from: ``weights.h5`` (each weight once: what a committed run keeps in git),
    the SavedModel, ``model.tflite`` and ``model.onnx`` (derivable again from weights.h5: maghand.net.derived).

    ``portable=False``: weights.h5 alone, as a committed run keeps it; the other three are derived on first use.
    Any of them left by an earlier training of the run is removed first (metadata.json lists every file the
    folder holds, and must not list another training's export as this one's)."""
    import shutil

    from maghand.net.run import DERIVABLE, DERIVED_FILE
    from maghand.net.weights import write_weights

    weights = write_weights(palm, fingers, model_dir / WEIGHTS_FILE)
    if not portable:
        for name in (*DERIVABLE, DERIVED_FILE):
            stale = model_dir / name
            if stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale)
            else:
                stale.unlink(missing_ok=True)
        return [weights]
    return [
        weights,
        export_savedmodel(palm, fingers, model_dir / "savedmodel"),
        *export_portable(palm, fingers, model_dir),
    ]


def package_versions() -> dict:
    import h5py
    import magpylib
    import scipy
    import tensorflow as tf

    return {
        "maghand": __version__,
        "python": platform.python_version(),
        "tensorflow": tf.__version__,
        "keras": keras.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "magpylib": magpylib.__version__,
        "h5py": h5py.__version__,
    }


def git_revision() -> str | None:
    """The repository's commit (with ``-dirty`` if it has uncommitted changes), or None outside a git checkout."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        return rev.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def rehash_run(model_dir: Path) -> Path:
    """Add (or renew) ``files_sha256`` and ``git_revision`` in an existing run's metadata.json.

    For runs exported before metadata.json listed its files: their files are
    taken as they are now, so do this only for a run you trust.
    """
    path = model_dir / "metadata.json"
    meta = json.loads(path.read_text())
    meta["files_sha256"] = file_hashes(model_dir)
    meta.setdefault("git_revision", None)
    write_text_atomically(path, json.dumps(meta, indent=2, default=_json_default))
    return path


def recordings_summary(recs: list[Recording], split, config: dict, data_paths: list[str]) -> dict:
    """The ``training_data`` entry of a run trained on recordings."""
    import hashlib

    fingerprints = [rec.fingerprint() for rec in recs]
    return {
        "path": data_paths[0] if len(data_paths) == 1 else data_paths,
        "fingerprint_sha256": fingerprints[0]
        if len(recs) == 1
        else hashlib.sha256("".join(fingerprints).encode()).hexdigest(),
        "recordings": [
            {
                "path": p,
                "fingerprint_sha256": f,
                "frames": r.n_frames,
                "hand": r.attrs.get("hand"),
                "entry_edge": r.attrs.get("entry_edge", "-y"),
                "seed": r.attrs.get("seed"),
            }
            for p, f, r in zip(data_paths, fingerprints, recs)
        ],
        "augmentation": config["training"].get("augment", "none"),
        "train_windows": int(len(split.x_train)),
        "test_windows": int(len(split.x_test)),
        "source": recs[0].attrs.get("source"),
    }


def write_metadata(
    model_dir: Path,
    config: dict,
    *,
    n_markers: int,
    marker_frequencies_hz,
    coil_pitch_m: float,
    coil_radius_m: float,
    hand: str,
    training_data: dict,
) -> Path:
    """metadata.json: what a downstream tool needs to feed the model and trust its output.

    Written last: it lists every other file of the run with its SHA-256, so
    a loader can check that nothing was changed or swapped.
    """
    history = config["preprocess"]["history"]
    metadata = {
        "format": RUN_FORMAT,
        "input_shape": [history + 1, n_markers, 32],
        "input": "raw demodulated coil voltages in V, frames oldest first (t-5 ... t)",
        "history_padding": config["preprocess"]["history_padding"],
        "marker_frequencies_hz": [float(f) for f in marker_frequencies_hz],
        "coil_layout": {
            "pitch_m": coil_pitch_m,
            "radius_m": coil_radius_m,
            "coil_cells_row_col": COIL_CELLS.tolist(),
            "order": "row by row along +y, columns along +x, corners skipped",
        },
        "hand": hand,
        "pose_names": list(POSE_NAMES),
        "outputs": {
            "palm_position": "m, array frame",
            "palm_quaternion": "xyzw, w >= 0",
            "finger_angles": "degrees, pose_names[7:]",
        },
        "training_data": training_data,
        "config": config,
        "versions": package_versions(),
        "git_revision": git_revision(),
        "files_sha256": file_hashes(model_dir),
    }
    path = model_dir / "metadata.json"
    write_text_atomically(path, json.dumps(metadata, indent=2, default=_json_default))
    return path


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return str(value)
    raise TypeError(f"cannot serialize {type(value)}")
