"""Mutation score of the fast, pure modules with a real mutation tool (mutmut), beside benchmarks/mutants.py.

    python benchmarks/mutation_score.py                       # every listed module (see benchmarks/mutation.md)
    python benchmarks/mutation_score.py --modules maghand/metrics.py maghand/angles.py
    python benchmarks/mutation_score.py --survivors           # also print each surviving mutant's diff

mutmut (``pip install mutmut``) makes every mutant it knows of each function (operators, constants,
comparisons, arguments, returns) and runs the tests that cover the function against it. This script copies
the code and the tests that the modules' tests need to a temporary folder, writes mutmut's configuration
there (the repository's own pyproject.toml is not touched), runs ``mutmut run`` and prints the score per
module: killed / (killed + survived), with timeouts counted as killed and mutants no test covers listed
apart. Surviving mutants are triaged in benchmarks/mutation.md. Not part of CI: it takes minutes per module.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Each module and the test modules of its own part (the tests mutmut may run against its mutants).
MODULES = {
    "maghand/metrics.py": ("tests/test_metrics.py", "tests/test_bounds_metric.py"),
    "maghand/angles.py": ("tests/test_metrics.py", "tests/test_dataset.py"),
    "maghand/pose.py": ("tests/test_layout.py", "tests/test_metrics.py"),
    "maghand/layout.py": ("tests/test_layout.py",),
    "maghand/io/protocol.py": ("tests/test_live_protocol.py",),
    "maghand/io/frames.py": ("tests/test_live_protocol.py", "tests/test_hardening.py"),
    "maghand/io/demodulate.py": ("tests/test_live_protocol.py",),
    "maghand/classical/posefit.py": ("tests/test_classical.py",),
    "maghand/classical/calibrate.py": ("tests/test_calibration.py",),
    "maghand/sim/symmetry.py": ("tests/test_augment.py",),
    "maghand/net/preprocess.py": ("tests/test_preprocess.py",),
}
#: What the copied tests read besides the package and the tests.
ALSO_COPY = ("configs", "models/general", "models/paper", "results/paper", "results/general", "reproduce",
             "README.md")


def prepare(tree: Path, modules: list[str]) -> None:
    """A copy of the repository with mutmut's configuration for ``modules`` in its pyproject.toml."""
    for name in ("maghand", "tests", "benchmarks", *ALSO_COPY, "pyproject.toml"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, tree / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
        elif src.exists():
            (tree / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, tree / name)
    tests = sorted({t for m in modules for t in MODULES[m]})
    config = "\n".join([
        "", "[tool.mutmut]",
        'source_paths = ["maghand"]',
        f"only_mutate = {json.dumps(modules)}",
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}",
        f"also_copy = {json.dumps(list(ALSO_COPY))}",
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q"]',
        "",
    ])
    with open(tree / "pyproject.toml", "a") as f:
        f.write(config)


def results(tree: Path) -> dict[str, str]:
    """mutmut's verdict of every mutant, by name (``maghand.metrics.x_palm_error__mutmut_3``)."""
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"], cwd=tree,
                         capture_output=True, text=True)
    verdicts = {}
    for line in out.stdout.splitlines():
        match = re.match(r"\s*([\w.]+__mutmut_\d+): (.+)$", line)
        if match:
            verdicts[match.group(1)] = match.group(2).strip()
    return verdicts


#: Kinds of survivor recognised from the diff alone, with the reason each is not a bug the suite should catch.
KINDS = (
    ("dtype", "equivalent: the dtype argument dropped or None where the values are float64 already or the "
              "arithmetic that follows makes them so (numbers in, the same numbers out)"),
    ("message", "message wording only: what is refused or counted is tested; the words are tested where a user "
                "relies on them (the file, key and value named)"),
)


def diff_of(tree: Path, name: str) -> tuple[str, str]:
    """The removed and the added line of a mutant (the first of each)."""
    out = subprocess.run([sys.executable, "-m", "mutmut", "show", name], cwd=tree, capture_output=True,
                         text=True).stdout.splitlines()
    old = next((line[1:].strip() for line in out if line.startswith("-") and not line.startswith("---")), "")
    new = next((line[1:].strip() for line in out if line.startswith("+") and not line.startswith("+++")), "")
    return old, new


