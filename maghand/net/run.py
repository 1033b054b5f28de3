"""An exported run (``models/<run>/``): its files, metadata.json and its schema, the files' hashes, the files
derived here, and what each way of loading it trusts. Every other module of maghand.net asks this one; it
imports none of them, and no TensorFlow.

Opened once: :func:`open_run` reads metadata.json (checked by :func:`read_metadata`) and derived.json into a
:class:`Run`, and every decision after is a method of that Run, on what it holds; nothing reads them again.

Files: ``metadata.json`` lists the SHA-256 of every other file the run was exported with (``files_sha256``);
``weights.h5`` (WEIGHTS_FILE, the format is maghand.net.weights) holds the weights once; the SavedModel,
``model.tflite`` and ``model.onnx`` hold them again, and a committed run derives them on first use
(maghand.net.derived) and records their hashes in ``derived.json`` (DERIVED_FILE; :meth:`Run.missing` says
what is to derive).

Trust (``trust_model``, ``--trust-model`` on the command line): every file is checked against the hash
metadata.json lists (or, derived here, derived.json's) before it is read. A SavedModel is a program (its
graph may read and write files), so it runs only with ``trust_model``, for runs you trained yourself or
whose source you trust (:meth:`Run.trusted_savedmodel`: an exported SavedModel folder holding a file its
hash list does not name is refused); otherwise the weights are read as data (:meth:`Run.weights_source`).
The LiteRT and ONNX files can do nothing but arithmetic (:meth:`Run.portable_file`).

The walk from the adapter's start (maghand.live.estimate.HandEstimator; maghand.Tracker opens the run
first and hands it on) enters each module once (tests/test_run_walk.py):

1. maghand.net.runtimes.open_runtime takes a folder or a Run;
2. here, in one visit: the run opened (unless given opened), its weights' hash checked, what the runtime
   needs and lacks (:meth:`Run.missing`), each file it will read checked (:meth:`Run.portable_file`, or for
   TensorFlow :meth:`Run.trusted_savedmodel` / :meth:`Run.weights_source`);
3. only on a first use, maghand.net.derived.ensure derives what is missing and returns the Run with its new
   record (deriving enters this module again: the model built from the verified weights, the digests and
   the record written);
4. the runtime (maghand.net.portable_runtimes, or maghand.net.estimator for TensorFlow) opens the checked
   file and checks its outputs against the contract (maghand.net.portable_runtimes.check_outputs).

Which runs a models folder holds: a run is finished when metadata.json lists the SHA-256 of its weights.h5
and the file has it (:func:`finished`): the two files a committed run keeps in git (.gitignore), so that the
answer is the same on a fresh clone, before the other files are derived, as after (:func:`newest`).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from maghand.errors import MaghandError
from maghand.io.protocol import RAW_SAMPLE_RATE_HZ
from maghand.io.safe import UnsafeInputError, quote, read_json

#: The run's weights, each distinct array once (maghand.net.weights): what every other file derives from.
WEIGHTS_FILE = "weights.h5"
#: The record of the files derived from a run's weights (maghand.net.derived writes it).
DERIVED_FILE = "derived.json"
#: The portable file of each portable runtime (maghand.net.portable_runtimes), by the runtime's name.
PORTABLE_FILES = {"litert": "model.tflite", "onnx": "model.onnx"}
#: What can be derived, each from the verified weights.
DERIVABLE = ("savedmodel", *PORTABLE_FILES.values())
#: What a user calls each derivable file.
FORMAT_NAMES = {"savedmodel": "SavedModel", "model.tflite": "LiteRT", "model.onnx": "ONNX"}
#: The outputs of the model contract and their sizes, in the pose vector's order: position, quaternion, angles.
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
#: The runs committed with the repository; reproduce/train.py trains beside them, never over them unless told
#: twice (--overwrite --replace-reference).
REFERENCE_RUNS = ("paper", "general")
#: The run reproduce/train.py writes when no --run is given, by protocol: a run of its own, not the reference.
LOCAL_RUNS = {"paper": "paper-local", "general": "general-local"}


class ModelError(MaghandError, ValueError):
    """An exported run is incomplete, altered or inconsistent; the message names the file and what is wrong."""


def default_run(name: str = "general") -> Path:
    """The shipped run ``models/NAME``: under the working directory if it is there, else in the checkout the
    package was installed from (``pip install -e .``), so that the commands find it from any directory."""
    here = Path("models") / name
    if (here / "metadata.json").exists():
        return here
    checkout = Path(__file__).resolve().parents[2] / "models" / name
    return checkout if (checkout / "metadata.json").exists() else here


def pose_vector(parts: dict) -> np.ndarray:
    """Pose vectors (..., 32) float64 from the SavedModel's named outputs (arrays, tensors or lists)."""
    return np.concatenate([np.asarray(parts[k], dtype=np.float64) for k in OUTPUT_SIZES], axis=-1)


