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
import os
import time
from pathlib import Path

import numpy as np

from maghand.net.derived import ensure
from maghand.net.estimator import OUTPUT_SIZES, ModelError, check_outputs, read_metadata, verify_files
from maghand.pose import POSE_SIZE

log = logging.getLogger(__name__)

RUNTIMES = ("litert", "onnx", "tf")
FILES = {"litert": "model.tflite", "onnx": "model.onnx"}
OUTPUTS = tuple(OUTPUT_SIZES)  # the pose vector's order: position, quaternion, finger angles
#: Threads of the portable runtimes (this project's machines have 2 cores; the reader thread needs little).
DEFAULT_THREADS = min(2, os.cpu_count() or 1)


class _Runtime:
    """Shared part: the run's metadata and the preallocated window and pose buffers."""

    name = ""

    def __init__(self, run_dir: Path, meta: dict):
        self.run_dir, self.metadata = run_dir, meta
        self.window_shape = tuple(meta["input_shape"])
        self._window = np.zeros((1, *self.window_shape), dtype=np.float32)
        self._pose = np.zeros(POSE_SIZE)

    def serve(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        """The three named outputs for windows (B, 6, M, 32) float32 V."""
        raise NotImplementedError

    def pose(self, window: np.ndarray) -> np.ndarray:
        """Pose vector (32,) of one window (6, M, 32) V; the returned array is reused by the next call."""
        self._window[0] = window
        out = self._serve_one()
        return np.concatenate([out[k][0] for k in OUTPUTS], out=self._pose)

    def _serve_one(self) -> dict[str, np.ndarray]:
        return self.serve(self._window)


class LiteRTRuntime(_Runtime):
    name = "litert"

    def __init__(self, run_dir: Path, meta: dict, threads: int = DEFAULT_THREADS):
        super().__init__(run_dir, meta)
        from ai_edge_litert.interpreter import Interpreter

        self._it = Interpreter(model_path=str(run_dir / FILES["litert"]), num_threads=threads)
        self._it.allocate_tensors()
        self._input = self._it.get_input_details()[0]["index"]
        by_size = {int(d["shape"][-1]): d["index"] for d in self._it.get_output_details()}
        if sorted(by_size) != sorted(OUTPUT_SIZES.values()):
            raise ModelError(f"{run_dir / FILES['litert']}: output sizes {sorted(by_size)} are not the model "
                             f"contract's {sorted(OUTPUT_SIZES.values())}")
        self._outputs = {name: by_size[n] for name, n in OUTPUT_SIZES.items()}
        self._batch = 1

    def serve(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        windows = np.ascontiguousarray(windows, dtype=np.float32)
        if len(windows) != self._batch:
            self._it.resize_tensor_input(self._input, list(windows.shape))
            self._it.allocate_tensors()
            self._batch = len(windows)
        self._it.set_tensor(self._input, windows)
        self._it.invoke()
        return {name: self._it.get_tensor(index) for name, index in self._outputs.items()}


class OnnxRuntime(_Runtime):
    name = "onnx"

    def __init__(self, run_dir: Path, meta: dict, threads: int = DEFAULT_THREADS):
        super().__init__(run_dir, meta)
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        # Idle pool threads would spin between frames (30 ms of CPU per frame at 30 frames/s, measured): sleep.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(str(run_dir / FILES["onnx"]), options,
                                             providers=["CPUExecutionProvider"])
        self._names = [o.name for o in self._session.get_outputs()]
        self._feed = {"voltages": self._window}

    def serve(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        out = self._session.run(self._names, {"voltages": np.ascontiguousarray(windows, dtype=np.float32)})
        return dict(zip(self._names, out))

    def _serve_one(self) -> dict[str, np.ndarray]:
        return dict(zip(self._names, self._session.run(self._names, self._feed)))


class TensorFlowRuntime(_Runtime):
    name = "tf"

    def __init__(self, run_dir: Path, meta: dict, trust_model: bool = False):
        super().__init__(run_dir, meta)
        from maghand import logs

        logs.import_tensorflow_quietly()  # only this runtime needs TensorFlow: the others start without it
        from maghand.net.estimator import PoseEstimator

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


def open_runtime(run_dir: str | Path, kind: str = "auto", trust_model: bool = False,
                 threads: int = DEFAULT_THREADS) -> _Runtime:
    """The run in runtime ``kind`` (litert, onnx, tf), or with ``auto`` the fastest portable one here.

    ``auto`` times 30 single-window calls of each available portable runtime
    and keeps the fastest (machines differ 2-6x, and so does the order); it
    falls back to TensorFlow only when the run has no portable file.
    """
    run_dir = Path(run_dir)
    meta = read_metadata(run_dir)
    if kind not in (*RUNTIMES, "auto"):
        raise ModelError(f"unknown runtime {kind!r}; expected auto, {', '.join(RUNTIMES)}")
    if kind != "tf":  # a committed run's portable files are derived on first use (maghand.net.derived)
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
        raise ModelError(f"{run_dir}: runtime {kind!r} unavailable (no {FILES.get(kind)} in the run, or its package "
                         "is not installed); available: " + ", ".join(names))
    return _open(run_dir, meta, kind, trust_model, threads)


def _open(run_dir: Path, meta: dict, kind: str, trust_model: bool, threads: int) -> _Runtime:
    if kind == "tf":
        return TensorFlowRuntime(run_dir, meta, trust_model)
    if isinstance(meta.get("files_sha256"), dict):
        verify_files(run_dir, meta, [FILES[kind]])
    else:
        raise ModelError(f"{run_dir}/metadata.json lists no file hashes; its {FILES[kind]} cannot be verified")
    runtime = (LiteRTRuntime if kind == "litert" else OnnxRuntime)(run_dir, meta, threads)
    check_outputs(runtime.serve(np.zeros((1, *runtime.window_shape), dtype=np.float32)), run_dir / FILES[kind])
    return runtime


def _median_call_s(runtime: _Runtime, calls: int = 30) -> tuple[float, _Runtime]:
    window = np.zeros(runtime.window_shape, dtype=np.float32)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        runtime.pose(window)
        times.append(time.perf_counter() - start)
    return float(np.median(times)), runtime
