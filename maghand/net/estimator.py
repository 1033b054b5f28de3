"""Loading an exported run for downstream use: raw voltage windows in, pose vectors out.

Trust: a SavedModel is a program (its graph may read and write files), so a
run is loaded by default from its weights alone — ``weights.h5`` read as data
(maghand.net.weights), or its ``.keras`` files in Keras' safe mode (layer
configurations and weights only; maghand's own layers are the only custom
classes, Lambda layers are refused) — into maghand's own models and served by
its own code (the same graph the export writes). Before anything is loaded, every file is checked
against the SHA-256 that ``metadata.json`` lists. The SavedModel itself runs
only with ``trust_savedmodel=True`` (``--trust-model`` on the command line),
for runs you trained yourself or whose source you trust.
"""

from __future__ import annotations

from maghand.errors import MaghandError
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from maghand.io.protocol import RAW_SAMPLE_RATE_HZ
from maghand.io.recording import check_compatible  # noqa: F401  (a run's check of a recording, re-exported)
from maghand.io.safe import UnsafeInputError, quote, read_json

OUTPUT_SIZES = {"palm_position": 3, "palm_quaternion": 4, "finger_angles": 25}
#: The format of metadata.json this code reads (maghand.net.export writes it).
RUN_FORMAT = "maghand-run/1"
#: The hands a run is trained for (``both``: the generalist, either side).
RUN_HANDS = ("right", "left", "both")
#: Marker frequencies a device can demodulate, Hz: above 1 kHz (a bin of the 1 ms block), below the ADC's Nyquist
#: frequency (maghand.io.protocol's 512 kS/s).
MARKER_BAND_HZ = (1e3, RAW_SAMPLE_RATE_HZ / 2)
#: The type of every top-level key of metadata.json; the first group must be present (maghand.net.export
#: writes them all), the others are checked when present.
REQUIRED_KEYS: dict[str, type | tuple[type, ...]] = {
    "format": str,
    "input_shape": list,
    "history_padding": str,
    "marker_frequencies_hz": list,
    "coil_layout": dict,
    "hand": str,
    "pose_names": list,
    "config": dict,
}
OPTIONAL_KEYS: dict[str, type | tuple[type, ...]] = {
    "input": str,
    "outputs": dict,
    "training_data": dict,
    "versions": dict,
    "git_revision": (str, type(None)),
    "files_sha256": dict,
}


class ModelError(MaghandError, ValueError):
    """An exported run is incomplete, altered or inconsistent; the message names the file and what is wrong."""


def check_outputs(out: dict, source) -> None:
    """The outputs of one window must be the contract's names and sizes (OUTPUT_SIZES); ModelError names ``source``."""
    sizes = {k: tuple(np.shape(v)) for k, v in out.items()}
    expected = {k: (1, n) for k, n in OUTPUT_SIZES.items()}
    if sizes != expected:
        raise ModelError(f"{source}: the model's outputs are {sizes}, the contract is {expected}")


def pose_vector(parts: dict) -> np.ndarray:
    """Pose vectors (..., 32) float64 from the SavedModel's named outputs (arrays, tensors or lists)."""
    return np.concatenate([np.asarray(parts[k], dtype=np.float64) for k in OUTPUT_SIZES], axis=-1)


def default_run(name: str = "general") -> Path:
    """The shipped run ``models/NAME``: under the working directory if it is there, else in the checkout the
    package was installed from (``pip install -e .``), so that the commands find it from any directory."""
    here = Path("models") / name
    if (here / "metadata.json").exists():
        return here
    checkout = Path(__file__).resolve().parents[2] / "models" / name
    return checkout if (checkout / "metadata.json").exists() else here


