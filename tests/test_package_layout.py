"""The package layout: imports flow one way (contracts and I/O at the bottom, live and record on top), no circles.

Every ``import`` in ``maghand/`` is read with ``ast`` (also those inside
functions, which a circle can hide in), mapped to the stage it belongs to,
and checked against the order below.
"""

import ast
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

PACKAGE = Path(__file__).resolve().parents[1] / "maghand"

#: Stage of each subpackage; a module may import its own stage or a lower one.
STAGES = {
    "": 0,
    "io": 1,
    "forward": 1,
    "sim": 2,
    "net": 2,
    "classical": 2,
    "live": 3,
    "record": 3,
    "exports": 3,
    "cli": 4,
}
#: Imports between stages of the same level that are allowed, as (importer, imported).
SIDEWAYS = {("net", "sim"), ("classical", "sim"), ("record", "live"), ("forward", "io")}
#: Modules of a higher stage that import nothing of maghand (the bounded file reader, the temp-and-rename
#: writer, the error base, the commands' error boundary and option ranges): any stage may use them, since modules
#: that import only each other cannot close a circle.
LEAVES = {"maghand.io.safe", "maghand.io.outputs", "maghand.errors", "maghand.cli.boundary", "maghand.cli.options"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """The maghand modules one file imports (``from maghand.x import y`` counts y if it is a module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("maghand")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("maghand"):
            for alias in node.names:
                candidate = f"{node.module}.{alias.name}"
                is_module = (PACKAGE.parent / Path(*candidate.split("."))).with_suffix(".py").exists() or (
                    PACKAGE.parent / Path(*candidate.split("."))
                ).is_dir()
                found.add(candidate if is_module else node.module)
    return found


def stage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and (PACKAGE / parts[1]).is_dir()) else ""


def circles(edges: set[tuple[str, str]]) -> list[list[str]]:
    """Groups of modules that import each other, directly or round a circle (strongly connected, size > 1)."""
    names = sorted({n for edge in edges for n in edge})
    index = {n: k for k, n in enumerate(names)}
    rows, cols = zip(*[(index[a], index[b]) for a, b in edges]) if edges else ((), ())
    adjacency = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names)))
    _, labels = connected_components(adjacency, directed=True, connection="strong")
    groups = [[names[k] for k in np.flatnonzero(labels == label)] for label in np.unique(labels)]
    return [g for g in groups if len(g) > 1]


@pytest.fixture(scope="module")
def edges():
    found = set()
    for path in PACKAGE.rglob("*.py"):
        source = module_name(path)
        found |= {(source, target) for target in imports_of(path) if target not in (source, "maghand")}
    return found


def test_no_import_circle(edges):
    assert not circles(edges), f"import circles: {circles(edges)}"


def test_imports_flow_downward(edges):
    upward = []
    for source, target in sorted(edges):
        s, t = stage(source), stage(target)
        if s == t or STAGES[t] < STAGES[s] or (s, t) in SIDEWAYS or target in LEAVES:
            continue
        upward.append(f"{source} -> {target}")
    assert not upward, "imports against the stage order: " + ", ".join(sorted(upward))


def test_the_leaves_import_nothing_of_maghand(edges):
    assert not [f"{a} -> {b}" for a, b in edges if a in LEAVES and b not in LEAVES], "a leaf module imports maghand"
    assert not [b for a, b in edges if a == "maghand.errors"], "the error base imports maghand"


def test_few_modules_at_the_top():
    top = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert len(top) <= 10, top  # the shared contracts and leaves (pose, layout, angles, metrics, report, errors, ...)
    assert {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()} == set(STAGES) - {""}


def test_the_checker_sees_a_circle_and_an_upward_import():
    """The check itself: a circle and an upward import made on purpose are found."""
    assert circles(
        {("maghand.io.a", "maghand.io.b"), ("maghand.io.b", "maghand.io.c"), ("maghand.io.c", "maghand.io.a")}
    )
    assert not circles({("maghand.io.a", "maghand.io.b"), ("maghand.io.b", "maghand.io.c")})
    assert STAGES[stage("maghand.live.session")] > STAGES[stage("maghand.io.recording")]
