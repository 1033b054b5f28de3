"""Small serializable Keras layers that put maghand's pre- and post-processing into the graph.

Registered with ``keras.saving.register_keras_serializable`` so the ``.keras``
files load in safe mode (no Lambda layers). Fixed statistics are stored as
non-trainable weights, so they travel inside the model files.
"""

from __future__ import annotations

import keras
import numpy as np
from keras import ops

from maghand.layout import COIL_CELLS, GRID_SIZE, N_COILS

PACKAGE = "maghand"


@keras.saving.register_keras_serializable(package=PACKAGE)
class Standardize(keras.layers.Layer):
    """(x - mean) / std over the trailing (M, 32) axes; mean and std in V, fitted outside."""

    def __init__(self, n_markers: int, **kwargs):
        super().__init__(**kwargs)
        self.n_markers = n_markers
        self.mean = self.add_weight(shape=(n_markers, N_COILS), initializer="zeros", trainable=False, name="mean")
        self.std = self.add_weight(shape=(n_markers, N_COILS), initializer="ones", trainable=False, name="std")

    def set_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean.assign(np.asarray(mean, dtype="float32"))
        self.std.assign(np.asarray(std, dtype="float32"))

    def call(self, x):
        return (x - self.mean) / self.std

    def get_config(self):
        return {**super().get_config(), "n_markers": self.n_markers}


@keras.saving.register_keras_serializable(package=PACKAGE)
class SplitHistory(keras.layers.Layer):
    """(B, T, M, 32) -> current frame (B, M, 32) and the T - 1 earlier frames flattened (B, (T-1) * M * 32)."""

    def call(self, x):
        current = x[:, -1]
        frames, markers, coils = x.shape[1:]
        history = ops.reshape(x[:, :-1], (-1, (frames - 1) * markers * coils))
        return current, history


@keras.saving.register_keras_serializable(package=PACKAGE)
class CoilGrid(keras.layers.Layer):
    """(..., M, 32) coil values -> (..., 6, 6, M) channels-last grid, zeros in the four corners."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        index = np.full(GRID_SIZE * GRID_SIZE, N_COILS)  # corners point at an appended zero
        index[COIL_CELLS[:, 0] * GRID_SIZE + COIL_CELLS[:, 1]] = np.arange(N_COILS)
        self._index = index

    def call(self, x):
        padded = ops.concatenate([x, ops.zeros_like(x[..., :1])], axis=-1)
        grid = ops.take(padded, self._index, axis=-1)
        shape = ops.shape(x)
        grid = ops.reshape(grid, (*shape[:-1], GRID_SIZE, GRID_SIZE))
        rank = len(x.shape)
        perm = list(range(rank - 2)) + [rank - 1, rank, rank - 2]  # (..., M, 6, 6) -> (..., 6, 6, M)
        return ops.transpose(grid, perm)


@keras.saving.register_keras_serializable(package=PACKAGE)
class Denormalize(keras.layers.Layer):
    """Inverse of Eq. 2: y = (y' + 1) / 2 * (high - low) + low, unclamped; low/high in the outputs' units."""

    def __init__(self, n_outputs: int, **kwargs):
        super().__init__(**kwargs)
        self.n_outputs = n_outputs
        self.low = self.add_weight(shape=(n_outputs,), initializer="zeros", trainable=False, name="low")
        self.span = self.add_weight(shape=(n_outputs,), initializer="ones", trainable=False, name="span")

    def set_range(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low.assign(np.asarray(low, dtype="float32"))
        self.span.assign(np.asarray(high, dtype="float32") - np.asarray(low, dtype="float32"))

    def call(self, x):
        return (x + 1.0) * 0.5 * self.span + self.low

    def get_config(self):
        return {**super().get_config(), "n_outputs": self.n_outputs}
