"""reproduce/evaluate.py end to end on the shared --quick run."""

import json
import subprocess

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from tests.conftest import ROOT, reproduce_command


@pytest.mark.slow
def test_evaluate_quick_run_writes_metrics_tables_and_figures(quick_run):
    base = quick_run["base"]
    result = subprocess.run(
        reproduce_command("evaluate.py", base),  # no --run: the run just trained (the newest finished one)
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "scoring run 'quick'" in result.stderr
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


def test_evaluate_missing_run_is_a_clear_error(tmp_path, capsys):
    """In this process (the refusal is the script's error boundary's, as in a process of its own)."""
    from tests.docs_examples import script

    argv = ["--run", "nothing", "--models-dir", str(tmp_path), "--results-dir", str(tmp_path / "results")]
    assert script(ROOT / "reproduce" / "evaluate.py").main(argv) == 2
    assert "no trained run" in capsys.readouterr().err


def test_fig5_marks_the_papers_medians_and_the_reference_and_tells_overlapping_curves_apart(tmp_path, monkeypatch):
    from matplotlib.lines import Line2D

    from maghand import plots
    from maghand.net.evaluation import reference_errors
    from maghand.report import PAPER_MEDIANS

    figures = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path: figures.append(fig) or path)
    reference = reference_errors(ROOT / "results" / "paper")
    frames = np.arange(len(reference["palm_position_m"]))
    plots.plot_error_figure(frames, reference, tmp_path / "f.png", 5, PAPER_MEDIANS, reference, "paper")
    for ax, paper in zip(figures[0].axes[::2], ("0.4", "0.0049", "2.065")):
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert f"paper: median {paper}" in labels and "run 'paper' (reference)" in labels
        curves = sorted(
            (c for c in ax.get_lines() if not c.get_label().startswith(("median", "paper"))), key=Line2D.get_zorder
        )
        assert len(curves) == 3
        for k, upper in enumerate(curves[1:]):  # a curve drawn over another leaves it visible: thinner or dashed
            for lower in curves[: k + 1]:
                assert upper.get_zorder() > lower.get_zorder()
                assert upper.get_linewidth() < lower.get_linewidth() or upper.get_linestyle() != "-"
    plots.plot_error_figure(frames, reference, tmp_path / "g.png", 5)
    labels = [t.get_text() for t in figures[1].axes[0].get_legend().get_texts()]
    assert not any("paper" in label for label in labels)


def test_a_png_carries_no_version_and_reports_are_rounded(tmp_path):
    import matplotlib.pyplot as plt

    from maghand import plots
    from maghand.report import rounded

    fig, _ = plt.subplots()
    path = plots.save_figure(fig, tmp_path / "x.png")
    assert b"Software" not in path.read_bytes() and b"atplotlib" not in path.read_bytes()
    assert rounded({"a": [0.0014383046200456785, 3, 0.0], "b": {"c": 2.0210987495}}, 6) == {
        "a": [0.00143830, 3, 0.0],
        "b": {"c": 2.02110},
    }


def test_the_reference_is_drawn_beside_a_run_scored_against_the_same_truth_only(tmp_path):
    import json

    from maghand.net.evaluation import comparable

    ours, reference = tmp_path / "mine", tmp_path / "paper"
    for folder, truth in ((ours, "exact"), (reference, "recorded")):
        folder.mkdir()
        (folder / "metrics.json").write_text(json.dumps({"scored_against": truth}))
    assert comparable(reference, ours, "recorded") and not comparable(reference, ours, "exact")
    assert not comparable(ours, ours, "exact")  # the reference itself
    assert not comparable(tmp_path / "none", ours, "recorded")
