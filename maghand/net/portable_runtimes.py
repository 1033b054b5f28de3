"""The Runtime interface of an exported run, and the two portable runtimes behind it: LiteRT (``model.tflite``)
and ONNX Runtime (``model.onnx``), one window at a time, buffers allocated once.

Neither needs TensorFlow, and neither format can do anything but arithmetic. maghand.net.runtimes opens a
run in one of them (or in TensorFlow) after maghand.net.run has verified the file; maghand.net.derived checks
a file it derives with them. Each takes the opened run (maghand.net.run.Run) and reads nothing of it but the
file it serves. Every runtime's outputs are checked against the model contract here (:func:`check_outputs`).
"""

from __future__ import annotations

import logging
import os

import numpy as np

from maghand import logs
from maghand.net.run import OUTPUT_SIZES, PORTABLE_FILES, ModelError, Run
from maghand.pose import POSE_SIZE

OUTPUTS = tuple(OUTPUT_SIZES)  # the pose vector's order: position, quaternion, finger angles
#: Threads of the portable runtimes (this project's machines have 2 cores; the reader thread needs little).
DEFAULT_THREADS = min(2, os.cpu_count() or 1)

log = logging.getLogger(__name__)


def check_outputs(out: dict, source: object) -> None:
    """The outputs of one window must be the contract's names and sizes (OUTPUT_SIZES); ModelError names ``source``."""
    sizes = {k: tuple(np.shape(v)) for k, v in out.items()}
    expected = {k: (1, n) for k, n in OUTPUT_SIZES.items()}
    if sizes != expected:
        raise ModelError(f"{source}: the model's outputs are {sizes}, the contract is {expected}")


class Runtime:
    """Shared part: the opened run (its folder and metadata) and the preallocated window and pose buffers."""

    name = ""

    def __init__(self, run: Run):
        self.run, self.run_dir, self.metadata = run, run.folder, run.metadata
        self.window_shape = tuple(self.metadata["input_shape"])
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


class LiteRTRuntime(Runtime):
    name = "litert"

    def __init__(self, run: Run, threads: int = DEFAULT_THREADS):
        super().__init__(run)
        run_dir = run.folder
        from ai_edge_litert.interpreter import Interpreter

        self._it = Interpreter(model_path=str(run_dir / PORTABLE_FILES["litert"]), num_threads=threads)
        with logs.native_notices_to(log):  # LiteRT's XNNPACK notice, printed from C++ (maghand.logs)
            self._it.allocate_tensors()
        self._input = self._it.get_input_details()[0]["index"]
        by_size = {int(d["shape"][-1]): d["index"] for d in self._it.get_output_details()}
        if sorted(by_size) != sorted(OUTPUT_SIZES.values()):
            raise ModelError(
                f"{run_dir / PORTABLE_FILES['litert']}: output sizes {sorted(by_size)} are not the model "
                f"contract's {sorted(OUTPUT_SIZES.values())}"
            )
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


class OnnxRuntime(Runtime):
    name = "onnx"

    def __init__(self, run: Run, threads: int = DEFAULT_THREADS):
        super().__init__(run)
        run_dir = run.folder
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        # Idle pool threads would spin between frames (30 ms of CPU per frame at 30 frames/s, measured): sleep.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self._session = ort.InferenceSession(
            str(run_dir / PORTABLE_FILES["onnx"]), options, providers=["CPUExecutionProvider"]
        )
        self._names = [o.name for o in self._session.get_outputs()]
        self._feed = {"voltages": self._window}

    def serve(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        out = self._session.run(self._names, {"voltages": np.ascontiguousarray(windows, dtype=np.float32)})
        return dict(zip(self._names, out))

    def _serve_one(self) -> dict[str, np.ndarray]:
        return dict(zip(self._names, self._session.run(self._names, self._feed)))


#: The runtime of each portable file, by the runtime's name (the keys of maghand.net.run.PORTABLE_FILES).
PORTABLE = {"litert": LiteRTRuntime, "onnx": OnnxRuntime}