def read_metadata(run_dir: Path) -> dict:
    """metadata.json of a run (read by maghand.io.safe), checked for the fields a consumer relies on."""
    path = Path(run_dir) / "metadata.json"
    if not path.exists():
        raise ModelError(f"{path}: no metadata; not an exported run (train one with reproduce/train.py)")
    try:
        meta = read_json(path, "model metadata file")
    except UnsafeInputError as err:
        raise ModelError(str(err)) from None
    if not isinstance(meta, dict):
        raise ModelError(f"{path}: expected a JSON object of fields, got {quote(meta)}")
    shape = meta.get("input_shape")
    if not (
        isinstance(shape, list)
        and len(shape) == 3
        and all(_is_int(n) and 0 < n <= 4096 for n in shape)
        and shape[2] == 32
    ):
        raise ModelError(f"{path}: field 'input_shape' must be [frames, markers, 32], got {quote(shape)}")
    freqs = meta.get("marker_frequencies_hz")
    if not isinstance(freqs, list) or len(freqs) != shape[1]:
        raise ModelError(
            f"{path}: field 'marker_frequencies_hz' lists {len(freqs) if isinstance(freqs, list) else quote(freqs)}"
            f" frequencies for a model of {shape[1]} markers"
        )
    if not all(_is_number(f) and 0 < f < 1e9 for f in freqs):
        raise ModelError(
            f"{path}: field 'marker_frequencies_hz' must hold positive frequencies in Hz, got {quote(freqs)}"
        )
    low, high = MARKER_BAND_HZ
    if not all(low <= f < high for f in freqs) or len(set(freqs)) != len(freqs):
        raise ModelError(
            f"{path}: field 'marker_frequencies_hz' must hold distinct frequencies from {low:.0f} Hz to below "
            f"{high:.0f} Hz (what the device demodulates), got {quote(freqs)}"
        )
    names = meta.get("pose_names")
    if not (isinstance(names, list) and len(names) == 32 and all(isinstance(n, str) for n in names)):
        raise ModelError(f"{path}: field 'pose_names' must name the 32 values of the pose vector, got {quote(names)}")
    layout = meta.get("coil_layout", {})
    lengths: list[Any] = (
        [layout.get(k) for k in ("pitch_m", "radius_m") if k in layout] if isinstance(layout, dict) else [None]
    )
    if not all(_is_number(v) and 0 < v < 10 for v in lengths):
        raise ModelError(
            f"{path}: field 'coil_layout' must give pitch_m and radius_m as positive lengths in m, got {quote(layout)}"
        )
    _check_schema(meta, path)  # the remaining keys, after the fields above that name their own problem
    return meta


def _check_schema(meta: dict, path: Path) -> None:
    """Every key of metadata.json of its type (REQUIRED_KEYS, OPTIONAL_KEYS), the format and the hand known."""
    for key in REQUIRED_KEYS:
        if key not in meta:
            raise ModelError(f"{path}: field '{key}' is missing; not a {RUN_FORMAT} run (re-export it)")
    kinds = {**REQUIRED_KEYS, **OPTIONAL_KEYS}
    for key, kind in kinds.items():
        if key in meta and not isinstance(meta[key], kind):
            names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
            raise ModelError(f"{path}: field '{key}' must be a JSON {names}, got {quote(meta[key])}")
    if meta["format"] != RUN_FORMAT:
        raise ModelError(f"{path}: field 'format' is {quote(meta['format'])}; this maghand reads {RUN_FORMAT!r}")
    if meta["hand"] not in RUN_HANDS:
        raise ModelError(f"{path}: field 'hand' must be one of {', '.join(RUN_HANDS)}, got {quote(meta['hand'])}")
    if meta["history_padding"] not in ("edge", "zeros"):
        raise ModelError(f"{path}: field 'history_padding' must be edge or zeros, got {quote(meta['history_padding'])}")
    listed = meta.get("files_sha256", {})
    if not all(isinstance(v, str) and len(v) == 64 for v in listed.values()):
        raise ModelError(f"{path}: field 'files_sha256' must map each file to its SHA-256 (64 hex digits)")


def verify_weights(run_dir: Path, meta: dict) -> None:
    """The run's weights.h5 has the SHA-256 metadata.json lists and lies inside the run (not a link to another
    run's): checked on every load, whatever the runtime, since the derived files are trusted by that hash."""
    from maghand.net.weights import WEIGHTS_FILE

    if WEIGHTS_FILE in (meta.get("files_sha256") or {}):
        verify_files(run_dir, meta, [WEIGHTS_FILE])


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def listed_path(run_dir: Path, rel) -> Path:
    """The file a hash list's key names, which must lie inside ``run_dir`` (checked before anything is read:
    a key such as ``savedmodel/../../etc/passwd`` or an absolute path is a ModelError)."""
    root = Path(run_dir).resolve()
    if not isinstance(rel, str) or not rel or Path(rel).is_absolute() or ".." in Path(rel).parts:
        raise ModelError(f"{run_dir / 'metadata.json'}: hash list names {quote(rel)}, not a path inside the run")
    path = (root / rel).resolve()
    if not path.is_relative_to(root):
        raise ModelError(
            f"{run_dir / 'metadata.json'}: hash list names {quote(rel)}, which leads out of the run (a link)"
        )
    return path


