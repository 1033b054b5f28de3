"""The network's own layers (``maghand.net.layers``) against numpy, scipy and the array layout, computed apart.

TensorFlow is not loaded here: the module is loaded a second time with ``keras`` stood in by a small module
whose ops are numpy's and whose ``Layer`` keeps its weights as arrays (:func:`numpy_layers`). That keeps these
tests fast and lets a mutation tool that forks one process per mutant run them (TensorFlow's thread pools,
made before a fork, leave the child waiting). ``tests/test_model.py`` ties the stand-in to Keras itself: every
layer gives the same values both ways.
"""

from __future__ import annotations

import importlib.util
import sys
import types

import numpy as np
import pytest
from scipy.signal import correlate2d
from scipy.spatial.transform import Rotation

from maghand.layout import COIL_CELLS, GRID_SIZE, N_COILS

#: keras.ops by their numpy namesakes (the same signatures for what the layers call).
_OPS = ("sqrt", "mean", "square", "log", "concatenate", "zeros_like", "take", "shape", "reshape", "transpose", "stack",
        "sum", "where", "maximum", "pad", "matmul")  # fmt: skip


class Weight(np.ndarray):
    """A layer weight: an array with Keras' ``assign``, its ``name`` and whether it is ``trainable``."""

    def assign(self, value) -> None:
        self[...] = value


def _reshape(x, newshape):
    """keras.ops.reshape: numpy's, but like Keras it refuses a negative size other than one -1 (numpy takes any
    negative size as the unknown one)."""
    if any(n < -1 for n in newshape) or list(newshape).count(-1) > 1:
        raise ValueError(f"each dimension must be non-negative or a single -1, got {newshape}")
    return np.reshape(x, newshape)


def _stand_in_keras() -> types.ModuleType:
    keras = types.ModuleType("keras")
    keras.ops = types.SimpleNamespace(**{name: getattr(np, name) for name in _OPS})
    keras.ops.reshape = _reshape
    rng = np.random.default_rng(0)
    initial = {"zeros": np.zeros, "ones": np.ones, "glorot_uniform": lambda shape: rng.uniform(-0.5, 0.5, shape)}

    class Layer:
        def __init__(self, name=None, **kwargs):
            self.name, self.built, self.weights = name, False, []

        def add_weight(self, shape, initializer, trainable=True, name=None):
            weight = np.asarray(initial[initializer](shape), np.float32).view(Weight)
            weight.name, weight.trainable = name, trainable
            self.weights.append(weight)
            return weight

        def __call__(self, x):
            if not self.built and hasattr(self, "build"):
                self.build(np.shape(x))
            self.built = True
            return self.call(x)

        def get_config(self):
            return {"name": self.name}

    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    keras.layers = types.SimpleNamespace(Layer=Layer)
    keras.saving = types.SimpleNamespace(register_keras_serializable=lambda package: lambda cls: cls)
    keras.activations = types.SimpleNamespace(
        get=lambda name: {None: lambda x: x, "relu": relu}[name],
        serialize=lambda f: "relu" if f is relu else "linear",
    )
    return keras


def numpy_layers() -> types.ModuleType:
    """``maghand.net.layers`` loaded anew over the stand-in keras (sys.modules is left as it was)."""
    origin = importlib.util.find_spec("maghand.net.layers").origin
    spec = importlib.util.spec_from_file_location("maghand.net.layers", origin)
    module = importlib.util.module_from_spec(spec)
    saved = sys.modules.get("keras")
    sys.modules["keras"] = _stand_in_keras()
    try:
        spec.loader.exec_module(module)
    finally:
        if saved is None:
            del sys.modules["keras"]
        else:
            sys.modules["keras"] = saved
    return module


@pytest.fixture(scope="module")
def layers():
    return numpy_layers()


RNG = np.random.default_rng(39)


