"""Recordings: the HDF5 session format (docs/recording-format.md), validated I/O, history windows.

| dataset     | shape, dtype         | meaning                                   |
| time        | (N,) float64         | seconds from session start                |
| voltages    | (N, M, 32) float32   | demodulated coil voltages, V              |
| pose        | (N, 32) float64      | recorded ground truth (NaN where invalid) |
| valid       | (N,) bool            | ground truth usable                       |
| pose_true   | (N, 32) float64      | simulated recordings only: exact pose     |

Optional per-frame extras (``Recording.extras``) are stored as further datasets under
``extras/``: simulated sessions carry ``finger_angles_leap_raw_deg`` (N, 25), the finger
angles as a Leap/Unity pipeline delivers them (0..360 degrees), so that the paper's unwrap
step has real input.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import h5py
import numpy as np

from maghand.errors import MaghandError
from maghand.io.hdf5 import H5PY_ERRORS, open_contained
from maghand.io.outputs import hdf5_atomically
from maghand.io.safe import UnsafeInputError, parse_json, quote
from maghand.layout import N_COILS
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, POSE_SIZE

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
#: Largest recording (all datasets, uncompressed) a load will allocate, bytes: a file that declares more is
#: refused before any read (a 200 kB file may declare 10^12 frames).
MAX_LOAD_BYTES = 8 << 30
#: A file may declare at most this many times the bytes it stores (plus 64 MiB): gzip makes recordings about 1.2x
#: smaller (noise does not compress), so a 7 kB file declaring gigabytes of never-written chunks is refused before
#: a read would allocate them.
MAX_DECLARED_PER_STORED = 64
#: Shortest step between two frames, s: the recorder nudges a repeated clock time by 1 us (half of that allows
#: for the rounding of a nudged time); a step of 1e-300 s is a damaged or forged file.
MIN_TIME_STEP_S = 5e-7
#: Highest frame rate a recording may have over its whole span, frames/s: trackers deliver 30 to 240. The mean
#: step is checked, not the median: host arrival times of a live recording come in bursts (frames read together,
#: 1 us apart), so most of its steps may be short while its rate is the device's.
MAX_FRAME_RATE_HZ = 10_000.0
#: Largest frame time, s (seconds from the session's start; a clock's epoch time would be ~1.7e9).
MAX_TIME_S = 1e9
#: Largest palm coordinate a pose may hold where it is flagged valid (and pose_true and a finite estimate), m:
#: four times the refined fit's bounds (0.5 m), room for a mocap's ground truth beyond the tracker's reach. A
#: value beyond (1e300, an inf in C3D) is no hand at this device: the file is damaged or forged, so it is
#: refused whole, as a NaN flagged valid is, rather than the frame quietly marked invalid.
WORKING_VOLUME_M = 2.0
HISTORY = 5  # previous frames the model sees besides the current one
REQUIRED_ATTRS = ("format_version", "marker_frequencies_hz", "coil_pitch_m", "coil_radius_m", "source", "hand")


class RecordingError(MaghandError, ValueError):
    """A recording file or array is malformed; the message names the file and field."""


@dataclass
class Recording:
    """One session: voltages and ground truth per frame, plus descriptive attributes."""

    time: np.ndarray
    voltages: np.ndarray
    pose: np.ndarray
    valid: np.ndarray
    pose_true: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        self.time = np.asarray(self.time, dtype=np.float64)
        self.voltages = np.asarray(self.voltages, dtype=np.float32)
        self.pose = np.asarray(self.pose, dtype=np.float64)
        self.valid = np.asarray(self.valid, dtype=bool)
        if self.pose_true is not None:
            self.pose_true = np.asarray(self.pose_true, dtype=np.float64)
        validate(self, source="<in memory>")

    @property
    def n_frames(self) -> int:
        return self.time.shape[0]

    @property
    def n_markers(self) -> int:
        return self.voltages.shape[1]

    def fingerprint(self) -> str:
        """SHA-256 of the voltages and recorded pose: identifies the training data of a model."""
        digest = hashlib.sha256()
        for array in (self.voltages, np.nan_to_num(self.pose, nan=-9999.0), self.valid):
            digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()

    def subset(self, frames: np.ndarray | slice) -> "Recording":
        """A recording of the selected frames (same attributes)."""
        return Recording(
            self.time[frames],
            self.voltages[frames],
            self.pose[frames],
            self.valid[frames],
            None if self.pose_true is None else self.pose_true[frames],
            dict(self.attrs),
            {k: np.asarray(v)[frames] for k, v in self.extras.items()},
        )


def _fail(source, name, message) -> NoReturn:
    raise RecordingError(f"{source}: field '{name}': {message}")


def validate(rec: Recording, source: str) -> None:
    """Check shapes, dtypes and value ranges; raise RecordingError naming source and field."""
    if rec.time.ndim != 1:
        _fail(source, "time", f"expected shape (N,), got {rec.time.shape}")
    n = rec.time.shape[0]
    if rec.voltages.ndim != 3 or rec.voltages.shape[0] != n or rec.voltages.shape[2] != N_COILS:
        _fail(source, "voltages", f"expected shape ({n}, M, {N_COILS}), got {rec.voltages.shape}")
    if not np.all(np.isfinite(rec.voltages)):
        bad = np.argwhere(~np.isfinite(rec.voltages))[0]
        _fail(source, "voltages", f"non-finite value at frame {bad[0]}, marker {bad[1]}, coil {bad[2]}")
    if rec.pose.shape != (n, POSE_SIZE):
        _fail(source, "pose", f"expected shape ({n}, {POSE_SIZE}), got {rec.pose.shape}")
    if rec.valid.shape != (n,):
        _fail(source, "valid", f"expected shape ({n},), got {rec.valid.shape}")
    _check_time(rec.time, source)
    good = rec.pose[rec.valid]
    if not np.all(np.isfinite(good)):
        _fail(source, "pose", "non-finite value in a frame flagged valid")
    _check_palm(good, source, "pose", " in a frame flagged valid")
    norms = np.linalg.norm(good[:, PALM_QUATERNION_SLICE], axis=1)
    if good.size and np.max(np.abs(norms - 1)) > 1e-3:
        _fail(source, "pose", "palm quaternions (columns 3-6) must have unit norm")
    if good.size and (np.any(good[:, FINGER_SLICE] <= -180.0) or np.any(good[:, FINGER_SLICE] > 180.0 + 1e-9)):
        _fail(source, "pose", "finger angles (columns 7-31) must lie in (-180, 180] degrees")
    if rec.pose_true is not None:
        if rec.pose_true.shape != (n, POSE_SIZE):
            _fail(source, "pose_true", f"expected shape ({n}, {POSE_SIZE}), got {rec.pose_true.shape}")
        if not np.all(np.isfinite(rec.pose_true)):
            _fail(source, "pose_true", "non-finite value (the simulator's exact pose is known in every frame)")
        _check_palm(rec.pose_true, source, "pose_true", "")
    for name, values in rec.extras.items():
        if np.shape(values)[:1] != (n,):
            _fail(source, f"extras/{name}", f"expected {n} frames, got shape {np.shape(values)}")
        if np.asarray(values).dtype.kind not in "biuf":
            _fail(source, f"extras/{name}", f"expected numbers, got dtype {np.asarray(values).dtype}")
    estimate = rec.extras.get("estimate")
    if estimate is not None:
        shape = np.shape(estimate)
        if len(shape) != 2 or shape[1] == 0 or shape[1] % POSE_SIZE:
            _fail(source, "extras/estimate", f"expected ({n}, {POSE_SIZE} per hand) pose vectors, got shape {shape}")
        for hand in range(shape[1] // POSE_SIZE):
            poses = np.asarray(estimate, dtype=np.float64)[:, hand * POSE_SIZE : (hand + 1) * POSE_SIZE]
            _check_palm(poses[np.all(np.isfinite(poses), axis=1)], source, "extras/estimate", " in a finite estimate")
    for key in ("coil_pitch_m", "coil_radius_m"):
        value = rec.attrs.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 10):
            _fail(source, key, f"expected a positive length in m, got {quote(value)}")
    rate = rec.attrs.get("rate_hz")  # the writer's nominal rate (the timeline reads the frames' own times)
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float)) or not 0 < rate <= 1e6):
        _fail(source, "rate_hz", f"expected a frame rate in 1/s (0 to 1e6], got {quote(rate)}")
    freqs = rec.attrs.get("marker_frequencies_hz")
    if freqs is not None and (
        np.ndim(freqs) > 1
        or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < 1e9
            for v in np.atleast_1d(freqs).tolist()
        )
    ):
        _fail(source, "marker_frequencies_hz", f"expected positive frequencies in Hz, got {quote(freqs)}")
    if freqs is not None and len(np.atleast_1d(freqs)) != rec.voltages.shape[1]:
        _fail(
            source,
            "marker_frequencies_hz",
            f"{len(np.atleast_1d(freqs))} frequencies for {rec.voltages.shape[1]} marker channels",
        )


def _check_time(time: np.ndarray, source) -> None:
    """Frame times (N,) s: finite, within MAX_TIME_S, strictly increasing by at least MIN_TIME_STEP_S, and a
    mean step no shorter than a frame of MAX_FRAME_RATE_HZ (a rate the formats and exports can hold)."""
    if not np.all(np.isfinite(time)):
        _fail(source, "time", f"non-finite time at frame {int(np.flatnonzero(~np.isfinite(time))[0])}")
    if time.size and np.max(np.abs(time)) > MAX_TIME_S:
        _fail(source, "time", f"a time of {np.max(np.abs(time)):.3g} s: beyond {MAX_TIME_S:.0e} s")
    steps = np.diff(time)
    if np.any(steps <= 0):
        _fail(source, "time", f"timestamps must increase strictly (frame {int(np.flatnonzero(steps <= 0)[0]) + 1})")
    if np.any(steps < MIN_TIME_STEP_S):
        k = int(np.argmin(steps))
        _fail(source, "time", f"a step of {steps[k]:.3g} s at frame {k + 1}, below the {MIN_TIME_STEP_S:.0e} s minimum")
    if steps.size and np.mean(steps) < 1.0 / MAX_FRAME_RATE_HZ:
        _fail(
            source,
            "time",
            f"a mean step of {np.mean(steps):.3g} s ({1 / np.mean(steps):.3g} frames/s): above the "
            f"{MAX_FRAME_RATE_HZ:.0f} frames/s any tracker delivers",
        )


def _check_palm(poses: np.ndarray, source, name: str, where: str) -> None:
    """Palm positions (columns 0-2, m) within WORKING_VOLUME_M of the array's centre."""
    if poses.size and np.max(np.abs(poses[:, PALM_POSITION_SLICE])) > WORKING_VOLUME_M:
        worst = np.max(np.abs(poses[:, PALM_POSITION_SLICE]))
        _fail(source, name, f"a palm coordinate of {worst:.3g} m{where}: outside the +-{WORKING_VOLUME_M} m volume")


