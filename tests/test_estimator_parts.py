"""The PoseEstimator's trust decision and loading paths (maghand.net.estimator) without TensorFlow.

TensorFlow, Keras, maghand's serving function and the weight readers are stood in (modules in sys.modules,
attributes of maghand.net.weights), and the run is a maghand.net.run.Run whose two trust decisions record that
they were asked: what is checked is which decision each mode asks for, which file each source is read from,
what a refusal names, and how windows are checked and batched. The real loading paths run in
tests/test_model_trust.py and tests/test_weights.py (TensorFlow, minutes under a mutation tool's forks).
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

from maghand.net import weights
from maghand.net.estimator import PoseEstimator, load
from maghand.net.run import OUTPUT_SIZES, ModelError, Run
from maghand.net.weights import WeightsError

WINDOW = (6, 7, 32)


class RecordingRun(Run):
    """A Run whose trust decisions are recorded: which was asked, and the answer given."""

    def __init__(self, folder: Path, source: str = "weights.h5"):
        super().__init__(folder, {"input_shape": list(WINDOW)})
        self.asked: list[str] = []
        self.source = source

    def trusted_savedmodel(self) -> Path:
        self.asked.append("trusted_savedmodel")
        return self.folder / "savedmodel"

    def weights_source(self) -> str:
        self.asked.append("weights_source")
        return self.source


def contract_outputs(batch: int, offset: float = 0.0) -> dict[str, np.ndarray]:
    return {k: np.full((batch, n), offset + i, np.float32) for i, (k, n) in enumerate(OUTPUT_SIZES.items())}


class Serving:
    """A serving function: records each batch it was given, answers the contract's outputs (the batch's first
    value in the palm's position, to tell the batches apart)."""

    def __init__(self, outputs=None):
        self.calls: list[np.ndarray] = []
        self.outputs = outputs

    def __call__(self, x):
        self.calls.append(np.array(x))
        if self.outputs is not None:
            return self.outputs
        out = contract_outputs(len(x))
        out["palm_position"][:, 0] = np.asarray(x)[:, 0, 0, 0]
        return out


@pytest.fixture
def stand_ins(monkeypatch):
    """TensorFlow (saved_model.load records its path), maghand.net.export.serving_function (records the models),
    the weight readers (record what they read) and keras (load_model records its arguments)."""
    seen: dict[str, list] = {"saved_model": [], "serving": [], "build": [], "checkpoint": [], "weights": []}
    seen.update(assign=[], keras=[])
    saved = types.SimpleNamespace(serve=Serving())
    tf = types.ModuleType("tensorflow")
    tf.saved_model = types.SimpleNamespace(load=lambda path: seen["saved_model"].append(path) or saved)
    monkeypatch.setitem(sys.modules, "tensorflow", tf)
    export = types.ModuleType("maghand.net.export")
    serving = Serving()
    export.serving_function = lambda palm, fingers: seen["serving"].append((palm, fingers)) or serving
    monkeypatch.setitem(sys.modules, "maghand.net.export", export)
    models = (object(), object())
    monkeypatch.setattr(weights, "build_models", lambda meta: seen["build"].append(meta) or models)
    monkeypatch.setattr(weights, "checkpoint_lookup", lambda path: seen["checkpoint"].append(path) or "checkpoint")
    monkeypatch.setattr(weights, "weights_lookup", lambda path: seen["weights"].append(path) or "weights")
    monkeypatch.setattr(weights, "assign", lambda m, lookup, source: seen["assign"].append((m, lookup, source)))
    keras_models = {}

    def load_model(path, safe_mode, compile):
        seen["keras"].append((Path(path).name, safe_mode, compile))
        return keras_models.get(Path(path).name) or types.SimpleNamespace(
            input=types.SimpleNamespace(shape=(None, *WINDOW))
        )

    keras = types.ModuleType("keras")
    keras.saving = types.SimpleNamespace(load_model=load_model)
    monkeypatch.setitem(sys.modules, "keras", keras)
    monkeypatch.setitem(sys.modules, "maghand.net.layers", types.ModuleType("maghand.net.layers"))
    return types.SimpleNamespace(
        seen=seen, saved=saved, serving=serving, models=models, keras_models=keras_models, monkeypatch=monkeypatch
    )


