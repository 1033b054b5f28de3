"""The recording ``maghand estimate`` writes, copied slice by slice from its input: a long recording's voltages
never all in memory uncompressed (an hour at 120 Hz is 0.4 GB of them), the file built compressed in memory and
written under a temporary name, synced and renamed into place (maghand.io.outputs.hdf5_atomically: HDF5's own
writes never meet a full disk).

The layout is that of maghand.io.recording.save (docs/recording-format.md): the input's ``time``, ``voltages``,
``pose_true``, attributes and extras kept; ``pose`` the estimate (NaN where not valid), ``valid`` its validity;
``extras/estimate``, ``extras/residual``, ``extras/position_std_m`` (m), ``extras/input_pose`` and
``extras/input_valid`` the input's own pose and flags.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import h5py
import numpy as np

from maghand.io.outputs import hdf5_atomically
from maghand.io.recording import FORMAT_VERSION

#: Frames copied at a time (an hour at 120 Hz is 22 slices of ~18 MB of voltages).
SLICE_FRAMES = 20_000
GZIP = {"compression": "gzip", "compression_opts": 4}
WRITTEN = ("estimate", "residual", "position_std_m", "input_pose", "input_valid")


def _copy(source: h5py.Dataset, target: h5py.Group, name: str, compressed: bool = True) -> None:
    """``source`` into ``target[name]``, SLICE_FRAMES frames at a time."""
    options = GZIP if compressed and source.ndim > 0 and len(source) > 0 else {}
    dataset = target.create_dataset(name, shape=source.shape, dtype=source.dtype, **options)
    if source.ndim == 0:
        dataset[()] = source[()]
        return
    for start in range(0, len(source), SLICE_FRAMES):
        dataset[start : start + SLICE_FRAMES] = source[start : start + SLICE_FRAMES]


def write_estimate(source: Path, path: Path, out: dict[str, Any], attrs: dict[str, Any]) -> None:
    """The estimate ``out`` (pose (N, 32), valid, residual, position_std_m (m), as maghand.live.chunked gives)
    of recording ``source`` written to ``path``, its attributes updated with ``attrs``."""
    n = len(out["valid"])
    with h5py.File(source, "r") as src:
        with hdf5_atomically(path) as f:
            _copy(src["time"], f, "time", compressed=False)
            _copy(src["voltages"], f, "voltages")
            pose = f.create_dataset("pose", shape=(n, 32), dtype=float, **GZIP)
            for start in range(0, n, SLICE_FRAMES):
                part = slice(start, start + SLICE_FRAMES)
                pose[part] = np.where(out["valid"][part, None], out["pose"][part], np.nan)
            f.create_dataset("valid", data=out["valid"])
            if "pose_true" in src:
                _copy(src["pose_true"], f, "pose_true")
            for name in src["extras"] if "extras" in src else ():
                if name not in WRITTEN:
                    _copy(src["extras"][name], f, f"extras/{name}")
            f.create_dataset("extras/estimate", data=out["pose"], **GZIP)
            f.create_dataset("extras/residual", data=out["residual"], **GZIP)
            f.create_dataset("extras/position_std_m", data=out["position_std_m"], **GZIP)
            _copy(src["pose"], f, "extras/input_pose")
            _copy(src["valid"], f, "extras/input_valid")
            for key, value in src.attrs.items():
                f.attrs[key] = value
            for key, value in {"format_version": FORMAT_VERSION, **attrs}.items():
                f.attrs[key] = json.dumps(value) if isinstance(value, dict) else value


def truth_view(source: Path) -> Any:
    """What maghand.live.scoring.truth_of reads of a recording (its pose_true where it has one, else its pose and
    valid), without the voltages or what it does not read."""
    with h5py.File(source, "r") as f:
        if "pose_true" in f:
            pose_true = f["pose_true"][()]
            return SimpleNamespace(pose_true=pose_true, n_frames=len(pose_true), extras={})
        pose = f["pose"][()]
        extras = {k: f["extras"][k][()] for k in ("input_pose", "input_valid") if "extras" in f and k in f["extras"]}
        return SimpleNamespace(pose=pose, valid=f["valid"][()], pose_true=None, extras=extras, n_frames=len(pose))
