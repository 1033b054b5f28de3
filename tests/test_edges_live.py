"""The live path's small pure parts at their edges (found by mutmut, benchmarks/mutation.md), each against a value
written out by hand; and the adapter's stages (settings, window, estimate, markers, outputs, session, labels, the
API) with each option shown to change what it says, each limit on both sides (issue 39). The network is faked
(FakeRuntime) where the test is of the stage around it: no runtime is opened, nothing is derived."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from maghand.live.plausibility import finite_list
from tests.conftest import ROOT


def test_finite_list_rounds_to_the_decimals_asked_for():
    assert finite_list(np.array([0.1234567, -2.71828, np.nan]), 3) == [0.123, -2.718, None]
    assert finite_list(np.array([1.25, 1.35]), 1) == [1.2, 1.4]  # numpy rounds half to even, on the stored double


# --- the estimate stage's options, each shown to change what it says (issue 39) ---------------------------------


PAPER = ROOT / "models" / "paper"  # a right-hand run; its network is faked (FakeRuntime)
#: The network's pose of the fake runtime: a flat hand 5 cm above the array's centre (the warm-up's).
NET_POSE = np.r_[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0, np.zeros(25)]


class FakeRuntime:
    """The paper run's metadata and a network that always says NET_POSE: the estimate stage's logic on its own,
    without opening (hashing, allocating) a real runtime; ``name`` is the runtime the stage asked for."""

    def __init__(self, source, kind="auto", trust_model=False, threads=1):
        self.run_dir, self.name = source, kind
        self.metadata = json.loads((PAPER / "metadata.json").read_text())

    def pose(self, window):
        return NET_POSE.copy()


@pytest.fixture
def fake_net(monkeypatch):
    import maghand.net.runtimes

    monkeypatch.setattr(maghand.net.runtimes, "open_runtime", FakeRuntime)


def _live(**options):
    from maghand.live.estimate import LiveEstimator

    runs = options.pop("runs", {"auto": PAPER})
    return LiveEstimator(runs, runtime=options.pop("runtime", "litert"), **options)


def _volts(live):
    """A frame of the nominal model at the warm-up pose (maghand.live.startup), every hand's channels."""
    from maghand.live.startup import warm_up_volts

    return warm_up_volts(live)[0]


@pytest.mark.usefixtures("fake_net")
def test_the_refined_fits_options_reach_it_and_their_defaults_leave_it_as_it_was():
    """--free-gains, --hand-scale, --hand and --noise-v each change the refined fit the estimator builds: 7 fewer
    degrees of freedom (the marker gains fitted), every bone 1.1 of the default hand's, the side named, the noise
    sigma given; without them the size and side are chosen over the first frames and the noise is nominal."""
    from maghand.classical.refined import HandSelectingEstimator, RefinedEstimator
    from maghand.forward.hand import HandModel

    fixed = _live(runs={"left": PAPER}, free_gains=True, hand_scale=1.1, noise_v=3e-6).hands[0]
    plain = _live(runs={"left": PAPER}, hand_scale=1.1).hands[0]
    assert isinstance(fixed.refined, RefinedEstimator) and fixed.refined.free_gains
    assert not plain.refined.free_gains and plain.refined.dof - fixed.refined.dof == 7  # 7 marker gains
    assert fixed.side == "left" and fixed.refined.model.side == "left"  # the run is right-handed: the option wins
    np.testing.assert_allclose(fixed.refined.model.hand.bone_lengths, 1.1 * HandModel("left").bone_lengths)
    assert fixed.refined.sigma == pytest.approx(3e-6) and plain.refined.sigma != pytest.approx(3e-6)
    chosen = _live(runs={"left": PAPER}).hands[0]
    assert isinstance(chosen.refined, HandSelectingEstimator) and chosen.refined.fixed_scale is None
    assert chosen.refined.sides == ("left",) and chosen.side == "left"
    both = _live().hands[0]  # "auto": the run's side names the hand, the fit tries both
    assert both.hand == "right" and both.refined.sides == ("right",)


@pytest.mark.usefixtures("fake_net")
@pytest.mark.parametrize("runtime", ["litert", "onnx", "auto"])
def test_the_runtime_named_serves_the_network(runtime):
    assert _live(runtime=runtime).hands[0].runtime.name == runtime


