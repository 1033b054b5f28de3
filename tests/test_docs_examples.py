"""Docs that cannot drift: every shell and Python example of README.md, docs/*.md and every ``--help`` checked.

The rules (tests/docs_examples.py finds the examples as the docs are when the tests run):

- Shell examples: every command of a ```bash / ```sh / ```shell / ```console block of the pages, and every line of
  a ``--help`` (``maghand``, each subcommand of maghand.cli.COMMANDS, each script or ``python -m`` module with a
  ``main``) that begins with ``maghand`` or ``python``. A line is split into simple commands at ``;`` ``&`` ``&&``
  ``|`` ``||`` and ``$( )``; redirections and ``NAME=value`` prefixes are left out; a placeholder (one capital
  letter, or a shell variable: ``--start-at T``, ``$T``) stands for ``1``.
- Skipped by rule: every command whose program is not ``maghand``, ``python SCRIPT.py`` or ``python -m maghand...``
  (pip, git, ruff, cd, export, ``python -m pytest``, ``python -m mypy``, ``python -c``, what a pipe feeds).
- Parsed: every maghand command, in-process, by the parser its own ``main`` builds (``main`` stops at
  ``parse_args``): an unknown option, a missing required argument or a bad choice fails, naming page, line and
  command; so does a path into the checkout's configs/, models/, tests/ or docs/ that does not exist.
- Named in prose: a command in backquotes (`maghand ...`, `python ...`) is often a fragment or a synopsis
  (``[--lag N]``): its program must exist, and each ``--option`` it shows must be one of its parser's (of the
  subcommand it names: ``maghand record client --lsl``); ``maghand SUBCOMMAND`` in capitals is a placeholder.
- Executed for real: the examples of RUN (``maghand simulate`` with ``--frames``, ``estimate``, ``score``,
  ``plot``, ``export``, ``calibrate --apply``, ``record import``), in-process by ``maghand.cli.main`` in a folder laid out as the
  checkout (LINKED: configs/, models/, tests/), ``--frames N`` made small (SMALL). The commands of a page's block
  run in order in one folder (a later one reads what an earlier one wrote); each line of a ``--help`` runs on its
  own. A file the command reads that does not exist is supplied, unless an earlier command of the block wrote
  into its folder (``--out``): a ``.h5`` as a small estimated session, an option's file of SAMPLES as the
  committed sample (a device profile: the nominal one). Each must exit 0 and leave every file it names; one
  whose ``--out`` points into a linked folder is refused.
- Python blocks: each one executed here or in tests/test_api.py, or listed in ILLUSTRATIVE with the reason (its
  imports are executed all the same).
"""

from __future__ import annotations

import ast
import contextlib
import io
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from maghand.io import recording
from tests import docs_examples as docs
from tests.conftest import COMMITTED
from tests.docs_examples import ROOT, DocError, Example

#: The subcommands whose examples are executed: cheap and self-contained on a small recording.
#: The subcommands whose examples are executed, cheap and self-contained on a small recording: subcommand -> the
#: option without which it is not (a simulation of the paper's sizes, a device profile's fit: minutes).
RUN = {
    "simulate": "--frames",
    "estimate": None,
    "score": None,
    "plot": None,
    "export": None,
    "calibrate": "--apply",
    "record import": None,
}
#: Inputs the test supplies where an executed example's file does not exist: option -> committed sample (the
#: one of the same suffix where there are several); a .h5 recording is the small estimated session.
SAMPLES = {
    "--device": "device profile",
    "--apply": "device profile",
    "--im3d": "tests/data/im3d_frames.bin",
    "--motive": "tests/data/motive_take.csv",
    "--leap": "tests/data/leap_unity",
}
#: What the example folder links from the checkout (for the commands' default and documented paths).
LINKED = ("configs", "models", "tests")
#: The options of a documented size, and what the executed example gets instead.
SMALL = {"--frames": "24"}
#: Checkout folders a documented path may point into: each such path must exist.
CHECKOUT = ("configs", "models", "tests", "docs")
#: The file suffixes of what an executed example reads or writes: each one named must exist after it ran.
FILES = (".h5", ".png", ".bvh", ".csv", ".c3d", ".json", ".jsonl")

PAGES = [str(page.relative_to(ROOT)) for page in docs.pages()]
HELPS = docs.helps()


# The checker itself: what it splits, skips and refuses ------------------------------------------------------------


