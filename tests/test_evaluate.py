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


def _scored_folder(tmp_path, rows=40, seed=0):
    """A results folder as evaluate writes it (metrics.json, errors.csv) from random per-frame errors."""
    from maghand.net.evaluation import ERRORS_DIGITS, METRICS_DIGITS
    from maghand.report import rounded

    rng = np.random.default_rng(seed)
    table = pd.DataFrame(
        {
            "frame": np.arange(rows),
            "time_s": np.arange(rows) / 30,
            "palm_position_m": rng.uniform(1e-4, 5e-3, rows),
            "palm_rotation_quat": rng.uniform(1e-3, 3e-2, rows),
            "index_distal_flexion_deg": rng.uniform(0.01, 12.0, rows),
        }
    )
    report = rounded(
        {
            "palm_position_m": {"median": float(table["palm_position_m"].median()), "n": rows},
            "scored_against": "recorded",
            "evaluation_data": {"path": "data/paper/eval.h5", "fingerprint_sha256": "9e28"},
        },
        METRICS_DIGITS,
    )
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "metrics.json").write_text(json.dumps(report, indent=2))
    (folder / "errors.csv").write_text(table.to_csv(index=False, float_format=f"%.{ERRORS_DIGITS}g"))
    return folder, table, report


@pytest.mark.parametrize(
    "column, within",
    [
        ("palm_position_m", 1e-6),  # CPU noise: under 1 µm
        ("index_distal_flexion_deg", 1e-3),  # under a thousandth of a degree
        ("palm_rotation_quat", 1e-5),
        ("frame", 0.0),  # frames and times exactly
        ("time_s", 0.0),
    ],
)
@pytest.mark.parametrize("factor", [0.9, 1.1])
def test_a_rescore_within_float_noise_of_the_folder_reproduces_it_and_beyond_it_does_not(
    tmp_path, column, within, factor
):
    """Per-frame errors within REPRODUCED_WITHIN of errors.csv (per its column's unit) and one unit of its last
    digit, on both sides of that bound; one frame changed is enough."""
    from maghand.net.evaluation import ERRORS_DIGITS, reproduces

    folder, table, report = _scored_folder(tmp_path)
    assert reproduces(folder, report, table.to_csv(index=False, float_format=f"%.{ERRORS_DIGITS}g"))
    changed = pd.read_csv(folder / "errors.csv")  # as written: the other frames equal
    value = changed.loc[7, column]
    if within:
        changed.loc[7, column] = value + factor * (within + 10.0 ** (1 - ERRORS_DIGITS) * abs(value))
    else:  # exact: a frame number one off (an integer column), a time a millisecond
        changed.loc[7, column] = value + (1 if column == "frame" else factor * 1e-3)
    text = changed.to_csv(index=False, float_format="%.12g")
    assert reproduces(folder, report, text) is (factor < 1 and within > 0)


def test_a_rescore_with_other_numbers_texts_or_rows_than_its_report_is_written_anew(tmp_path):
    from maghand.net.evaluation import ERRORS_DIGITS, reproduces

    folder, table, report = _scored_folder(tmp_path)
    text = table.to_csv(index=False, float_format=f"%.{ERRORS_DIGITS}g")
    median = report["palm_position_m"]["median"]
    assert reproduces(folder, {**report, "palm_position_m": {"median": median * (1 + 0.9e-3), "n": 40}}, text)
    assert not reproduces(folder, {**report, "palm_position_m": {"median": median * (1 + 1.1e-3), "n": 40}}, text)
    assert not reproduces(folder, {**report, "palm_position_m": {"median": median, "n": 41}}, text)
    assert not reproduces(folder, {**report, "scored_against": "exact"}, text)
    assert not reproduces(folder, {**report, "full_history": {}}, text)  # a key more: a report of another kind
    # the same session simulated on another CPU: other bits, the same frames (their errors compared above)
    assert reproduces(
        folder, {**report, "evaluation_data": {"path": "data/paper/eval.h5", "fingerprint_sha256": "9c41"}}, text
    )
    assert not reproduces(
        folder, {**report, "evaluation_data": {"path": "other.h5", "fingerprint_sha256": "9e28"}}, text
    )
    assert not reproduces(folder, report, table.iloc[:-1].to_csv(index=False))  # a frame fewer
    assert not reproduces(folder, report, table.drop(columns="palm_rotation_quat").to_csv(index=False))
    with_nan = table.copy()
    with_nan.loc[3, "palm_position_m"] = np.nan
    assert not reproduces(folder, report, with_nan.to_csv(index=False))
    (folder / "errors.csv").write_text("not, a table\n\x00")
    assert not reproduces(folder, report, text)
    (folder / "metrics.json").unlink()
    assert not reproduces(folder, report, text)
