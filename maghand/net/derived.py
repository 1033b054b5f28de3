"""The files of a run derived from its weights on first use: the SavedModel, ``model.tflite`` and ``model.onnx``.

A committed run keeps its weights once (``weights.h5``, maghand.net.weights) and ``metadata.json``; the
other formats hold the same numbers again (three to four copies in all), so they are written on the machine
that first needs them, from the weights verified against metadata.json, and kept beside them. Each derived
file is checked before it is kept — its outputs against maghand's own models on fixed windows — and its
SHA-256 is written to ``derived.json`` with the hash of the weights it came from; a later use verifies it by
that hash (no TensorFlow needed), and a file whose hash differs, or whose weights changed, is derived again.
What is missing and the record itself (``derived.json``) are the run's (maghand.net.run.Run); this module writes
the files, and :func:`ensure` returns the run with its new record (nothing read again).

    python -m maghand.net.derived models/general models/paper     # derive now (e.g. for another tool)
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import json
import logging
import os
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from maghand.io.outputs import write_text_atomically
from maghand.net import run
from maghand.net.estimator import load

log = logging.getLogger(__name__)

#: Largest difference of a derived file's outputs from maghand's models on the check windows: palm position (m),
#: quaternion (unitless), finger angles (degrees). A converter that changes the numbers beyond float32 rounding
#: fails; the committed exports agree to 1e-6 m and 1e-4 degrees (tests/test_runtimes.py).
TOLERANCE = {"palm_position": 1e-5, "palm_quaternion": 1e-4, "finger_angles": 1e-2}


def ensure(source: str | Path | run.Run, names: tuple[str, ...] | list[str] = run.DERIVABLE) -> run.Run:
    """Derive what ``names`` lacks (maghand.net.run.Run.missing) from the verified weights of the run (a folder,
    or a run opened: maghand.net.run.open_run); returns the run with the record of what it holds now.

    Needs TensorFlow (and tf2onnx for ONNX) only when something is missing. Each file is written under a
    temporary name, checked against maghand's models, and renamed into place; ``derived.json`` last.
    """
    opened = source if isinstance(source, run.Run) else run.open_run(source)
    run_dir, meta = opened.folder, opened.metadata
    todo = opened.missing(names)
    if not todo:
        return opened
    if run.WEIGHTS_FILE not in (meta.get("files_sha256") or {}):
        raise run.ModelError(
            f"{run_dir}: {', '.join(todo)} missing, and the run lists no {run.WEIGHTS_FILE} to derive them "
            "from (re-export the run)"
        )
    for name in todo:
        if (run_dir / name).exists():
            log.warning(
                f"{run_dir / name}: not the file derived from the run's weights here (changed since, or "
                "from before weights.h5); deriving it again"
            )
    kinds = "/".join(run.FORMAT_NAMES[n] for n in todo)
    log.info(f"deriving the {kinds} files of {run_dir} from its {run.WEIGHTS_FILE} (first use, ~30 s)...")
    started = time.monotonic()
    try:
        record = _derive(opened, todo)
    except OSError as err:
        raise run.ModelError(f"{run_dir}: cannot write the derived {', '.join(todo)} ({err})") from None
    log.info(f"{run_dir}: derived {', '.join(todo)} in {time.monotonic() - started:.1f} s")
    return replace(opened, derived=record)


def _derive(opened: run.Run, todo: list[str]) -> dict:
    """Write the files ``todo`` of the run and derived.json; returns the record written."""
    from maghand import logs

    logs.import_tensorflow_quietly()
    from maghand.net.export import export_portable, export_savedmodel

    run_dir = opened.folder
    estimator = load(opened)  # the weights verified against metadata.json, in maghand's own models
    windows = check_windows(estimator.window_shape)
    reference = estimator.predict_parts(windows)
    scratch = run_dir / f".derive-{os.getpid()}"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    try:
        if "savedmodel" in todo:
            export_savedmodel(*estimator.keras_models, scratch / "savedmodel")
        if {"model.tflite", "model.onnx"} & set(todo):
            export_portable(*estimator.keras_models, scratch)
        files = opened.derived_files()
        for name in todo:
            worst = _parity(run.Run(scratch, opened.metadata), name, windows, reference)
            if worst:
                raise run.ModelError(f"{run_dir / name}: the derived file's {worst} differs from the weights' models")
            files[name] = run.file_digest(scratch / name)
            target = run_dir / name
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(scratch / name, target)
        text = opened.derived_json(files, _versions())
        write_text_atomically(run_dir / run.DERIVED_FILE, text)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return json.loads(text)


def check_windows(window_shape: tuple[int, ...]) -> np.ndarray:
    """Fixed, plausible input windows (V): a few millivolts with structure, the same on every machine."""
    rng = np.random.default_rng(0)
    return (2e-3 * np.exp(rng.normal(0.0, 1.0, (8, *window_shape)))).astype(np.float32)


def _parity(scratch: run.Run, name: str, windows: np.ndarray, reference: dict) -> str | None:
    """The first output of file ``name`` in ``scratch`` (the files written, with the run's metadata) whose largest
    difference from ``reference`` exceeds TOLERANCE, or None."""
    if name == "savedmodel":
        import tensorflow as tf

        # our own file, written a moment ago from verified weights
        loaded = tf.saved_model.load(str(scratch.folder / name))
        out = {k: v.numpy() for k, v in loaded.serve(windows).items()}
    else:
        from maghand.net.portable_runtimes import PORTABLE

        kind = next(kind for kind, file in run.PORTABLE_FILES.items() if file == name)
        out = PORTABLE[kind](scratch).serve(windows)
    for key, tol in TOLERANCE.items():
        if not np.max(np.abs(np.asarray(out[key], dtype=np.float64) - reference[key])) <= tol:
            return key
    return None


def _versions() -> dict[str, str]:
    import importlib.metadata

    out = {}
    for package in ("tensorflow", "tensorflow-cpu", "tf2onnx", "onnx"):
        try:
            out[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


@error_boundary("python -m maghand.net.derived")
def main(argv: list[str] | None = None) -> int:
    """``python -m maghand.net.derived RUN_DIR ...``: derive every missing SavedModel, LiteRT and ONNX file now."""
    import argparse

    from maghand import logs

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("runs", type=Path, nargs="+")
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    for run_dir in args.runs:
        opened = run.open_run(run_dir)
        written = opened.missing()
        ensure(opened, written)
        print(f"{run_dir}: " + (f"derived {', '.join(written)}" if written else "nothing to derive"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