def save(rec: Recording, path: str | Path) -> Path:
    """Write a recording to HDF5 (compressed); attribute values that are dicts are stored as JSON.

    The file is written under a temporary name in the same folder and renamed into place when complete, so a
    process killed mid-write leaves the previous file (if any) intact and never a half-written one.
    """
    path = Path(path)
    with hdf5_atomically(path) as f:
        f.create_dataset("time", data=rec.time)
        f.create_dataset("voltages", data=rec.voltages, compression="gzip", compression_opts=4)
        f.create_dataset("pose", data=rec.pose, compression="gzip", compression_opts=4)
        f.create_dataset("valid", data=rec.valid)
        if rec.pose_true is not None:
            f.create_dataset("pose_true", data=rec.pose_true, compression="gzip", compression_opts=4)
        for name, values in rec.extras.items():
            f.create_dataset(f"extras/{name}", data=values, compression="gzip", compression_opts=4)
        attrs = {"format_version": FORMAT_VERSION, **rec.attrs}
        for key, value in attrs.items():
            f.attrs[key] = json.dumps(value) if isinstance(value, dict) else value
    return path


def _read(group, name: str, path: Path, field_name: str | None = None) -> np.ndarray:
    """One dataset's values, a scalar dataset's as a 0-d array (which the shape checks refuse; a dataset without
    dataspace was refused before anything is read); a damaged chunk (a failing filter, a truncated file) names
    the file and field."""
    try:
        return np.asarray(group[name][()])
    except H5PY_ERRORS as err:
        _fail(path, field_name or name, f"cannot be read: the file is damaged ({err})")


