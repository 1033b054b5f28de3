"""reproduce/train.py refuses bad input with a clear message and a non-zero exit, no traceback."""

import hashlib
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from maghand.io import recording
from maghand.sim.simulator import Simulator
from tests.conftest import ROOT


def run_train(capsys: pytest.CaptureFixture, *args: str) -> subprocess.CompletedProcess:
    """``reproduce/train.py --epochs 1 ARGS`` in this process (a refusal is its error boundary's, as in a process
    of its own, without a TensorFlow import of its own): its exit code and what it printed."""
    from tests.docs_examples import script

    capsys.readouterr()
    code = script(ROOT / "reproduce" / "train.py").main(["--epochs", "1", *args])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(["train.py", *args], code, out.out, out.err)


def test_missing_data_file(tmp_path, capsys):
    result = run_train(capsys, "--data", str(tmp_path / "none.h5"), "--models-dir", str(tmp_path))
    assert result.returncode == 2
    assert "none.h5: no such recording file" in result.stderr and "Traceback" not in result.stderr


def test_nan_voltages_named(tmp_path, capsys):
    path = recording.save(Simulator().session("paper", 50, seed=0), tmp_path / "nan.h5")
    with h5py.File(path, "a") as f:
        v = f["voltages"][()]
        v[3, 0, 0] = np.nan
        f["voltages"][...] = v
    result = run_train(capsys, "--data", str(path), "--models-dir", str(tmp_path))
    assert result.returncode == 2
    assert "nan.h5" in result.stderr and "'voltages'" in result.stderr and "frame 3" in result.stderr
    assert "Traceback" not in result.stderr


def test_wrong_marker_count(tmp_path, capsys):
    rec = Simulator().session("paper", 50, seed=0)
    rec.voltages = rec.voltages[:, :5]
    rec.attrs["marker_frequencies_hz"] = rec.attrs["marker_frequencies_hz"][:5]
    path = recording.save(rec, tmp_path / "five.h5")
    result = run_train(capsys, "--data", str(path), "--models-dir", str(tmp_path), "--results-dir", str(tmp_path))
    assert result.returncode == 2
    assert "five.h5: 5 marker channels" in result.stderr and "expects 7" in result.stderr


def tree_digest(path: Path) -> str:
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(file.relative_to(path).as_posix().encode() + file.read_bytes())
    return digest.hexdigest()


def committed_run(root: Path) -> tuple[Path, Path]:
    """models/paper as a fresh clone has it (metadata.json and weights.h5 only: nothing derived), hard-linked
    into ``root``, and a copy of results/paper."""
    import os
    import shutil

    models, results = root / "models", root / "results"
    (models / "paper").mkdir(parents=True)
    for name in ("metadata.json", "weights.h5"):
        os.link(ROOT / "models" / "paper" / name, models / "paper" / name)
    shutil.copytree(ROOT / "results" / "paper", results / "paper")
    return models, results