@pytest.mark.usefixtures("fake_net")
def test_the_net_estimators_field_check_takes_the_threshold_and_noise_given():
    """``estimator="net"``: no refined fit, the field check built with the FieldCheck's threshold and noise; a
    FieldCheck switched off builds none; without a threshold the uncalibrated unit's default."""
    from maghand.live.plausibility import UNCALIBRATED_THRESHOLD
    from maghand.live.settings import FieldCheck

    given = _live(estimator="net", field_check=FieldCheck(True, 4e-6, 7.5)).hands[0]
    assert given.refined is None and given.threshold == 7.5 and given.consistency.threshold == 7.5
    assert _live(estimator="net", field_check=FieldCheck(False)).hands[0].consistency is None
    default = _live(estimator="net").hands[0]
    assert default.threshold == UNCALIBRATED_THRESHOLD == default.consistency.threshold


@pytest.mark.usefixtures("fake_net")
def test_a_residual_at_the_threshold_is_valid_and_just_above_it_reads_field_distortion(monkeypatch):
    """The threshold is the largest residual still valid: residual == threshold passes, 1e-9 above fails."""
    live = _live(residual_threshold=2.0)
    hand = live.hands[0]
    volts = _volts(live)
    for k, (residual, distorted) in enumerate([(2.0, False), (2.0 + 1e-9, True), (1.0, False)]):
        monkeypatch.setattr(hand, "refine", lambda v, pose, t, r=residual: (pose.copy(), r, None))
        (record,), _, _ = live.estimate_frame(k, k * 10_000, volts, 0.0)
        assert ("field distortion" in record["warnings"]) is distorted and record["valid"] is not distorted


@pytest.mark.usefixtures("fake_net")
def test_a_gap_is_bridged_up_to_max_fill_frames_and_restarts_the_window_beyond():
    """A gap of exactly ``max_fill`` lost frames is held ("gap bridged"); one frame longer restarts the window
    (no warning, no full history)."""
    live = _live(max_fill=2, estimator="net")
    volts = _volts(live)
    seqs = [0, 1, 2, 3, 4, 5, 8, 12]  # 2 lost before 8 (= max_fill), 3 lost before 12
    records = [live.estimate_frame(s, s * 10_000, volts, 0.0)[0][0] for s in seqs]
    bridged, restarted = records[6], records[7]
    assert bridged["gap_before"] == 2 and "gap bridged" in bridged["warnings"] and bridged["full_history"]
    assert restarted["gap_before"] == 3 and "gap bridged" not in restarted["warnings"]
    assert not restarted["full_history"]
    assert all("gap bridged" not in r["warnings"] for r in records[:6])


@pytest.mark.usefixtures("fake_net")
def test_a_device_profile_corrects_the_networks_input_and_removes_only_the_background_for_the_fit(
    tmp_path, monkeypatch
):
    """With --device the network reads (V - background) / (marker gain x coil gain) and the refined fit reads
    V - background with the gains kept (its model told the unit's gains), each computed here by hand."""
    from maghand.forward.device import DeviceProfile

    rng = np.random.default_rng(4)
    coil, marker = 1 + 0.05 * rng.standard_normal(32), 1 + 0.05 * rng.standard_normal(7)
    background = 1e-6 * rng.standard_normal((7, 32))
    path = DeviceProfile(coil, marker, background, np.zeros((7, 32))).save(tmp_path / "unit.json")
    live = _live(device=path)
    hand = live.hands[0]
    seen = {}
    estimate, refine = hand.estimate, hand.refine
    monkeypatch.setattr(hand, "estimate", lambda s, v: (seen.__setitem__("net", v.copy()), estimate(s, v))[1])
    monkeypatch.setattr(hand, "refine", lambda v, p, t: (seen.__setitem__("fit", v.copy()), refine(v, p, t))[1])
    volts = _volts(live)
    live.estimate_frame(0, 0, volts, 0.0)
    np.testing.assert_allclose(seen["net"], (volts - background) / (marker[:, None] * coil[None, :]), rtol=1e-12)
    np.testing.assert_allclose(seen["fit"], volts - background, rtol=1e-12)