# metadata.json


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


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


# Hashes


def file_digest(path: Path) -> str:
    """SHA-256 of a file, or of a folder's files (relative names and contents, in sorted order)."""
    digest = hashlib.sha256()
    if path.is_dir():
        for file in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(file.relative_to(path).as_posix().encode() + b"\0" + file.read_bytes())
    else:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def file_hashes(run_dir: Path) -> dict[str, str]:
    """``files_sha256``: the SHA-256 of every file of a run (relative paths; metadata.json itself and backups
    excluded), as maghand.net.export writes it into metadata.json."""
    out = {}
    for path in sorted(run_dir.rglob("*")):
        rel = path.relative_to(run_dir).as_posix()
        if path.is_file() and rel != "metadata.json" and not rel.startswith("backup/"):
            out[rel] = file_digest(path)
    return out


def listed_path(run_dir: Path, rel: object) -> Path:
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


def derived_record(run_dir: Path) -> dict:
    """derived.json of a run ({} when there is none or it is not one)."""
    path = Path(run_dir) / DERIVED_FILE
    try:
        record = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) and isinstance(record.get("files"), dict) else {}


def portable_files_for(runtime: str) -> list[str]:
    """The portable files runtime ``runtime`` may serve: its own, or with ``auto`` both (none for ``tf``)."""
    return [file for kind, file in PORTABLE_FILES.items() if runtime in (kind, "auto")]


# The run, opened once


def open_run(run_dir: str | Path) -> Run:
    """The run in folder ``run_dir``: its metadata.json read and checked (:func:`read_metadata`) and its
    derived.json record read, once; every trust decision after is the Run's, on what it holds."""
    return Run(Path(run_dir), read_metadata(Path(run_dir)), derived_record(Path(run_dir)))


