"""weights.h5 read as data (maghand.net.weights.weights_lookup) without Keras: each array by its place, None for
a place the file does not hold, and each refusal naming what is wrong (another format, an index that is not a
map of places to digests, an index naming an array the file lacks). Small files written here with h5py."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from maghand.net.weights import WEIGHTS_FORMAT, WeightsError, weights_lookup


def weights_file(path: Path, index: object, arrays: dict[str, np.ndarray], fmt: object = WEIGHTS_FORMAT) -> Path:
    with h5py.File(path, "w") as f:
        f.attrs["format"] = fmt
        f.attrs["index"] = json.dumps(index)
        for digest, value in arrays.items():
            f[f"arrays/{digest}"] = value
    return path


def test_each_place_reads_its_array_and_a_shared_one_is_read_once(tmp_path):
    trunk, head = np.arange(6.0).reshape(2, 3), np.array([7.0])
    index = {"palm/_operations/0/kernel": "aa", "fingers/_operations/0/kernel": "aa", "palm/_operations/1/bias": "bb"}
    lookup = weights_lookup(weights_file(tmp_path / "w.h5", index, {"aa": trunk, "bb": head}))
    np.testing.assert_array_equal(lookup("palm/_operations/0/kernel"), trunk)
    np.testing.assert_array_equal(lookup("fingers/_operations/0/kernel"), trunk)
    np.testing.assert_array_equal(lookup("palm/_operations/1/bias"), head)
    assert lookup("fingers/_operations/9/bias") is None


@pytest.mark.parametrize(
    "index, fmt, words",
    [
        ({"p": "aa"}, 2, "weights format 2, expected 1"),  # h5py reads it back as np.int64(2): named as 2
        ({"p": "aa"}, 2.5, "weights format 2.5, expected 1"),
        ({"p": "aa"}, "1", "weights format '1', expected 1"),
        (["aa"], WEIGHTS_FORMAT, "its index is not a map of places to arrays"),
        ({"p": 3}, WEIGHTS_FORMAT, "its index is not a map of places to arrays"),
        ({"p": "aa", "q": "cc"}, WEIGHTS_FORMAT, "the index names arrays/cc, which is not an array of the file"),
    ],
)
def test_a_file_that_is_not_a_weights_file_of_this_format_is_named(tmp_path, index, fmt, words):
    path = weights_file(tmp_path / "w.h5", index, {"aa": np.zeros(2)}, fmt)
    with pytest.raises(WeightsError, match=words):
        weights_lookup(path)


def test_an_index_that_is_not_json_or_absent_is_a_damaged_file(tmp_path):
    path = weights_file(tmp_path / "w.h5", {}, {"aa": np.zeros(2)})
    with h5py.File(path, "a") as f:
        f.attrs["index"] = "{not json"
    with pytest.raises(WeightsError, match="weights file is damaged"):
        weights_lookup(path)
    with h5py.File(path, "a") as f:
        del f.attrs["index"]
    with pytest.raises(WeightsError, match="weights file is damaged"):
        weights_lookup(path)


def test_write_weights_stores_each_distinct_array_once_under_its_digest(tmp_path):
    """Two tiny networks sharing a layer: every weight's place maps to the SHA-256 of its dtype, shape and bytes
    (computed here with hashlib), the shared layer's arrays stored once, the file's format the current one."""
    import hashlib

    import keras

    from maghand.net.weights import write_weights

    shared = keras.layers.Dense(2, name="shared")
    palm = keras.Sequential([keras.Input((3,)), shared])
    fingers = keras.Sequential([keras.Input((3,)), shared, keras.layers.Dense(1, name="head")])
    path = write_weights(palm, fingers, tmp_path / "weights.h5")
    assert path == tmp_path / "weights.h5" and sorted(p.name for p in tmp_path.iterdir()) == ["weights.h5"]

    def digest(value: np.ndarray) -> str:
        return hashlib.sha256(value.dtype.str.encode() + str(value.shape).encode() + value.tobytes()).hexdigest()

    kernel, bias = (np.asarray(w) for w in shared.weights)
    head_kernel, head_bias = (np.asarray(w) for w in fingers.layers[1].weights)
    expected = {
        "palm/_operations/0/kernel": digest(kernel),
        "palm/_operations/0/bias": digest(bias),
        "fingers/_operations/0/kernel": digest(kernel),
        "fingers/_operations/0/bias": digest(bias),
        "fingers/_operations/1/kernel": digest(head_kernel),
        "fingers/_operations/1/bias": digest(head_bias),
    }
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == WEIGHTS_FORMAT
        assert json.loads(f.attrs["index"]) == expected
        assert sorted(f["arrays"]) == sorted(set(expected.values()))
        for value in (kernel, bias, head_kernel, head_bias):
            np.testing.assert_array_equal(f["arrays"][digest(value)][()], value)
    lookup = weights_lookup(path)
    np.testing.assert_array_equal(lookup("fingers/_operations/1/kernel"), head_kernel)


def test_an_array_of_another_shape_is_refused_even_with_as_many_values(tmp_path):
    """assign: a kernel stored (2, 3) for a layer that needs (3, 2) holds six values like the right one, yet is
    another weight (transposed): a WeightsError naming the place and both shapes; the right shape is assigned."""
    import keras

    from maghand.net.weights import assign

    model = keras.Sequential([keras.Input((3,)), keras.layers.Dense(2, name="d")])
    kernel, bias = np.arange(6.0).reshape(3, 2), np.array([0.5, -0.5])
    good = {"palm/_operations/0/kernel": kernel, "palm/_operations/0/bias": bias}
    assign((model,), good.get, "w.h5")
    np.testing.assert_array_equal(model.layers[0].kernel.numpy(), kernel)
    transposed = {**good, "palm/_operations/0/kernel": kernel.T.copy()}
    with pytest.raises(
        WeightsError, match=r"w\.h5: palm/_operations/0/kernel has shape \(2, 3\), the model needs \(3, 2\)"
    ):
        assign((model,), transposed.get, "w.h5")


# ---- places, write_weights and assign without TensorFlow: keras.Model stood in ---------------------------------


def stand_in_weight(name: str, value):
    """A layer's weight as places(), write_weights and assign use it: an array with a name and Keras' assign (the
    layers' stand-in weight, tests/test_layers_parts.py)."""
    from tests.test_layers_parts import Weight

    weight = np.array(value).view(Weight)
    weight.name = name
    return weight


class StandInModel:
    """keras.Model as places() reads it: its layers, each with its weights (a nested model is a layer too)."""

    def __init__(self, *layers):
        self.layers = list(layers)


def stand_in_layer(*weights):
    from types import SimpleNamespace

    return SimpleNamespace(weights=list(weights))


@pytest.fixture
def stand_in_keras(monkeypatch):
    import sys
    import types

    keras = types.ModuleType("keras")
    keras.Model = StandInModel
    monkeypatch.setitem(sys.modules, "keras", keras)


def sha256_of(value: np.ndarray) -> str:
    import hashlib

    return hashlib.sha256(value.dtype.str.encode() + str(value.shape).encode() + value.tobytes()).hexdigest()


def test_places_walk_nested_models_by_layer_index_and_name_each_weight(stand_in_keras):
    from maghand.net.weights import places

    kernel, bias, inner, gamma = (stand_in_weight(n, np.zeros(2)) for n in ("kernel", "bias", "kernel", "gamma"))
    model = StandInModel(
        stand_in_layer(kernel, bias), StandInModel(stand_in_layer(inner), stand_in_layer()), stand_in_layer(gamma)
    )
    found = list(places(model, "palm"))
    assert [place for place, _ in found] == [
        "palm/_operations/0/kernel",
        "palm/_operations/0/bias",
        "palm/_operations/1/_operations/0/kernel",
        "palm/_operations/2/gamma",
    ]
    assert [id(w) for _, w in found] == [id(kernel), id(bias), id(inner), id(gamma)]


def test_write_weights_keys_each_array_by_its_dtype_shape_and_bytes(stand_in_keras, tmp_path):
    """Content-addressed: a weight shared by both networks and another one with the same values are one array;
    the same values in another dtype or another shape are others (sha-256 computed here with hashlib)."""
    from maghand.net.weights import write_weights

    shared = stand_in_weight("kernel", np.arange(6.0).reshape(2, 3))
    same_values = stand_in_weight("kernel", np.arange(6.0).reshape(2, 3))
    as_float32 = stand_in_weight("kernel", np.arange(6.0, dtype=np.float32).reshape(2, 3))
    transposed = stand_in_weight("kernel", np.arange(6.0).reshape(3, 2))
    palm = StandInModel(stand_in_layer(shared), stand_in_layer(as_float32))
    fingers = StandInModel(stand_in_layer(shared), stand_in_layer(same_values), stand_in_layer(transposed))
    path = write_weights(palm, fingers, tmp_path / "weights.h5")
    assert path == tmp_path / "weights.h5" and sorted(p.name for p in tmp_path.iterdir()) == ["weights.h5"]
    values = {"shared": np.asarray(shared), "float32": np.asarray(as_float32), "transposed": np.asarray(transposed)}
    digests = {key: sha256_of(value) for key, value in values.items()}
    assert len(set(digests.values())) == 3
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == WEIGHTS_FORMAT
        assert json.loads(f.attrs["index"]) == {
            "palm/_operations/0/kernel": digests["shared"],
            "palm/_operations/1/kernel": digests["float32"],
            "fingers/_operations/0/kernel": digests["shared"],
            "fingers/_operations/1/kernel": digests["shared"],
            "fingers/_operations/2/kernel": digests["transposed"],
        }
        assert sorted(f["arrays"]) == sorted(digests.values())
        for key, value in values.items():
            stored = f["arrays"][digests[key]][()]
            assert stored.dtype == value.dtype and stored.shape == value.shape
            np.testing.assert_array_equal(stored, value)


def test_assign_fills_every_place_of_both_networks_and_names_a_missing_or_misshapen_one(stand_in_keras):
    from maghand.net.weights import assign

    palm = StandInModel(stand_in_layer(stand_in_weight("kernel", np.zeros((3, 2))), stand_in_weight("bias", [0.0])))
    fingers = StandInModel(StandInModel(stand_in_layer(stand_in_weight("gamma", np.zeros(2)))))
    stored = {
        "palm/_operations/0/kernel": np.arange(6.0).reshape(3, 2),
        "palm/_operations/0/bias": np.array([4.0]),
        "fingers/_operations/0/_operations/0/gamma": np.array([1.5, -1.5]),
    }
    assign((palm, fingers), stored.get, "w.h5")
    np.testing.assert_array_equal(palm.layers[0].weights[0], stored["palm/_operations/0/kernel"])
    np.testing.assert_array_equal(palm.layers[0].weights[1], [4.0])
    np.testing.assert_array_equal(fingers.layers[0].layers[0].weights[0], [1.5, -1.5])
    missing = {k: v for k, v in stored.items() if not k.startswith("fingers")}
    with pytest.raises(WeightsError, match=r"^w\.h5: no weight for fingers/_operations/0/_operations/0/gamma "):
        assign((palm, fingers), missing.get, "w.h5")
    transposed = {**stored, "palm/_operations/0/kernel": np.zeros((2, 3))}
    with pytest.raises(WeightsError, match=r"^w\.h5: palm/_operations/0/kernel has shape \(2, 3\), the model needs"):
        assign((palm, fingers), transposed.get, "w.h5")


@pytest.mark.parametrize("kind", ["general", "paper"])
def test_build_models_builds_the_runs_architecture_for_its_window_untrained(monkeypatch, kind):
    """build_models from a run's metadata (maghand.net.generalist and maghand.net.model stood in: they need
    Keras): the generalist's network for M markers and T - 1 frames of history, its physical models over unit
    output ranges (the ranges are weights: assigned with the rest); the paper's two networks, each with its
    part's size and a 0..1 denormalisation."""
    import sys
    import types

    from maghand.net.weights import build_models

    calls = []
    general = types.ModuleType("maghand.net.generalist")
    general.TargetScaling = lambda *ranges: ("scaling", ranges)
    general.build_general_network = lambda model, markers, history: (
        calls.append(("network", model, markers, history)) or "net"
    )
    general.physical_models = lambda network, scaling: calls.append(("physical", network, scaling)) or ("p", "f")
    paper = types.ModuleType("maghand.net.model")
    paper.build_network = lambda model, size, markers, history, part: ("built", model, size, markers, history, part)
    paper.with_denormalization = lambda net, low, high: calls.append(("denorm", net, low, high)) or f"{net[-1]}-model"
    monkeypatch.setitem(sys.modules, "maghand.net.generalist", general)
    monkeypatch.setitem(sys.modules, "maghand.net.model", paper)
    model_cfg = {"architecture": "a"}
    meta = {"config": {"kind": kind, "model": model_cfg}, "input_shape": [6, 7, 32]}
    models = build_models(meta)
    if kind == "general":
        assert models == ("p", "f") and calls[0] == ("network", model_cfg, 7, 5)
        (_, network, (_, ranges)) = calls[1]
        assert network == "net" and [list(r) for r in ranges] == [[0] * 3, [1] * 3, [0] * 25, [1] * 25]
        return
    assert models == ("palm-model", "fingers-model")
    for call, part, size in zip(calls, ("palm", "fingers"), (7, 25)):
        assert call[1] == ("built", model_cfg, size, 7, 5, part)
        np.testing.assert_array_equal(call[2], np.zeros(size))
        np.testing.assert_array_equal(call[3], np.ones(size))


def test_a_checkpoints_array_is_read_under_the_name_or_its_underscored_attribute(monkeypatch, tmp_path):
    """checkpoint_lookup (tensorflow stood in): a place's array from the key path/name/.ATTRIBUTES/VARIABLE_VALUE,
    else path/_name/... (Keras' private attributes), else None; the checkpoint is read from the path given."""
    import sys
    import types

    from maghand.net.weights import checkpoint_lookup

    tensors = {
        "palm/_operations/0/kernel/.ATTRIBUTES/VARIABLE_VALUE": np.ones(2),
        "palm/_operations/1/_bias/.ATTRIBUTES/VARIABLE_VALUE": np.zeros(3),
        "palm/_operations/1/bias/.OTHER/VARIABLE_VALUE": np.full(3, 9.0),
    }
    opened = []

    def load_checkpoint(path):
        opened.append(path)
        return types.SimpleNamespace(has_tensor=tensors.__contains__, get_tensor=tensors.__getitem__)

    tf = types.ModuleType("tensorflow")
    tf.train = types.SimpleNamespace(load_checkpoint=load_checkpoint)
    monkeypatch.setitem(sys.modules, "tensorflow", tf)
    lookup = checkpoint_lookup(tmp_path / "variables" / "variables")
    assert opened == [str(tmp_path / "variables" / "variables")]
    np.testing.assert_array_equal(lookup("palm/_operations/0/kernel"), np.ones(2))
    np.testing.assert_array_equal(lookup("palm/_operations/1/bias"), np.zeros(3))
    assert lookup("palm/_operations/2/kernel") is None and lookup("fingers/_operations/0/kernel") is None