def test_without_trust_the_weights_are_read_as_data_and_the_graph_is_never_loaded(stand_ins, tmp_path):
    run = RecordingRun(tmp_path)
    estimator = PoseEstimator(run)
    assert run.asked == ["weights_source"] and stand_ins.seen["saved_model"] == []
    assert stand_ins.seen["weights"] == [tmp_path / "weights.h5"] and stand_ins.seen["checkpoint"] == []
    assert stand_ins.seen["assign"] == [(stand_ins.models, "weights", tmp_path / "weights.h5")]
    assert stand_ins.seen["serving"] == [stand_ins.models] and estimator.serve is stand_ins.serving
    assert stand_ins.seen["build"] == [run.metadata], "the run's own architecture"
    assert estimator.keras_models == stand_ins.models and estimator.trust_model is False
    assert estimator.run is run and estimator.run_dir == tmp_path and estimator.window_shape == WINDOW
    # one call on a zero window checked the outputs
    (window,) = stand_ins.serving.calls
    assert window.shape == (1, *WINDOW) and window.dtype == np.float32 and not window.any()


def test_with_trust_the_savedmodel_graph_is_served_and_no_weights_are_read(stand_ins, tmp_path):
    run = RecordingRun(tmp_path)
    estimator = load(run, trust_model=True)
    assert run.asked == ["trusted_savedmodel"] and stand_ins.seen["saved_model"] == [str(tmp_path / "savedmodel")]
    assert stand_ins.seen["build"] == [] and stand_ins.seen["serving"] == []
    assert estimator.serve is stand_ins.saved.serve and estimator._saved is stand_ins.saved
    with pytest.raises(ModelError, match=r"served from its SavedModel graph \(trusted\); no Keras models to give"):
        estimator.keras_models
    assert load(RecordingRun(tmp_path)).trust_model is False, "load is safe by default"


def test_a_run_without_weights_h5_reads_its_savedmodels_variables_as_data(stand_ins, tmp_path):
    PoseEstimator(RecordingRun(tmp_path, "savedmodel"))
    assert stand_ins.seen["checkpoint"] == [tmp_path / "savedmodel" / "variables" / "variables"]
    assert stand_ins.seen["assign"] == [(stand_ins.models, "checkpoint", tmp_path / "savedmodel")]
    assert stand_ins.seen["weights"] == [] and stand_ins.seen["saved_model"] == []


def test_a_run_of_keras_files_loads_both_in_safe_mode_uncompiled(stand_ins, tmp_path):
    palm, fingers = (types.SimpleNamespace(input=types.SimpleNamespace(shape=(None, *WINDOW))) for _ in range(2))
    stand_ins.keras_models.update({"palm.keras": palm, "fingers.keras": fingers})
    estimator = PoseEstimator(RecordingRun(tmp_path, "keras"))
    assert stand_ins.seen["keras"] == [("palm.keras", True, False), ("fingers.keras", True, False)]
    assert stand_ins.seen["build"] == [] and estimator.keras_models == (palm, fingers)
    assert stand_ins.seen["serving"] == [(palm, fingers)]


def test_a_keras_file_that_does_not_load_or_takes_other_windows_is_refused_naming_it(stand_ins, tmp_path):
    def failing(path, safe_mode, compile):
        raise ValueError("Lambda layers are not allowed in safe mode")

    stand_ins.keras_models["fingers.keras"] = types.SimpleNamespace(input=types.SimpleNamespace(shape=(None, 6, 6, 32)))
    with pytest.raises(ModelError) as refused:
        PoseEstimator(RecordingRun(tmp_path, "keras"))
    assert str(refused.value) == (
        f"{tmp_path / 'fingers.keras'}: input shape (6, 6, 32) does not match metadata.json's input_shape [6, 7, 32]"
    )
    stand_ins.monkeypatch.setattr(sys.modules["keras"].saving, "load_model", failing)
    with pytest.raises(ModelError) as refused:
        PoseEstimator(RecordingRun(tmp_path, "keras"))
    assert str(refused.value) == (
        f"{tmp_path / 'palm.keras'}: cannot be loaded in safe mode (Lambda layers are not allowed in safe mode)"
    )
    assert refused.value.__cause__ is None and refused.value.__suppress_context__


