"""The paper's CNN (Keras 3), and loading an exported run for downstream use.

Architecture (Sugawara et al.; see configs/paper.yaml):
raw window (B, 6, M, 32) V, oldest first -> Standardize (Eq. 1) ->
current frame as a 6x6 grid with M channels -> 4 convolutions with 2x2
kernels and 224, 448, 896, 448 filters, ReLU on every one, average pooling
after the first and max pooling after the second -> flatten; concatenated
with the standardized coil values of the 5 previous frames -> 3 dense layers,
the last one the (linear) output, in Eq. 2's normalized units.

Padding is 'same' for convolutions and pools. The paper does not say; with
2x2 kernels on a 6x6 grid, 'valid' convolutions and two poolings leave no
room for four layers (6 -> 5 -> 2 -> 1 -> 0), 'same' keeps 6 -> 3 -> 2 -> 2.
"""

from __future__ import annotations

import keras
import numpy as np

from maghand.layout import N_COILS
from maghand.net.layers import CoilGrid, Denormalize, PatchConv2D, SplitHistory, Standardize

POOLS = {"average": keras.layers.AveragePooling2D, "max": keras.layers.MaxPooling2D}


def conv_features(model_cfg: dict, n_markers: int, name: str) -> keras.Model:
    """The paper's convolutional trunk: a (6, 6, M) coil grid -> flattened features (``model`` section keys
    ``conv_filters``, ``kernel_size``, ``padding``, ``pooling``, ``conv``); shared by the paper CNN and the
    generalist."""
    grid = keras.Input(shape=(6, 6, n_markers), name=f"{name}_grid")
    x = grid
    pools = list(model_cfg.get("pooling", [])) + [None] * len(model_cfg["conv_filters"])
    conv = model_cfg.get("conv", "conv2d")
    if conv not in ("conv2d", "matmul"):
        raise ValueError(f"model.conv is {conv!r}; expected 'conv2d' or 'matmul'")
    if conv == "matmul" and model_cfg["padding"] != "same":
        raise ValueError("model.conv 'matmul' (PatchConv2D) is written for padding 'same'")
    for k, filters in enumerate(model_cfg["conv_filters"]):
        if conv == "matmul":
            x = PatchConv2D(filters, model_cfg["kernel_size"], activation="relu", name=f"conv{k + 1}")(x)
        else:
            x = keras.layers.Conv2D(
                filters, model_cfg["kernel_size"], padding=model_cfg["padding"], activation="relu", name=f"conv{k + 1}"
            )(x)
        if pools[k]:
            x = POOLS[pools[k]](pool_size=2, padding=model_cfg["padding"], name=f"{pools[k]}_pool{k + 1}")(x)
    return keras.Model(grid, keras.layers.Flatten(name="cnn_features")(x), name=f"{name}_cnn")


def build_network(model_cfg: dict, n_outputs: int, n_markers: int, history: int, name: str) -> keras.Model:
    """The trainable network: raw voltage windows (B, history+1, M, 32) -> normalized outputs (B, n_outputs)."""
    window = keras.Input(shape=(history + 1, n_markers, N_COILS), name="voltages")
    # Input statistics and the output layer compute in float32 under any precision policy (mixed bfloat16
    # trains the layers between in bfloat16; a bfloat16 standardization would round the inputs to 3 digits).
    standardized = Standardize(n_markers, name="standardize", dtype="float32")(window)
    temporal = model_cfg.get("temporal", "raw_history")
    if temporal == "raw_history":
        current, past = SplitHistory(name="split_history")(standardized)
        features = conv_features(model_cfg, n_markers, name)(CoilGrid(name="coil_grid")(current))
        x = keras.layers.Concatenate(name="features_and_history")([features, past])
    elif temporal == "shared_cnn":
        grids = CoilGrid(name="coil_grid")(standardized)  # (B, T, 6, 6, M)
        per_frame = keras.layers.TimeDistributed(conv_features(model_cfg, n_markers, name), name="shared_cnn")(grids)
        x = keras.layers.Flatten(name="features_all_frames")(per_frame)
    else:
        raise ValueError(f"unknown temporal mode {temporal!r}; expected 'raw_history' or 'shared_cnn'")
    for k, units in enumerate(model_cfg["dense_units"]):
        x = keras.layers.Dense(units, activation="relu", name=f"dense{k + 1}")(x)
    out = keras.layers.Dense(n_outputs, name="output", dtype="float32")(x)
    return keras.Model(window, out, name=name)


def float32_twin(
    network: keras.Model, model_cfg: dict, n_outputs: int, n_markers: int, history: int, name: str
) -> keras.Model:
    """The same network built in float32 with keras Conv2D layers, holding ``network``'s weights (layer by layer,
    by name): what a run trained under mixed bfloat16 with matmul convolutions is saved and exported as, so every
    runtime computes it in float32 with standard operators."""
    previous = keras.mixed_precision.global_policy().name
    keras.mixed_precision.set_global_policy("float32")
    try:
        twin = build_network({**model_cfg, "conv": "conv2d"}, n_outputs, n_markers, history, name)
    finally:
        keras.mixed_precision.set_global_policy(previous)
    trained = {layer.name: layer for layer in _all_layers(network)}
    for layer in _all_layers(twin):
        if layer.weights:
            layer.set_weights(trained[layer.name].get_weights())
    return twin


def with_denormalization(network: keras.Model, low: np.ndarray, high: np.ndarray) -> keras.Model:
    """The network followed by Eq. 2's inverse: outputs in physical units (m, quaternion, degrees)."""
    denorm = Denormalize(len(low), name="denormalize")
    out = denorm(network.output)
    denorm.set_range(low, high)
    return keras.Model(network.input, out, name=network.name)


def flops_per_window(network: keras.Model) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass through the Conv2D and Dense layers."""
    total = 0
    for layer in _all_layers(network):
        if isinstance(layer, (keras.layers.Conv2D, PatchConv2D)):
            out_shape = layer.output.shape
            kh, kw = layer.kernel.shape[:2]
            total += 2 * int(np.prod(out_shape[1:])) * kh * kw * int(layer.input.shape[-1])
        elif isinstance(layer, keras.layers.Dense):
            total += 2 * int(layer.kernel.shape[0]) * int(layer.kernel.shape[1])
    return total


def _all_layers(model):
    for layer in model.layers:
        if isinstance(layer, keras.Model):
            yield from _all_layers(layer)
        elif isinstance(layer, keras.layers.TimeDistributed) and isinstance(layer.layer, keras.Model):
            for inner in _all_layers(layer.layer):
                yield inner
        else:
            yield layer
