"""The public Python API (maghand.estimate, maghand.Tracker): the commands' defaults, the adapter's poses, a light
``import maghand``, AdapterSettings without a model, and the documented Python snippets executed as written."""

import logging
import re
import shutil

import numpy as np
import pytest

import maghand
from maghand.io import recording
from maghand.net.run import default_run
from maghand.sim.simulator import Simulator
from tests.conftest import COMMITTED, fresh_python
from tests.docs_examples import snippets

pytestmark = pytest.mark.usefixtures("committed_cwd")  # the default run: the derived copy (tests/conftest.py)

GENERAL = COMMITTED / "general"


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A short simulated free session (the truth in it), saved as session.h5."""
    path = tmp_path_factory.mktemp("api") / "session.h5"
    recording.save(Simulator().session("free", 24, seed=5), path)
    return path


@pytest.fixture(scope="module")
def result(session):
    return maghand.estimate(session)


def test_import_maghand_stays_light_and_the_api_comes_on_first_use():
    code = (
        "import sys, maghand\n"
        "assert not [m for m in ('numpy', 'maghand.live', 'tensorflow') if m in sys.modules], sys.modules.keys()\n"
        "assert maghand.Tracker.__module__ == 'maghand.live.api' and 'maghand.live.api' in sys.modules\n"
        "try:\n    maghand.no_such_name\nexcept AttributeError as err:\n    print(err)\n"
    )
    out = fresh_python(code)
    assert out.returncode == 0, out.stderr
    assert "no attribute 'no_such_name'" in out.stdout


def test_estimate_gives_the_estimate_commands_poses(session, result, tmp_path, capsys):
    from maghand.cli.estimate import main

    assert main(["--recording", str(session), "--out", str(tmp_path / "poses.h5"), "--quiet"]) == 0
    written = recording.load(tmp_path / "poses.h5")
    assert result.pose.shape == (24, 32) and result.valid.shape == (24,) and result.hand == "right"
    np.testing.assert_allclose(result.pose, written.extras["estimate"], atol=1e-9)
    np.testing.assert_array_equal(result.valid, written.valid)
    np.testing.assert_allclose(result.extras["residual"], written.extras["residual"])
    np.testing.assert_allclose(result.extras["position_std_m"], written.extras["position_std_m"])
    assert np.all(result.extras["position_std_m"][result.valid] > 0)  # the refined fit's, by default


def test_the_options_reach_the_estimator(session, result):
    net = maghand.estimate(recording.load(session), estimator="net", runtime="onnx")
    assert np.all(np.isnan(net.extras["position_std_m"]))  # the network alone: no fit, no deviation
    assert not np.allclose(net.pose, result.pose)
    with pytest.raises(ValueError, match="lag"):
        maghand.estimate(session, lag=-1)
    with pytest.raises(ValueError, match="estimator"):
        maghand.estimate(session, estimator="magic")


def test_the_tracker_frame_by_frame_gives_the_same_poses(session, result):
    """Frame by frame, the adapter's poses: maghand.estimate's with hindsight=False (the default's hindsight,
    which sees the frames after each, gives others: their backward pass on this session's frame 13)."""
    rec = recording.load(session)
    tracker = maghand.Tracker(hand="right")  # the recording's side, which maghand.estimate reads from the file
    assert tracker.model == default_run("general") and tracker.n_markers == 7
    records = [tracker.update(v, time_s=t) for v, t in zip(rec.voltages, rec.time)]
    assert [r["seq"] for r in records] == list(range(rec.n_frames))
    as_live = maghand.estimate(session, hindsight=False)
    np.testing.assert_allclose([r["palm_position"] for r in records], as_live.pose[:, :3], atol=2e-6)
    np.testing.assert_array_equal([r["valid"] for r in records], as_live.valid)
    assert not np.allclose([r["palm_position"] for r in records], result.pose[:, :3], atol=2e-6)
    with pytest.raises(ValueError, match=r"\(7, 32\)"):
        tracker.update(rec.voltages[0, :6])


@pytest.mark.parametrize("hand", ["rigth", "both", "Right", ""])
def test_a_tracker_refuses_a_hand_it_does_not_know_before_it_reads_the_model(hand, tmp_path):
    """A misspelt side is an error naming it, not the side chosen from the voltages (a run that does not exist
    would be a ModelError: the hand is checked first)."""
    words = rf"^hand must be 'right', 'left' or 'auto' \(None: the run's own side\), got {re.escape(repr(hand))}$"
    with pytest.raises(ValueError, match=words):
        maghand.Tracker(tmp_path / "no-such-run", hand=hand)


def test_a_recording_of_another_marker_count_is_refused(session):
    rec = recording.load(session)
    fewer = recording.Recording(
        rec.time,
        rec.voltages[:, :6],
        rec.pose,
        rec.valid,
        None,
        {**rec.attrs, "marker_frequencies_hz": rec.attrs["marker_frequencies_hz"][:6]},
    )
    with pytest.raises(ValueError, match="6 marker channels"):
        maghand.estimate(fewer)


@pytest.mark.parametrize(
    "attrs, words",
    [
        ({"marker_frequencies_hz": [200e3 + 15e3 * k for k in range(7)]}, "marker_frequencies_hz"),
        ({"coil_pitch_m": 0.05}, "coil_pitch_m"),
    ],
)
def test_a_recording_of_another_device_is_refused_by_the_api_and_by_score(session, tmp_path, capsys, attrs, words):
    """Like maghand estimate: markers at other frequencies or another coil pitch are another device, not scored;
    the session's own attributes pass (test_estimate_gives_the_estimate_commands_poses)."""
    from maghand.cli import main

    rec = recording.load(session)
    other = tmp_path / "other.h5"
    recording.save(
        recording.Recording(rec.time, rec.voltages, rec.pose, rec.valid, rec.pose_true, {**rec.attrs, **attrs}), other
    )
    with pytest.raises(recording.RecordingError, match=words):
        maghand.estimate(other)
    assert main(["score", str(other), "--estimate-from", "estimator"]) == 2
    assert words in capsys.readouterr().err


def test_adapter_settings_without_a_model_serve_the_default_run(tmp_path):
    from maghand.live.settings import AdapterSettings
    from maghand.live.session import run

    assert AdapterSettings(port="loop://").runs() == {"auto": default_run("general")}
    assert AdapterSettings(port="loop://", model_right=GENERAL).runs() == {"right": GENERAL}
    # the documented call: the estimator is made (no IndexError), then the closed port ends the session (in a
    # thread of its own, so that the adapter leaves this process's signal handlers alone)
    from concurrent.futures import ThreadPoolExecutor

    settings = AdapterSettings(port="socket://127.0.0.1:9", out=tmp_path / "p.jsonl", runtime="litert")
    with ThreadPoolExecutor(1) as pool:
        assert pool.submit(run, settings).result(timeout=120) == 2  # a port that cannot be opened: exit 2


# The documented snippets, executed as written in a folder holding session.h5 and the committed runs -----------------


@pytest.fixture
def folder(session, tmp_path, monkeypatch):
    shutil.copy(session, tmp_path / "session.h5")
    (tmp_path / "models").symlink_to(COMMITTED)
    monkeypatch.chdir(tmp_path)
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield tmp_path
    root.handlers[:], root.level = handlers, level  # the snippets' logging.basicConfig, undone


@pytest.mark.parametrize(
    "page, words",
    [
        ("README.md", ("maghand.estimate", "maghand.Tracker")),
        ("README.md", ("onnxruntime", "history_windows")),
        ("docs/model-contract.md", ("onnxruntime", "history_windows")),
        ("docs/model-contract.md", ("Interpreter", "history_windows")),
        ("docs/commands.md", ("maghand.estimate", "score(")),
    ],
)
def test_the_documented_snippet_runs(folder, page, words):
    for block in snippets(page, *words):
        scope: dict = {}
        exec(compile(block, f"{page} snippet", "exec"), scope)
        if "result" in scope:
            assert scope["result"].pose.shape == (24, 32)
        if "finger_angles" in scope:
            assert scope["finger_angles"].shape == (24, 25) and np.all(np.abs(scope["palm_quaternion"]) <= 1)
        if "out" in scope:
            assert sorted(scope["out"]) == [3, 4, 25]
        if "report" in scope:
            assert 0 < scope["report"]["palm_position_m"]["median"] < 0.1


def test_the_documented_adapter_snippet_runs(folder, monkeypatch):
    import maghand.live.session as adapter

    seen = []
    monkeypatch.setattr(adapter, "run", lambda settings: seen.append(settings.runs()) or 0)
    (block,) = snippets("docs/commands.md", "AdapterSettings(")
    exec(compile(block, "docs/commands.md snippet", "exec"), {})
    assert seen == [{"auto": default_run("general")}]


@pytest.mark.slow
def test_the_onnx_snippet_runs_on_a_fresh_clone(session, tmp_path, monkeypatch, caplog):
    """Only weights.h5 and metadata.json, as committed: the snippet's first use derives the ONNX file, saying so."""
    run = tmp_path / "models" / "general"
    run.mkdir(parents=True)
    for name in ("weights.h5", "metadata.json"):
        shutil.copy(GENERAL / name, run / name)
    shutil.copy(session, tmp_path / "session.h5")
    monkeypatch.chdir(tmp_path)
    # a command run earlier in this process (maghand.cli.estimate.main) stops maghand's records at its own handler
    monkeypatch.setattr(logging.getLogger("maghand"), "propagate", True)
    (block,) = snippets("README.md", "onnxruntime", "history_windows")
    scope: dict = {}
    with caplog.at_level(logging.INFO, logger="maghand"):
        exec(compile(block, "README.md snippet", "exec"), scope)
    assert "deriving" in caplog.text and (run / "model.onnx").exists()
    assert scope["palm_position"].shape == (24, 3)