@pytest.mark.usefixtures("fake_net")
def test_with_a_device_profile_the_network_estimators_field_check_reads_the_corrected_frame(tmp_path, monkeypatch):
    """``--estimator net --device``: the field check's model is nominal (no unit in it), so it reads what the
    network reads, (V - background) / (marker gain x coil gain), not the background-removed frame the refined
    fit reads; computed here by hand."""
    from maghand.forward.device import DeviceProfile

    rng = np.random.default_rng(5)
    coil, marker = 1 + 0.05 * rng.standard_normal(32), 1 + 0.05 * rng.standard_normal(7)
    background = 1e-6 * rng.standard_normal((7, 32))
    path = DeviceProfile(coil, marker, background, np.zeros((7, 32))).save(tmp_path / "unit.json")
    live = _live(device=path, estimator="net")
    hand = live.hands[0]
    assert hand.refined is None and hand.consistency is not None
    seen = {}
    refine = hand.refine
    monkeypatch.setattr(hand, "refine", lambda v, p, t: (seen.__setitem__("check", v.copy()), refine(v, p, t))[1])
    volts = _volts(live)
    live.estimate_frame(0, 0, volts, 0.0)
    np.testing.assert_allclose(seen["check"], (volts - background) / (marker[:, None] * coil[None, :]), rtol=1e-12)


def _runtime(pitch, radius, name="run"):
    return SimpleNamespace(run_dir=name, metadata={"coil_layout": {"pitch_m": pitch, "radius_m": radius}})


def test_two_runs_are_one_device_only_with_the_same_coil_pitch_and_radius():
    from maghand.live.estimate import check_one_device
    from maghand.net.run import ModelError

    check_one_device([_runtime(0.04, 0.015), _runtime(0.04, 0.015)])  # the same array: accepted
    with pytest.raises(ModelError, match="radius 0.012 m"):
        check_one_device([_runtime(0.04, 0.015), _runtime(0.04, 0.012)])
    with pytest.raises(ModelError, match="pitch 0.05 m"):
        check_one_device([_runtime(0.04, 0.015), _runtime(0.05, 0.015)])


# --- the settings ------------------------------------------------------------------------------------------------


def test_a_field_check_given_whole_sets_each_of_its_settings():
    from maghand.live.settings import EstimateSettings, FieldCheck

    settings = EstimateSettings.of(field_check=FieldCheck(False, 3e-6, 9.0))
    assert (settings.field_check, settings.noise_v, settings.residual_threshold) == (False, 3e-6, 9.0)
    assert settings.threshold() == 9.0
    assert EstimateSettings.of(field_check=False).field_check is False


def test_the_distortion_threshold_is_the_calibrated_units_with_a_profile_and_the_given_one_over_both():
    from maghand.live.plausibility import DISTORTION_THRESHOLD, UNCALIBRATED_THRESHOLD
    from maghand.live.settings import EstimateSettings, FieldCheck

    assert DISTORTION_THRESHOLD < UNCALIBRATED_THRESHOLD  # a calibrated unit's physics explains more
    assert EstimateSettings().threshold() == UNCALIBRATED_THRESHOLD
    assert EstimateSettings(device=Path("unit.json")).threshold() == DISTORTION_THRESHOLD
    assert EstimateSettings(device=Path("unit.json"), residual_threshold=8.0).threshold() == 8.0
    assert FieldCheck().resolved(calibrated=True).threshold == DISTORTION_THRESHOLD
    assert FieldCheck().resolved(calibrated=False).threshold == UNCALIBRATED_THRESHOLD
    assert FieldCheck(threshold=4.0).resolved(calibrated=False).threshold == 4.0


def test_a_model_with_hand_names_that_side_and_two_models_name_both():
    from maghand.live.settings import AdapterSettings

    run = Path("runs/a")
    assert AdapterSettings("p", model=run, hand="left").runs() == {"left": run}
    assert AdapterSettings("p", model=run, hand="right").runs() == {"right": run}
    assert AdapterSettings("p", model=run, hand="auto").runs() == {"auto": run}
    assert AdapterSettings("p", model=run).runs() == {"auto": run}
    assert AdapterSettings("p", model_right=run, model_left=Path("b")).runs() == {"right": run, "left": Path("b")}


@pytest.mark.parametrize(
    "output",
    [
        {"lsl": "maghand"},
        {"web": 0},  # port 0 (any free port) is still a web view
        {"record": Path("live.h5")},
        {"calibrate_out": Path("unit.json")},
        {"view": True},
    ],
)
def test_each_output_shaped_by_the_hands_count_says_so_and_jsonl_udp_do_not(output):
    from maghand.live.settings import AdapterSettings

    assert AdapterSettings("p", **output).shapes_outputs()
    assert not AdapterSettings("p", out=Path("p.jsonl"), udp=9000).shapes_outputs()


