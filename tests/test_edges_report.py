"""maghand.report's statistics at a session's edges and its rounding, against values written out here: one
error alone, two (the percentiles interpolated between them), NaN counted by finite_fraction only, and
``rounded`` to significant digits (not decimals) through nested reports, leaving integers, zero and NaN."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from maghand.report import rounded, summarize


def test_one_error_is_every_statistic_and_two_are_interpolated():
    assert summarize(np.array([[0.003]])) == {"median": 0.003, "mean": 0.003, "p90": 0.003, "p99": 0.003, "n": 1}
    two = summarize(np.array([1.0, 3.0]))  # numpy's linear percentiles: 1 + q (3 - 1)
    assert two == {"median": 2.0, "mean": 2.0, "p90": pytest.approx(2.8), "p99": pytest.approx(2.98), "n": 2}
    assert summarize(np.array([np.nan, np.nan, 1.0]), ("finite_fraction", "n")) == {
        "finite_fraction": 1 / 3,
        "n": 3,
    }


def test_rounding_keeps_significant_digits_through_a_nested_report():
    report = {"a": 0.000123456789, "b": [123456.789, (2.0 / 3.0, 7)], "c": {"d": 0.0, "e": float("nan"), "f": 5}}
    out = rounded(report, 4)
    assert out["a"] == 0.0001235 and out["b"][0] == 123500.0 and out["b"][1] == [0.6667, 7]
    assert out["c"]["d"] == 0.0 and math.isnan(out["c"]["e"]) and out["c"]["f"] == 5 and isinstance(out["c"]["f"], int)
    assert rounded(1.23456789) == 1.23457  # six by default


def test_the_suite_overview_leaves_an_estimator_the_file_lacks_empty_and_a_session_it_lacks_out():
    from maghand.report import SUITE_ESTIMATORS, cells, suite_overview

    stats = {name: {"median": value} for name, value in zip(HEADLINE_NAMES, (0.001, 2.0, 3.0))}
    compare = {"sessions": {"free": {"estimators": {"refined": stats}}, "not a suite session": {"estimators": {}}}}
    lines = suite_overview(compare)
    assert len(lines) == 3  # header, rule, the one suite session the file has
    row = [c.strip() for c in lines[2].strip("|").split("|")]
    assert row[0] == "free" and len(row) == 1 + len(SUITE_ESTIMATORS)
    assert row[1 + SUITE_ESTIMATORS.index("refined")] == cells(stats)
    assert [c for i, c in enumerate(row[1:]) if SUITE_ESTIMATORS[i] != "refined"] == [""] * 4


HEADLINE_NAMES = ("palm_position_m", "palm_rotation_deg", "finger_angle_deg")


def test_an_unknown_generated_block_names_the_blocks_there_are():
    from maghand.report import update_generated

    with pytest.raises(ValueError) as err:
        update_generated("<!-- generated: nope from x.json -->\nold\n<!-- end -->", Path("."))
    assert str(err.value) == (
        "generated block 'nope' from 'x.json': known blocks are "
        "paper from results/paper/metrics.json, suite from results/compare/metrics.json"
    )


def test_medians_are_each_named_errors_median_fingers_over_every_frame_and_joint():
    from maghand.report import medians

    errors = {
        "palm_position_m": np.array([0.003, 0.001, 0.002]),
        "palm_rotation_deg": np.array([4.0, 1.0, 2.0, 3.0]),
        "finger_angle_deg": np.array([[1.0, 9.0], [5.0, 7.0]]),
        "unused": np.array([100.0]),
    }
    assert medians(errors) == {"palm_position_m": 0.002, "palm_rotation_deg": 2.5, "finger_angle_deg": 6.0}
    assert medians(errors, ("unused",)) == {"unused": 100.0}


def test_write_report_writes_the_indented_metrics_and_the_readme_into_a_new_folder(tmp_path):
    import json

    from maghand.report import write_report

    out = tmp_path / "new" / "results"
    write_report(out, {"a": {"b": 1.5}}, "# Results\n")
    assert (out / "metrics.json").read_text() == '{\n  "a": {\n    "b": 1.5\n  }\n}'
    assert json.loads((out / "metrics.json").read_text()) == {"a": {"b": 1.5}}
    assert (out / "README.md").read_text() == "# Results\n"
    assert sorted(p.name for p in out.iterdir()) == ["README.md", "metrics.json"]
    write_report(out, {"a": 2}, "# Again\n")  # a report regenerated into its folder, which exists
    assert json.loads((out / "metrics.json").read_text()) == {"a": 2} and (out / "README.md").read_text() == "# Again\n"


def test_a_generated_block_of_many_lines_is_rewritten_from_its_metrics_with_ours_over_the_papers(tmp_path):
    """A paper block whose old table spans several lines, under a root whose results/paper/metrics.json has three
    times the paper's medians: the block becomes the table of ours, the paper's and ours / paper = 3.0x (not
    1/3), the text around it untouched; --check finds the stale page (exit 1), a rewrite makes it current."""
    import json

    from maghand.report import PAPER_MEDIANS, main, update_generated

    (tmp_path / "results" / "paper").mkdir(parents=True)
    metrics = {name: {"median": 3 * value} for name, value in PAPER_MEDIANS.items()}
    (tmp_path / "results" / "paper" / "metrics.json").write_text(json.dumps(metrics))
    head = "<!-- generated: paper from results/paper/metrics.json -->\n"
    page = f"intro\n{head}| old | table |\n|---|---|\n| 1 | 2 |\n<!-- end -->\noutro\n"
    expected = (
        f"intro\n{head}| measure | ours: median | paper: median | ours / paper |\n|---|---|---|---|\n"
        "| palm position (mm) | 1.2 | 0.4 | 3.0× |\n"  # 3 x 0.4 mm
        "| palm rotation (quat. dist.) | 0.0147 | 0.0049 | 3.0× |\n"
        "| finger angles (°) | 6.2 | 2.07 | 3.0× |\n"  # 3 x 2.0654 degrees to three figures
        "<!-- end -->\noutro\n"
    )
    assert update_generated(page, tmp_path) == expected
    path = tmp_path / "page.md"
    path.write_text(page)
    assert main(["--check", "--root", str(tmp_path), str(path)]) == 1 and path.read_text() == page
    assert main(["--root", str(tmp_path), str(path)]) == 0 and path.read_text() == expected
    assert main(["--check", "--root", str(tmp_path), str(path)]) == 0
