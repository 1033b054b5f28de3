"""Loading an exported run for downstream use: raw voltage windows in, pose vectors out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def pose_vector(parts: dict) -> np.ndarray:
    """Pose vectors (..., 32) float64 from the SavedModel's named outputs (arrays, tensors or lists)."""
    return np.concatenate([np.asarray(parts[k], dtype=np.float64)
                           for k in ("palm_position", "palm_quaternion", "finger_angles")], axis=-1)


class PoseEstimator:
    """A trained run for downstream code: raw voltage windows in, pose vectors out.

    Runs the exported SavedModel (the same path a tool without maghand takes).
    """

    def __init__(self, run_dir: str | Path):
        import tensorflow as tf

        self.run_dir = Path(run_dir)
        saved = self.run_dir / "savedmodel"
        if not saved.exists():
            raise FileNotFoundError(f"{saved}: no exported SavedModel; train the run first (reproduce/train.py)")
        self.metadata = json.loads((self.run_dir / "metadata.json").read_text())
        self._model = tf.saved_model.load(str(saved))
        self.window_shape = tuple(self.metadata["input_shape"])

    @property
    def serve(self):
        """The SavedModel's ``serve`` function: float32 tensor (batch, 6, M, 32) -> dict of tensors."""
        return self._model.serve

    def predict_parts(self, voltage_windows: np.ndarray, batch_size: int = 1024) -> dict[str, np.ndarray]:
        """The SavedModel's named outputs for windows (N, 6, M, 32) V."""
        x = np.asarray(voltage_windows, dtype=np.float32)
        if x.shape[1:] != self.window_shape:
            raise ValueError(f"voltage windows must be (N, {', '.join(map(str, self.window_shape))}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("voltage windows contain NaN or infinite values")
        parts = [self._model.serve(x[i:i + batch_size]) for i in range(0, len(x), batch_size)]
        return {k: np.concatenate([p[k].numpy() for p in parts]) for k in parts[0]}

    def predict(self, voltage_windows: np.ndarray) -> np.ndarray:
        """Pose vectors (N, 32): palm position m, quaternion xyzw, 25 finger angles in degrees."""
        return pose_vector(self.predict_parts(voltage_windows))


def load(run_dir: str | Path) -> PoseEstimator:
    """Load an exported run (``models/<run>/``) for prediction."""
    return PoseEstimator(run_dir)