def listed_under(listed: dict, name: str) -> list[str]:
    """The keys of a hash list (``files_sha256``) for ``name``: the file itself, or every file under a folder."""
    return [k for k in listed if k == name or k.startswith(name.rstrip("/") + "/")]


def verify_files(run_dir: Path, meta: dict, names) -> None:
    """Each file (or every file under a folder) in ``names`` has the SHA-256 that metadata.json lists; every
    listed path is checked to lie inside the run before any file is read."""
    listed = meta.get("files_sha256")
    if not isinstance(listed, dict):
        raise ModelError(
            f"{run_dir / 'metadata.json'}: lists no file hashes ('files_sha256'); re-export the run "
            f"(maghand.net.export.rehash_run) or load it with --trust-model"
        )
    paths = {rel: listed_path(run_dir, rel) for rel in listed}
    for name in names:
        wanted = listed_under(listed, name)
        if not wanted:
            if is_derived(run_dir, meta, name):  # derived here from the listed weights, checked by derived.json
                continue
            raise ModelError(f"{run_dir / 'metadata.json'}: no hash listed for {name}")
        for rel in wanted:
            path = paths[rel]
            if not path.is_file():
                raise ModelError(f"{run_dir / rel}: listed in metadata.json but missing")
            digest = file_digest(path)
            if digest != listed[rel]:
                raise ModelError(
                    f"{run_dir / rel}: SHA-256 {digest[:16]}... differs from metadata.json's "
                    f"{str(listed[rel])[:16]}...: the file was changed after export"
                )


#: The record of the files derived from a run's weights (maghand.net.derived writes it).
DERIVED_FILE = "derived.json"


def file_digest(path: Path) -> str:
    """SHA-256 of a file, or of a folder's files (relative names and contents, in sorted order)."""
    digest = hashlib.sha256()
    if path.is_dir():
        for file in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(file.relative_to(path).as_posix().encode() + b"\0" + file.read_bytes())
    else:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def derived_record(run_dir: Path) -> dict:
    """derived.json of a run ({} when there is none or it is not one)."""
    path = Path(run_dir) / DERIVED_FILE
    try:
        record = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) and isinstance(record.get("files"), dict) else {}


def is_derived(run_dir: Path, meta: dict, name: str) -> bool:
    """``name`` of the run exists and is the file derived from the weights metadata.json lists (by hash)."""
    record, path = derived_record(run_dir), Path(run_dir) / name
    from maghand.net.weights import WEIGHTS_FILE

    weights = (meta.get("files_sha256") or {}).get(WEIGHTS_FILE)
    return bool(
        weights
        and record.get("weights_sha256") == weights
        and path.exists()
        and record["files"].get(name) == file_digest(path)
    )


