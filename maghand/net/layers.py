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
class MarkerGrids(CoilGrid):
    """(B, M, 32) coil values -> (B, M, 6, 6, 1): one single-channel grid per marker, for a CNN shared by markers."""

    def call(self, x):
        return super().call(x[..., None, :])  # the marker axis stays in front, one channel per grid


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


@keras.saving.register_keras_serializable(package=PACKAGE)
class MarkerNormalize(keras.layers.Layer):
    """Scale-free input: each marker's 32 coil values divided by their RMS, and the standardized log RMS.

    (B, T, M, 32) V -> patterns (B, T, M, 32), dimensionless with unit RMS,
    and log-scales (B, T, M): (ln rms - mean) / std with mean and std of
    ln(V) fitted outside. The pattern carries where the marker is relative to
    the coils and how it is turned; the scale carries its distance. A marker
    gain error moves only the log-scale, by a constant. ``floor_v`` (V) keeps
    an absent marker (all noise) from being divided by zero.
    """

    def __init__(self, n_markers: int, floor_v: float = 1e-7, **kwargs):
        super().__init__(**kwargs)
        self.n_markers = n_markers
        self.floor_v = floor_v
        self.log_mean = self.add_weight(shape=(n_markers,), initializer="zeros", trainable=False, name="log_mean")
        self.log_std = self.add_weight(shape=(n_markers,), initializer="ones", trainable=False, name="log_std")

    def set_statistics(self, log_mean: np.ndarray, log_std: np.ndarray) -> None:
        self.log_mean.assign(np.asarray(log_mean, dtype="float32"))
        self.log_std.assign(np.asarray(log_std, dtype="float32"))

    def call(self, x):
        rms = ops.sqrt(ops.mean(ops.square(x), axis=-1) + self.floor_v**2)
        pattern = x / rms[..., None]
        scale = (ops.log(rms) - self.log_mean) / self.log_std
        return pattern, scale

    def get_config(self):
        return {**super().get_config(), "n_markers": self.n_markers, "floor_v": self.floor_v}


@keras.saving.register_keras_serializable(package=PACKAGE)
class PalmOutput(keras.layers.Layer):
    """Normalized palm output (B, 9) -> position (m) and unit quaternion xyzw with w >= 0, (B, 7).

    The first 3 values are Eq. 2's normalized position, de-normalized with
    ``low``/``high`` (m). The last 6 are the 6-D rotation representation of
    Zhou et al. (CVPR 2019): the first two columns of the rotation matrix,
    continuous over all rotations (a quaternion hemisphere w >= 0 breaks at
    180 degrees of yaw). Gram-Schmidt makes them an orthonormal frame; the
    matrix becomes a quaternion by the branch-free formula of the largest
    diagonal term (Shepperd's method), selected with ``where``.
    """

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.low = self.add_weight(shape=(3,), initializer="zeros", trainable=False, name="low")
        self.span = self.add_weight(shape=(3,), initializer="ones", trainable=False, name="span")

    def set_range(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low.assign(np.asarray(low, dtype="float32"))
        self.span.assign(np.asarray(high, dtype="float32") - np.asarray(low, dtype="float32"))

    def call(self, x):
        position = (x[:, :3] + 1.0) * 0.5 * self.span + self.low
        return ops.concatenate([position, sixd_to_quaternion(x[:, 3:9])], axis=-1)


def sixd_to_quaternion(sixd):
    """6-D rotation representation (B, 6) = (column 1, column 2) -> unit quaternions (B, 4) xyzw, w >= 0."""
    a, b = sixd[:, :3], sixd[:, 3:6]
    x = a / ops.sqrt(ops.sum(ops.square(a), axis=-1, keepdims=True) + 1e-12)
    b = b - ops.sum(x * b, axis=-1, keepdims=True) * x
    y = b / ops.sqrt(ops.sum(ops.square(b), axis=-1, keepdims=True) + 1e-12)
    # Cross product and first-largest selection written out: ops.cross and ops.argmax lower to TensorFlow ops
    # (Cross, BitwiseAnd) that LiteRT's builtin set lacks; these are the same values.
    z = ops.stack(
        [
            x[:, 1] * y[:, 2] - x[:, 2] * y[:, 1],
            x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2],
            x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0],
        ],
        axis=-1,
    )
    m00, m10, m20 = x[:, 0], x[:, 1], x[:, 2]
    m01, m11, m21 = y[:, 0], y[:, 1], y[:, 2]
    m02, m12, m22 = z[:, 0], z[:, 1], z[:, 2]
    trace = m00 + m11 + m22
    # Four candidate quaternions, each well conditioned where its own diagonal term is the largest.
    cands = [
        ops.stack([m21 - m12, m02 - m20, m10 - m01, 1.0 + trace], axis=-1),
        ops.stack([1.0 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], axis=-1),
        ops.stack([m01 + m10, 1.0 - m00 + m11 - m22, m12 + m21, m02 - m20], axis=-1),
        ops.stack([m02 + m20, m12 + m21, 1.0 - m00 - m11 + m22, m10 - m01], axis=-1),
    ]
    q, best = cands[0], trace
    for k, key in ((1, m00), (2, m11), (3, m22)):
        larger = key > best
        q = ops.where(larger[:, None], cands[k], q)
        best = ops.maximum(best, key)
    q = q / ops.sqrt(ops.sum(ops.square(q), axis=-1, keepdims=True))
    return ops.where(q[:, 3:4] < 0, -q, q)


@keras.saving.register_keras_serializable(package=PACKAGE)
class PatchConv2D(keras.layers.Layer):
    """A stride-1, 'same'-padded 2-D convolution written as one matrix product over its patches (im2col).

    The same weights as ``keras.layers.Conv2D`` (kernel (kh, kw, C_in, C_out), bias) and the same values; written
    out because oneDNN runs bfloat16 matrix products on this CPU's AMX units (4-5x float32) but not these small
    convolutions, so under ``mixed_bfloat16`` the paper network trains several times faster this way
    (benchmarks/bench_train.py --bf16). The padding follows TensorFlow's 'same': the extra row and column of an
    even kernel go after.
    """

    def __init__(self, filters: int, kernel_size: int, activation=None, **kwargs):
        super().__init__(**kwargs)
        self.filters = int(filters)
        self.kernel_size = int(kernel_size)
        self.activation = keras.activations.get(activation)

    def build(self, input_shape):
        k = self.kernel_size
        self.kernel = self.add_weight(
            shape=(k, k, int(input_shape[-1]), self.filters), initializer="glorot_uniform", name="kernel"
        )
        self.bias = self.add_weight(shape=(self.filters,), initializer="zeros", name="bias")

    def call(self, x):
        k = self.kernel_size
        before = (k - 1) // 2
        height, width, channels = x.shape[1], x.shape[2], x.shape[3]
        padded = ops.pad(x, [[0, 0], [before, k - 1 - before], [before, k - 1 - before], [0, 0]])
        patches = ops.concatenate(
            [padded[:, i : i + height, j : j + width, :] for i in range(k) for j in range(k)], axis=-1
        )  # (B, H, W, k*k*C): kernel order
        y = ops.matmul(ops.reshape(patches, (-1, k * k * channels)), ops.reshape(self.kernel, (-1, self.filters)))
        return self.activation(ops.reshape(y, (-1, height, width, self.filters)) + self.bias)

    def get_config(self):
        return {
            **super().get_config(),
            "filters": self.filters,
            "kernel_size": self.kernel_size,
            "activation": keras.activations.serialize(self.activation),
        }
