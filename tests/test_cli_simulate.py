import subprocess
import sys

import numpy as np

from maghand.io import recording
from tests.conftest import ROOT


def test_simulate_paper_writes_two_different_sessions(tmp_path):
    out = tmp_path / "paper"
    subprocess.run(
        [sys.executable, "reproduce/simulate.py", "--protocol", "paper", "--out", str(out)],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    train, evaluation = recording.load(out / "train.h5"), recording.load(out / "eval.h5")
    assert train.n_frames == 5120 and evaluation.n_frames == 498
    assert train.attrs["seed"] != evaluation.attrs["seed"]
    assert not np.allclose(train.pose_true[:498, 7:], evaluation.pose_true[:, 7:])


def test_simulate_free_with_frames(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "reproduce/simulate.py",
            "--protocol",
            "free",
            "--frames",
            "300",
            "--seed",
            "9",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
        text=True,
    )
    rec = recording.load(tmp_path / "free_9.h5")
    assert rec.n_frames == 300 and rec.attrs["protocol"] == "free"
    assert "wrote" in result.stdout


def test_simulate_help_explains_every_option_with_its_default(capsys):
    """--protocol, --config and --hand had no help, and no default was shown."""
    import pytest

    from maghand.cli import main

    with pytest.raises(SystemExit) as done:
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert done.value.code == 0
    assert "the motion protocol (docs/simulator.md) (default: paper)" in text
    assert "(default: configs/paper.yaml)" in text and "the simulated hand (default: right)" in text
