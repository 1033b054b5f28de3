"""weights.h5: each distinct array once, read back into maghand's models exactly; a wrong file is named."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from maghand.net.weights import WeightsError, assign, build_models, weights_lookup, write_weights
from tests.conftest import fresh_python

ROOT = Path(__file__).resolve().parents[1]
GENERAL = ROOT / "models" / "general"


def test_the_generalist_trunk_is_stored_once_and_read_back_exactly(tmp_path):
    from maghand.net.estimator import load

    models = load(GENERAL).keras_models
    path = write_weights(*models, tmp_path / "w.h5")
    with h5py.File(path) as f:
        index, arrays = json.loads(f.attrs["index"]), list(f["arrays"])
    palm_places = [p for p in index if p.startswith("palm/")]
    shared = {index[p] for p in palm_places} & {index[p] for p in index if p.startswith("fingers/")}
    assert len(shared) >= 10, "the convolutional trunk and the dense layers are the palm's and the fingers'"
    assert len(arrays) == len(set(index.values())) == len(index) - len(shared)
    rebuilt = build_models(json.loads((GENERAL / "metadata.json").read_text()))
    assign(rebuilt, weights_lookup(path), path)
    x = np.random.default_rng(0).normal(2e-3, 1e-3, (4, 6, 7, 32)).astype(np.float32)
    for a, b in zip(models, rebuilt):
        np.testing.assert_array_equal(a.predict(x, verbose=0), b.predict(x, verbose=0))


def test_a_weights_file_that_lacks_a_place_or_is_not_one_is_named(tmp_path):
    meta = json.loads((GENERAL / "metadata.json").read_text())
    with h5py.File(GENERAL / "weights.h5") as f:
        index = json.loads(f.attrs["index"])
    path = tmp_path / "short.h5"
    with h5py.File(GENERAL / "weights.h5") as src, h5py.File(path, "w") as f:
        dropped = sorted(index)[0]
        kept = {k: v for k, v in index.items() if k != dropped}
        f.attrs.update(format=1, index=json.dumps(kept))
        for digest in set(kept.values()):
            f[f"arrays/{digest}"] = src[f"arrays/{digest}"][()]
    with pytest.raises(WeightsError, match=f"no weight for {dropped}"):
        assign(build_models(meta), weights_lookup(path), path)
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(WeightsError, match="text.h5: not a readable HDF5 file"):
        weights_lookup(tmp_path / "text.h5")


def test_a_committed_run_serves_from_its_derived_files_without_tensorflow(derived_runs):
    """Once derived (the derived_runs fixture), the adapter's runtimes start with TensorFlow unimportable."""
    runs = (str(derived_runs / "general"), str(derived_runs / "paper"))
    code = (
        "import sys; sys.modules['tensorflow'] = None; sys.modules['keras'] = None\n"
        "import numpy as np\nfrom maghand.net.runtimes import open_runtime\n"
        f"for run in {runs!r}:\n"
        "    r = open_runtime(run, 'auto'); print(r.name, r.pose(np.full((6, 7, 32), 1e-3, np.float32)).shape)\n"
    )
    done = fresh_python(code)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count("(32,)") == 2
