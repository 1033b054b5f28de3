"""reproduce/train.py refuses bad input with a clear message and a non-zero exit, no traceback."""

import hashlib
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from maghand.io import recording
from maghand.sim.simulator import Simulator
from tests.conftest import ROOT


def run_train(*args):
    return subprocess.run(
        [sys.executable, "reproduce/train.py", "--epochs", "1", *args], cwd=ROOT, capture_output=True, text=True
    )


def test_missing_data_file(tmp_path):
    result = run_train("--data", str(tmp_path / "none.h5"), "--models-dir", str(tmp_path))
    assert result.returncode == 2
    assert "none.h5: no such recording file" in result.stderr and "Traceback" not in result.stderr


def test_nan_voltages_named(tmp_path):
    path = recording.save(Simulator().session("paper", 50, seed=0), tmp_path / "nan.h5")
    with h5py.File(path, "a") as f:
        v = f["voltages"][()]
        v[3, 0, 0] = np.nan
        f["voltages"][...] = v
    result = run_train("--data", str(path), "--models-dir", str(tmp_path))
    assert result.returncode == 2
    assert "nan.h5" in result.stderr and "'voltages'" in result.stderr and "frame 3" in result.stderr
    assert "Traceback" not in result.stderr


def test_wrong_marker_count(tmp_path):
    rec = Simulator().session("paper", 50, seed=0)
    rec.voltages = rec.voltages[:, :5]
    rec.attrs["marker_frequencies_hz"] = rec.attrs["marker_frequencies_hz"][:5]
    path = recording.save(rec, tmp_path / "five.h5")
    result = run_train("--data", str(path), "--models-dir", str(tmp_path), "--results-dir", str(tmp_path))
    assert result.returncode == 2
    assert "five.h5: 5 marker channels" in result.stderr and "expects 7" in result.stderr


def tree_digest(path: Path) -> str:
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(file.relative_to(path).as_posix().encode() + file.read_bytes())
    return digest.hexdigest()


def test_the_main_job_never_changes_a_finished_run(tmp_path):
    """`train.py` on a finished run (such as the committed models/paper) says so and changes nothing."""
    import shutil

    models, results = tmp_path / "models", tmp_path / "results"
    shutil.copytree(ROOT / "models" / "paper", models / "paper")
    shutil.copytree(ROOT / "results" / "paper", results / "paper")
    before = tree_digest(models), tree_digest(results)
    done = subprocess.run(
        [sys.executable, "reproduce/train.py", "--models-dir", str(models), "--results-dir", str(results)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "already holds a finished run" in done.stderr
    assert (tree_digest(models), tree_digest(results)) == before
