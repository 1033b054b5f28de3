"""One exported run behind one interface, in the runtime that serves it fastest: LiteRT, ONNX Runtime or TensorFlow.

Every runtime computes the run's ``serve`` graph (maghand.net.export) on one
window at a time for the live path, with its input and output buffers
allocated once. The portable files (``model.tflite``, ``model.onnx``) are
checked against metadata.json's SHA-256 before they are opened, and neither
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

from maghand.net.derived import ensure
from maghand.net.engines import DEFAULT_THREADS, FILES, PORTABLE, Runtime
from maghand.net.estimator import (
    ModelError,
    check_outputs,
    listed_under,
    read_metadata,
    verify_files,
    verify_weights,
)

log = logging.getLogger(__name__)

RUNTIMES = ("litert", "onnx", "tf")


class TensorFlowRuntime(Runtime):
    name = "tf"

    def __init__(self, run_dir: Path, meta: dict, trust_model: bool = False):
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
        if (run_dir / FILES[name]).exists():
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
    meta = read_metadata(run_dir)
    if kind not in (*RUNTIMES, "auto"):
        raise ModelError(f"unknown runtime {kind!r}; expected auto, {', '.join(RUNTIMES)}")
    if kind != "tf":  # tf verifies the weights as it loads them; the portable files are trusted by their hash
        verify_weights(run_dir, meta)
        # a committed run's portable files are derived on first use (maghand.net.derived)
        ensure(run_dir, [FILES[k] for k in FILES if kind in (k, "auto")])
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
        raise ModelError(
            f"{run_dir}: runtime {kind!r} unavailable (no {FILES.get(kind)} in the run, or its package "
            "is not installed); available: " + ", ".join(names)
        )
    return _open(run_dir, meta, kind, trust_model, threads)


def _open(run_dir: Path, meta: dict, kind: str, trust_model: bool, threads: int) -> Runtime:
    if kind == "tf":
        return TensorFlowRuntime(run_dir, meta, trust_model)
    listed = meta.get("files_sha256")
    if not isinstance(listed, dict):
        raise ModelError(f"{run_dir}/metadata.json lists no file hashes; its {FILES[kind]} cannot be verified")
    if listed_under(listed, FILES[kind]):  # exported with the run: checked against metadata.json's hash
        verify_files(run_dir, meta, [FILES[kind]])
    # else derived from the run's weights: open_runtime's ensure() has just checked it against derived.json
    runtime = PORTABLE[kind](run_dir, meta, threads)
    check_outputs(runtime.serve(np.zeros((1, *runtime.window_shape), dtype=np.float32)), run_dir / FILES[kind])
    return runtime


def _median_call_s(runtime: Runtime, calls: int = 30) -> tuple[float, Runtime]:
    window = np.zeros(runtime.window_shape, dtype=np.float32)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        runtime.pose(window)
        times.append(time.perf_counter() - start)
    return float(np.median(times)), runtime
