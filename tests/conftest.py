import fcntl
import hashlib
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


import pytest  # noqa: E402

#: The committed runs the tests use: their metadata.json and weights.h5 as the checkout has them.
COMMITTED_RUNS = ("general", "paper")
#: What a committed run is made of in git; everything else in its folder is derived (maghand.net.derived).
COMMITTED_FILES = ("metadata.json", "weights.h5")


def cache_home() -> Path:
    """Where the tests keep what they derive, outside the checkout: MAGHAND_TEST_CACHE, else the user's cache."""
    given = os.environ.get("MAGHAND_TEST_CACHE")
    if given:
        return Path(given)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "maghand-tests"


def committed_key() -> str:
    """The committed runs' metadata.json files hashed together: they list their weights' SHA-256, so a change of
    either weights.h5 (or of its metadata) gives the tests another cache folder."""
    digest = hashlib.sha256()
    for run in COMMITTED_RUNS:
        digest.update((ROOT / "models" / run / "metadata.json").read_bytes())
    return digest.hexdigest()[:16]


# Hypothesis keeps its examples (.hypothesis/ in the working directory by default) beside the derived runs
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", str(cache_home() / "hypothesis"))

#: A models/ folder outside the checkout with copies of the committed runs (metadata.json and weights.h5), in
#: which a run's first use derives its SavedModel, LiteRT and ONNX files as on a user's machine; the tests use
#: it instead of the checkout's models/, which they never write into. Shared by the sessions of one user.
COMMITTED = cache_home() / committed_key() / "models"


def copy_committed_runs() -> None:
    """Copy each committed run's files into COMMITTED (each under a temporary name, then renamed into place)."""
    for run in COMMITTED_RUNS:
        (COMMITTED / run).mkdir(parents=True, exist_ok=True)
        for name in COMMITTED_FILES:
            target = COMMITTED / run / name
            if not target.exists():
                partial = target.with_name(f".{name}.{os.getpid()}")
                shutil.copyfile(ROOT / "models" / run / name, partial)
                os.replace(partial, target)


def checkout_status() -> str | None:
    """``git status`` of the checkout with its ignored files (none of Python's or pytest's caches), or None
    outside a git checkout: what the suite must leave as it found it."""
    try:
        done = subprocess.run(
            ["git", "status", "--porcelain", "--ignored", "--untracked-files=all"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    lines = done.stdout.splitlines()
    return "\n".join(line for line in lines if "__pycache__/" not in line and ".pytest_cache/" not in line)


def models_listing() -> list[tuple[str, int]]:
    """The checkout's models/ folder as (path, size) pairs: checked after every test (cheap, unlike git)."""
    return sorted((str(p.relative_to(ROOT)), p.stat().st_size) for p in (ROOT / "models").rglob("*"))


#: The checkout's status when the session started (None outside a git checkout).
STATUS_AT_START = pytest.StashKey[str | None]()


class DoctestFolder:
    """The package's doctests (``--doctest-modules``; outside tests/, where this file's fixtures do not reach) run
    in a folder whose models/ is COMMITTED: an example's ``models/general`` (maghand.net.runtimes opens its ONNX
    file) then derives there, not in the checkout."""

    @pytest.fixture(autouse=True)
    def doctest_folder(
        self, request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        from _pytest.doctest import DoctestItem

        if isinstance(request.node, DoctestItem):
            folder = tmp_path_factory.mktemp("doctest")
            (folder / "models").symlink_to(COMMITTED)
            monkeypatch.chdir(folder)


def pytest_configure(config: pytest.Config) -> None:
    config.pluginmanager.register(DoctestFolder(), "maghand-doctest-folder")
    if not hasattr(config, "workerinput"):  # the controller (or a run without workers), before workers start
        warm_numba_cache()


def warm_numba_cache() -> None:
    """On a cold numba cache (a fresh clone), compile the kernels once in two processes side by side
    (tests/numba_cache.py: why); a failure here is left to the tests that use the kernels to report."""
    from tests.numba_cache import cold

    # Not under mutmut (benchmarks/mutation_score.py): its trampolined copy of the package cannot be imported by
    # a plain subprocess, so the cache stayed cold and every mutant's pytest start paid ~11 s for nothing.
    if "MUTANT_UNDER_TEST" in os.environ or not cold():
        return
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "tests.numba_cache", part],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for part in ("refined", "check")
    ]
    for proc in procs:
        try:
            proc.wait(timeout=600)
        except subprocess.TimeoutExpired:
            proc.kill()


#: Fixtures that take about a minute each, made once per pytest-xdist worker: the --quick training and the
#: recorder rig's session (tests/test_recorder_e2e.py). The tests that use one run on one worker.
ONE_WORKER_FIXTURES = ("quick_run", "rig_session")


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist's own hook reads the groups (--dist loadgroup)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        for name in ONE_WORKER_FIXTURES:
            if name in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(name))


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config.stash[STATUS_AT_START] = checkout_status()
    copy_committed_runs()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """The suite fails when it changed the checkout (ignored files included): tests write under tmp_path."""
    before = session.config.stash.get(STATUS_AT_START, None)
    after = checkout_status()
    if before is not None and after is not None and after != before:
        changed = sorted(set(after.splitlines()) ^ set(before.splitlines()))
        session.config.get_terminal_writer().line(
            "the tests changed the checkout (git status --ignored): " + "; ".join(changed), red=True
        )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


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
    """One `reproduce/train.py --quick --epochs 2` run, shared by the model and evaluation tests (on one worker:
    ONE_WORKER_FIXTURES)."""
    import subprocess

    from maghand.io import recording

    base = tmp_path_factory.mktemp("quick")
    config = base / "quick.yaml"
    config.write_text(f"base: paper\ndata:\n  dir: {base / 'data' / 'paper'}\n")
    cmd = reproduce_command(
        "train.py", base, "--quick", "--epochs", "2", "--config", str(config), "--run", "quick", "--progress", "0"
    )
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


@pytest.fixture(scope="session")
def derived_runs() -> Path:
    """COMMITTED with each run's SavedModel, LiteRT and ONNX files derived (on a fresh machine about 50 s of CPU,
    once: later sessions find them verified by derived.json), for the tests whose adapter must start within a
    deadline; a test module that serves a committed run asks for it (``pytestmark``). One process at a time
    derives a run (a lock per run beside the folder)."""
    from maghand.net.derived import ensure

    # One lock per run, and each pytest-xdist worker starts with another run: on a fresh machine the two workers
    # derive the two runs side by side (about 25 s each) instead of one after the other while the second waits.
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
    order = COMMITTED_RUNS[worker % len(COMMITTED_RUNS) :] + COMMITTED_RUNS[: worker % len(COMMITTED_RUNS)]
    for run in order:
        with open(COMMITTED.parent / f"lock-{run}", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            ensure(COMMITTED / run)
    return COMMITTED


@pytest.fixture(scope="module")
def committed_cwd(derived_runs: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A working directory whose models/ is the derived copy, for a module whose in-process commands take the
    default run (maghand.net.estimator.default_run: models/general under the working directory first)."""
    folder = tmp_path_factory.mktemp("cwd")
    (folder / "models").symlink_to(derived_runs)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(folder)
        yield folder


@pytest.fixture(autouse=True)
def checkout_untouched() -> Iterator[None]:
    """Every test leaves the checkout's models/ as it was: a committed run is used from COMMITTED, and a
    command's default run (models/general) is given as --model or found from a working directory in tmp_path."""
    before = models_listing()
    yield
    after = models_listing()
    assert after == before, f"the test changed the checkout's models/: {sorted(set(after) ^ set(before))}"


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
