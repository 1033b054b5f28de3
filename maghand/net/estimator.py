"""An exported run in TensorFlow, for downstream Python: raw voltage windows in, pose vectors out.

By default a run is loaded from its weights alone, read as data — ``weights.h5`` (maghand.net.weights), its
``.keras`` files in Keras' safe mode (layer configurations and weights only; maghand's own layers are the
only custom classes, Lambda layers are refused), or its SavedModel's variables file — into maghand's own
models and served by its own code (the same graph the export writes). The SavedModel graph itself runs only
with ``trust_model=True`` (``--trust-model`` on the command line), for runs you trained yourself or whose
source you trust. Which files each way trusts, and their hashes, are the run's (maghand.net.run): a
PoseEstimator takes a folder or a run opened (maghand.net.run.open_run), and maghand.net.runtimes hands it
the trust decision it made with the run's other checks (:meth:`PoseEstimator.from_verified`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from maghand.net.portable_runtimes import check_outputs
from maghand.net.run import ModelError, Run, open_run, pose_vector


class PoseEstimator:
    """A trained run for downstream code: raw voltage windows in, pose vectors out.

    ``serve`` takes float32 (batch, 6, M, 32) V and returns the SavedModel
    contract's three named outputs; ``predict`` returns pose vectors.
    """

    def __init__(self, source: str | Path | Run, trust_model: bool = False):
        """The run in folder ``source`` (or opened: maghand.net.run.open_run), verified as ``trust_model`` says."""
        run = source if isinstance(source, Run) else open_run(source)
        self._load(run, trust_model, run.trusted_savedmodel() if trust_model else run.weights_source())

    @classmethod
    def from_verified(cls, run: Run, trust_model: bool, source: str | Path) -> PoseEstimator:
        """The run from what its trust decision verified a moment ago: with ``trust_model`` the SavedModel folder
        (maghand.net.run.Run.trusted_savedmodel), else where the weights are read as data (Run.weights_source);
        for maghand.net.runtimes, which makes the decision with the run's other checks."""
        estimator = cls.__new__(cls)
        estimator._load(run, trust_model, source)
        return estimator

    def _load(self, run: Run, trust_model: bool, source: str | Path) -> None:
        import tensorflow as tf

        self.run, self.run_dir, self.metadata = run, run.folder, run.metadata
        self.window_shape = tuple(self.metadata["input_shape"])
        self.trust_model = trust_model
        if trust_model:
            self._saved = tf.saved_model.load(str(source))  # kept: ``serve`` holds only weak references to it
            self._serve = self._saved.serve
        else:
            self._serve = self._safe_serve(str(source))
        self._check_outputs()

    def _safe_serve(self, source: str) -> Callable:
        """The run's weights, verified and read as data (``source``: maghand.net.run.Run.weights_source), in
        maghand's own models behind its own serving function."""
        from maghand.net.export import serving_function
        from maghand.net.weights import WeightsError, assign, build_models, checkpoint_lookup, weights_lookup

        try:
            if source == "keras":
                self._models = self._keras_files()
            else:
                self._models = build_models(self.metadata)
                if source == "savedmodel":
                    lookup = checkpoint_lookup(self.run_dir / "savedmodel" / "variables" / "variables")
                else:
                    lookup = weights_lookup(self.run_dir / source)
                assign(self._models, lookup, self.run_dir / source)
        except WeightsError as err:
            raise ModelError(str(err)) from None
        return serving_function(*self._models)  # the function holds only weak references to the models' variables

    def _keras_files(self) -> tuple[Any, Any]:
        """(palm, fingers) from the run's .keras files (verified: maghand.net.run.Run.weights_source), loaded in
        Keras' safe mode."""
        import keras

        import maghand.net.layers  # noqa: F401  (registers the only custom classes a safe load may build)

        models = []
        for name in ("palm.keras", "fingers.keras"):
            try:
                model = keras.saving.load_model(self.run_dir / name, safe_mode=True, compile=False)
            except Exception as err:  # noqa: BLE001 - any failure to rebuild the file is the file's fault
                raise ModelError(f"{self.run_dir / name}: cannot be loaded in safe mode ({err})") from None
            if tuple(model.input.shape[1:]) != self.window_shape:
                raise ModelError(
                    f"{self.run_dir / name}: input shape {tuple(model.input.shape[1:])} does not match "
                    f"metadata.json's input_shape {list(self.window_shape)}"
                )
            models.append(model)
        return tuple(models)

    @property
    def keras_models(self) -> tuple[Any, Any]:
        """(palm, fingers) Keras models behind the serving function (the safe loading path only)."""
        if not hasattr(self, "_models"):
            raise ModelError(f"{self.run_dir}: served from its SavedModel graph (trusted); no Keras models to give")
        return self._models

    def _check_outputs(self) -> None:
        """One call on a zero window: the outputs must be the contract's (names and sizes)."""
        check_outputs(self._serve(np.zeros((1, *self.window_shape), dtype=np.float32)), self.run_dir)

    @property
    def serve(self):
        """float32 tensor (batch, 6, M, 32) V -> dict of the three named output tensors."""
        return self._serve

    def predict_parts(self, voltage_windows: np.ndarray, batch_size: int = 1024) -> dict[str, np.ndarray]:
        """The named outputs for windows (N, 6, M, 32) V."""
        x = np.asarray(voltage_windows, dtype=np.float32)
        if x.shape[1:] != self.window_shape:
            raise ValueError(f"voltage windows must be (N, {', '.join(map(str, self.window_shape))}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("voltage windows contain NaN or infinite values")
        parts = [self._serve(x[i : i + batch_size]) for i in range(0, len(x), batch_size)]
        return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}

    def predict(self, voltage_windows: np.ndarray) -> np.ndarray:
        """Pose vectors (N, 32): palm position m, quaternion xyzw, 25 finger angles in degrees."""
        return pose_vector(self.predict_parts(voltage_windows))


def load(run_dir: str | Path | Run, trust_model: bool = False) -> PoseEstimator:
    """Load an exported run (``models/<run>/``, or one opened: maghand.net.run.open_run) for prediction (safe by
    default: see the module docstring)."""
    return PoseEstimator(run_dir, trust_model)
