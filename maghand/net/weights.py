"""A run's weights with each distinct array stored once: ``weights.h5``, the file a committed run keeps in git.

The palm and fingers networks are written weight by weight into one HDF5 file: every distinct array once,
under its SHA-256 (the generalist's two networks carry the same trunk, which the ``.keras`` files and the
SavedModel's checkpoint each store twice), and an index from each weight's place to its array. A place is
``<part>/_operations/<layer index>/.../<weight name>``, the same path the SavedModel's checkpoint uses, so
the models maghand's builders make (:func:`build_models`) take their weights from either source by the
same walk. The file is read as data (h5py): no code, no pickle, every array's shape checked. The run's other
files (SavedModel, LiteRT, ONNX) are derived from it (maghand.net.derived); its name in a run, WEIGHTS_FILE,
and its hash are the run's (maghand.net.run).
"""

from __future__ import annotations

from maghand.errors import MaghandError
import hashlib
import json
from collections.abc import Callable, Iterator
from typing import Any
from pathlib import Path

import numpy as np

from maghand.io.outputs import replaced_atomically

#: Format of weights.h5 (its ``format`` attribute).
WEIGHTS_FORMAT = 1
PARTS = ("palm", "fingers")


class WeightsError(MaghandError, ValueError):
    """A weights file or checkpoint does not hold what the run's architecture needs (the message names it)."""


def places(model, prefix: str) -> Iterator[tuple[str, Any]]:
    """(place, variable) of every weight of a Keras model, nested models walked by layer index."""
    import keras

    for index, layer in enumerate(model.layers):
        path = f"{prefix}/_operations/{index}"
        if isinstance(layer, keras.Model):
            yield from places(layer, path)
            continue
        for weight in layer.weights:
            yield f"{path}/{weight.name}", weight


def write_weights(palm, fingers, path: Path) -> Path:
    """Write both networks' weights to ``path`` (each distinct array once), renamed into place."""
    import h5py

    index: dict[str, str] = {}
    arrays: dict[str, np.ndarray] = {}
    for part, model in zip(PARTS, (palm, fingers)):
        for place, weight in places(model, part):
            value = np.ascontiguousarray(np.asarray(weight))
            digest = hashlib.sha256(value.dtype.str.encode() + str(value.shape).encode() + value.tobytes()).hexdigest()
            arrays.setdefault(digest, value)
            index[place] = digest
    with replaced_atomically(Path(path)) as partial:
        with h5py.File(partial, "w") as f:
            f.attrs["format"] = WEIGHTS_FORMAT
            f.attrs["index"] = json.dumps(index)
            for digest, value in arrays.items():
                f.create_dataset(f"arrays/{digest}", data=value)
    return Path(path)


def weights_lookup(path: Path) -> Callable[[str], np.ndarray | None]:
    """The array of each place in a weights file (None for a place it does not hold)."""
    from maghand.io.hdf5 import open_contained

    with open_contained(path, WeightsError, "maghand weights file") as (f, datasets):
        fmt = f.attrs.get("format")
        if fmt != WEIGHTS_FORMAT:
            fmt = fmt.item() if isinstance(fmt, np.generic) else fmt  # h5py gives numpy scalars: named as plain ones
            raise WeightsError(f"{path}: weights format {fmt!r}, expected {WEIGHTS_FORMAT}")
        index = json.loads(f.attrs["index"])
        if not isinstance(index, dict) or not all(isinstance(v, str) for v in index.values()):
            raise WeightsError(f"{path}: its index is not a map of places to arrays")
        missing = sorted({f"arrays/{d}" for d in index.values()} - set(datasets))
        if missing:
            raise WeightsError(f"{path}: the index names {missing[0]}, which is not an array of the file")
        arrays = {digest: f[f"arrays/{digest}"][()] for digest in set(index.values())}
    return lambda place: arrays.get(index.get(place))


def checkpoint_lookup(variables: Path) -> Callable[[str], np.ndarray | None]:
    """The array of each place in a SavedModel's variables checkpoint, read as data (the graph never runs)."""
    import tensorflow as tf

    reader = tf.train.load_checkpoint(str(variables))

    def lookup(place: str) -> np.ndarray | None:
        path, name = place.rsplit("/", 1)
        for attr in (name, f"_{name}"):
            key = f"{path}/{attr}/.ATTRIBUTES/VARIABLE_VALUE"
            if reader.has_tensor(key):
                return reader.get_tensor(key)
        return None

    return lookup


def assign(models, lookup: Callable[[str], np.ndarray | None], source) -> None:
    """Every weight of (palm, fingers) from ``lookup``; a missing place or another shape is a WeightsError."""
    for part, model in zip(PARTS, models):
        for place, weight in places(model, part):
            value = lookup(place)
            if value is None:
                raise WeightsError(f"{source}: no weight for {place} (another architecture?)")
            if tuple(value.shape) != tuple(weight.shape):
                raise WeightsError(f"{source}: {place} has shape {value.shape}, the model needs {tuple(weight.shape)}")
            weight.assign(value)


def build_models(meta: dict):
    """The (palm, fingers) Keras models of a run's architecture (metadata.json's configuration), untrained."""
    from maghand.config import run_kind
    from maghand.pose import FINGER_SLICE, PALM_SLICE

    config, (frames, markers, _) = meta["config"], meta["input_shape"]
    if run_kind(config) == "general":
        from maghand.net.generalist import TargetScaling, build_general_network, physical_models

        zero3, zero25 = np.zeros(3), np.zeros(25)  # the output ranges are weights: assigned with the rest
        network = build_general_network(config["model"], markers, frames - 1)
        return physical_models(network, TargetScaling(zero3, zero3 + 1, zero25, zero25 + 1))
    from maghand.net.model import build_network, with_denormalization

    models = []
    for part, sl in zip(PARTS, (PALM_SLICE, FINGER_SLICE)):
        size = sl.stop - sl.start
        models.append(
            with_denormalization(
                build_network(config["model"], size, markers, frames - 1, part), np.zeros(size), np.ones(size)
            )
        )
    return tuple(models)