def test_standardize_is_each_channels_offset_over_its_scale(layers):
    mean, std = RNG.normal(size=(3, N_COILS)), RNG.uniform(0.5, 2.0, (3, N_COILS))
    x = RNG.normal(size=(2, 5, 3, N_COILS)).astype(np.float32)
    layer = layers.Standardize(3, name="standardize")
    np.testing.assert_array_equal(layer(x), x)  # before its statistics: zero mean, unit scale
    layer.set_statistics(mean, std)
    np.testing.assert_allclose(layer(x), (x - mean) / std, rtol=1e-5, atol=1e-6)
    assert layer.mean.dtype == layer.std.dtype == np.float32 and layer.mean.shape == (3, N_COILS)
    assert layer.get_config() == {"name": "standardize", "n_markers": 3}


def test_split_history_is_the_last_frame_and_the_earlier_ones_in_time_order(layers):
    x = RNG.normal(size=(2, 4, 3, N_COILS))
    current, history = layers.SplitHistory()(x)
    np.testing.assert_array_equal(current, x[:, 3])
    assert history.shape == (2, 3 * 3 * N_COILS)
    for t, m, c in ((0, 0, 0), (1, 2, 5), (2, 1, 31), (2, 2, 31)):
        np.testing.assert_array_equal(history[:, (t * 3 + m) * N_COILS + c], x[:, t, m, c])


def test_the_coil_grid_puts_each_coil_in_its_cell_and_zeros_in_the_four_corners(layers):
    x = RNG.normal(size=(2, 3, N_COILS)) + 5.0  # no value is zero
    grid = layers.CoilGrid()(x)
    assert grid.shape == (2, GRID_SIZE, GRID_SIZE, 3)
    for coil, (row, column) in enumerate(COIL_CELLS):
        np.testing.assert_array_equal(grid[:, row, column, :], x[:, :, coil])
    empty = np.ones((GRID_SIZE, GRID_SIZE), bool)
    empty[COIL_CELLS[:, 0], COIL_CELLS[:, 1]] = False
    assert empty.sum() == GRID_SIZE**2 - N_COILS == 4 and all(empty[r, c] for r in (0, 5) for c in (0, 5))
    assert np.all(grid[:, empty, :] == 0.0)
    grids = layers.MarkerGrids()(x)  # one single-channel grid per marker, the marker axis in front
    assert grids.shape == (2, 3, GRID_SIZE, GRID_SIZE, 1)
    for marker in range(3):
        np.testing.assert_array_equal(grids[:, marker, :, :, 0], grid[..., marker])
    window = layers.CoilGrid()(x[None])  # a leading time axis too: (B, T, M, 32) -> (B, T, 6, 6, M)
    np.testing.assert_array_equal(window[0], grid)


def test_denormalize_maps_minus_one_and_one_to_the_range_and_is_affine_between(layers):
    low, high = np.array([-2.0, 0.0, 10.0]), np.array([2.0, 1.0, 30.0])
    layer = layers.Denormalize(3, name="denormalize")
    np.testing.assert_allclose(layer(np.array([[-1.0, 0.0, 1.0]])), [[0.0, 0.5, 1.0]])  # before its range: 0..1
    layer.set_range(low, high)
    y = layer(np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.5, -0.5], [3.0, -3.0, 0.0]]))
    np.testing.assert_allclose(y, [low, high, [0.0, 0.75, 15.0], [-2.0 + 2.0 * 4.0, 0.0 - 1.0, 20.0]], rtol=1e-6)
    assert layer.get_config() == {"name": "denormalize", "n_outputs": 3}