def test_a_weights_error_is_a_model_error_with_its_words(stand_ins, tmp_path):
    def short(models, lookup, source):
        raise WeightsError(f"{source}: no weight for palm/_operations/0/kernel (another architecture?)")

    stand_ins.monkeypatch.setattr(weights, "assign", short)
    with pytest.raises(ModelError) as refused:
        PoseEstimator(RecordingRun(tmp_path))
    assert (
        str(refused.value)
        == f"{tmp_path / 'weights.h5'}: no weight for palm/_operations/0/kernel (another architecture?)"
    )
    assert type(refused.value) is ModelError and refused.value.__suppress_context__


def test_from_verified_loads_the_source_it_is_given_without_asking_again(stand_ins, tmp_path):
    run = RecordingRun(tmp_path)
    estimator = PoseEstimator.from_verified(run, False, "weights.h5")
    assert run.asked == [] and stand_ins.seen["weights"] == [tmp_path / "weights.h5"]
    trusted = PoseEstimator.from_verified(run, True, tmp_path / "elsewhere")
    assert run.asked == [] and stand_ins.seen["saved_model"] == [str(tmp_path / "elsewhere")]
    assert isinstance(estimator, PoseEstimator) and trusted.trust_model is True


def test_outputs_that_break_the_contract_are_refused_at_load(stand_ins, tmp_path):
    stand_ins.saved.serve = Serving(outputs={**contract_outputs(1), "finger_angles": np.zeros((1, 24))})
    with pytest.raises(ModelError) as refused:
        PoseEstimator(RecordingRun(tmp_path), trust_model=True)
    assert str(refused.value).startswith(f"{tmp_path}: the model's outputs are ")
    assert "'finger_angles': (1, 24)" in str(refused.value)


def test_windows_are_checked_then_served_in_batches_and_concatenated(stand_ins, tmp_path):
    estimator = PoseEstimator(RecordingRun(tmp_path))
    stand_ins.serving.calls.clear()
    windows = np.zeros((5, *WINDOW))
    windows[:, 0, 0, 0] = np.arange(5)
    parts = estimator.predict_parts(windows, batch_size=2)
    assert [len(c) for c in stand_ins.serving.calls] == [2, 2, 1]
    assert all(c.dtype == np.float32 for c in stand_ins.serving.calls)
    np.testing.assert_array_equal(parts["palm_position"][:, 0], np.arange(5))
    assert {k: v.shape for k, v in parts.items()} == {k: (5, n) for k, n in OUTPUT_SIZES.items()}
    pose = estimator.predict(windows)
    assert pose.shape == (5, 32) and pose.dtype == np.float64
    np.testing.assert_array_equal(pose[:, 0], np.arange(5))
    np.testing.assert_array_equal(pose[:, 3:7], 1.0)  # the quaternion's block (the second output)
    with pytest.raises(ValueError, match=r"^voltage windows must be \(N, 6, 7, 32\), got \(5, 6, 6, 32\)$"):
        estimator.predict_parts(np.zeros((5, 6, 6, 32)))
    windows[3, 2, 1, 0] = np.nan
    with pytest.raises(ValueError, match=r"^voltage windows contain NaN or infinite values$"):
        estimator.predict(windows)
    windows[3, 2, 1, 0] = np.inf
    with pytest.raises(ValueError, match=r"^voltage windows contain NaN or infinite values$"):
        estimator.predict(windows)
    stand_ins.serving.calls.clear()
    estimator.predict_parts(np.zeros((1025, *WINDOW)))  # batches of 1024 windows by default
    assert [len(c) for c in stand_ins.serving.calls] == [1024, 1]


def test_a_folder_is_opened_as_a_run_first(stand_ins, tmp_path, monkeypatch):
    from maghand.net import estimator

    opened = []
    monkeypatch.setattr(estimator, "open_run", lambda folder: opened.append(folder) or RecordingRun(Path(folder)))
    loaded = PoseEstimator(tmp_path / "run")
    assert (
        opened == [tmp_path / "run"] and loaded.run_dir == tmp_path / "run" and loaded.run.asked == ["weights_source"]
    )