def example(text: str) -> Example:
    ((argv, stdout),) = docs.commands(text)
    return Example("test:1", text, tuple(argv), stdout, "test")


def test_a_shell_line_splits_into_its_commands():
    assert docs.commands('T=$(python -c "print(1)") && maghand score p.h5 --json > s.json  # note') == [
        (["python", "-c", "print(1)"], None),
        (["maghand", "score", "p.h5", "--json"], "s.json"),
    ]
    assert docs.commands("maghand emulate --socket 7777 & maghand live --port x | jq . ; A=1 pip list") == [
        (["maghand", "emulate", "--socket", "7777"], None),
        (["maghand", "live", "--port", "x"], None),
        (["jq", "."], None),
        (["pip", "list"], None),
    ]
    assert docs.commands("python -m maghand.record.emulators im3d --start-at T --to $PORT --out IN.h5") == [
        (["python", "-m", "maghand.record.emulators", "im3d", "--start-at", "1", "--to", "1", "--out", "IN.h5"], None)
    ]
    assert docs.commands("python reproduce/evaluate.py --run paper  (and all8)")[0][0][-4:] == ["(", "and", "all8", ")"]
    lines = ["maghand simulate \\", "    --frames 5   # comment", "# a comment line", "", "$ not a prompt here"]
    assert list(docs.joined(lines, 10)) == [
        (10, "maghand simulate      --frames 5   # comment"),
        (14, "$ not a prompt here"),
    ]
    assert list(docs.joined(["output", "$ maghand view x.h5", "more output"], 1, console=True)) == [
        (2, "maghand view x.h5")
    ]


def test_the_blocks_of_a_page_are_found_with_their_lines(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        "# A page\n```bash\nmaghand view a.h5   # x\n```\ntext `maghand inline --not-checked`\n"
        "```console\n$ maghand simulate --frames 5 \\\n    --out d\nwrote d/paper_1.h5\n```\n"
        "```python\nprint(1)\n```\n```json\n{}\n```\n"
    )
    assert [(lang, first) for lang, first, _ in docs.blocks(page)] == [
        ("bash", 3),
        ("console", 7),
        ("python", 12),
        ("json", 15),
    ]
    found = [
        e
        for lang, first, lines in docs.blocks(page)
        if lang in docs.SHELL
        for e in docs.shell_examples("page.md", f"page.md:{first}", lines, first, lang == "console")
    ]
    assert [(e.where, e.argv) for e in found] == [
        ("page.md:3", ("maghand", "view", "a.h5")),
        ("page.md:7", ("maghand", "simulate", "--frames", "5", "--out", "d")),
    ]


@pytest.mark.parametrize(
    "text",
    ["pip install -e .", "git status", "python -m pytest -q", "python -c 'print(1)'", "cd docs", "ruff check ."],
)
def test_other_programs_are_skipped(text):
    assert docs.parse(example(text)) is None


@pytest.mark.parametrize(
    "text, error",
    [
        ("maghand simulate --no-such-option 1", "unrecognized arguments: --no-such-option"),
        ("maghand estimate --out x.h5", "the following arguments are required: --recording"),
        ("maghand simulate --protocol nope", "invalid choice: 'nope'"),
        ("maghand simulate --frames many", "'many' is not an integer"),
        ("maghand nosuch --x", "no subcommand 'nosuch'"),
        ("maghand --no-such-flag", "required: SUBCOMMAND"),
        ("python reproduce/nosuch.py --x", "no script reproduce/nosuch.py"),
        ("python -m maghand.nosuch", "no module maghand.nosuch"),
        ("python -m maghand.pose --x", "maghand.pose has no main()"),
        ("python reproduce/evaluate.py --run paper  (and all8)", "unrecognized arguments: ( and all8 )"),
        ("python -m maghand.record.emulators leap --start-at T", "required: --to"),
    ],
)
def test_a_broken_example_is_refused_in_its_parsers_words(text, error):
    with pytest.raises(DocError, match=re.escape(error)):
        docs.parse(example(text))


@pytest.mark.parametrize(
    "text, command",
    [
        ("maghand simulate --protocol free --frames 24 --out data/free", "maghand simulate"),
        ("maghand --version", "maghand"),
        ("maghand live --help", "maghand live"),
        ("python reproduce/train.py --quick --run q", "python reproduce/train.py"),
        ("python -m maghand.record.rig --duration 20", "python -m maghand.record.rig"),
        ("python3 -m maghand.record.emulators leap --to 6438 --format unity", "python -m maghand.record.emulators"),
    ],
)
def test_a_working_example_is_parsed_by_its_own_parser(text, command):
    found, namespace = docs.parse(example(text))
    assert found.name == command
    if "--frames" in text:
        assert namespace.frames == 24 and namespace.protocol == "free"


