"""The model's architecture against the paper, its in-graph preprocessing, and its export."""

import json
import os
import subprocess
import sys

import keras
import numpy as np
import pytest

from maghand.config import load_config
from maghand.io.recording import history_windows
from maghand.net.model import build_network, flops_per_window


@pytest.fixture(scope="module")
def config():
    return load_config()


def cnn_layers(model):
    cnn = next(layer for layer in model.layers if isinstance(layer, keras.Model))
    return [layer for layer in cnn.layers if not isinstance(layer, keras.layers.InputLayer)]


@pytest.mark.parametrize("n_outputs", [7, 25])
def test_architecture_matches_paper(config, n_outputs):
    model = build_network(config["model"], n_outputs, 7, 5, "net")
    layers = cnn_layers(model)
    kinds = [type(layer).__name__ for layer in layers]
    assert kinds == ["Conv2D", "AveragePooling2D", "Conv2D", "MaxPooling2D", "Conv2D", "Conv2D", "Flatten"]
    convs = [layer for layer in layers if isinstance(layer, keras.layers.Conv2D)]
    assert [c.filters for c in convs] == [224, 448, 896, 448]
    assert all(c.kernel_size == (2, 2) and c.padding == "same" for c in convs)
    assert all(c.activation.__name__ == "relu" for c in convs)
    dense = [layer for layer in model.layers if isinstance(layer, keras.layers.Dense)]
    assert len(dense) == 3 and dense[-1].units == n_outputs
    assert model.input.shape[1:] == (6, 7, 32) and model.output.shape[1:] == (n_outputs,)
    # CNN features of the current frame + the 5 previous frames' 7 x 32 values
    concat = model.get_layer("features_and_history")
    assert concat.output.shape[-1] == 2 * 2 * 448 + 5 * 7 * 32
    # FLOPs by hand (2 per multiply-add): 2x2 'same' convolutions on the 6 x 6 coil grid with 7 marker channels,
    # average pooling to 3 x 3, max pooling ('same') to 2 x 2, then the dense layers on 2*2*448 + 5*7*32 inputs.
    macs = (
        36 * 4 * 7 * 224
        + 9 * 4 * 224 * 448
        + 4 * 4 * 448 * 896
        + 4 * 4 * 896 * 448
        + (2 * 2 * 448 + 5 * 7 * 32) * 512
        + 512 * 256
        + 256 * n_outputs
    )
    assert flops_per_window(model) == 2 * macs


def test_shared_cnn_alternative_builds(config):
    model = build_network({**config["model"], "temporal": "shared_cnn"}, 7, 7, 5, "net")
    assert model.get_layer("shared_cnn").output.shape[1] == 6
    with pytest.raises(ValueError, match="temporal"):
        build_network({**config["model"], "temporal": "lstm"}, 7, 7, 5, "net")


def test_each_layer_computes_in_keras_what_it_computes_on_the_numpy_stand_in():
    """tests/test_layers_parts.py checks the layers' values against numpy without TensorFlow, on a stand-in
    keras; here each layer in Keras itself, with the same statistics and weights, gives the same values."""
    from maghand.net import layers as in_keras
    from tests.test_layers_parts import numpy_layers

    on_numpy = numpy_layers()
    rng = np.random.default_rng(5)
    window = (rng.normal(size=(2, 4, 3, 32)) * 1e-3).astype("float32")
    mean, std = rng.normal(size=(3, 32)) * 1e-4, rng.uniform(1e-4, 1e-3, (3, 32))
    low, high = rng.normal(size=5), rng.normal(size=5) + 3.0
    kernel, bias = rng.normal(size=(3, 3, 3, 4)), rng.normal(size=4)
    cases = {
        "Standardize": (lambda m: m.Standardize(3), lambda layer: layer.set_statistics(mean, std), window),
        "SplitHistory": (lambda m: m.SplitHistory(), None, window),
        "CoilGrid": (lambda m: m.CoilGrid(), None, window),
        "MarkerGrids": (lambda m: m.MarkerGrids(), None, window[:, 0]),
        "Denormalize": (
            lambda m: m.Denormalize(5),
            lambda layer: layer.set_range(low, high),
            rng.uniform(-1, 1, (4, 5)),
        ),
        "MarkerNormalize": (
            lambda m: m.MarkerNormalize(3, floor_v=1e-6),
            lambda layer: layer.set_statistics(np.log(std[:, 0]), [0.5, 1.0, 2.0]),
            window,
        ),
        "PalmOutput": (
            lambda m: m.PalmOutput(),
            lambda layer: layer.set_range(low[:3], high[:3]),
            rng.normal(size=(6, 9)),
        ),
        "PatchConv2D": (
            lambda m: m.PatchConv2D(4, 3, activation="relu"),
            lambda layer: (layer.kernel.assign(kernel), layer.bias.assign(bias)),
            rng.normal(size=(2, 6, 6, 3)),
        ),
    }
    for name, (make, prepare, x) in cases.items():
        x = np.asarray(x, "float32")
        outputs = []
        for module in (in_keras, on_numpy):
            layer = make(module)
            layer(x)  # built
            if prepare is not None:
                prepare(layer)
            outputs.append(layer(x))
        keras_out, numpy_out = (out if isinstance(out, tuple) else (out,) for out in outputs)
        for a, b in zip(keras_out, numpy_out, strict=True):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-6, err_msg=name)
    sixd = rng.normal(size=(50, 6)).astype("float32")
    np.testing.assert_allclose(
        np.asarray(in_keras.sixd_to_quaternion(sixd)), on_numpy.sixd_to_quaternion(sixd), atol=1e-5
    )


