"""Every result in one vocabulary: the metric names, their statistics, and the Markdown and JSON writers.

A metric's name is the recording format's and ends in its unit (``palm_position_m`` in metres,
``palm_rotation_deg`` in degrees, ``palm_rotation_quat`` the paper's unitless quaternion distance,
``finger_angle_deg`` in degrees); a statistic's name is ``median``, ``mean``, ``p90``, ``p99`` or ``n``.
``metrics.json`` files keep SI values under those names; only a table scales them for display
(:data:`MEASURES`). Every ``reproduce/`` script and ``maghand.net.evaluation`` write their tables with
:func:`table` and their files with :func:`write_report`, and the README's result tables are blocks
generated from the committed ``metrics.json`` files (:func:`update_generated`, ``python -m maghand.report``).

>>> from maghand.report import MEASURES, cells
>>> MEASURES["palm_position_m"].label
'palm position (mm)'
>>> cells({"palm_position_m": {"median": 0.00144}, "palm_rotation_deg": {"median": 2.0},
...        "finger_angle_deg": {"median": 3.53}})
'1.44 / 2 / 3.53'
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import json
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maghand.io.outputs import write_text_atomically


@dataclass(frozen=True)
class Measure:
    """How one metric is shown: its name in words, the unit of a table cell, and the factor from its SI value."""

    name: str
    unit: str
    scale: float = 1.0

    @property
    def label(self) -> str:
        """ "palm position (mm)": the name with the unit a table shows it in."""
        return f"{self.name} ({self.unit})"

    def show(self, value: float, digits: int = 3) -> str:
        """The value (in the metric's SI unit) as a table shows it, to ``digits`` significant figures."""
        return f"{value * self.scale:.{digits}g}"


#: The metrics of maghand.metrics.per_frame_errors a report shows, by their names (values in the named unit).
MEASURES = {
    "palm_position_m": Measure("palm position", "mm", 1e3),
    "palm_rotation_deg": Measure("palm rotation", "°"),
    "palm_rotation_quat": Measure("palm rotation", "quat. dist."),
    "finger_angle_deg": Measure("finger angles", "°"),
}
#: The three errors most tables give, in this order: palm position, palm rotation (geodesic), finger angles.
HEADLINE = ("palm_position_m", "palm_rotation_deg", "finger_angle_deg")
#: The paper's three measures (Fig. 5): its rotation error is the quaternion distance.
PAPER_MEASURES = ("palm_position_m", "palm_rotation_quat", "finger_angle_deg")
#: The paper's three medians on its evaluation session (Fig. 5): the reference lines our reports compare with.
PAPER_MEDIANS = {"palm_position_m": 0.0004, "palm_rotation_quat": 0.0049, "finger_angle_deg": 2.0654}
#: Every statistic a summary may hold, by name: a function of the flattened errors.
STATISTICS = {
    "median": lambda v: float(np.median(v)),
    "mean": lambda v: float(np.mean(v)),
    "p90": lambda v: float(np.percentile(v, 90)),
    "p99": lambda v: float(np.percentile(v, 99)),
    "n": lambda v: int(v.size),
    "finite_fraction": lambda v: float(np.isfinite(v).sum() / v.size),
}
#: What a summary holds unless told otherwise.
SUMMARY = ("median", "mean", "p90", "p99", "n")


def summarize(values: np.ndarray, statistics: Sequence[str] = SUMMARY) -> dict[str, float]:
    """The named statistics (:data:`STATISTICS`) of a set of errors, flattened, in the errors' unit."""
    flat = np.asarray(values, dtype=float).ravel()
    return {name: STATISTICS[name](flat) for name in statistics}


def medians(errors: Mapping[str, np.ndarray], names: Sequence[str] = HEADLINE) -> dict[str, float]:
    """The median of each named per-frame error (finger angles over every frame and joint), in its unit."""
    return {name: float(np.median(errors[name])) for name in names}


def cells(
    stats: Mapping[str, Mapping[str, float]],
    names: Sequence[str] = HEADLINE,
    statistic: str = "median",
    separator: str = " / ",
) -> str:
    """One table cell: a statistic of several metrics, each shown in its table unit ("1.44 / 2.01 / 3.26")."""
    return separator.join(MEASURES[name].show(stats[name][statistic]) for name in names)


def table(header: Sequence[str], rows: Iterable[Sequence[object]]) -> list[str]:
    """A Markdown table's lines: the header, the rule, one line per row (cells as given, ``None`` empty)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join("" if c is None else str(c) for c in row) + " |" for row in rows]
    return lines


def rounded(value, digits: int = 6):
    """``value`` (a report: dicts, lists, numbers) with every float rounded to ``digits`` significant digits, so
    that float noise below them (another thread count, another CPU) does not change the file written."""
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [rounded(v, digits) for v in value]
    if isinstance(value, float) and np.isfinite(value) and value != 0:
        return float(f"{value:.{digits}g}")
    return value


def write_report(out_dir: Path, report: dict, readme: str) -> None:
    """``out_dir``/metrics.json (the report, indented) and README.md (its tables), each renamed into place."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomically(out_dir / "metrics.json", json.dumps(report, indent=2))
    write_text_atomically(out_dir / "README.md", readme)


# The README's result tables -------------------------------------------------------------------------------------


def paper_table(metrics: dict) -> list[str]:
    """Our medians on the paper's evaluation session beside the paper's (results/paper/metrics.json)."""
    ratio = {k: metrics[k]["median"] / PAPER_MEDIANS[k] for k in PAPER_MEASURES}
    return table(
        ["measure", "ours: median", "paper: median", "ours / paper"],
        [
            [
                MEASURES[k].label,
                MEASURES[k].show(metrics[k]["median"]),
                MEASURES[k].show(PAPER_MEDIANS[k]),
                f"{ratio[k]:.1f}×",
            ]
            for k in PAPER_MEASURES
        ],
    )


#: The estimators of the README's suite table (names of results/compare/metrics.json), in its column order.
SUITE_ESTIMATORS = ("CNN paper", "CNN general", "refined", "refined, lag 3", "direct fit to voltages")
#: Its rows: sessions of the evaluation suite (maghand.net.suite) that show one kind of variation each.
SUITE_SESSIONS = ("paper evaluation", "free", "left +x", "hand x1.12", "snr 34 dB", "unit ±3/10 %, hand x1.08")


def suite_overview(compare: dict) -> list[str]:
    """Medians palm mm / rotation ° / fingers ° of the main estimators on a few suite sessions
    (results/compare/metrics.json; a session or estimator the file lacks is left out or empty)."""
    sessions = [s for s in SUITE_SESSIONS if s in compare["sessions"]]
    rows = []
    for name in sessions:
        estimators = compare["sessions"][name]["estimators"]
        rows.append([name, *(cells(estimators[e]) if e in estimators else None for e in SUITE_ESTIMATORS)])
    return table(["session", *SUITE_ESTIMATORS], rows)


#: README blocks: name -> (the metrics file it is generated from, relative to the repository, the writer).
GENERATORS = {
    "paper": ("results/paper/metrics.json", paper_table),
    "suite": ("results/compare/metrics.json", suite_overview),
}
_BLOCK = re.compile(r"(<!-- generated: (?P<name>[\w-]+) from (?P<source>\S+) -->\n)(?P<body>.*?)(<!-- end -->)", re.S)


def update_generated(text: str, root: Path) -> str:
    """``text`` with every generated block rewritten from its metrics file under ``root``.

    A block is ``<!-- generated: NAME from PATH -->`` ... ``<!-- end -->``; NAME picks the writer
    (:data:`GENERATORS`) and must name its own metrics file. An unknown name or a wrong file is a ValueError.
    """

    def render(match: re.Match) -> str:
        name, source = match["name"], match["source"]
        if name not in GENERATORS or GENERATORS[name][0] != source:
            raise ValueError(
                f"generated block {name!r} from {source!r}: known blocks are "
                + ", ".join(f"{n} from {s}" for n, (s, _) in GENERATORS.items())
            )
        writer = GENERATORS[name][1]
        body = "\n".join(writer(json.loads((root / source).read_text()))) + "\n"
        return match.group(1) + body + match.group(5)

    return _BLOCK.sub(render, text)


@error_boundary("python -m maghand.report")
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m maghand.report [--check] FILE...``: regenerate (or check) the generated tables of Markdown files."""
    parser = argparse.ArgumentParser(prog="python -m maghand.report", description=main.__doc__)
    parser.add_argument("files", nargs="+", type=Path, help="Markdown files with generated blocks (README.md)")
    parser.add_argument("--root", type=Path, default=Path("."), help="the repository the metrics paths are under")
    parser.add_argument("--check", action="store_true", help="only report files whose tables disagree (exit 1)")
    args = parser.parse_args(argv)
    stale = []
    for path in args.files:
        text = path.read_text()
        new = update_generated(text, args.root)
        if new != text:
            stale.append(path)
            if not args.check:
                write_text_atomically(path, new)
    for path in stale:
        print(f"{path}: {'tables disagree with their metrics' if args.check else 'tables regenerated'}")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
