"""The derivation of a run's SavedModel, LiteRT and ONNX files (maghand.net.derived) in its parts, without
TensorFlow: what ensure asks for and refuses, what it logs, and how it reports a failed write; what _derive writes
where (the exports, each checked, moved into place, derived.json last with the files' hashes, the scratch folder
gone whatever happens) with stand-in exports, model and check; the check windows; the converters' versions; the
command line. The real conversion is in tests/test_runtimes.py and tests/test_model_trust.py."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

import sys
import types

from maghand import logs
from maghand.net import derived
from maghand.net import run as runs
from maghand.net.run import ModelError

WEIGHTS_SHA = hashlib.sha256(b"weights").hexdigest()


def weights_run(tmp_path: Path, files: dict[str, bytes] | None = None, derived_record: dict | None = None) -> runs.Run:
    """A run folder whose metadata lists weights.h5 (and ``files``, written), with ``derived_record``."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "weights.h5").write_bytes(b"weights")
    listed = {"weights.h5": WEIGHTS_SHA}
    for name, content in (files or {}).items():
        (tmp_path / name).write_bytes(content)
        listed[name] = hashlib.sha256(content).hexdigest()
    return runs.Run(tmp_path, {"files_sha256": listed}, derived_record or {})


def test_a_run_that_holds_every_file_asked_for_comes_back_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setattr(derived, "_derive", lambda *args: pytest.fail("nothing should be derived"))
    opened = weights_run(tmp_path, {"model.tflite": b"t", "model.onnx": b"o"})
    assert derived.ensure(opened, ["model.tflite", "model.onnx"]) is opened


def test_by_default_every_derivable_format_is_asked_for(tmp_path, monkeypatch):
    asked = []
    monkeypatch.setattr(derived, "_derive", lambda opened, todo: asked.append(list(todo)) or {"files": {}})
    derived.ensure(weights_run(tmp_path))
    assert asked == [list(runs.DERIVABLE)]


def test_a_folder_path_is_opened_as_a_run(tmp_path, monkeypatch):
    opened = weights_run(tmp_path, {"model.onnx": b"o"})
    monkeypatch.setattr(runs, "open_run", lambda folder: opened if Path(folder) == tmp_path else pytest.fail())
    assert derived.ensure(str(tmp_path), ["model.onnx"]) is opened


def test_a_missing_file_without_listed_weights_is_refused_naming_the_run_and_the_files(tmp_path):
    opened = runs.Run(tmp_path, {"files_sha256": {}})
    with pytest.raises(ModelError) as err:
        derived.ensure(opened, ["model.tflite", "model.onnx"])
    assert str(err.value) == (
        f"{tmp_path}: model.tflite, model.onnx missing, and the run lists no weights.h5 to derive them from "
        "(re-export the run)"
    )
    with pytest.raises(ModelError, match="lists no weights.h5"):
        derived.ensure(runs.Run(tmp_path, {}), ["model.onnx"])  # no hash list at all


def test_deriving_logs_what_it_replaces_and_what_it_derives_and_returns_the_new_record(tmp_path, monkeypatch, caplog):
    """model.onnx present but neither listed nor derived here (a stale file): a warning names it; the info lines
    name the formats and the run, then what was derived; the run comes back with _derive's record."""
    opened = weights_run(tmp_path)
    (tmp_path / "model.onnx").write_bytes(b"stale")
    record = {"weights_sha256": WEIGHTS_SHA, "files": {"model.onnx": "x", "model.tflite": "y"}}
    monkeypatch.setattr(derived, "_derive", lambda got, todo: record if got is opened else pytest.fail())
    with caplog.at_level(logging.INFO, logger="maghand.net.derived"):
        out = derived.ensure(opened, ["model.tflite", "model.onnx"])
    assert out.derived == record and out.folder == opened.folder and out.metadata == opened.metadata
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == [
        f"{tmp_path / 'model.onnx'}: not the file derived from the run's weights here (changed since, or from before "
        "weights.h5); deriving it again"
    ]
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert infos[0] == f"deriving the LiteRT/ONNX files of {tmp_path} from its weights.h5 (first use, ~30 s)..."
    assert infos[1].startswith(f"{tmp_path}: derived model.tflite, model.onnx in ") and infos[1].endswith(" s")
    seconds = float(infos[1].rsplit(" in ", 1)[1][:-2])
    assert 0.0 <= seconds < 60.0  # the time the (stand-in, instant) derivation took


