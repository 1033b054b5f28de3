"""Opening an exported run in a runtime: LiteRT, ONNX Runtime (maghand.net.portable_runtimes) or TensorFlow
(maghand.net.estimator, behind the same Runtime interface here), or with ``auto`` the one that serves it fastest.

Every runtime computes the run's ``serve`` graph (maghand.net.export) on one
window at a time for the live path, with its input and output buffers
allocated once. The portable files (``model.tflite``, ``model.onnx``) are
derived first where the run lacks them (maghand.net.derived) and checked
against their hashes before they are opened (maghand.net.run), and neither
format can do anything but arithmetic, so they need no ``--trust-model``.
A run is opened once (maghand.net.run.open_run: metadata.json read once) and
checked before any runtime is entered; the walk is in maghand.net.run's docstring.

>>> import numpy as np
>>> runtime = open_runtime("models/general", "onnx")          # or "litert", "tf", "auto" (the faster)
>>> window = np.full((6, 7, 32), 1e-3, dtype=np.float32)      # 6 frames, oldest first, V
>>> runtime.pose(window).shape                                # position m, quaternion, 25 angles degrees
(32,)
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from maghand.net.derived import ensure
from maghand.net.portable_runtimes import DEFAULT_THREADS, PORTABLE, Runtime, check_outputs
from maghand.net.run import PORTABLE_FILES, ModelError, Run, open_run, portable_files_for

log = logging.getLogger(__name__)

RUNTIMES = ("litert", "onnx", "tf")


class TensorFlowRuntime(Runtime):
    name = "tf"

    def __init__(self, run: Run, trust_model: bool = False) -> None:
        """``run`` in TensorFlow: the SavedModel graph with ``trust_model`` (a committed run's derived first, by
        open_runtime), else its weights read as data (maghand.net.estimator)."""
        from maghand import logs

        logs.import_tensorflow_quietly()  # only this runtime needs TensorFlow: the others start without it
        from maghand.net.estimator import PoseEstimator

        # what the estimator reads, verified here with the run's other checks (maghand.net.run)
        source = run.trusted_savedmodel() if trust_model else run.weights_source()
        self.estimator = PoseEstimator.from_verified(run, trust_model, source)
        super().__init__(run)

    def serve(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v.numpy() for k, v in self.estimator.serve(np.asarray(windows, dtype=np.float32)).items()}


def available(run: str | Path | Run) -> list[str]:
    """The runtimes this run (a folder, or opened) and this Python can use: a file for each portable one, its
    package importable."""
    folder = run.folder if isinstance(run, Run) else Path(run)
    out = []
    for name, module in (("litert", "ai_edge_litert"), ("onnx", "onnxruntime")):
        if (folder / PORTABLE_FILES[name]).exists():
            try:
                __import__(module)
                out.append(name)
            except ImportError:
                pass
    return out + ["tf"]


def open_runtime(
    source: str | Path | Run, kind: str = "auto", trust_model: bool = False, threads: int = DEFAULT_THREADS
) -> Runtime:
    """The run (a folder, or a run already opened: maghand.net.run.open_run) in runtime ``kind`` (litert, onnx,
    tf), or with ``auto`` the fastest portable one here.

    The run is opened once, and every check of it is made before a runtime is entered: the weights' hash,
    what must be derived (then derived: maghand.net.derived), the hash of each file a runtime will read.
    ``auto`` times 30 single-window calls of each available portable runtime
    and keeps the fastest (machines differ 2-6x, and so does the order); it
    falls back to TensorFlow only when the run has no portable file.
    """
    run = source if isinstance(source, Run) else open_run(source)
    if kind not in (*RUNTIMES, "auto"):
        raise ModelError(f"unknown runtime {kind!r}; expected auto, {', '.join(RUNTIMES)}")
    if kind != "tf":  # tf verifies the weights as it loads them; the portable files are trusted by their hash
        run.verify_weights()
        todo = run.missing(portable_files_for(kind))  # a committed run's portable files: derived on first use
        if todo:
            run = ensure(run, todo)
    names = available(run)
    if kind == "tf" or (kind == "auto" and names == ["tf"]):
        if kind == "auto":
            log.info(f"{run}: no LiteRT or ONNX file (or runtime); serving with TensorFlow")
        todo = run.missing(["savedmodel"]) if trust_model else []  # the SavedModel graph itself, derived likewise
        if todo:
            run = ensure(run, todo)
        return TensorFlowRuntime(run, trust_model)
    if kind not in names and kind != "auto":
        raise ModelError(
            f"{run}: runtime {kind!r} unavailable (no {PORTABLE_FILES.get(kind)} in the run, or its package "
            "is not installed); available: " + ", ".join(names)
        )
    portable = [n for n in names if n != "tf" and kind in (n, "auto")]
    paths = {n: run.portable_file(PORTABLE_FILES[n]) for n in portable}  # each hashed before any is opened
    opened = {n: _open(run, n, paths[n], threads) for n in portable}
    if kind != "auto":
        return opened[kind]
    timed = {n: _median_call_s(runtime) for n, runtime in opened.items()}
    best = min(timed, key=lambda n: timed[n])
    log.info("runtime: " + ", ".join(f"{n} {t * 1e3:.2f} ms" for n, t in timed.items()) + f" -> {best}")
    return opened[best]


def _open(run: Run, kind: str, path: Path, threads: int) -> Runtime:
    runtime = PORTABLE[kind](run, threads)
    check_outputs(runtime.serve(np.zeros((1, *runtime.window_shape), dtype=np.float32)), path)
    return runtime


def _median_call_s(runtime: Runtime, calls: int = 30) -> float:
    window = np.zeros(runtime.window_shape, dtype=np.float32)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        runtime.pose(window)
        times.append(time.perf_counter() - start)
    return float(np.median(times))
