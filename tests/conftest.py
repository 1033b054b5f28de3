import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


import pytest  # noqa: E402


def fresh_python(code: str) -> subprocess.CompletedProcess:
    """Python ``code`` in a fresh interpreter (nothing imported yet) at the repository root, its output as text."""
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)


def reproduce_command(script: str, where: Path, *args: str) -> list[str]:
    """``python reproduce/SCRIPT ARGS`` with its runs in ``where``/models and its results in ``where``/results."""
    return [
        sys.executable,
        str(ROOT / "reproduce" / script),
        *args,
        *("--models-dir", str(where / "models"), "--results-dir", str(where / "results")),
    ]


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory):
    """One `reproduce/train.py --quick` run, shared by the model and evaluation tests."""
    import subprocess

    from maghand.io import recording

    base = tmp_path_factory.mktemp("quick")
    config = base / "quick.yaml"
    config.write_text(f"base: paper\ndata:\n  dir: {base / 'data' / 'paper'}\n")
    cmd = reproduce_command("train.py", base, "--quick", "--config", str(config), "--run", "quick", "--progress", "0")
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)
    import pandas as pd

    return {
        "base": base,
        "config": config,
        "model_dir": base / "models" / "quick",
        "results_dir": base / "results" / "quick",
        "history": pd.read_csv(base / "results" / "quick" / "history.csv"),
        "eval": recording.load(base / "data" / "quick" / "eval.h5"),
    }


@pytest.fixture(scope="session", autouse=True)
def derived_committed_runs():
    """The committed runs' SavedModel, LiteRT and ONNX files, derived from their weights.h5 once before any test
    (on a fresh clone: about 35 s), so that no test's adapter spends its start-up deadline deriving them."""
    from maghand.net.derived import ensure

    for run in ("general", "paper"):
        ensure(ROOT / "models" / run)


@pytest.fixture(autouse=True)
def maghand_logging():
    """A command run in-process (``maghand.cli.main([...])``) binds maghand's log to that test's stderr
    (logs.configure): undone after each test, so that the next one's caplog and capsys see its own lines."""
    import logging

    yield
    for name in ("maghand", "__main__"):
        logger = logging.getLogger(name)
        logger.handlers[:] = []
        logger.propagate = True
        logger.setLevel(logging.NOTSET)