def test_the_marker_normalisation_is_a_unit_rms_pattern_and_a_standardised_log_rms(layers):
    x = RNG.normal(size=(2, 3, 4, N_COILS)) * 1e-3
    layer = layers.MarkerNormalize(4, floor_v=1e-9, name="marker_normalize")
    log_mean, log_std = RNG.normal(-7.0, 1.0, 4), RNG.uniform(0.5, 2.0, 4)
    layer.set_statistics(log_mean, log_std)
    pattern, scale = layer(x)
    rms = np.sqrt(np.mean(x**2, axis=-1))
    np.testing.assert_allclose(np.sqrt(np.mean(pattern**2, axis=-1)), 1.0, rtol=1e-6)
    np.testing.assert_allclose(pattern * rms[..., None], x, rtol=1e-6, atol=1e-15)
    np.testing.assert_allclose(scale, (np.log(rms) - log_mean) / log_std, rtol=1e-5)
    gains = np.array([1.0, 0.5, 2.0, 1.1])  # a marker's gain moves its log-scale by ln g / std, not its pattern
    pattern_g, scale_g = layer(x * gains[:, None])
    np.testing.assert_allclose(pattern_g, pattern, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(scale_g - scale, np.broadcast_to(np.log(gains) / log_std, scale.shape), atol=1e-5)
    assert layer.get_config() == {"name": "marker_normalize", "n_markers": 4, "floor_v": 1e-9}


def test_the_floor_keeps_an_absent_marker_finite_and_counts_in_quadrature(layers):
    layer = layers.MarkerNormalize(2, floor_v=3e-7)
    x = np.zeros((1, 1, 2, N_COILS))
    x[..., 1, :] = 4e-7  # rms 4e-7 with the floor 3e-7 in quadrature: 5e-7
    pattern, scale = layer(x)
    np.testing.assert_array_equal(pattern[..., 0, :], 0.0)
    np.testing.assert_allclose(scale[0, 0], [np.log(3e-7), np.log(5e-7)], rtol=1e-9)
    np.testing.assert_allclose(pattern[..., 1, :], 0.8, rtol=1e-9)
    assert layers.MarkerNormalize(2).floor_v == 1e-7


def _columns(rotations: Rotation, rng: np.random.Generator) -> np.ndarray:
    """The 6-D representation of ``rotations`` as a network may give it: its first two columns, each of any
    length, the second leaning toward the first."""
    matrix = rotations.as_matrix()
    n = len(rotations)
    a = matrix[:, :, 0] * rng.uniform(0.3, 3.0, (n, 1))
    b = matrix[:, :, 1] * rng.uniform(0.3, 3.0, (n, 1)) + a * rng.uniform(-0.8, 0.8, (n, 1))
    return np.concatenate([a, b], axis=1)


def _canonical(quat: np.ndarray) -> np.ndarray:
    return np.where(quat[:, 3:4] < 0, -quat, quat)


def test_the_six_d_output_is_scipys_rotation_for_every_largest_diagonal_term(layers):
    """Shepperd's four branches: turns near the identity (the trace largest) and near half turns about x, y and
    z (that axis' diagonal term largest), and random ones; each quaternion scipy's, w >= 0, unit length."""
    half_turns = [Rotation.from_rotvec(np.array(axis) * np.radians(170.0)) for axis in np.eye(3)]
    rotations = Rotation.concatenate(
        [Rotation.from_rotvec(RNG.normal(size=(20, 3)) * 0.2), *half_turns, Rotation.random(200, random_state=1)]
    )
    diagonal = rotations.as_matrix()[:, [0, 1, 2], [0, 1, 2]]
    trace = diagonal.sum(axis=1)
    assert {0, 1, 2, 3} <= set(np.argmax(np.column_stack([trace, diagonal]), axis=1))
    quat = layers.sixd_to_quaternion(_columns(rotations, RNG))
    np.testing.assert_allclose(quat, _canonical(rotations.as_quat()), atol=1e-9)
    assert np.all(quat[:, 3] >= 0)
    # exact turns about an axis, where the other candidates are exactly zero: small ones (the trace's) and half
    # turns (that axis' diagonal term's); a half turn's w is 0, so q and -q are both right
    exact = Rotation.from_rotvec(np.concatenate([np.eye(3) * 0.3, np.eye(3) * np.pi]))
    quat = layers.sixd_to_quaternion(_columns(exact, RNG))
    assert np.isfinite(quat).all()
    np.testing.assert_allclose(np.abs(np.sum(quat * exact.as_quat(), axis=1)), 1.0, atol=1e-12)


def test_the_palm_output_is_the_denormalised_position_and_the_rotations_quaternion(layers):
    layer = layers.PalmOutput()
    low, high = np.array([-0.1, -0.05, 0.02]), np.array([0.1, 0.15, 0.12])
    layer.set_range(low, high)
    rotations = Rotation.random(5, random_state=2)
    position = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.5, -0.5, 0.2], [-0.2, 0.9, 1.0]])
    y = layer(np.concatenate([position, _columns(rotations, RNG)], axis=1))
    assert y.shape == (5, 7)
    np.testing.assert_allclose(y[:, :3], low + (position + 1.0) / 2.0 * (high - low), rtol=1e-6)
    np.testing.assert_allclose(y[:, 3:], _canonical(rotations.as_quat()), atol=1e-6)