def _attributes(f, path: Path) -> dict:
    """The file's attributes as Python values (a JSON text starting with ``{`` parsed); one that cannot be
    read or decoded (a damaged file) names its key."""
    attrs = {}
    for key in f.attrs.keys():
        try:
            value = f.attrs[key]
        except H5PY_ERRORS as err:
            _fail(path, key, f"attribute cannot be read: the file is damaged ({type(err).__name__}: {err})")
        if isinstance(value, bytes):
            try:
                value = value.decode()
            except UnicodeDecodeError:
                _fail(path, key, "attribute is not UTF-8 text")
        if isinstance(value, str) and value.startswith("{"):
            try:
                value = parse_json(value, f"{path}: field '{key}': attribute")
            except UnsafeInputError as err:
                raise RecordingError(str(err)) from None
        elif isinstance(value, np.ndarray):
            value = value.tolist()
        elif isinstance(value, np.generic):
            value = value.item()
        attrs[key] = value
    return attrs


def _check_members(f, datasets: dict, path: Path) -> None:
    """The standard fields are datasets of the right kind; ``extras/`` holds numeric datasets only."""
    for name in ("time", "voltages", "pose", "valid"):
        if name not in f:
            _fail(path, name, "missing dataset")
        if name not in datasets:
            _fail(path, name, f"expected a dataset, found a {type(f[name]).__name__}")
    if "pose_true" in f and "pose_true" not in datasets:
        _fail(path, "pose_true", f"expected a dataset, found a {type(f['pose_true']).__name__}")
    if "extras" in f:
        if not isinstance(f["extras"], h5py.Group):
            _fail(path, "extras", f"expected a group of datasets, found a {type(f['extras']).__name__}")
        for name in f["extras"]:
            if f"extras/{name}" not in datasets:
                _fail(path, f"extras/{name}", f"expected a dataset, found a {type(f['extras'][name]).__name__}")
    expected = {"time": np.floating, "voltages": np.floating, "pose": np.floating, "valid": np.bool_}
    if "pose_true" in f:
        expected["pose_true"] = np.floating
    for name, kind in expected.items():
        if not np.issubdtype(datasets[name].dtype, kind):
            _fail(path, name, f"expected a {kind.__name__} dataset, got dtype {datasets[name].dtype}")
    for name, ds in datasets.items():
        if name.startswith("extras/") and ds.dtype.kind not in "biuf":
            _fail(path, name, f"expected a numeric or boolean dataset, got dtype {ds.dtype}")
        if ds.shape is None and (name in expected or name.startswith("extras/")):
            _fail(path, name, "an empty dataset (no dataspace): expected one value per frame")


