"""Opening an exported run in a runtime: LiteRT, ONNX Runtime (maghand.net.portable_runtimes) or TensorFlow
(maghand.net.estimator, behind the same Runtime interface here), or with ``auto`` the one that serves it fastest.

Every runtime computes the run's ``serve`` graph (maghand.net.export) on one
window at a time for the live path, with its input and output buffers
allocated once. The portable files (``model.tflite``, ``model.onnx``) are
derived first where the run lacks them (maghand.net.derived) and checked
against their hashes before they are opened (maghand.net.run), and neither
format can do anything but arithmetic, so they need no ``--trust-model``.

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

from maghand.net import run
from maghand.net.derived import ensure
from maghand.net.portable_runtimes import DEFAULT_THREADS, PORTABLE, Runtime

log = logging.getLogger(__name__)

RUNTIMES = ("litert", "onnx", "tf")


class TensorFlowRuntime(Runtime):
    name = "tf"

    def __init__(self, run_dir: Path, meta: dict, trust_model: bool = False) -> None:
        super().__init__(run_dir, meta)
        from maghand import logs

        logs.import_tensorflow_quietly()  # only this runtime needs TensorFlow: the others start without it
        from maghand.net.estimator import PoseEstimator

        if trust_model:  # the SavedModel graph itself: a committed run derives it on first use
            ensure(run_dir, ["savedmodel"])
        self.estimator = PoseEstimator(run_dir, trust_model)

    def serve(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v.numpy() for k, v in self.estimator.serve(np.asarray(windows, dtype=np.float32)).items()}


def available(run_dir: Path) -> list[str]:
    """The runtimes this run and this Python can use: a file for each portable one, its package importable."""
    out = []
    for name, module in (("litert", "ai_edge_litert"), ("onnx", "onnxruntime")):
        if (run_dir / run.PORTABLE_FILES[name]).exists():
            try:
                __import__(module)
                out.append(name)
            except ImportError:
                pass
    return out + ["tf"]


def open_runtime(
    run_dir: str | Path, kind: str = "auto", trust_model: bool = False, threads: int = DEFAULT_THREADS
) -> Runtime:
    """The run in runtime ``kind`` (litert, onnx, tf), or with ``auto`` the fastest portable one here.

    ``auto`` times 30 single-window calls of each available portable runtime
    and keeps the fastest (machines differ 2-6x, and so does the order); it
    falls back to TensorFlow only when the run has no portable file.
    """
    run_dir = Path(run_dir)
    meta = run.read_metadata(run_dir)
    if kind not in (*RUNTIMES, "auto"):
        raise run.ModelError(f"unknown runtime {kind!r}; expected auto, {', '.join(RUNTIMES)}")
    if kind != "tf":  # tf verifies the weights as it loads them; the portable files are trusted by their hash
        run.verify_weights(run_dir, meta)
        # a committed run's portable files are derived on first use (maghand.net.derived)
        ensure(run_dir, run.portable_files_for(kind))
    names = available(run_dir)
    if kind == "auto":
        portable = [n for n in names if n != "tf"]
        if not portable:
            log.info(f"{run_dir}: no LiteRT or ONNX file (or runtime); serving with TensorFlow")
            return TensorFlowRuntime(run_dir, meta, trust_model)
        timed = {n: _median_call_s(_open(run_dir, meta, n, trust_model, threads)) for n in portable}
        best = min(timed, key=lambda n: timed[n][0])
        log.info("runtime: " + ", ".join(f"{n} {t * 1e3:.2f} ms" for n, (t, _) in timed.items()) + f" -> {best}")
        return timed[best][1]
    if kind not in names:
        raise run.ModelError(
            f"{run_dir}: runtime {kind!r} unavailable (no {run.PORTABLE_FILES.get(kind)} in the run, or its package "
            "is not installed); available: " + ", ".join(names)
        )
    return _open(run_dir, meta, kind, trust_model, threads)


def _open(run_dir: Path, meta: dict, kind: str, trust_model: bool, threads: int) -> Runtime:
    if kind == "tf":
        return TensorFlowRuntime(run_dir, meta, trust_model)
    path = run.portable_file(run_dir, meta, run.PORTABLE_FILES[kind])
    runtime = PORTABLE[kind](run_dir, meta, threads)
    run.check_outputs(runtime.serve(np.zeros((1, *runtime.window_shape), dtype=np.float32)), path)
    return runtime


def _median_call_s(runtime: Runtime, calls: int = 30) -> tuple[float, Runtime]:
    window = np.zeros(runtime.window_shape, dtype=np.float32)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        runtime.pose(window)
        times.append(time.perf_counter() - start)
    return float(np.median(times)), runtime