@dataclass(frozen=True)
class Run:
    """An exported run, opened once (:func:`open_run`): its folder, its metadata.json (read and checked), and
    its derived.json record ({}: nothing derived here); the trust decisions are its methods. Prints as its
    folder, so a message names a run the same whether it was given as a path or opened."""

    folder: Path
    metadata: dict
    derived: dict = field(default_factory=dict)

    def __str__(self) -> str:
        return str(self.folder)

    # Hashes: every file checked against metadata.json's (or, derived here, derived.json's) before it is read

    def verify_files(self, names: list[str]) -> None:
        """Each file (or every file under a folder) in ``names`` has the SHA-256 that metadata.json lists (or,
        derived here, derived.json's); every listed path is checked to lie inside the run before any file is
        read."""
        run_dir, listed = self.folder, self.metadata.get("files_sha256")
        if not isinstance(listed, dict):
            raise ModelError(
                f"{run_dir / 'metadata.json'}: lists no file hashes ('files_sha256'); re-export the run "
                f"(maghand.net.export.rehash_run) or load it with --trust-model"
            )
        paths = {rel: listed_path(run_dir, rel) for rel in listed}
        for name in names:
            wanted = listed_under(listed, name)
            if not wanted:
                if self.is_derived(name):  # derived here from the listed weights, checked by derived.json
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

    def verify_only_listed(self, folder: str) -> None:
        """The exported folder ``folder`` holds no file beyond those metadata.json lists under it (a file added
        to a SavedModel after export is not checked by any hash, yet the graph may read it)."""
        listed = set(listed_under(self.metadata.get("files_sha256") or {}, folder))
        if not listed:  # derived here: derived.json's digest covers every file of the folder
            return
        root = self.folder / folder
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            rel = path.relative_to(self.folder).as_posix()
            if rel not in listed:
                raise ModelError(
                    f"{self.folder / rel}: not listed in metadata.json; a {folder} folder with files its export "
                    "did not write is not the exported one (remove the file or re-export the run)"
                )

    def verify_weights(self) -> None:
        """The run's weights.h5 has the SHA-256 metadata.json lists and lies inside the run (not a link to
        another run's): checked on every load, whatever the runtime, since the derived files are trusted by
        that hash."""
        if WEIGHTS_FILE in (self.metadata.get("files_sha256") or {}):
            self.verify_files([WEIGHTS_FILE])

    # The files derived here (derived.json)

    def is_derived(self, name: str) -> bool:
        """``name`` of the run exists and is the file derived from the weights metadata.json lists (by hash)."""
        path = self.folder / name
        weights = (self.metadata.get("files_sha256") or {}).get(WEIGHTS_FILE)
        return bool(
            weights
            and self.derived.get("weights_sha256") == weights
            and path.exists()
            and self.derived["files"].get(name) == file_digest(path)
        )

    def missing(self, names: tuple[str, ...] | list[str] = DERIVABLE) -> list[str]:
        """The derivable files of ``names`` this run must derive: those neither exported with it (listed in
        metadata.json and present) nor derived from its current weights."""
        listed = self.metadata.get("files_sha256") or {}
        exported = {n for n in names if (self.folder / n).exists() and listed_under(listed, n)}
        return [n for n in names if n not in exported and not self.is_derived(n)]

    def derived_files(self) -> dict[str, str]:
        """The hashes derived.json holds of files derived from the run's current weights ({} after a retrain)."""
        current = self.derived.get("weights_sha256") == self.metadata["files_sha256"][WEIGHTS_FILE]
        return dict(self.derived["files"]) if current else {}

    def derived_json(self, files: dict[str, str], versions: dict[str, str]) -> str:
        """The text of derived.json: the files derived from the weights metadata.json lists, with the hash of
        those weights and the versions of the converters."""
        weights = self.metadata["files_sha256"][WEIGHTS_FILE]
        return json.dumps({"weights_sha256": weights, "files": files, "versions": versions}, indent=2)

    # Trust: what each way of loading a run checks before it reads a file

    def portable_file(self, name: str) -> Path:
        """The run's portable file ``name`` (model.tflite, model.onnx), safe to open: exported with the run, it
        has metadata.json's hash; else it was derived here, and :meth:`missing` has just checked it against
        derived.json (each file is hashed once at start-up)."""
        listed = self.metadata.get("files_sha256")
        if not isinstance(listed, dict):
            raise ModelError(f"{self.folder}/metadata.json lists no file hashes; its {name} cannot be verified")
        if listed_under(listed, name):
            self.verify_files([name])
        return self.folder / name

    def trusted_savedmodel(self) -> Path:
        """The SavedModel to run with ``trust_model``: trusted as a program, but still checked for corruption
        (its files and the weights against metadata.json's hashes, where it lists them, and no file beside
        those listed)."""
        saved = self.folder / "savedmodel"
        if not saved.exists():
            raise ModelError(
                f"{saved}: no SavedModel; a committed run derives it on first use "
                f"(python -m maghand.net.derived {self.folder}), another is trained first "
                "(reproduce/train.py)"
            )
        if isinstance(self.metadata.get("files_sha256"), dict):
            self.verify_weights()
            self.verify_files(["savedmodel"])
            self.verify_only_listed("savedmodel")
        return saved

    def weights_source(self) -> str:
        """Where the run's weights are read as data without ``trust_model``, verified against metadata.json:
        ``weights.h5`` (each array once; what a committed run keeps), else ``savedmodel`` (its variables file
        only: the graph is never loaded) when the run has no .keras files, else ``keras`` (``palm.keras`` and
        ``fingers.keras``, to load in Keras' safe mode)."""
        listed = self.metadata.get("files_sha256") or {}
        if WEIGHTS_FILE in listed or (self.folder / WEIGHTS_FILE).exists():
            self.verify_files([WEIGHTS_FILE])
            return WEIGHTS_FILE
        if not (self.folder / "palm.keras").exists() and (self.folder / "savedmodel").exists():
            self.verify_files(["savedmodel/variables"])
            return "savedmodel"
        self.verify_files(["palm.keras", "fingers.keras"])
        return "keras"


# The runs of a models folder


def finished(run_dir: Path) -> bool:
    """True if ``run_dir`` holds a finished run (metadata.json and the weights it lists, hashes consistent);
    False if it holds no metadata.json (nothing yet, or a run still training: it resumes). A metadata.json
    whose weights are missing or differ is a ModelError naming the file."""
    run_dir = Path(run_dir)
    if not (run_dir / "metadata.json").exists():
        return False
    opened = open_run(run_dir)
    listed = opened.metadata.get("files_sha256") or {}
    # weights.h5 is what every other file derives from; a run from before it: every file exported with it
    opened.verify_files([WEIGHTS_FILE] if WEIGHTS_FILE in listed else sorted(listed) or [WEIGHTS_FILE])
    return True


def newest(models_dir: Path, fallback: str = "paper") -> str:
    """The name of the finished run trained here last (by metadata.json's modification time), the committed
    references aside; ``fallback`` (the reference) when there is none. Broken runs are passed over."""
    runs = []
    for meta in Path(models_dir).glob("*/metadata.json"):
        if meta.parent.name in REFERENCE_RUNS:
            continue
        try:
            if finished(meta.parent):
                runs.append((meta.stat().st_mtime_ns, meta.parent.name))
        except ModelError:
            continue
    return max(runs)[1] if runs else fallback