@pytest.mark.parametrize("kernel", [1, 2, 3, 4])
def test_the_patch_convolution_is_a_same_padded_correlation_the_even_kernels_extra_after(layers, kernel):
    x = RNG.normal(size=(2, 5, 7, 3))  # not square: height and width apart
    layer = layers.PatchConv2D(4, kernel, activation="relu", name="conv")
    out = layer(x)  # built at its first call: a kernel (k, k, 3, 4) and a bias (4,)
    assert layer.kernel.shape == (kernel, kernel, 3, 4) and layer.bias.shape == (4,)
    layer.kernel.assign(RNG.normal(size=layer.kernel.shape))
    layer.bias.assign([0.1, -0.2, 0.3, 0.0])
    out = layer(x)
    before = (kernel - 1) // 2
    padded = np.pad(x, [(0, 0), (before, kernel - 1 - before), (before, kernel - 1 - before), (0, 0)])
    expected = np.zeros((2, 5, 7, 4))
    for b in range(2):
        for f in range(4):
            expected[b, :, :, f] = sum(
                correlate2d(padded[b, :, :, c], layer.kernel[:, :, c, f], mode="valid") for c in range(3)
            )
    expected += layer.bias
    np.testing.assert_allclose(out, np.maximum(expected, 0.0), rtol=1e-5, atol=1e-5)
    assert np.any(expected < 0)  # the activation had something to do
    linear = layers.PatchConv2D(4, kernel)
    linear(x)
    linear.kernel.assign(layer.kernel)
    linear.bias.assign(layer.bias)
    np.testing.assert_allclose(linear(x), expected, rtol=1e-5, atol=1e-5)
    assert layer.get_config() == {"name": "conv", "filters": 4, "kernel_size": kernel, "activation": "relu"}


def test_fixed_statistics_are_untrained_weights_under_the_names_the_weights_files_use(layers):
    """The statistics and ranges are non-trainable (training must not move them) and named as weights.h5 and the
    .keras files place them (maghand.net.weights: ``<part>/_operations/<i>/<name>``); the convolution's own
    weights are trainable."""
    expected = {
        layers.Standardize(3): [("mean", (3, N_COILS)), ("std", (3, N_COILS))],
        layers.Denormalize(5): [("low", (5,)), ("span", (5,))],
        layers.MarkerNormalize(4): [("log_mean", (4,)), ("log_std", (4,))],
        layers.PalmOutput(): [("low", (3,)), ("span", (3,))],
    }
    for layer, weights in expected.items():
        assert [(w.name, w.shape) for w in layer.weights] == weights, type(layer).__name__
        assert all(w.trainable is False for w in layer.weights), type(layer).__name__
    conv = layers.PatchConv2D(4, 3)
    conv(np.zeros((1, 6, 6, 2)))
    assert [(w.name, w.shape, w.trainable) for w in conv.weights] == [
        ("kernel", (3, 3, 2, 4), True),
        ("bias", (4,), True),
    ]


def test_a_six_d_output_with_a_zero_column_is_a_finite_unit_quaternion(layers):
    """A network may give a column of zeros (an untrained one does): the 1e-12 under the square roots keeps the
    frame finite instead of NaN; the quaternion is still of unit length with w >= 0."""
    sixd = np.array([[0.0, 0.0, 0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0] * 6])
    quat = layers.sixd_to_quaternion(sixd)
    assert np.isfinite(quat).all()
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0)
    assert np.all(quat[:, 3] >= 0)