# --- the window --------------------------------------------------------------------------------------------------


def test_the_window_holds_the_last_frame_over_a_gap_and_counts_the_held_frames_towards_full_history():
    from maghand.live.window import FrameWindow

    w = FrameWindow(history=5, max_fill=3)
    for k in range(6):
        window, _ = w.push(k, np.full((2, 3), float(k)))
    assert w.full_history
    window, lost = w.push(9, np.full((2, 3), 9.0))  # 6, 7, 8 lost (= max_fill): frame 5 held over them
    assert lost == 3 and list(window[:, 0, 0]) == [4, 5, 5, 5, 5, 9]  # 2 kept, 3 held, the new one
    window, lost = w.push(14, np.full((2, 3), 14.0))  # 4 lost > max_fill: a restart
    assert lost == 4 and list(window[:, 0, 0]) == [14] * 6 and not w.full_history
    w.push(15, np.full((2, 3), 15.0))
    w.push(18, np.full((2, 3), 18.0))  # 2 held: 1 + 1 + (1 + 2) = 5 frames since the restart, history is 5
    assert not w.full_history
    w.push(19, np.full((2, 3), 19.0))  # 6 > 5: the window is all frames of the session
    assert w.full_history


# --- marker counts -----------------------------------------------------------------------------------------------


def test_the_marker_count_hint_names_what_serves_the_frames():
    from maghand.live.markers import MarkerCountNotice

    one = MarkerCountNotice({"auto": "runs/g"}, 7)
    assert "--model-right runs/g --model-left runs/g" in one.hint(14)
    assert "is --model the run" in one.hint(3)
    two = MarkerCountNotice({"right": "runs/g", "left": "runs/g"}, 14)
    assert "one hand: give --model instead" in two.hint(7)
    assert "is --model the run" in two.hint(28)


@pytest.mark.usefixtures("fake_net")
def test_a_one_side_run_is_not_split_into_two_hands():
    """Only a run that serves either hand (``hand: both``) is put on both halves of a two-hands device."""
    from maghand.live.markers import serve_both_hands

    live = _live()
    assert live.hands[0].hand == "right"
    assert serve_both_hands(live, 14) is False and len(live.hands) == 1 and live.n_markers == 7


# --- the outputs -------------------------------------------------------------------------------------------------


def _fake_live(sides):
    from maghand.io.frames import FrameAccounting, LiveCounters

    counters = LiveCounters()
    hands = [SimpleNamespace(side=s, hand=s) for s in sides]
    return SimpleNamespace(
        hands=hands,
        frequencies=[100e3 + 15e3 * k for k in range(7 * len(sides))],
        n_markers=7 * len(sides),
        metadata={"coil_layout": {"pitch_m": 0.04, "radius_m": 0.015}},
        counters=counters,
        accounting=FrameAccounting(counters),
    )


def test_a_recordings_hand_is_its_first_hands_and_hands_lists_both_in_channel_order():
    from maghand.live.outputs import recorded_sides

    assert recorded_sides(_fake_live(["right", "left"])) == {
        "hand": "right",
        "live_hand": "right",
        "hands": ["right", "left"],
    }
    assert recorded_sides(_fake_live(["left"])) == {"hand": "left", "live_hand": "left"}


def test_the_session_outputs_record_device_time_in_seconds_and_the_view_sees_no_lagged_tail(tmp_path):
    """A frame's device time (µs) is recorded in s, its estimate and validity beside it; the lagged tail written
    at the end goes to the JSON lines file but not to the view (``on_pose``)."""
    from maghand.io import recording
    from maghand.live.outputs import SessionOutputs
    from maghand.live.settings import AdapterSettings

    live = _fake_live(["right"])
    settings = AdapterSettings("loop://", out=tmp_path / "p.jsonl", record=tmp_path / "live.h5")
    seen = []
    outputs = SessionOutputs(settings, live, seen.append)
    volts = np.full((7, 32), 1e-3)
    for k in range(3):
        record = {"seq": k, "device_time_us": 1_250_000 + k * 8_000, "valid": k != 1, "palm_position": [0.0] * 3}
        outputs.emit([record], volts, 0.1 * k, record["device_time_us"])
        outputs.record(0.1 * k, volts, np.full(32, float(k)), [record], record["device_time_us"], 40 + k)
    outputs.finish(live, [[{"seq": 3, "device_time_us": 1_274_000, "valid": True}]])
    assert [r["seq"] for r in seen] == [0, 1, 2]  # the tail (seq 3) went to the file only
    lines = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in lines] == [0, 1, 2, 3]
    rec = recording.load(tmp_path / "live.h5")
    np.testing.assert_allclose(rec.extras["device_time_s"], [1.25, 1.258, 1.266])
    np.testing.assert_array_equal(rec.extras["sequence"], [40, 41, 42])
    np.testing.assert_array_equal(np.ravel(rec.extras["estimate_valid"]), [1.0, 0.0, 1.0])
    assert rec.attrs["hand"] == "right" and rec.attrs["port"] == "loop://"