@pytest.mark.parametrize(
    "text, unknown",
    [
        ("maghand plot REC.h5 --out session.png [--source auto|pose|estimate] [--angles NAME,...]", []),
        ("maghand record client ... --lsl NAME", []),
        ("maghand record client --rigid-body 1", ["--rigid-body"]),  # a server option
        ("maghand calibrate --apply", []),
        ("maghand estimate --recording IN.h5 [--smooth N]", ["--smooth"]),
        ("maghand SUBCOMMAND --help", []),
        ("python reproduce/train.py --quick --fast", ["--fast"]),
        ("python -m pytest -q --no-such", []),
        ("python benchmarks/bench_simulator.py", []),
    ],
)
def test_a_command_named_in_prose_is_checked_for_its_options(text, unknown):
    (found,) = [e for e in docs.inline_examples_of(f"see `{text}` here") if e.text == text]
    assert docs.unknown_options(found) == unknown


@pytest.mark.parametrize(
    "text, error",
    [
        ("maghand nosuch", "no subcommand 'nosuch'"),
        ("python reproduce/nosuch.py", "no script"),
        ("python -m maghand.nosuch", "no module"),
    ],
)
def test_a_command_named_in_prose_must_exist(text, error):
    (found,) = docs.inline_examples_of(f"`{text}`")
    with pytest.raises(DocError, match=error):
        docs.unknown_options(found)


def test_a_main_stops_at_its_options_whichever_way_it_parses():
    import argparse

    ran = []

    def main(argv, known):
        parser = argparse.ArgumentParser(prog="demo")
        sub = parser.add_subparsers(dest="part", required=True)
        sub.add_parser("one").add_argument("--x", type=int, required=True)
        ran.append(parser.parse_known_args(argv)[0] if known else parser.parse_args(argv))

    with docs.intercepted(), pytest.raises(docs.Parsed) as parsed:
        main(["one", "--x", "3", "more"], known=True)
    assert parsed.value.namespace.x == 3 and parsed.value.parser.prog == "demo"
    with docs.intercepted(), pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()) as err:
        main(["one", "--x", "3", "more"], known=False)
    assert "unrecognized arguments: more" in err.getvalue()
    with docs.intercepted(parse=False), pytest.raises(docs.Parsed) as parsed:
        main([], known=False)
    assert parsed.value.namespace is None and not ran


def test_every_subcommand_and_page_is_found_and_each_subcommand_shows_an_example_of_itself():
    from maghand.cli import COMMANDS

    assert {"README.md", "docs/commands.md"} <= set(PAGES) and len(HELPS) > len(COMMANDS)
    for name in COMMANDS:
        own = [e for e in docs.help_examples(f"maghand {name}") if e.argv[:2] == ("maghand", name)]
        assert own, f"maghand {name} --help shows no example of maghand {name}"


# Every shell example parses ----------------------------------------------------------------------------------------


def missing_paths(found: Example) -> list[str]:
    """The paths into the checkout's CHECKOUT folders that a command names and that do not exist."""
    return [w for w in found.argv if w.split("/")[0] in CHECKOUT and "/" in w and not (ROOT / w).exists()]


def check_parses(examples: list[Example]) -> None:
    refused = []
    for found in examples:
        try:
            parsed = docs.parse(found)
        except DocError as err:
            refused.append(f"{found}\n    -> {err}")
            continue
        if parsed is not None:
            refused += [f"{found}\n    -> no such path in the checkout: {w}" for w in missing_paths(found)]
    assert not refused, "documented commands that do not parse:\n" + "\n".join(refused)


@pytest.mark.parametrize("page", PAGES)
def test_the_shell_examples_of_a_page_parse(page):
    check_parses([e for e in docs.page_examples() if e.where.split(":")[0] == page])


@pytest.mark.parametrize("page", PAGES)
def test_the_commands_a_page_names_in_its_prose_exist_with_their_options(page):
    wrong = []
    for found in [e for e in docs.inline_examples() if e.where.split(":")[0] == page]:
        try:
            wrong += [
                f"{found}\n    -> no option {o} in {' '.join(found.argv[:2])}" for o in docs.unknown_options(found)
            ]
            wrong += [f"{found}\n    -> no such path in the checkout: {w}" for w in missing_paths(found)]
        except DocError as err:
            wrong.append(f"{found}\n    -> {err}")
    assert not wrong, "commands named in the prose that do not exist:\n" + "\n".join(wrong)


