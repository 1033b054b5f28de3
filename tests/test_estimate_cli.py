"""maghand estimate (run here as reproduce/estimate.py, its caller kept for old command lines): offline poses by
the adapter's own code, a safe output, and the same poses as live."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from maghand.io import recording
from maghand.live.lag import smooth_trajectory
from maghand.live.testing import start_adapter, start_emulator
from maghand.metrics import per_frame_errors
from maghand.sim.simulator import Simulator
from tests.conftest import COMMITTED, ROOT

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

GENERAL = COMMITTED / "general"


def estimate(*args):
    return subprocess.run(
        [sys.executable, "reproduce/estimate.py", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("estimate") / "free.h5"
    recording.save(Simulator().session("free", 60, seed=31), path)
    return path


def test_the_estimate_is_a_recording_with_residuals_and_better_than_the_network(session_file, tmp_path):
    refined, net = tmp_path / "refined.h5", tmp_path / "net.h5"
    result = estimate("--recording", session_file, "--out", refined, "--model", GENERAL)
    assert result.returncode == 0
    assert estimate("--recording", session_file, "--out", net, "--model", GENERAL, "--estimator", "net").returncode == 0
    out, plain, source = recording.load(refined), recording.load(net), recording.load(session_file)
    np.testing.assert_array_equal(out.voltages, source.voltages)  # the voltages as measured, the truth kept
    np.testing.assert_array_equal(out.extras["input_pose"], source.pose)
    assert out.attrs["estimator"] == "refined" and plain.attrs["estimator"] == "net"
    assert np.isfinite(out.extras["residual"]).all() and np.all(out.extras["position_std_m"] > 0)
    np.testing.assert_array_equal(out.pose[out.valid], out.extras["estimate"][out.valid])
    assert np.all(np.isnan(out.pose[~out.valid]))
    refined_mm = per_frame_errors(out.extras["estimate"], source.pose_true)["palm_position_m"][20:] * 1e3
    net_mm = per_frame_errors(plain.extras["estimate"], source.pose_true)["palm_position_m"][20:] * 1e3
    assert np.median(refined_mm) < 0.6 * np.median(net_mm)
    # the input has truth: the medians are told, against the exact pose, over the valid frames
    palm = per_frame_errors(out.extras["estimate"][out.valid], source.pose_true[out.valid])["palm_position_m"]
    assert f"against the exact truth, median errors over {out.valid.sum()} frames: " in result.stderr
    assert f"palm position {np.median(palm) * 1e3:.3g} mm" in result.stderr


def test_no_medians_without_truth(session_file, tmp_path, capsys):
    from maghand.cli.estimate import main

    rec = recording.load(session_file)
    blind = recording.Recording(
        rec.time, rec.voltages, np.full_like(rec.pose, np.nan), np.zeros(60, bool), None, rec.attrs
    )
    recording.save(blind, tmp_path / "blind.h5")
    assert (
        main(["--recording", str(tmp_path / "blind.h5"), "--out", str(tmp_path / "o.h5"), "--model", str(GENERAL)]) == 0
    )
    err = capsys.readouterr().err
    assert "60 frames" in err and "median errors" not in err


def test_the_input_is_never_written_over(session_file, tmp_path):
    before = session_file.read_bytes()
    result = estimate("--recording", session_file, "--out", session_file, "--model", GENERAL)
    assert result.returncode == 2 and "input" in result.stderr
    link = tmp_path / "link.h5"
    os.link(session_file, link)
    result = estimate("--recording", session_file, "--out", link, "--model", GENERAL, "--overwrite")
    assert result.returncode == 2 and "input" in result.stderr
    assert session_file.read_bytes() == before


def test_an_existing_output_needs_overwrite(session_file, tmp_path):
    out = tmp_path / "taken.h5"
    out.write_text("keep me")
    result = estimate("--recording", session_file, "--out", out, "--model", GENERAL)
    assert result.returncode == 2 and "--overwrite" in result.stderr
    assert out.read_text() == "keep me"


def test_bad_input_is_named_with_exit_2(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    result = estimate("--recording", bad, "--out", tmp_path / "o.h5", "--model", GENERAL)
    assert result.returncode == 2 and "bad.h5" in result.stderr and "Traceback" not in result.stderr
    result = estimate("--recording", tmp_path / "missing.h5", "--out", tmp_path / "o.h5")
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_the_adapter_and_estimate_give_the_same_poses_frame_by_frame(tmp_path):
    """Emulator -> pty -> adapter (refined, --record, --lag 3) and estimate.py --lag 3 on that record: one pose
    per frame, the filter's fixed-lag smoother's in both (its states reach the adapter's lag stage)."""
    emulator, port = start_emulator("--pty", "--session", "paper", "--frames", "60", "--rate", "30")
    lines, record = tmp_path / "poses.jsonl", tmp_path / "live.h5"
    live_options = (
        "--runtime",
        "litert",
        "--record",
        str(record),
        "--duration",
        "30",
        "--max-poses",
        "60",
        "--lag",
        "3",
    )
    adapter = start_adapter(port, GENERAL, lines, *live_options)
    emulator.stdin.write("go\n")
    emulator.stdin.flush()
    emulator.wait(timeout=60)
    try:
        adapter.wait(timeout=60)
    except subprocess.TimeoutExpired:
        adapter.send_signal(signal.SIGINT)
        adapter.wait(timeout=20)
    time.sleep(0.1)
    live = [json.loads(line) for line in lines.read_text().splitlines()]
    assert len(live) == 60
    offline = tmp_path / "offline.h5"
    # --as-live: the adapter's own pass (the default, in hindsight, chooses the hand first and runs backward too)
    options = ("--runtime", "litert", "--lag", 3, "--as-live")
    result = estimate("--recording", record, "--out", offline, "--model", GENERAL, *options)
    assert result.returncode == 0, result.stderr
    out = recording.load(offline)
    poses = np.array([r["palm_position"] + r["palm_quaternion"] + r["finger_angles"] for r in live])
    np.testing.assert_allclose(out.extras["estimate"][:, :7], poses[:, :7], atol=2e-6)  # the JSON's rounding
    np.testing.assert_allclose(out.extras["estimate"][:, 7:], poses[:, 7:], atol=2e-3)
    np.testing.assert_allclose(out.extras["residual"], [r["residual"] for r in live], atol=2e-3)
    assert [bool(v) for v in out.valid] == [r["valid"] for r in live]
    assert sum(r["lag_frames"] == 3 for r in live) >= 50
    unlagged = recording.load(record).extras["estimate"]  # the adapter's record: its poses before the lag
    assert not np.allclose(poses[:, :3], smooth_trajectory(unlagged, 3)[:, :3], atol=1e-5)  # not Savitzky-Golay


def test_the_estimator_options_are_the_adapters_own_with_one_default():
    """``maghand estimate`` and ``maghand live`` declare the model's and the estimator's options once (the
    adapter's model_options / estimator_options): same names, defaults, choices and help."""
    from maghand.cli.estimate import build_parser as estimate_parser
    from maghand.cli.live import build_parser as live_parser

    def options(parser):
        return {
            a.dest: (a.default, a.choices, a.help)
            for g in parser._action_groups
            if g.title in ("the model", "the estimator and its checks")
            for a in g._group_actions
        }

    offline, live = options(estimate_parser()), options(live_parser())
    assert {"runtime", "lag", "model", "device", "hand", "estimator", "hand_scale", "noise_v"} <= set(offline)
    assert {k: v for k, v in live.items() if k not in ("model_right", "model_left")} == offline
    assert offline["runtime"][0] == "auto"
    args = estimate_parser().parse_args(["--recording", "a.h5", "--out", "b.h5", "--lag", "2", "--hand", "left"])
    assert (args.lag, args.hand, args.field_check, args.trust_model) == (2, "left", True, False)


def test_live_hand_names_the_side_of_model_and_refuses_two_models(tmp_path):
    from maghand.live.settings import AdapterSettings
    from maghand.cli.live import main

    assert AdapterSettings("loop://", model=tmp_path, hand="left").runs() == {"left": tmp_path}
    assert AdapterSettings("loop://", model=tmp_path, hand="auto").runs() == {"auto": tmp_path}
    with pytest.raises(SystemExit) as exit_:
        main(["--port", "loop://", "--model-right", str(tmp_path), "--hand", "left"])
    assert exit_.value.code == 2


@pytest.fixture(scope="module")
def short_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("options") / "short.h5"
    recording.save(Simulator().session("free", 8, seed=32), path)
    return path


@pytest.mark.parametrize(
    "options, runtime, refined",
    [
        (["--runtime", "onnx", "--free-gains", "--hand-scale", "0.9", "--hand", "left"], "onnx", (True, 0.9, "left")),
        (["--runtime", "litert", "--lag", "2"], "litert", (False, None, None)),
        (["--runtime", "onnx", "--estimator", "net"], "onnx", None),  # tf: test_runtimes (its import costs 8 s)
    ],
)
def test_each_estimator_option_reaches_the_estimator_it_names(
    short_file, tmp_path, monkeypatch, options, runtime, refined
):
    """``maghand estimate``'s options as the estimator gets them (the same LiveEstimator as ``maghand live``):
    the runtime serving the network, free gains on the refined fit, the hand's size (every bone 0.9 of the default
    hand's) and side, the lag written; without --hand-scale and --hand the size and side are chosen."""
    from maghand.classical.refined import HandSelectingEstimator, RefinedEstimator
    from maghand.cli import estimate as command
    from maghand.forward.hand import HandModel

    from maghand.live import chunked

    made, real = [], chunked.LiveEstimator  # built by the chunked runner (maghand.live.chunked), none cached
    monkeypatch.setattr(chunked, "LiveEstimator", lambda *a, **k: made.append(real(*a, **k)) or made[-1])
    chunked.forget_built()
    out = tmp_path / "out.h5"
    assert command.main(["--recording", str(short_file), "--out", str(out), "--model", str(GENERAL), *options]) == 0
    (hand,) = made[0].hands
    assert hand.runtime.name == runtime
    if refined is None:
        assert hand.refined is None
    else:
        free, scale, side = refined
        if scale is None:
            assert isinstance(hand.refined, HandSelectingEstimator) and hand.refined.fixed_scale is None
            assert hand.refined.settings.get("free_gains", False) is free
        else:
            assert isinstance(hand.refined, RefinedEstimator) and hand.refined.free_gains is free
            model_hand = hand.refined.model.hand
            assert model_hand.side == side
            np.testing.assert_allclose(model_hand.bone_lengths, scale * HandModel(side).bone_lengths)
    lag = int(options[options.index("--lag") + 1]) if "--lag" in options else 0
    assert recording.load(out).attrs["lag_frames"] == lag


def test_a_device_profile_corrects_the_networks_input_and_is_told_to_the_fit(short_file, tmp_path, monkeypatch):
    """``--device``: voltages of a unit 20 % hotter on one marker, with a coil spread and a background, estimated
    with that unit's profile: the network reads them corrected (its poses those of the nominal unit's voltages,
    ``--estimator net``), the refined fit's forward model is told the unit (its gains) and reads the frames with
    only the background removed (its data chi-square at the nominal frames' poses is theirs); without the profile
    the network's poses differ."""
    from maghand.classical.refined import RefinedEstimator
    from maghand.cli.estimate import main
    from maghand.forward.device import DeviceProfile
    from maghand.forward.model import ForwardModel
    from maghand.live import chunked

    rng = np.random.default_rng(4)
    marker_gains = np.ones(7)
    marker_gains[2] = 1.2
    profile = DeviceProfile(
        coil_gains=1 + rng.uniform(-0.05, 0.05, 32),
        marker_gains=marker_gains,
        background_v=1e-4 * rng.standard_normal((7, 32)),
        background_quadrature_v=np.zeros((7, 32)),
    )
    profile.save(tmp_path / "unit.json")
    rec = recording.load(short_file)
    gains = marker_gains[:, None] * profile.coil_gains[None, :]
    volts = rec.voltages * gains + profile.background_v  # what the unit measures
    hot = recording.Recording(rec.time, volts, rec.pose, rec.valid, rec.pose_true, rec.attrs, rec.extras)
    recording.save(hot, tmp_path / "hot.h5")
    runs = {
        "nominal": [short_file, "--estimator", "net"],
        "corrected": [tmp_path / "hot.h5", "--estimator", "net", "--device", tmp_path / "unit.json"],
        "uncorrected": [tmp_path / "hot.h5", "--estimator", "net"],
        "told": [tmp_path / "hot.h5", "--device", tmp_path / "unit.json"],
    }
    made, real = [], chunked.LiveEstimator
    monkeypatch.setattr(chunked, "LiveEstimator", lambda *a, **k: made.append(real(*a, **k)) or made[-1])
    chunked.forget_built()
    poses = {}
    for name, (source, *options) in runs.items():
        out = tmp_path / f"{name}.h5"
        argv = ["--recording", source, "--out", out, "--model", GENERAL, "--runtime", "onnx", "--hand", "right"]
        assert main([str(a) for a in argv + options + ["--hand-scale", "1"]]) == 0
        poses[name] = recording.load(out).extras["estimate"]
    assert recording.load(tmp_path / "corrected.h5").attrs["device_profile"] == str(tmp_path / "unit.json")
    np.testing.assert_allclose(poses["corrected"][:, :3], poses["nominal"][:, :3], atol=1e-5)
    assert np.max(np.abs(poses["uncorrected"][:, :3] - poses["nominal"][:, :3])) > 1e-4
    (hand,) = made[-1].hands
    assert isinstance(hand.refined, RefinedEstimator)
    told = hand.refined.model.device
    np.testing.assert_array_equal(told.marker_gains, marker_gains)
    np.testing.assert_array_equal(told.coil_gains, profile.coil_gains)
    # the fit's data: the unit's frames less the background, against the told model at the true poses
    nominal = ForwardModel(noise_v=hand.refined.sigma).voltages(rec.pose_true)
    fit_data = made[-1].device.without_background(volts)
    np.testing.assert_allclose(hand.refined.model.voltages(rec.pose_true), nominal * gains, rtol=1e-12)
    np.testing.assert_allclose(fit_data, rec.voltages * gains, rtol=1e-9, atol=1e-15)


def test_maghand_live_hands_each_estimator_option_to_its_estimator(monkeypatch, tmp_path):
    """``maghand live``'s options reach the LiveEstimator it builds (stopped there: no device is opened) and
    its fixed-lag smoother: the same options as ``maghand estimate``, through the adapter's settings."""
    from maghand.cli import live as adapter
    from maghand.live import session

    class Built(Exception):
        pass

    seen = {}

    def capture(runs, settings):
        seen.update(vars(settings), runs=runs)
        raise Built

    monkeypatch.setattr(session, "LiveEstimator", capture)
    argv = ["--port", "loop://", "--model", str(GENERAL), "--hand", "left", "--runtime", "onnx", "--free-gains"]
    with pytest.raises(Built):
        adapter.main(argv + ["--hand-scale", "0.9", "--estimator", "refined", "--device", str(tmp_path / "u.json")])
    assert seen["runs"] == {"left": GENERAL} and seen["runtime"] == "onnx" and seen["estimator"] == "refined"
    assert seen["free_gains"] is True and seen["hand_scale"] == pytest.approx(0.9)
    assert str(seen["device"]) == str(tmp_path / "u.json")
    seen.clear()
    with pytest.raises(Built):
        adapter.main(["--port", "loop://", "--model", str(GENERAL), "--estimator", "net"])
    assert seen["free_gains"] is False and seen["hand_scale"] is None and seen["estimator"] == "net"