def _check_declared_size(f, datasets: dict, path: Path) -> None:
    """Refuse a file whose datasets declare more than a load may allocate, or far more than it stores."""
    declared = sum((ds.size or 0) * ds.dtype.itemsize for ds in datasets.values())
    if declared > MAX_LOAD_BYTES:
        _fail(
            path,
            "voltages",
            f"the datasets declare {declared / 2**30:.3g} GiB (shape {f['voltages'].shape}); "
            f"refusing to load more than {MAX_LOAD_BYTES / 2**30:.0f} GiB",
        )
    stored = sum(ds.id.get_storage_size() for ds in datasets.values())
    if declared > MAX_DECLARED_PER_STORED * stored + (64 << 20):
        _fail(
            path,
            "voltages",
            f"the datasets declare {declared / 2**20:.3g} MiB (shape {f['voltages'].shape}) "
            f"but the file stores {stored / 2**10:.3g} kiB of them: a damaged or forged "
            "header; refusing to allocate it",
        )


def load(path: str | Path) -> Recording:
    """Read and validate an HDF5 recording; errors name the file and the field.

    Only what the file itself holds is read (maghand.io.hdf5: no external or soft link, no virtual dataset, a
    regular file); any h5py failure on a damaged file is a RecordingError. A file written frame by frame (the
    streaming writer's resizable datasets, or one whose writer died with it open) whose fields hold different
    numbers of frames (a writer killed during a flush, or out of disk space) is read as the frames every field
    holds, with a warning; any other file with fields of different lengths is refused.
    """
    path = Path(path)
    with open_contained(path, RecordingError, "recording file", swmr=True) as (f, datasets):
        _check_members(f, datasets, path)
        _check_declared_size(f, datasets, path)
        attrs = _attributes(f, path)
        for key in REQUIRED_ATTRS:
            if key not in attrs:
                _fail(path, key, "missing attribute")
        version = attrs["format_version"]
        if not _is_int(version) or version != FORMAT_VERSION:
            _fail(path, "format_version", f"expected the integer {FORMAT_VERSION}, got {quote(version)}")
        for key in ("source", "hand"):
            if not isinstance(attrs[key], str):
                _fail(path, key, f"expected a text attribute, got {quote(attrs[key])}")
        arrays = {name: _read(f, name, path) for name in ("time", "voltages", "pose", "valid")}
        pose_true = _read(f, "pose_true", path) if "pose_true" in f else None
        extras = (
            {name: _read(f["extras"], name, path, f"extras/{name}") for name in f["extras"]} if "extras" in f else {}
        )
        incremental = f.swmr_mode or all(datasets[n].maxshape[:1] == (None,) for n in arrays if datasets[n].maxshape)
    if incremental:  # a flush writes one field after the other: keep the frames all fields hold
        arrays, pose_true, extras = _complete_frames(arrays, pose_true, extras, path)
    try:
        return Recording(**arrays, pose_true=pose_true, attrs=attrs, extras=extras)
    except RecordingError as err:
        raise RecordingError(str(err).replace("<in memory>", str(path))) from None


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _complete_frames(arrays: dict, pose_true, extras: dict, path: Path) -> tuple[dict, np.ndarray | None, dict]:
    """The frames every field of a recording whose writer died holds (the last flush may have reached only some
    fields); the frames dropped are named in a warning."""
    fields = [*arrays.values(), *extras.values(), *([pose_true] if pose_true is not None else [])]
    lengths = [len(a) for a in fields if np.ndim(a) >= 1]
    n = min(lengths, default=0)
    if lengths and max(lengths) > n and all(np.ndim(a) >= 1 for a in fields):
        log.warning(
            f"{path}: its writer stopped during a flush (killed, or out of disk space): {max(lengths) - n} "
            "frames that only some fields hold "
            f"are left out ({n} complete frames kept)"
        )
        arrays = {k: v[:n] for k, v in arrays.items()}
        extras = {k: v[:n] for k, v in extras.items()}
        pose_true = None if pose_true is None else pose_true[:n]
    return arrays, pose_true, extras