@pytest.mark.parametrize("command", HELPS)
def test_the_examples_of_a_help_parse(command):
    check_parses(docs.help_examples(command))


# The cheap examples run --------------------------------------------------------------------------------------------


def runs(found: Example) -> bool:
    """Whether an example is one of RUN, with the option RUN asks for."""
    argv = found.argv
    return argv[:1] == ("maghand",) and any(
        argv[1 : 1 + len(name.split())] == tuple(name.split()) and (option is None or option in argv)
        for name, option in RUN.items()
    )


RUNNABLE = re.compile(r"^\s*maghand (%s) " % "|".join(RUN), re.M)  # a line of a help text that runs
RUN_PAGES = sorted({e.where.split(":")[0] for e in docs.page_examples() if runs(e)})
RUN_HELPS = [h for h in HELPS if RUNNABLE.search(docs.source_file(h).read_text())]


@pytest.fixture(scope="module")
def small_session(tmp_path_factory: pytest.TempPathFactory, derived_runs: Path) -> Path:
    """A small simulated free session, estimated by maghand estimate: a recording every executed example can read
    (voltages, the estimate as pose and extras/estimate, the exact truth). The examples that use it run in
    folders whose models/ is the tests' derived copy of the committed runs (checkout_like)."""
    from maghand.cli.estimate import main
    from maghand.sim.simulator import Simulator

    folder = tmp_path_factory.mktemp("docs_session")
    recording.save(Simulator().session("free", int(SMALL["--frames"]), seed=5), folder / "raw.h5")
    with kept_logging():
        assert (
            main(
                [
                    "--recording",
                    str(folder / "raw.h5"),
                    "--out",
                    str(folder / "poses.h5"),
                    "--quiet",
                    "--model",
                    str(derived_runs / "general"),
                ]
            )
            == 0
        )
    return folder / "poses.h5"


@contextlib.contextmanager
def kept_logging():
    """The loggers a command configures (maghand's, __main__'s, the root's) as they were before it."""
    loggers = [logging.getLogger(name) for name in ("maghand", "__main__", None)]
    kept = [(lg.handlers[:], lg.level, lg.propagate) for lg in loggers]
    try:
        yield
    finally:
        for lg, (handlers, level, propagate) in zip(loggers, kept):
            lg.handlers[:], lg.level, lg.propagate = handlers, level, propagate