def test_a_derivation_that_cannot_write_says_which_files_and_why(tmp_path, monkeypatch):
    def full(opened, todo):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(derived, "_derive", full)
    with pytest.raises(ModelError) as err:
        derived.ensure(weights_run(tmp_path), ["savedmodel", "model.onnx"])
    assert str(err.value) == (
        f"{tmp_path}: cannot write the derived savedmodel, model.onnx ([Errno 28] No space left on device)"
    )


class StandInEstimator:
    """What _derive reads of the weights' models: the window shape, the reference outputs and the Keras models."""

    window_shape = (6, 7, 32)
    keras_models = ("pose model", "serving model")

    def __init__(self):
        self.windows = None

    def predict_parts(self, windows):
        self.windows = windows
        return {"palm_position": np.zeros((len(windows), 3))}


@pytest.fixture
def stand_ins(monkeypatch):
    """_derive's TensorFlow parts stood in: the exports write small files into the scratch folder they are given,
    the check passes unless ``failing`` names a file; every call recorded."""
    calls = {"savedmodel": [], "portable": [], "parity": [], "failing": None}
    estimator = StandInEstimator()
    monkeypatch.setattr(logs, "import_tensorflow_quietly", lambda: None)

    def load(opened):
        assert isinstance(opened, runs.Run) and (opened.folder / "weights.h5").exists()  # the run's own weights
        return estimator

    monkeypatch.setattr(derived, "load", load)

    def export_savedmodel(model, serving, folder):
        calls["savedmodel"].append((model, serving, Path(folder).parent.name))
        Path(folder).mkdir()
        (Path(folder) / "saved_model.pb").write_bytes(b"graph")

    def export_portable(model, serving, folder):
        calls["portable"].append((model, serving, Path(folder).name))
        (Path(folder) / "model.tflite").write_bytes(b"tflite")
        (Path(folder) / "model.onnx").write_bytes(b"onnx")

    def parity(scratch, name, windows, reference):
        calls["parity"].append((scratch.folder.name, name, windows.shape, sorted(reference)))
        assert (scratch.folder / name).exists() and scratch.metadata["files_sha256"]["weights.h5"] == WEIGHTS_SHA
        return "finger_angles" if name == calls["failing"] else None

    # a stand-in module: the real one imports Keras (seconds, and threads that hang a forked test process)
    exports = types.ModuleType("maghand.net.export")
    exports.export_savedmodel, exports.export_portable = export_savedmodel, export_portable
    monkeypatch.setitem(sys.modules, "maghand.net.export", exports)
    monkeypatch.setattr(derived, "_parity", parity)
    monkeypatch.setattr(derived, "_versions", lambda: {"tf2onnx": "9.9"})
    calls["estimator"] = estimator
    return calls


def test_derive_writes_each_file_checked_into_the_run_and_derived_json_with_their_hashes(tmp_path, stand_ins):
    opened = weights_run(tmp_path)
    (tmp_path / "savedmodel").mkdir()
    (tmp_path / "savedmodel" / "old.pb").write_bytes(b"old")  # a stale folder is replaced, not merged
    record = derived._derive(opened, ["savedmodel", "model.onnx"])
    scratch = f".derive-{os.getpid()}"
    assert stand_ins["savedmodel"] == [("pose model", "serving model", scratch)]
    assert stand_ins["portable"] == [("pose model", "serving model", scratch)]
    windows = stand_ins["estimator"].windows
    assert [c[:3] for c in stand_ins["parity"]] == [
        (scratch, "savedmodel", windows.shape),
        (scratch, "model.onnx", windows.shape),
    ]
    np.testing.assert_array_equal(windows, derived.check_windows((6, 7, 32)))
    assert sorted(p.name for p in (tmp_path / "savedmodel").iterdir()) == ["saved_model.pb"]
    assert (tmp_path / "model.onnx").read_bytes() == b"onnx" and not (tmp_path / "model.tflite").exists()
    assert not (tmp_path / scratch).exists()
    expected = {
        "weights_sha256": WEIGHTS_SHA,
        "files": {
            "savedmodel": runs.file_digest(tmp_path / "savedmodel"),
            "model.onnx": hashlib.sha256(b"onnx").hexdigest(),
        },
        "versions": {"tf2onnx": "9.9"},
    }
    assert record == expected and json.loads((tmp_path / "derived.json").read_text()) == expected