def kind_of(old: str, new: str) -> str | None:
    """``dtype``, ``message`` or None (to be triaged by hand) for one mutant's diff."""
    if re.search(r"dtype=None|astype\(None\)", new) or (("dtype=" in old) and ("dtype=" not in new)):
        return "dtype"
    strip = lambda text: re.sub(r"(f?)(\"[^\"]*\"|'[^']*')", "S", text)  # noqa: E731 - string literals away
    if strip(old) == strip(new) and old != new:
        return "message"
    if re.match(r"(raise \w+\(|warn\(|log\.\w+\()", new) and ("None" in new or new.endswith(", )")):
        return "message"
    if re.match(r"warn\(", old) and re.sub(r",\s*(source|self\.source|None)?\s*\)$", ")", old) == \
            re.sub(r",\s*(source|self\.source|None)?\s*\)$", ")", new):
        return "message"
    return None


def module_of(mutant: str, modules: list[str]) -> str:
    dotted = {m.removesuffix(".py").replace("/", "."): m for m in modules}
    for prefix in sorted(dotted, key=len, reverse=True):
        if mutant.startswith(prefix + "."):
            return dotted[prefix]
    return "?"


def write_triage(path: Path, tree: Path, survivors: list[str]) -> None:
    """Each survivor with its diff, under its kind; the unrecognised ones last, for a reason by hand."""
    groups: dict[str, list[str]] = defaultdict(list)
    for name in survivors:
        old, new = diff_of(tree, name)
        groups[kind_of(old, new) or "other"].append(f"- `{name}`: `{old}` → `{new}`")
    lines = []
    for kind, reason in (*KINDS, ("other", "triaged one by one below")):
        if groups.get(kind):
            lines += [f"### {kind} ({len(groups[kind])}): {reason}", "", *groups[kind], ""]
    path.write_text("\n".join(lines))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--modules", nargs="+", default=list(MODULES), choices=list(MODULES))
    parser.add_argument("--survivors", action="store_true", help="print each surviving mutant's diff")
    parser.add_argument("--keep", type=Path, default=None, help="keep the working copy here (must not exist)")
    parser.add_argument("--triage", type=Path, default=None,
                        help="write the survivors, sorted into kinds, to this Markdown file")
    args = parser.parse_args(argv)
    if shutil.which("mutmut") is None and subprocess.run([sys.executable, "-m", "mutmut", "--help"],
                                                         capture_output=True).returncode != 0:
        print("mutmut is not installed: pip install mutmut", file=sys.stderr)
        return 2
    tmp = tempfile.mkdtemp(prefix="maghand-mutmut-") if args.keep is None else str(args.keep)
    tree = Path(tmp)
    try:
        tree.mkdir(exist_ok=True)
        prepare(tree, args.modules)
        started = time.monotonic()
        run = subprocess.run([sys.executable, "-m", "mutmut", "run"], cwd=tree, capture_output=True, text=True)
        seconds = time.monotonic() - started
        verdicts = results(tree)
        if not verdicts or all(v == "not checked" for v in verdicts.values()):
            print(run.stdout[-3000:], run.stderr[-3000:], sep="\n")
            return 1
        per_module: dict[str, Counter] = defaultdict(Counter)
        for name, verdict in verdicts.items():
            per_module[module_of(name, args.modules)][verdict] += 1
        print(f"mutmut over {len(args.modules)} modules: {len(verdicts)} mutants in {seconds / 60:.1f} min")
        print(f"{'module':34s} {'mutants':>8s} {'killed':>7s} {'survived':>9s} {'no tests':>9s} {'score':>7s}")
        for module in args.modules:
            c = per_module.get(module, Counter())
            killed = c["killed"] + c["timeout"]
            scored = killed + c["survived"]
            score = f"{100 * killed / scored:6.1f}%" if scored else "    -"
            print(f"{module:34s} {sum(c.values()):8d} {killed:7d} {c['survived']:9d} {c['no tests']:9d} {score:>7s}")
        survivors = sorted(n for n, v in verdicts.items() if v == "survived")
        if args.triage is not None:
            write_triage(args.triage, tree, survivors)
        print(f"\n{len(survivors)} survivors:" if survivors else "\nno survivors")
        for name in survivors:
            print(f"  {name}")
            if args.survivors:
                diff = subprocess.run([sys.executable, "-m", "mutmut", "show", name], cwd=tree, capture_output=True,
                                      text=True)
                print("    " + "\n    ".join(diff.stdout.strip().splitlines()[-12:]))
        return 0
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