# ---- the exported run (one --quick training shared by these tests) ----------------


@pytest.mark.slow
def test_quick_training_lowers_both_losses(quick_run):
    history = quick_run["history"]
    for part in ("palm", "fingers"):
        train = history[f"{part}_train_loss"].to_numpy()
        assert train[-1] < 0.75 * train[0], part
        assert np.isfinite(history[f"{part}_test_loss"]).all()


@pytest.mark.slow
def test_keras_files_load_in_safe_mode_and_match_savedmodel(quick_run):
    """Same raw volts in, same poses out, within 1e-5 in the network's own units (Eq. 2, [-1, 1]).

    The SavedModel endpoint is XLA-compiled; float32 reassociation moves outputs by ~1e-6 of their
    training range (a few 1e-5 degrees on angles of tens of degrees), so the tolerance is 1e-5 of
    each output's half-range, taken from the model's own Denormalize layer.
    """
    import tensorflow as tf

    run = quick_run["model_dir"]
    palm = keras.saving.load_model(run / "palm.keras", safe_mode=True)
    fingers = keras.saving.load_model(run / "fingers.keras", safe_mode=True)
    windows = history_windows(quick_run["eval"].voltages)[:64]
    loaded = tf.saved_model.load(str(run / "savedmodel"))  # keep a reference: its variables die with it
    saved = loaded.serve(windows)

    def half_range(model):
        return 0.5 * np.asarray(model.get_layer("denormalize").span)

    fingers_out = fingers.predict(windows, verbose=0)
    assert np.all(np.abs(saved["finger_angles"].numpy() - fingers_out) <= 1e-5 * half_range(fingers))
    palm_out = palm.predict(windows, verbose=0)
    assert np.all(np.abs(saved["palm_position"].numpy() - palm_out[:, :3]) <= 1e-5 * half_range(palm)[:3])
    q = palm_out[:, 3:7] / np.linalg.norm(palm_out[:, 3:7], axis=1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)
    np.testing.assert_allclose(saved["palm_quaternion"].numpy(), q, atol=1e-5)


@pytest.mark.slow
def test_savedmodel_runs_without_maghand(quick_run, tmp_path):
    script = tmp_path / "consumer.py"
    script.write_text(
        "import json, sys\n"
        "import numpy as np, tensorflow as tf\n"
        "m = tf.saved_model.load(sys.argv[1])\n"
        "out = m.serve(tf.constant(np.zeros((2, 6, 7, 32), np.float32)))\n"
        "assert 'maghand' not in sys.modules\n"
        "print(json.dumps({k: list(v.shape) for k, v in out.items()}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, str(script), str(quick_run["model_dir"] / "savedmodel")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    shapes = json.loads(result.stdout.strip().splitlines()[-1])
    assert shapes == {"palm_position": [2, 3], "palm_quaternion": [2, 4], "finger_angles": [2, 25]}


@pytest.mark.slow
def test_pose_estimator_api_and_metadata(quick_run):
    from maghand.net.estimator import load

    est = load(quick_run["model_dir"])
    windows = history_windows(quick_run["eval"].voltages)[:10]
    pose = est.predict(windows)
    assert pose.shape == (10, 32)
    np.testing.assert_allclose(np.linalg.norm(pose[:, 3:7], axis=1), 1, atol=1e-5)
    meta = est.metadata
    assert meta["input_shape"] == [6, 7, 32] and len(meta["pose_names"]) == 32
    assert len(meta["marker_frequencies_hz"]) == 7 and meta["training_data"]["fingerprint_sha256"]
    with pytest.raises(ValueError, match="NaN"):
        est.predict(np.full((1, 6, 7, 32), np.nan))
    with pytest.raises(ValueError, match="voltage windows must be"):
        est.predict(np.zeros((1, 6, 6, 32)))


@pytest.mark.parametrize("kernel", [2, 3])
def test_matmul_convolution_equals_keras_conv2d(kernel):
    """PatchConv2D (the bfloat16 training path) against Keras' own Conv2D with the same weights, 'same' padding."""
    from maghand.net.layers import PatchConv2D

    x = np.random.default_rng(0).normal(size=(5, 6, 6, 7)).astype("float32")
    reference = keras.layers.Conv2D(11, kernel, padding="same", activation="relu")
    patch = PatchConv2D(11, kernel, activation="relu")
    reference(x), patch(x)
    patch.set_weights(reference.get_weights())
    np.testing.assert_allclose(patch(x), reference(x), rtol=1e-5, atol=1e-5)


def test_a_bf16_matmul_network_is_saved_as_its_float32_conv2d_twin(config):
    from maghand.net.model import float32_twin

    cfg = {**config["model"], "conv": "matmul", "conv_filters": [8, 16, 16, 8], "dense_units": [16, 8]}
    keras.mixed_precision.set_global_policy("mixed_bfloat16")
    try:
        trained = build_network(cfg, 7, 7, 5, "net")
    finally:
        keras.mixed_precision.set_global_policy("float32")
    twin = float32_twin(trained, cfg, 7, 7, 5, "net")
    assert all(layer.dtype_policy.name == "float32" for layer in twin.layers)
    assert not any(type(layer).__name__ == "PatchConv2D" for layer in twin.get_layer("net_cnn").layers)
    x = np.random.default_rng(1).normal(size=(4, 6, 7, 32)).astype("float32")
    # bfloat16 keeps 8 bits of mantissa: the twin computes the same function, in float32.
    np.testing.assert_allclose(twin(x), trained(x), rtol=0.05, atol=0.05)