# --- the session and the API -------------------------------------------------------------------------------------


@pytest.mark.parametrize("max_poses", [1, 5])
def test_a_session_ends_at_its_max_poses_not_one_later(max_poses):
    from maghand.io.frames import LiveCounters
    from maghand.live.session import Session
    from maghand.live.settings import AdapterSettings

    session = object.__new__(Session)  # done() alone: no port, no estimator
    session.settings = AdapterSettings("p", max_poses=max_poses)
    session.stopping, session.stop_event, session.deadline = False, None, None
    session.live = SimpleNamespace(counters=LiveCounters(poses_out=max_poses - 1))
    assert not session.done()
    session.live.counters.poses_out = max_poses
    assert session.done()


@pytest.mark.usefixtures("fake_net")
def test_the_trackers_hand_and_frame_time_reach_the_record():
    """Tracker(hand="left") on a right-hand run reports the left hand; time_s (s) becomes device_time_us (µs)."""
    import maghand

    left = maghand.Tracker(PAPER, estimator="net", hand="left", runtime="litert")
    assert left.live.hands[0].side == "left"
    assert maghand.Tracker(PAPER, estimator="net", runtime="litert").live.hands[0].side == "right"
    volts = _volts(left.live)
    record = left.update(volts, time_s=2.5)
    assert record["device_time_us"] == 2_500_000 and record["hand"] == "left" and record["seq"] == 0
    assert left.update(volts, time_s=2.5125, sequence=7)["device_time_us"] == 2_512_500


# --- labels of a unit's own recording ----------------------------------------------------------------------------


@pytest.mark.usefixtures("fake_net")
@pytest.mark.parametrize("quantile", [None, 0.5])
def test_labels_need_a_whole_history_and_a_residual_within_the_limit_or_the_quantile(monkeypatch, quantile):
    """Frames 0-3 and 4-7 are two runs of consecutive sequence numbers (a gap between them). With history 2 a
    frame has its window from the third frame of its run on: frames 2, 3, 6, 7. Residuals 1..8: within
    max_residual 0.5 none; with residual_quantile 0.5 the limit rises to the median, 4.5, and keeps 2 and 3."""
    import maghand.live.offline
    from maghand.io.recording import Recording
    from maghand.live.labels import labelled_windows

    n = 8
    residual = np.arange(1.0, n + 1)
    poses = np.tile(NET_POSE, (n, 1))
    poses[:, 7:] += np.arange(n)[:, None]  # each frame's label its own (finger angles, degrees)
    fit = {"residual": residual, "valid": np.ones(n, bool), "pose": poses, "hand": "right"}
    monkeypatch.setattr(maghand.live.offline, "estimate_recording", lambda rec, live: fit)
    volts = np.arange(n, dtype=float)[:, None, None] * np.ones((n, 7, 32))
    attrs = {"hand": "right", "marker_frequencies_hz": FakeRuntime(PAPER).metadata["marker_frequencies_hz"]}
    rec = Recording(
        np.arange(n) / 120, volts, poses, np.ones(n, bool), None, attrs, {"sequence": [0, 1, 2, 3, 9, 10, 11, 12]}
    )
    windows, labels, summary = labelled_windows(rec, PAPER, 0.5, history=2, residual_quantile=quantile)
    if quantile is None:
        assert windows.shape == (0, 3, 7, 32) and summary["residual_limit"] == 0.5
        return
    assert summary["residual_limit"] == pytest.approx(4.5) and summary["windows"] == 2
    assert windows[:, :, 0, 0].tolist() == [[0, 1, 2], [1, 2, 3]]  # each frame and the two before it
    np.testing.assert_array_equal(labels, poses[[2, 3]])
    fit["residual"] = np.ones(n)  # every frame within the limit: both runs give windows
    windows, _, _ = labelled_windows(rec, PAPER, 1.0, history=2)
    assert windows[:, -1, 0, 0].tolist() == [2, 3, 6, 7]