def test_derive_exports_only_the_formats_asked_for_and_keeps_what_was_derived_before(tmp_path, stand_ins):
    before = {"weights_sha256": WEIGHTS_SHA, "files": {"savedmodel": "abc"}, "versions": {}}
    record = derived._derive(weights_run(tmp_path, derived_record=before), ["model.tflite"])
    assert stand_ins["savedmodel"] == [] and len(stand_ins["portable"]) == 1
    assert record["files"] == {"savedmodel": "abc", "model.tflite": hashlib.sha256(b"tflite").hexdigest()}
    stand_ins["portable"].clear()
    derived._derive(weights_run(tmp_path / "other"), ["savedmodel"])
    assert stand_ins["portable"] == [] and len(stand_ins["savedmodel"]) == 1


def test_a_derived_file_that_fails_its_check_is_not_kept_and_nothing_is_recorded(tmp_path, stand_ins):
    stand_ins["failing"] = "model.tflite"
    opened = weights_run(tmp_path)
    with pytest.raises(ModelError) as err:
        derived._derive(opened, ["model.onnx", "model.tflite"])
    assert str(err.value) == (
        f"{tmp_path / 'model.tflite'}: the derived file's finger_angles differs from the weights' models"
    )
    assert not (tmp_path / "model.tflite").exists() and not (tmp_path / "derived.json").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".derive")] == []


def test_the_check_windows_are_the_same_every_time_float32_and_millivolts():
    a, b = derived.check_windows((6, 7, 32)), derived.check_windows((6, 7, 32))
    assert a.shape == (8, 6, 7, 32) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert np.all(a > 0) and 1e-3 < float(np.median(a)) < 4e-3  # a lognormal of median 2 mV
    np.testing.assert_allclose(np.log(a / 2e-3).std(), 1.0, rtol=0.05)
    other = derived.check_windows((4, 7, 32))
    assert other.shape == (8, 4, 7, 32)


def test_the_versions_recorded_are_the_installed_converters(monkeypatch):
    import importlib.metadata

    installed = {"tensorflow": "2.98", "tensorflow-cpu": "2.99", "tf2onnx": "1.1", "onnx": "1.0"}

    def version(package):
        if package not in installed:
            raise importlib.metadata.PackageNotFoundError(package)
        return installed[package]

    monkeypatch.setattr(importlib.metadata, "version", version)
    assert derived._versions() == installed
    del installed["tensorflow"], installed["tf2onnx"]
    assert derived._versions() == installed  # what is not installed is left out


def test_the_command_derives_each_runs_missing_files_and_says_what(tmp_path, monkeypatch, capsys):
    full = weights_run(tmp_path / "full", {"model.tflite": b"t", "model.onnx": b"o"})
    (tmp_path / "full" / "savedmodel").mkdir()
    (tmp_path / "full" / "savedmodel" / "saved_model.pb").write_bytes(b"g")
    full.metadata["files_sha256"]["savedmodel/saved_model.pb"] = hashlib.sha256(b"g").hexdigest()
    bare = weights_run(tmp_path / "bare")
    opened = {tmp_path / "full": full, tmp_path / "bare": bare}
    monkeypatch.setattr(runs, "open_run", lambda folder: opened[Path(folder)])
    ensured = []
    monkeypatch.setattr(derived, "ensure", lambda got, names: ensured.append((got, list(names))))
    monkeypatch.setattr(logs, "configure", lambda *args, **kwargs: None)
    assert derived.main([str(tmp_path / "full"), str(tmp_path / "bare")]) == 0
    assert ensured == [(full, []), (bare, list(runs.DERIVABLE))]
    assert capsys.readouterr().out.splitlines() == [
        f"{tmp_path / 'full'}: nothing to derive",
        f"{tmp_path / 'bare'}: derived savedmodel, model.tflite, model.onnx",
    ]