def history_windows(voltages: np.ndarray, history: int = HISTORY, padding: str = "edge") -> np.ndarray:
    """Windows of the current and ``history`` previous frames, oldest first.

    Args:
        voltages: (N, ...) per-frame values (raw or preprocessed).
        history: number of previous frames.
        padding: how frames before the session start are filled: ``"edge"``
            repeats the first frame (a hand held still before recording);
            ``"zeros"`` fills zeros (for standardized inputs: the training mean).
    Returns:
        (N, history + 1, ...), window[t] = frames t - history ... t.
    """
    voltages = np.asarray(voltages)
    n = voltages.shape[0]
    index = np.arange(n)[:, None] + np.arange(-history, 1)[None, :]
    windows = voltages[np.clip(index, 0, None)]
    if padding == "zeros":
        windows[index < 0] = 0
    elif padding != "edge":
        raise ValueError(f"unknown history padding {padding!r}; expected 'edge' or 'zeros'")
    return windows


def hand_index(rec: Recording, hand: str | None, source="recording") -> int:
    """Which hand of a live recording's ``extras/estimate`` (its 32-value block, and its ``estimate_valid``
    column) is ``hand`` (``right``/``left``): its place in the ``hands`` attribute of a two-hand recording; 0 for
    a one-hand recording or ``hand=None`` (the first hand). A side the two-hand recording lacks is a
    RecordingError naming its sides."""
    hands = rec.attrs.get("hands")
    if hand is None or hands is None:
        return 0
    hands = list(hands)
    if hand not in hands:
        raise RecordingError(f"{source}: field 'hands': its hands are {', '.join(map(str, hands))}; no {hand} hand")
    if hands.count(hand) > 1:
        raise RecordingError(f"{source}: field 'hands': two {hand} hands ({', '.join(hands)}); which is meant?")
    return hands.index(hand)


def check_compatible(rec, meta: dict, source) -> None:
    """A recording is estimated or scored by a run only if it comes from the device the run expects (marker
    channels, marker frequencies, coil pitch and radius; docs/model-contract.md); otherwise a RecordingError
    names the file, the field and both values, before anything is computed or written."""
    markers = meta["input_shape"][1]
    if rec.n_markers != markers:
        raise RecordingError(
            f"{source}: field 'voltages': {rec.n_markers} marker channels, the model expects {markers}"
        )
    layout = meta.get("coil_layout") or {}
    for key, model_key in (("coil_pitch_m", "pitch_m"), ("coil_radius_m", "radius_m")):
        value, expected = rec.attrs.get(key), layout.get(model_key)
        if value is not None and expected is not None and abs(float(value) - float(expected)) > 1e-6:
            raise RecordingError(
                f"{source}: field '{key}': {value} m, the model was trained for {expected} m (another device)"
            )
    freqs, model_freqs = rec.attrs.get("marker_frequencies_hz"), meta.get("marker_frequencies_hz")
    if (
        freqs is not None
        and model_freqs is not None
        and (np.shape(freqs) != np.shape(model_freqs) or not np.allclose(freqs, model_freqs, rtol=1e-6))
    ):
        raise RecordingError(
            f"{source}: field 'marker_frequencies_hz': {freqs} Hz, the model expects {model_freqs} Hz (another device)"
        )
