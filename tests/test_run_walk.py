"""The walk of a run from the adapter's start (maghand.live.estimate.HandEstimator, maghand.Tracker) visits each
module of maghand.net once: the run is opened once (metadata.json read once), every check of it made in that
visit (maghand.net.run), then the runtime entered. Traced here with sys.setprofile (the modules of maghand.net
each call enters from another module, consecutive repeats collapsed, imports left out) and an audit hook that
sees every file opened. On the first use of a committed run, deriving its files re-enters maghand.net.run from
maghand.net.derived (the weights checked as the model is built, the digests and the record written): there
metadata.json is still read once and the run opened once."""

from __future__ import annotations

import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import maghand.net.derived
import maghand.net.estimator
import maghand.net.export
import maghand.net.runtimes  # noqa: F401  (imported before the trace: an import is not a step of the walk)
from maghand.live.estimate import HandEstimator
from maghand.live.settings import EstimateSettings

from tests.conftest import COMMITTED

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)
NET = "maghand.net."
#: The files opened while a trace runs (the audit hook stays installed; it records only while this is a list).
OPENED: list[str] | None = None


def _audit(event: str, args: tuple) -> None:
    if event == "open" and OPENED is not None and isinstance(args[0], (str, Path)):
        OPENED.append(str(args[0]))


sys.addaudithook(_audit)


def walk(start: Callable[[], Any], trace: bool = True) -> tuple[list[str], list[str], Any]:
    """The maghand.net modules entered while ``start()`` runs (each call from another module, consecutive
    repeats collapsed, module bodies left out; with ``trace`` only: the profile slows the converters of a
    derivation tenfold), the files opened, and what ``start`` returned."""
    global OPENED
    entered: list[str] = []

    def profile(frame: Any, event: str, arg: Any) -> None:
        if event != "call" or frame.f_code.co_name == "<module>":
            return
        module = frame.f_globals.get("__name__", "")
        caller = frame.f_back.f_globals.get("__name__") if frame.f_back is not None else None
        if module.startswith(NET) and module != caller and (not entered or entered[-1] != module):
            entered.append(module)

    OPENED = []
    sys.setprofile(profile if trace else None)
    try:
        result = start()
    finally:
        sys.setprofile(None)
        opened, OPENED = OPENED, None
    return entered, opened, result


def metadata_reads(opened: list[str], run: Path, name: str = "metadata.json") -> int:
    return sum(Path(path) == run / name for path in opened)


def hand(run: Path | Any, runtime: str, trust_model: bool = False) -> Callable[[], HandEstimator]:
    settings = EstimateSettings.of(runtime=runtime, trust_model=trust_model, estimator="net")
    return lambda: HandEstimator(run, 0, None, settings)


PORTABLE_WALK = ["maghand.net.runtimes", "maghand.net.run", "maghand.net.portable_runtimes"]


@pytest.mark.parametrize(
    "runtime, trust_model, expected",
    [
        ("litert", False, PORTABLE_WALK),
        ("onnx", False, PORTABLE_WALK),
        ("auto", False, PORTABLE_WALK),  # both files hashed, then both runtimes opened and timed
        # the SavedModel graph: checked with the rest of the run, loaded, its outputs checked by the Runtime's check
        (
            "tf",
            True,
            ["maghand.net.runtimes", "maghand.net.run", "maghand.net.estimator", "maghand.net.portable_runtimes"],
        ),
    ],
)
def test_the_adapter_opens_a_derived_run_once_and_enters_each_module_once(runtime, trust_model, expected):
    run = COMMITTED / "general"
    entered, opened, estimator = walk(hand(run, runtime, trust_model))
    assert entered == expected
    assert metadata_reads(opened, run) == 1 and metadata_reads(opened, run, "derived.json") == 1
    assert estimator.runtime.pose(np.full((6, 7, 32), 1e-3, np.float32)).shape == (32,)


def test_the_weights_read_as_data_enter_the_run_once():
    """TensorFlow without trust builds maghand's own models (weights, model, layers: Keras calls back into them),
    so those modules repeat; the run is still opened and checked in one visit, before the estimator."""
    run = COMMITTED / "general"
    entered, opened, _ = walk(hand(run, "tf"))
    assert entered[:3] == ["maghand.net.runtimes", "maghand.net.run", "maghand.net.estimator"]
    assert entered.count("maghand.net.run") == 1 and metadata_reads(opened, run) == 1


def test_a_run_given_opened_is_not_read_again():
    from maghand.net.run import open_run

    run = COMMITTED / "general"
    opened_run = open_run(run)
    entered, opened, estimator = walk(hand(opened_run, "litert"))
    assert metadata_reads(opened, run) == 0 and estimator.runtime.run is opened_run
    assert entered == PORTABLE_WALK


def test_the_tracker_reads_the_metadata_once():
    """maghand.Tracker announces what a first use derives and builds the adapter's estimator: one run, opened
    once (it read metadata.json twice before)."""
    from maghand.live.api import Tracker

    run = COMMITTED / "general"
    _, opened, tracker = walk(lambda: Tracker(run, estimator="net", runtime="litert"))
    assert metadata_reads(opened, run) == 1 and tracker.n_markers == 7


def test_deriving_on_first_use_reads_the_metadata_once_and_opens_the_run_once(tmp_path):
    """A committed run as a fresh clone has it (metadata.json and weights.h5): the LiteRT file is derived, checked
    and recorded, then served. Deriving re-enters maghand.net.run from maghand.net.derived (the model built
    from the verified weights, the digests, the record), so the walk is not one visit per module there; what
    holds is one read of metadata.json, the run opened once (open_run counted, not traced: see walk), and the
    record kept in memory the one written."""
    import json

    from maghand.net import run as runs

    run = tmp_path / "general"
    run.mkdir()
    for name in ("metadata.json", "weights.h5"):
        shutil.copy(COMMITTED / "general" / name, run / name)
    calls: list[str] = []
    original = runs.open_run
    runs_open = lambda folder: calls.append(str(folder)) or original(folder)  # noqa: E731
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(maghand.net.runtimes, "open_run", runs_open)
        patch.setattr(maghand.net.derived.run, "open_run", runs_open)
        patch.setattr(maghand.net.estimator, "open_run", runs_open)
        _, opened, estimator = walk(hand(run, "litert"), trace=False)
    assert (run / "model.tflite").exists() and not (run / "model.onnx").exists()
    assert metadata_reads(opened, run) == 1 and calls == [str(run)]
    assert metadata_reads(opened, run, "derived.json") == 0  # none yet: its absence is seen, not read
    assert estimator.runtime.run.derived == json.loads((run / "derived.json").read_text())


@pytest.mark.slow
def test_a_trusted_savedmodel_is_derived_on_first_use_with_one_read_of_the_metadata(tmp_path):
    """``--runtime tf --trust-model`` on a fresh clone's run: the SavedModel (only it) is derived, then its graph
    served; metadata.json read once."""
    run = tmp_path / "general"
    run.mkdir()
    for name in ("metadata.json", "weights.h5"):
        shutil.copy(COMMITTED / "general" / name, run / name)
    _, opened, estimator = walk(hand(run, "tf", trust_model=True), trace=False)
    assert sorted(p.name for p in run.iterdir()) == ["derived.json", "metadata.json", "savedmodel", "weights.h5"]
    assert metadata_reads(opened, run) == 1 and estimator.runtime.estimator.trust_model
    assert list(estimator.runtime.run.derived["files"]) == ["savedmodel"]