class PoseEstimator:
    """A trained run for downstream code: raw voltage windows in, pose vectors out.

    ``serve`` takes float32 (batch, 6, M, 32) V and returns the SavedModel
    contract's three named outputs; ``predict`` returns pose vectors.
    """

    def __init__(self, run_dir: str | Path, trust_savedmodel: bool = False):
        import tensorflow as tf

        self.run_dir = Path(run_dir)
        self.metadata = read_metadata(self.run_dir)
        self.window_shape = tuple(self.metadata["input_shape"])
        self.trusted = trust_savedmodel
        if trust_savedmodel:
            saved = self.run_dir / "savedmodel"
            if not saved.exists():
                raise ModelError(
                    f"{saved}: no SavedModel; a committed run derives it on first use "
                    f"(python -m maghand.net.derived {self.run_dir}), another is trained first "
                    "(reproduce/train.py)"
                )
            if isinstance(self.metadata.get("files_sha256"), dict):  # trusted, but still checked for corruption
                verify_weights(self.run_dir, self.metadata)
                verify_files(self.run_dir, self.metadata, ["savedmodel"])
            self._saved = tf.saved_model.load(str(saved))  # kept: ``serve`` holds only weak references to it
            self._serve = self._saved.serve
        else:
            self._serve = self._safe_serve()
        self._check_outputs()

    def _safe_serve(self):
        """The run's weights, verified and read as data, in maghand's own models behind its own serving function:
        from ``weights.h5`` (each array once; what a committed run keeps), else the ``.keras`` files in Keras'
        safe mode, else the SavedModel's variables file (its graph is never loaded)."""
        from maghand.net.export import serving_function
        from maghand.net.weights import (
            WEIGHTS_FILE,
            WeightsError,
            assign,
            build_models,
            checkpoint_lookup,
            weights_lookup,
        )

        listed = self.metadata.get("files_sha256") or {}
        try:
            if WEIGHTS_FILE in listed or (self.run_dir / WEIGHTS_FILE).exists():
                verify_files(self.run_dir, self.metadata, [WEIGHTS_FILE])
                self._models = build_models(self.metadata)
                assign(self._models, weights_lookup(self.run_dir / WEIGHTS_FILE), self.run_dir / WEIGHTS_FILE)
            elif not (self.run_dir / "palm.keras").exists() and (self.run_dir / "savedmodel").exists():
                verify_files(self.run_dir, self.metadata, ["savedmodel/variables"])
                self._models = build_models(self.metadata)
                assign(
                    self._models,
                    checkpoint_lookup(self.run_dir / "savedmodel" / "variables" / "variables"),
                    self.run_dir / "savedmodel",
                )
            else:
                self._models = self._keras_files()
        except WeightsError as err:
            raise ModelError(str(err)) from None
        return serving_function(*self._models)  # the function holds only weak references to the models' variables

    def _keras_files(self) -> tuple[Any, Any]:
        """(palm, fingers) from the run's .keras files, verified and loaded in Keras' safe mode."""
        import keras

        import maghand.net.layers  # noqa: F401  (registers the only custom classes a safe load may build)

        verify_files(self.run_dir, self.metadata, ["palm.keras", "fingers.keras"])
        models = []
        for name in ("palm.keras", "fingers.keras"):
            try:
                model = keras.saving.load_model(self.run_dir / name, safe_mode=True, compile=False)
            except Exception as err:  # noqa: BLE001 - any failure to rebuild the file is the file's fault
                raise ModelError(f"{self.run_dir / name}: cannot be loaded in safe mode ({err})") from None
            if tuple(model.input.shape[1:]) != self.window_shape:
                raise ModelError(
                    f"{self.run_dir / name}: input shape {tuple(model.input.shape[1:])} does not match "
                    f"metadata.json's input_shape {list(self.window_shape)}"
                )
            models.append(model)
        return tuple(models)

    @property
    def keras_models(self) -> tuple[Any, Any]:
        """(palm, fingers) Keras models behind the serving function (the safe loading path only)."""
        if not hasattr(self, "_models"):
            raise ModelError(f"{self.run_dir}: served from its SavedModel graph (trusted); no Keras models to give")
        return self._models

    def _check_outputs(self) -> None:
        """One call on a zero window: the outputs must be the contract's (names and sizes)."""
        check_outputs(self._serve(np.zeros((1, *self.window_shape), dtype=np.float32)), self.run_dir)

    @property
    def serve(self):
        """float32 tensor (batch, 6, M, 32) V -> dict of the three named output tensors."""
        return self._serve

    def predict_parts(self, voltage_windows: np.ndarray, batch_size: int = 1024) -> dict[str, np.ndarray]:
        """The named outputs for windows (N, 6, M, 32) V."""
        x = np.asarray(voltage_windows, dtype=np.float32)
        if x.shape[1:] != self.window_shape:
            raise ValueError(f"voltage windows must be (N, {', '.join(map(str, self.window_shape))}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("voltage windows contain NaN or infinite values")
        parts = [self._serve(x[i : i + batch_size]) for i in range(0, len(x), batch_size)]
        return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}

    def predict(self, voltage_windows: np.ndarray) -> np.ndarray:
        """Pose vectors (N, 32): palm position m, quaternion xyzw, 25 finger angles in degrees."""
        return pose_vector(self.predict_parts(voltage_windows))


def load(run_dir: str | Path, trust_savedmodel: bool = False) -> PoseEstimator:
    """Load an exported run (``models/<run>/``) for prediction (safe by default: see the module docstring)."""
    return PoseEstimator(run_dir, trust_savedmodel)
