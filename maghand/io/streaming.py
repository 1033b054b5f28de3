"""Writing a recording incrementally, so that a killed process loses at most the last second.

The file is written in HDF5's single-writer/multiple-reader (SWMR) mode:
HDF5 then orders its metadata flushes so that the file on disk is always
valid, even when the writer dies without closing it (h5py docs, "SWMR").
Frames are buffered and flushed every ``flush_interval_s`` (0.5 s by
default), so after a SIGKILL every frame received more than about one second
earlier is on disk. :func:`maghand.io.recording.load` reads such files.
The session is written to ``NAME.partial-PID.h5`` beside the path it was
given and renamed into place when it closes (maghand.io.outputs.GrowingFile):
an existing file of that name stays whole until then.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import h5py
import numpy as np

from maghand.io.outputs import GrowingFile
from maghand.io.recording import FORMAT_VERSION
from maghand.layout import N_COILS
from maghand.pose import POSE_SIZE

STANDARD = ("time", "voltages", "pose", "valid")


class StreamingRecordingWriter:
    """Append frames to an HDF5 recording of the recording format (docs/recording-format.md), crash-safe.

    Besides the standard fields it can carry extra per-frame columns
    (``extra={"estimate": 32, "device_time_s": 0}``: width, 0 for a scalar),
    stored under ``extras/`` where :func:`maghand.io.recording.load` finds them.
    """

    def __init__(
        self,
        path: str | Path,
        n_markers: int,
        attrs: dict,
        extra: dict[str, int] | None = None,
        flush_interval_s: float = 0.5,
    ):
        self.path = Path(path)
        self._growing = GrowingFile(self.path)
        self.flush_interval_s = flush_interval_s
        self._file = h5py.File(self._growing.partial, "w", libver="latest")
        shapes = {"time": (), "voltages": (n_markers, N_COILS), "pose": (POSE_SIZE,), "valid": ()}
        dtypes = {"time": "f8", "voltages": "f4", "pose": "f8", "valid": "?"}
        for name, width in (extra or {}).items():
            shapes[name], dtypes[name] = ((width,) if width else ()), "f8"
        self._datasets = {
            name: self._file.create_dataset(
                name if name in STANDARD else f"extras/{name}",
                shape=(0, *shape),
                maxshape=(None, *shape),
                dtype=dtypes[name],
                chunks=(256, *shape),
            )
            for name, shape in shapes.items()
        }
        for key, value in {"format_version": FORMAT_VERSION, **attrs}.items():
            self._file.attrs[key] = json.dumps(value) if isinstance(value, dict) else value
        self._file.swmr_mode = True
        self._pending: dict[str, list] = {name: [] for name in shapes}
        self._last_flush = time.monotonic()
        self.frames_written = 0

    def append(self, **columns) -> None:
        """Queue one frame: every dataset's value by name (time s, voltages V, pose, valid, extras)."""
        for name, rows in self._pending.items():
            rows.append(columns[name])
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Flush if ``flush_interval_s`` has passed since the last flush (call it also while no frames arrive)."""
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Write queued frames and flush them to disk."""
        n_new = len(self._pending["time"])
        if n_new:
            for name, rows in self._pending.items():
                ds = self._datasets[name]
                start = ds.shape[0]
                ds.resize(start + n_new, axis=0)
                ds[start:] = np.asarray(rows, dtype=ds.dtype)
                ds.flush()
                rows.clear()
            self.frames_written += n_new
        self._file.flush()
        self._last_flush = time.monotonic()

    @property
    def partial_path(self) -> Path:
        """Where the frames are until :meth:`close` renames the file onto ``path``."""
        return self._growing.partial

    @property
    def frames_pending(self) -> int:
        """Frames queued but not yet flushed."""
        return len(self._pending["time"])

    def close(self, keep: bool = True, attrs: dict | None = None) -> None:
        """Flush, close and rename the file onto ``path`` (the frames are kept even if the flush fails); with
        ``keep=False`` and no frame written, remove it instead (``path`` stays as it was). ``attrs`` are added
        to the file's attributes first (what is known only at the end; SWMR mode cannot add attributes, so the
        closed file is reopened for them)."""
        try:
            if self._file.id.valid:
                self.flush()
        finally:
            if self._file.id.valid:
                self._file.close()
            if attrs:
                with h5py.File(self._growing.partial, "a") as f:
                    for key, value in attrs.items():
                        f.attrs[key] = json.dumps(value) if isinstance(value, dict) else value
            if keep or self.frames_written:
                self._growing.finish()
            else:
                self._growing.discard()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class StrictlyIncreasing:
    """Times of one stream (s), nudged by 1 us where a clock mapping would repeat or reverse a time
    (recordings and the interpolators need strictly increasing times)."""

    def __init__(self):
        self.last = float("-inf")

    def __call__(self, t: float) -> float:
        self.last = max(t, self.last + 1e-6)
        return self.last