def test_a_scratch_folder_left_by_a_crashed_derivation_is_cleared_first(tmp_path, stand_ins):
    opened = weights_run(tmp_path)
    stale = tmp_path / f".derive-{os.getpid()}"
    stale.mkdir()
    (stale / "model.onnx").write_bytes(b"half written")
    derived._derive(opened, ["model.onnx"])
    assert (tmp_path / "model.onnx").read_bytes() == b"onnx" and not stale.exists()


class RecordingOutputs:
    """A portable runtime or a loaded SavedModel stood in: serves fixed float64 outputs and records what it was
    opened on and served."""

    outputs: dict = {}
    opened: list = []
    served: list = []

    def __init__(self, scratch):
        RecordingOutputs.opened.append(scratch)

    def serve(self, windows):
        RecordingOutputs.served.append(windows)
        return self.outputs


def outputs_off_by(offsets: dict) -> dict:
    return {key: np.full((8, 3), offsets.get(key, 0.0)) for key in derived.TOLERANCE}


def test_a_portable_files_check_opens_the_scratch_run_and_serves_the_check_windows(tmp_path, monkeypatch):
    from maghand.net import portable_runtimes

    monkeypatch.setitem(portable_runtimes.PORTABLE, "litert", RecordingOutputs)
    RecordingOutputs.opened, RecordingOutputs.served = [], []
    reference = outputs_off_by({})
    windows = derived.check_windows((6, 7, 32))
    scratch = runs.Run(tmp_path, {})
    for key, tol in derived.TOLERANCE.items():  # exactly at the tolerance passes (float64: no rounding)
        RecordingOutputs.outputs = outputs_off_by({key: tol})
        assert derived._parity(scratch, "model.tflite", windows, reference) is None
    assert all(opened is scratch for opened in RecordingOutputs.opened)
    assert all(served is windows for served in RecordingOutputs.served)


def test_a_savedmodels_check_loads_it_from_the_scratch_folder_and_serves_the_check_windows(tmp_path, monkeypatch):
    """tensorflow stood in (a module whose saved_model.load records the path): the SavedModel is loaded from the
    scratch run's folder, served the windows, its tensors read with .numpy(), and checked like the others."""
    loaded_from = []

    class Tensor:
        def __init__(self, value):
            self.value = value

        def numpy(self):
            return self.value

    class Loaded:
        def serve(self, windows):
            RecordingOutputs.served.append(windows)
            return {key: Tensor(value) for key, value in RecordingOutputs.outputs.items()}

    fake_tf = types.ModuleType("tensorflow")
    fake_tf.saved_model = types.SimpleNamespace(load=lambda path: loaded_from.append(path) or Loaded())
    monkeypatch.setitem(sys.modules, "tensorflow", fake_tf)
    RecordingOutputs.served = []
    reference = outputs_off_by({})
    windows = derived.check_windows((6, 7, 32))
    RecordingOutputs.outputs = outputs_off_by({"palm_quaternion": 3e-4})
    assert derived._parity(runs.Run(tmp_path, {}), "savedmodel", windows, reference) == "palm_quaternion"
    assert loaded_from == [str(tmp_path / "savedmodel")] and RecordingOutputs.served[0] is windows
    RecordingOutputs.outputs = outputs_off_by({})
    assert derived._parity(runs.Run(tmp_path, {}), "savedmodel", windows, reference) is None
