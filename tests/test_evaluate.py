"""reproduce/evaluate.py end to end on the shared --quick run."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from tests.conftest import ROOT


@pytest.mark.slow
def test_evaluate_quick_run_writes_metrics_tables_and_figures(quick_run):
    base = quick_run["base"]
    result = subprocess.run(
        [
            sys.executable,
            "reproduce/evaluate.py",
            "--run",
            "quick",
            "--models-dir",
            str(base / "models"),
            "--results-dir",
            str(base / "results"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    out = quick_run["results_dir"]
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg"):
        assert {"median", "mean", "p90", "p99"} <= set(metrics[key])
        assert metrics[key]["median"] > 0
    assert "full_history" in metrics and "finger_angle_deg_per_finger" in metrics
    errors = pd.read_csv(out / "errors.csv")
    assert len(errors) == metrics["evaluation_data"]["scored_frames"]
    assert "index_distal_flexion_deg" in errors
    readme = (out / "README.md").read_text()
    assert "2.0654" in readme and f"{metrics['finger_angle_deg']['median']:.4g}" in readme
    for name in ("fig4_loss.png", "fig5_errors.png", "skeletons.png"):
        image = Image.open(out / name)
        assert image.size[0] > 300 and len(np.unique(np.asarray(image.convert("L")))) > 10, name


def test_evaluate_missing_run_is_a_clear_error(tmp_path):
    result = subprocess.run(
        [sys.executable, "reproduce/evaluate.py", "--run", "nothing", "--models-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert "no trained run" in result.stderr and "Traceback" not in result.stderr