@pytest.mark.usefixtures("fake_net")
def test_min_signal_v_is_the_smallest_peak_that_is_a_hand_over_the_array():
    """A frame whose largest |V| is exactly --min-signal-v has a signal; one 1e-12 V below reads "no signal" and
    is invalid (the option, not the default, decides)."""
    live = _live(min_signal_v=1e-3, estimator="net", field_check=False)
    volts = _volts(live)
    scale = 1e-3 / np.max(np.abs(volts))
    for k, (peak_scale, quiet) in enumerate([(scale, False), (scale * (1 - 1e-9), True)]):
        (record,), _, _ = live.estimate_frame(k, k * 10_000, volts * peak_scale, 0.0)
        assert ("no signal" in record["warnings"]) is quiet and record["valid"] is not quiet


def test_a_pose_line_is_strict_json_a_nan_is_refused_not_written():
    import io

    from maghand.live.outputs import PoseSinks

    stream = io.StringIO()
    sinks = PoseSinks(stream)
    sinks.emit({"seq": 1, "residual": None})
    with pytest.raises(ValueError):
        sinks.emit({"seq": 2, "residual": float("nan")})
    assert stream.getvalue() == '{"seq":1,"residual":null}\n'


@pytest.mark.usefixtures("fake_net")
def test_estimate_takes_the_recordings_hand_unless_one_is_given():
    """maghand.estimate on a recording whose ``hand`` attribute is left: the left hand, though the run is
    right-handed; ``hand="right"`` given wins over the attribute."""
    import maghand
    from maghand.io.recording import Recording

    volts = np.tile(_volts(_live(estimator="net")), (3, 1, 1))
    pose = np.tile(NET_POSE, (3, 1))
    attrs = {"hand": "left", "marker_frequencies_hz": FakeRuntime(PAPER).metadata["marker_frequencies_hz"]}
    rec = Recording(np.arange(3) / 120, volts, pose, np.ones(3, bool), None, attrs)
    assert maghand.estimate(rec, PAPER, estimator="net", runtime="litert").hand == "left"
    assert maghand.estimate(rec, PAPER, estimator="net", hand="right", runtime="litert").hand == "right"


# --- the source ----------------------------------------------------------------------------------------------------


class FakeLink:
    """A port that opens at once, holds no backlog, and reads the chunks given (an exception raised as read)."""

    def __init__(self, chunks):
        self.chunks, self.opened, self.last_error, self.wait = list(chunks), 0, None, False
        self.port = SimpleNamespace(timeout=0.05, read=lambda n: b"")

    def open(self, done):
        self.opened += 1
        return True

    def read(self):
        chunk = self.chunks.pop(0) if self.chunks else b""
        if isinstance(chunk, Exception):
            raise chunk
        return chunk

    def close(self):
        pass


def test_a_vanished_device_is_waited_for_reopened_counted_and_its_frames_read_after():
    """Once the port has been open a vanished device is waited for (whatever --wait said), the windows are told
    (``vanished``) and the reconnect counted; every read, with or without bytes, lets the outputs flush."""
    import serial

    from maghand.io import protocol
    from maghand.io.frames import LiveCounters
    from maghand.live.settings import AdapterSettings
    from maghand.live.source import FrameSource

    counters = LiveCounters()
    source = FrameSource(AdapterSettings("loop://"), counters)
    packet = protocol.encode_demodulated(5, 50_000, np.full((7, 32), 1e-3))
    source.link = FakeLink([b"", serial.SerialException("gone"), packet])
    assert source.open(lambda: False) is None and source.link.wait is True
    calls = {"vanished": 0, "read": 0}
    frames = source.frames(
        lambda: calls["read"] >= 2,
        lambda: calls.__setitem__("vanished", calls["vanished"] + 1),
        lambda: calls.__setitem__("read", calls["read"] + 1),
    )
    (got, _), *rest = list(frames)
    assert [f.sequence for f in got] == [5] and rest == []
    assert calls == {"vanished": 1, "read": 2} and counters.reconnects == 1 and source.link.opened == 2