def checkout_like(folder: Path) -> Path:
    """A folder laid out as the checkout for the commands' default and documented paths (LINKED); its models/
    is the tests' copy of the committed runs (COMMITTED), in which a first use derives, not the checkout's."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in LINKED:
        (folder / name).symlink_to(COMMITTED if name == "models" else ROOT / name)
    return folder


def small(argv: tuple[str, ...]) -> list[str]:
    """The words of a command with ``--option=value`` as two words, and the sizes of SMALL made small."""
    words = [part for word in argv for part in (word.split("=", 1) if word.startswith("--") else [word])]
    return [SMALL.get(words[i - 1], word) if i else word for i, word in enumerate(words)]


def supply_inputs(argv: list[str], folder: Path, written: list[Path], session: Path) -> None:
    """The recordings and profiles a command reads that nothing before it wrote: a small session, a nominal profile."""
    from maghand.forward.device import DeviceProfile

    for before, word in zip(["", *argv], argv):
        path = folder / word
        if path.exists() or before == "--out" or any(path.is_relative_to(w) for w in written):
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if SAMPLES.get(before) == "device profile":
            DeviceProfile.nominal(recording.load(session).n_markers).save(path)
        elif before in SAMPLES:
            sample = ROOT / SAMPLES[before]
            shutil.copy(sample if sample.suffix else sample.with_suffix(path.suffix), path)
        elif word.endswith(".h5"):
            shutil.copy(session, path)


def run_example(found: Example, folder: Path, written: list[Path], session: Path) -> str | None:
    """Run one example in ``folder``; what went wrong, or None."""
    from maghand import cli

    argv = small(found.argv)
    outs = [argv[i + 1] for i, word in enumerate(argv[:-1]) if word == "--out"]
    if any(out.split("/")[0] in LINKED for out in outs):
        return f"writes into the checkout ({', '.join(outs)}): not run"
    supply_inputs(argv, folder, written, session)
    stdout, stderr = io.StringIO(), io.StringIO()
    with (
        kept_logging(),
        contextlib.chdir(folder),
        contextlib.redirect_stdout(stdout),
        contextlib.redirect_stderr(stderr),
    ):
        try:
            code = cli.main(argv[1:])
        except SystemExit as stop:
            code = stop.code
    if found.stdout:
        (folder / found.stdout).write_text(stdout.getvalue())
    if code != 0:
        return f"exit {code}: {(stdout.getvalue() + stderr.getvalue()).strip()[-400:]}"
    written += [folder / out for out in outs]
    named = [folder / w for w in [*argv, found.stdout] if w and (w.endswith(FILES) or w in outs or w == found.stdout)]
    missing = [str(p.relative_to(folder)) for p in named if not p.exists()]
    return f"exit 0, but no {', '.join(missing)}" if missing else None


#: What an example run on its own gave (the same line in two --help texts runs once): argv, stdout -> error.
ALONE: dict[tuple, str | None] = {}


def check_runs(examples: list[Example], base: Path, session: Path, together: bool) -> int:
    """Run the RUN examples: those of one block in order in one folder (``together``), else each in its own."""
    failed, folders, ran = [], {}, 0
    for n, found in enumerate(e for e in examples if runs(e)):
        key = found.block if together else n
        alone = (tuple(small(found.argv)), found.stdout)
        if not together and alone in ALONE:
            error = ALONE[alone]
        else:
            if key not in folders:
                folders[key] = (checkout_like(base / f"run{len(folders)}"), [])
            error = run_example(found, *folders[key], session)
            if not together:
                ALONE[alone] = error
        ran += 1
        if error:
            failed.append(f"{found}\n    -> {error}")
    assert not failed, "documented commands that fail:\n" + "\n".join(failed)
    return ran


@pytest.mark.parametrize("page", RUN_PAGES)
def test_the_cheap_examples_of_a_page_run(page, small_session, tmp_path):
    examples = [e for e in docs.page_examples() if e.where.split(":")[0] == page]
    assert check_runs(examples, tmp_path, small_session, together=True) > 0


@pytest.mark.parametrize("command", RUN_HELPS)
def test_the_cheap_examples_of_a_help_run(command, small_session, tmp_path):
    ran = check_runs(docs.help_examples(command), tmp_path, small_session, together=False)
    assert ran > 0, f"{command} --help: no example of {RUN} found to run"


def test_a_failing_example_is_reported_with_its_place(small_session, tmp_path):
    broken = example("maghand estimate --recording data/free/free_9.h5 --out poses.h5")
    with_simulation = [example("maghand simulate --protocol free --frames 600 --out data/free"), broken]
    with pytest.raises(
        AssertionError,
        match=r"test:1: maghand estimate --recording data/free/free_9.h5 --out poses.h5\s+-> exit 2: .*free_9.h5",
    ):
        check_runs(with_simulation, tmp_path / "a", small_session, together=True)  # not supplied: under --out
    assert not (tmp_path / "a" / "run0" / "data" / "free" / "free_9.h5").exists()
    assert check_runs([broken], tmp_path / "b", small_session, together=True) == 1  # supplied: nothing wrote it
    with pytest.raises(AssertionError, match=r"writes into the checkout \(tests/data/x\): not run"):
        check_runs([example("maghand simulate --frames 5 --out tests/data/x")], tmp_path / "c", small_session, True)
    assert not (ROOT / "tests" / "data" / "x").exists()
    assert len(list((tmp_path / "a" / "run0" / "data" / "free").glob("*.h5"))) == 1  # 24 frames, one session
    assert recording.load(next((tmp_path / "a" / "run0" / "data" / "free").glob("*.h5"))).n_frames == 24


# Python blocks ----------------------------------------------------------------------------------------------------

#: Python blocks executed in tests/test_api.py: (page, words that pick the block).
IN_TEST_API = [
    ("README.md", ("maghand.estimate", "maghand.Tracker")),
    ("README.md", ("onnxruntime", "history_windows")),
    ("docs/model-contract.md", ("onnxruntime", "history_windows")),
    ("docs/model-contract.md", ("Interpreter", "history_windows")),
    ("docs/commands.md", ("maghand.estimate", "score(")),
    ("docs/commands.md", ("AdapterSettings(",)),  # with the adapter's run() replaced: it needs a tracker
]
#: Python blocks executed here (the tests below).
HERE = [
    ("docs/model-contract.md", ("tf.saved_model.load", "np.zeros")),
    ("docs/model-contract.md", ("tf.saved_model.load", "model.serve(voltages)")),
    ("docs/recording-format.md", ("save(Recording(",)),
]
#: Python blocks not executed, and why (their imports are).
ILLUSTRATIVE = {
    ("docs/model-contract.md", ("estimator import load", ".predict(windows)")): (
        "PoseEstimator.predict of windows, as tests/test_model.py and tests/test_runtimes.py run it; one more "
        "Keras build of the run costs ~5 s"
    ),
}


def python_blocks() -> list[tuple[str, int, str]]:
    return [
        (page, first, "\n".join(lines))
        for page in PAGES
        for lang, first, lines in docs.blocks(ROOT / page)
        if lang in ("python", "py", "pycon")
    ]


def test_every_python_block_is_executed_or_listed_as_illustrative():
    import tests.test_api as api

    (mark,) = [m for m in api.test_the_documented_snippet_runs.pytestmark if m.name == "parametrize"]
    assert {(p, w) for p, w in IN_TEST_API if w != ("AdapterSettings(",)} <= set(mark.args[1])
    listed = IN_TEST_API + HERE + list(ILLUSTRATIVE)
    unlisted = []
    for page, first, text in python_blocks():
        matches = [(p, w) for p, w in listed if p == page and all(word in text for word in w)]
        if len(matches) != 1:
            unlisted.append(f"{page}:{first}: matched by {matches or 'no entry'}")
    assert not unlisted, "Python blocks neither executed by a test nor listed as illustrative (once):\n" + "\n".join(
        unlisted
    )
    for page, words in listed:
        assert docs.snippets(page, *words)


@pytest.mark.parametrize("page, words", list(ILLUSTRATIVE))
def test_an_illustrative_blocks_imports_run(page, words):
    for block in docs.snippets(page, *words):
        imports = [node for node in ast.parse(block).body if isinstance(node, ast.Import | ast.ImportFrom)]
        assert imports
        exec(compile(ast.Module(imports, []), f"{page} snippet", "exec"), {})


@pytest.fixture
def session_folder(small_session, tmp_path, monkeypatch):
    checkout_like(tmp_path)
    shutil.copy(small_session, tmp_path / "session.h5")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_the_savedmodel_snippets_run(session_folder):
    """Both SavedModel blocks, in one process's TensorFlow; ``voltages`` of the second, a window of session.h5."""
    from maghand.io.recording import history_windows

    (zeros,) = docs.snippets(HERE[0][0], *HERE[0][1])
    (served,) = docs.snippets(HERE[1][0], *HERE[1][1])
    scope: dict = {}
    exec(compile(zeros, "docs/model-contract.md snippet", "exec"), scope)
    assert [tuple(scope["out"][k].shape) for k in ("palm_position", "palm_quaternion", "finger_angles")] == [
        (1, 3),
        (1, 4),
        (1, 25),
    ]
    windows = history_windows(recording.load("session.h5").voltages)[:1]  # batch 1: compiled once, above
    scope = {"voltages": windows}
    exec(compile(served, "docs/model-contract.md snippet", "exec"), scope)
    norm = np.linalg.norm(np.asarray(scope["out"]["palm_quaternion"]), axis=-1)
    np.testing.assert_allclose(norm, 1, atol=1e-4)
    assert np.asarray(scope["out"]["palm_quaternion"])[:, 3] >= 0


def test_the_recording_format_snippet_runs(small_session, tmp_path, monkeypatch):
    """The names it takes (time, voltages, pose, valid) and its ``[...]`` (the marker frequencies) supplied."""
    monkeypatch.chdir(tmp_path)
    rec = recording.load(small_session)
    (block,) = docs.snippets(HERE[2][0], *HERE[2][1])
    assert block.count("[...]") == 1
    block = block.replace("[...]", repr(list(rec.attrs["marker_frequencies_hz"])))
    exec(compile(block, "docs/recording-format.md snippet", "exec"), vars(rec).copy())
    made = recording.load(tmp_path / "session.h5")
    assert made.n_frames == rec.n_frames and made.attrs["source"] == "my lab" and made.attrs["hand"] == "right"
    np.testing.assert_array_equal(made.voltages, rec.voltages)
