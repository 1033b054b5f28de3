"""maghand.report: the statistics against numpy's definitions, and every committed table against its metrics file."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from maghand import report

ROOT = Path(__file__).resolve().parents[1]
#: reproduce/ script -> the results folder whose README.md (and extra tables) it writes from metrics.json.
SCRIPTS = {
    "snr": "snr",
    "compare": "compare",
    "calibration_study": "calibration",
    "distortion": "distortion",
    "selfcal": "selfcal",
}
#: Results folders written by reproduce/evaluate.py (maghand.net.evaluation.run_readme).
RUNS = ("paper", "general", "recorded")


def script(name: str):
    spec = importlib.util.spec_from_file_location(f"reproduce_{name}", ROOT / "reproduce" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def metrics_of(folder: str) -> dict:
    return json.loads((ROOT / "results" / folder / "metrics.json").read_text())


def test_statistics_in_closed_form():
    values = np.arange(101.0).reshape(1, 101)[:, ::-1]  # 100 ... 0: the order and the shape must not matter
    out = report.summarize(values)
    assert out == {"median": 50.0, "mean": 50.0, "p90": 90.0, "p99": 99.0, "n": 101}
    assert report.summarize(np.array([1.0, np.nan, np.inf, 2.0]), ("finite_fraction", "n")) == {
        "finite_fraction": 0.5,
        "n": 4,
    }


def test_a_cell_shows_each_value_in_its_table_unit():
    stats = {
        "palm_position_m": {"median": 0.0012345},
        "palm_rotation_deg": {"median": 2.5},
        "finger_angle_deg": {"median": 10.0},
    }
    assert report.cells(stats) == "1.23 / 2.5 / 10"
    assert report.MEASURES["palm_position_m"].show(0.0004) == "0.4"


def test_a_table_has_one_rule_cell_per_column():
    lines = report.table(["a", "b", "c"], [[1, None, "x"]])
    assert lines == ["| a | b | c |", "|---|---|---|", "| 1 |  | x |"]


@pytest.mark.parametrize("name", list(SCRIPTS))
def test_each_results_readme_is_its_metrics_file(name):
    module, folder = script(name), ROOT / "results" / SCRIPTS[name]
    metrics = metrics_of(SCRIPTS[name])
    assert module.readme(metrics) == (folder / "README.md").read_text(), (
        f"results/{SCRIPTS[name]}/README.md disagrees with its metrics.json: run reproduce/{name}.py"
    )
    if name == "compare":
        assert module.summary(metrics) == (folder / "summary.md").read_text()


@pytest.mark.parametrize("run", RUNS)
def test_each_run_readme_is_its_metrics_file(run):
    from maghand.net.evaluation import run_readme

    folder = ROOT / "results" / run
    config = yaml.safe_load((folder / "config.yaml").read_text())
    expected = run_readme(metrics_of(run), config, run, folder, ROOT / "results" / "compare" / "metrics.json")
    assert expected == (folder / "README.md").read_text(), (
        f"results/{run}/README.md disagrees with its metrics.json: run reproduce/evaluate.py --run {run}"
    )


def test_the_readme_tables_are_the_metrics_files():
    text = (ROOT / "README.md").read_text()
    assert text.count("<!-- generated: ") == len(report.GENERATORS)
    assert report.update_generated(text, ROOT) == text, "README.md tables are stale: python -m maghand.report README.md"


def test_a_stale_table_is_found_and_regenerated(tmp_path):
    (tmp_path / "results" / "paper").mkdir(parents=True)
    metrics = {k: {"median": v * 2} for k, v in report.PAPER_MEDIANS.items()}
    (tmp_path / "results" / "paper" / "metrics.json").write_text(json.dumps(metrics))
    page = tmp_path / "page.md"
    page.write_text(
        "before\n<!-- generated: paper from results/paper/metrics.json -->\n| stale |\n<!-- end -->\nafter\n"
    )
    assert report.main(["--check", "--root", str(tmp_path), str(page)]) == 1
    assert report.main(["--root", str(tmp_path), str(page)]) == 0
    text = page.read_text()
    assert "| stale |" not in text and "2.0×" in text and text.startswith("before\n") and text.endswith("after\n")
    assert report.main(["--check", "--root", str(tmp_path), str(page)]) == 0


def test_a_block_naming_another_file_is_refused():
    with pytest.raises(ValueError, match="paper"):
        report.update_generated("<!-- generated: paper from results/x.json -->\n<!-- end -->", ROOT)


@pytest.mark.parametrize("page", sorted(p.name for p in (ROOT / "docs").glob("*.md")))
def test_the_docs_tables_are_the_metrics_files(page):
    text = (ROOT / "docs" / page).read_text()
    assert report.update_generated(text, ROOT) == text, f"docs/{page} tables are stale: python -m maghand.report"


def test_the_symmetry_tables_are_the_conditions_files():
    """results/symmetry/README.md's tables from each run's conditions.json (the lines above them name the runs'
    training, from models that are not committed)."""
    module = script("symmetry")
    tables = {
        run: json.loads((ROOT / "results" / run / "conditions.json").read_text())["medians"]
        for run in ("paper", "paper_d4", "all8")
    }
    text, expected = (ROOT / "results" / "symmetry" / "README.md").read_text(), module.readme(tables, ROOT / "models")
    assert text[text.index("## ") :] == expected[expected.index("## ") :]
