"""Resumable training: a killed generalist run resumes where it stopped and ends as an uninterrupted one."""

import re
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest

from tests.conftest import reproduce_command

ROOT = Path(__file__).resolve().parents[1]
EPOCHS = 4  # quick epochs take a second or two: the kill after the second lands mid-run (two more and the export left)


def train_command(tmp: Path, run: str, *more: str) -> list[str]:
    config = str(ROOT / "configs" / "general.yaml")
    command = ("--config", config, "--quick", "--epochs", str(EPOCHS), "--run", run, *more)
    return reproduce_command("train.py", tmp, *command)


def history(tmp: Path, run: str) -> pd.DataFrame:
    return pd.read_csv(tmp / "results" / run / "history_general.csv")


@pytest.mark.slow
def test_a_killed_run_resumes_and_ends_like_an_uninterrupted_one(tmp_path):
    # Both keep their weights alone (--export weights: the SavedModel and the portable files derived on first use;
    # the default export of them all: test_clean_clone.py).
    command = ("--export", "weights")
    whole = subprocess.run(train_command(tmp_path, "whole", *command), capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]
    # The same run, killed (SIGKILL: no clean-up) once its second epoch is on disk.
    killed = train_command(tmp_path, "killed", *command)
    proc = subprocess.Popen(killed, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    csv = tmp_path / "results" / "killed" / "history_general.csv"
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if csv.exists() and len(pd.read_csv(csv)) >= 2:
            proc.kill()
            break
        time.sleep(0.05)
    proc.wait()
    assert proc.returncode != 0, "the run finished before it could be killed"
    assert not (tmp_path / "models" / "killed" / "metadata.json").exists()
    resumed = subprocess.run(killed, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    started = int(re.search(r"from epoch (\d+)", resumed.stderr).group(1))
    assert 3 <= started <= EPOCHS  # where it stopped, not from the start
    a, b = history(tmp_path, "whole"), history(tmp_path, "killed")
    assert a["epoch"].nunique() == b["epoch"].nunique() == EPOCHS
    last_a, last_b = a.groupby("epoch").last().iloc[-1], b.groupby("epoch").last().iloc[-1]
    for column in [c for c in a.columns if c.startswith("val_")]:
        assert abs(last_a[column] - last_b[column]) <= 1e-3 * abs(last_a[column]) + 1e-6, column
    # Finished: what train.py asks before it trains (a finished run is not trained again: test_train_cli)
    from maghand.net.run import DERIVABLE, finished, open_run

    assert finished(tmp_path / "models" / "killed") and finished(tmp_path / "models" / "whole")
    for run in ("whole", "killed"):  # to be derived where first served
        assert open_run(tmp_path / "models" / run).missing() == list(DERIVABLE)
        assert not any((tmp_path / "models" / run / name).exists() for name in DERIVABLE)
    assert "exported: weights.h5\n" in resumed.stderr