def train_dirs(models: Path, results: Path, *args: str):
    return subprocess.run(
        [sys.executable, "reproduce/train.py", "--models-dir", str(models), "--results-dir", str(results), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_main_job_never_changes_a_finished_run(tmp_path):
    """`train.py --run paper` on the committed run as a fresh clone has it (no savedmodel/) says so and changes
    nothing: a run is finished by its committed files alone."""
    models, results = committed_run(tmp_path)
    before = tree_digest(models), tree_digest(results)
    done = train_dirs(models, results, "--run", "paper")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "already holds a finished run" in done.stderr
    assert (tree_digest(models), tree_digest(results)) == before


def test_without_run_the_paper_protocol_trains_a_run_of_its_own(tmp_path):
    """No --run: 'paper-local' beside the committed run (stopped here at the missing data, before training)."""
    models, results = committed_run(tmp_path)
    before = tree_digest(models), tree_digest(results)
    done = train_dirs(models, results, "--data", str(tmp_path / "none.h5"))
    assert done.returncode == 2 and "none.h5: no such recording file" in done.stderr
    assert "training run 'paper-local'" in done.stderr and "--run paper names the committed reference" in done.stderr
    assert (tree_digest(models), tree_digest(results)) == before


def test_overwrite_of_the_committed_reference_is_refused_without_replace_reference(tmp_path):
    models, results = committed_run(tmp_path)
    before = tree_digest(models), tree_digest(results)
    done = train_dirs(models, results, "--run", "paper", "--overwrite")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "committed reference run 'paper'" in done.stderr and "--replace-reference" in done.stderr
    alone = train_dirs(models, results, "--run", "paper", "--replace-reference")
    assert alone.returncode == 2 and "--replace-reference applies with --overwrite only" in alone.stderr
    assert (tree_digest(models), tree_digest(results)) == before


def test_a_run_whose_weights_differ_from_its_metadata_is_named_not_trained_over(tmp_path):
    import json

    run = tmp_path / "models" / "mine"
    run.mkdir(parents=True)
    meta = json.loads((ROOT / "models" / "paper" / "metadata.json").read_text())
    (run / "metadata.json").write_text(json.dumps(meta))
    (run / "weights.h5").write_bytes(b"not the weights")
    done = train_dirs(tmp_path / "models", tmp_path / "results", "--run", "mine")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "weights.h5" in done.stderr and "--overwrite retrains it" in done.stderr
    assert (run / "weights.h5").read_bytes() == b"not the weights"


def test_epoch_progress_logs_an_eta_every_tenth_in_a_pipe_and_counts_from_a_resumed_epoch(caplog):
    import logging

    from maghand.net.training import EpochProgress, fit_verbosity

    assert fit_verbosity("palm", 2) == (2, [])
    verbose, (bar,) = fit_verbosity("palm", "epochs")
    assert verbose == 0 and isinstance(bar, EpochProgress)
    bar.set_params({"epochs": 20})
    with caplog.at_level(logging.INFO, logger="maghand.net.training"):
        for epoch in range(6, 20):  # resumed after epoch 6
            bar.on_epoch_begin(epoch)
            bar.on_epoch_end(epoch, {"loss": 0.5, "val_loss": 0.25})
        bar.on_train_end()
    lines = [r.getMessage() for r in caplog.records]
    assert [line.split(":")[0] for line in lines] == [f"[palm] epoch {n}/20" for n in (8, 10, 12, 14, 16, 18, 20)]
    assert "loss 0.5, val_loss 0.25; ETA" in lines[0] and lines[-1].endswith("ETA 00:00")
    assert bar.bar.disable and bar.first == 6  # no bar outside a terminal; the ETA from the resumed epoch on


@pytest.mark.parametrize("portable", [False, True])
def test_a_weights_only_export_removes_what_an_earlier_export_left_and_all_writes_every_format(
    tmp_path, monkeypatch, portable
):
    """``--export weights`` (``portable=False``) writes weights.h5 and removes the SavedModel, the portable files and
    derived.json an earlier training of the run left (metadata.json lists every file the folder holds); ``all``
    writes each format. The writers are stand-ins (each format's own export: tests/test_runtimes.py)."""
    from maghand.net import export, weights

    def writer(name):
        def write(palm, fingers, path):
            path = Path(path)
            path.mkdir(exist_ok=True) if name == "savedmodel" else path.write_text(name)
            return path

        return write

    monkeypatch.setattr(weights, "write_weights", writer("weights.h5"))
    monkeypatch.setattr(export, "export_savedmodel", writer("savedmodel"))
    monkeypatch.setattr(
        export, "export_portable", lambda palm, fingers, d: [writer(n)(palm, fingers, d / n) for n in PORTABLE]
    )
    run = tmp_path / "run"
    (run / "savedmodel" / "variables").mkdir(parents=True)
    for name in (*PORTABLE, "derived.json", "palm.keras"):
        (run / name).write_text("earlier")
    written = export.export_run(None, None, run, portable=portable)
    assert [p.name for p in written] == ["weights.h5", *(("savedmodel", *PORTABLE) if portable else ())]
    left = sorted(p.name for p in run.iterdir())
    if portable:
        assert left == sorted(["weights.h5", "savedmodel", *PORTABLE, "derived.json", "palm.keras"])
        assert all((run / n).read_text() == n for n in PORTABLE)  # written anew
    else:
        assert left == ["palm.keras", "weights.h5"]  # the Keras files are the training's own (written before)


PORTABLE = ("model.tflite", "model.onnx")
