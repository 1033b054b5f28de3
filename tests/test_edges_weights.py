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
