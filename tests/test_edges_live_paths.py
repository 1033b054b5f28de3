"""The live session's paths a user takes, each option on both sides (issue 39, found by mutmut): the recording's
attributes as written at the start, the calibration's settings, the status line, a stop, a vanished device seen
twice. Fakes stand in for the estimator and the port (tests/test_edges_live.py): nothing is derived or trained,
no real-time wait."""

from __future__ import annotations

from dataclasses import replace

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from tests.test_edges_live import (  # noqa: F401 (fake_net: a fixture)
    NET_POSE,
    PAPER,
    FakeLink,
    FakeRuntime,
    _fake_live,
    _live,
    _runtime,
    _volts,
    fake_net,
)

#: The paper run's metadata (marker frequencies, coil layout), read as the adapter reads it.
META = json.loads((PAPER / "metadata.json").read_text())


@pytest.fixture
def maghand_logs(monkeypatch, caplog):
    """caplog sees maghand's records (a command run earlier in this process may stop them at its own handler)."""
    monkeypatch.setattr(logging.getLogger("maghand"), "propagate", True)
    caplog.set_level(logging.INFO, logger="maghand")
    return caplog


# --- the recording's attributes as written at the start ------------------------------------------------------------


def test_a_recording_opened_by_a_both_hands_run_names_the_runs_sides_and_the_profile_until_the_end(tmp_path):
    """A recording killed before the end keeps the attributes written at the start: the runs' sides (``both``,
    not yet the side the fit chose), the adapter as its source, the --device profile's path (the voltages are
    as measured) and, two hands, 2 x 32 estimate columns and 2 validity columns."""
    import h5py

    from maghand.live.outputs import open_recorder
    from maghand.live.settings import AdapterSettings

    live = _fake_live(["right", "left"])
    for h in live.hands:
        h.hand = "both"  # a both-hands run: the fit has not chosen yet
    settings = AdapterSettings("loop://", device=tmp_path / "unit.json")
    writer = open_recorder(tmp_path / "live.h5", settings, live)
    writer.append(
        time=0.0,
        voltages=np.zeros((14, 32)),
        pose=np.full(32, np.nan),
        valid=False,
        estimate=np.arange(64.0),
        estimate_valid=[1.0, 0.0],
        device_time_s=0.5,
        sequence=3,
    )
    writer.close(keep=True)  # no end attributes: as a killed session's file
    with h5py.File(tmp_path / "live.h5", "r") as f:
        attrs = dict(f.attrs)
        assert f["extras/estimate"].shape == (1, 64) and f["extras/estimate_valid"].shape == (1, 2)
        np.testing.assert_array_equal(f["extras/estimate"][0], np.arange(64.0))
    assert attrs["hand"] == "both" and attrs["live_hand"] == "auto" and list(attrs["hands"]) == ["both", "both"]
    assert attrs["source"] == "maghand.live.adapter" and attrs["port"] == "loop://"
    assert attrs["device_profile"] == str(tmp_path / "unit.json")
    assert attrs["coil_pitch_m"] == 0.04 and attrs["coil_radius_m"] == 0.015


def test_a_recording_without_a_profile_names_none(tmp_path):
    import h5py

    from maghand.live.outputs import open_recorder
    from maghand.live.settings import AdapterSettings

    writer = open_recorder(tmp_path / "live.h5", AdapterSettings("loop://"), _fake_live(["left"]))
    writer.close(keep=True)
    with h5py.File(tmp_path / "live.h5", "r") as f:
        assert "device_profile" not in f.attrs and f.attrs["hand"] == "left" and "hands" not in f.attrs
        assert f["extras/estimate"].shape == (0, 32)


def test_the_session_outputs_flush_puts_every_frame_on_disk_and_does_nothing_without_a_recording(tmp_path):
    """``flush`` (a vanished device) writes every queued frame; ``flush_if_due`` writes them once its interval
    has passed (here 0 s); neither fails for a session that records nothing."""
    from maghand.live.outputs import SessionOutputs
    from maghand.live.settings import AdapterSettings

    live = _fake_live(["right"])
    plain = SessionOutputs(AdapterSettings("loop://", out=tmp_path / "p.jsonl"), live)
    plain.flush()
    plain.flush_if_due()
    assert not plain.produced()
    plain.finish(live, [])

    outputs = SessionOutputs(AdapterSettings("loop://", out=tmp_path / "q.jsonl", record=tmp_path / "r.h5"), live)
    outputs.recorder.flush_interval_s = 1e9  # never due while recording: only the explicit flush writes
    record = {"valid": True}
    for k in range(2):
        outputs.record(0.1 * k, np.zeros((7, 32)), np.zeros(32), [record], 1000 * k, k)
    assert outputs.recorder.frames_pending == 2 and outputs.produced()
    outputs.flush()
    assert outputs.recorder.frames_pending == 0 and outputs.recorder.frames_written == 2
    outputs.record(0.3, np.zeros((7, 32)), np.zeros(32), [record], 3000, 2)
    outputs.flush_if_due()
    assert outputs.recorder.frames_pending == 1  # not due
    outputs.recorder.flush_interval_s = 0.0
    outputs.flush_if_due()
    assert outputs.recorder.frames_pending == 0 and outputs.recorder.frames_written == 3
    outputs.finish(live, [])


# --- the source: a device that vanishes ------------------------------------------------------------------------------


class CountingLink(FakeLink):
    """FakeLink that keeps what each open was told to stop on (the session's ``done``)."""

    def __init__(self, chunks):
        super().__init__(chunks)
        self.told = []

    def open(self, done):
        self.told.append(done)
        return super().open(done)


def test_a_device_vanishing_twice_is_counted_twice_reopened_on_the_sessions_done_and_said(maghand_logs):
    """Each vanishing is a reconnect (2, not 1); the reopening waits on the session's own ``done`` (so a stop
    ends the wait); the log says that the device vanished and that the port is back; each frame's arrival is
    the monotonic clock's, in s."""
    import time

    import serial

    from maghand.io import protocol
    from maghand.io.frames import LiveCounters
    from maghand.live.settings import AdapterSettings
    from maghand.live.source import FrameSource

    counters = LiveCounters()
    source = FrameSource(AdapterSettings("loop://"), counters)
    packets = [protocol.encode_demodulated(k, 10_000 * k, np.full((7, 32), 1e-3)) for k in (1, 2)]
    gone = serial.SerialException("gone")
    source.link = CountingLink([gone, packets[0], OSError("unplugged"), packets[1]])

    reads = []

    def done():  # two frames decoded (or, for a broken reader, 50 reads: never a hang)
        return counters.decoder.frames >= 2 or len(reads) > 50

    before = time.monotonic()
    got = list(source.frames(done, lambda: None, lambda: reads.append(1)))
    after = time.monotonic()
    assert [f.sequence for frames, _ in got for f in frames] == [1, 2]
    assert counters.reconnects == 2 and source.link.told == [done, done]
    assert all(isinstance(t, float) and before <= t <= after for _, t in got)
    assert "device vanished (gone)" in maghand_logs.text and "device vanished (unplugged)" in maghand_logs.text
    assert "loop:// is back" in maghand_logs.text


def test_a_vanished_device_that_does_not_come_back_before_the_session_ends_ends_the_frames():
    """The reopening is told the session's ``done``: a stop while waiting ends the frames, no reconnect."""
    import serial

    from maghand.io.frames import LiveCounters
    from maghand.live.settings import AdapterSettings
    from maghand.live.source import FrameSource

    class NeverBack(CountingLink):
        def open(self, done):
            self.told.append(done)
            return not done()

    counters = LiveCounters()
    source = FrameSource(AdapterSettings("loop://"), counters)
    source.link = NeverBack([serial.SerialException("gone")])
    state = {"stopped": False}

    def vanished():
        state["stopped"] = True  # the user stops the session while the device is away

    assert list(source.frames(lambda: state["stopped"], vanished, lambda: None)) == []
    assert counters.reconnects == 0 and len(source.link.told) == 1


# --- the session: calibration, status, stop ------------------------------------------------------------------------


def _calibration_live(sides):
    return SimpleNamespace(
        hands=[SimpleNamespace(side=s) for s in sides], metadata=META, device=SimpleNamespace(name="start")
    )


def test_the_calibration_takes_every_option_and_the_tracked_hands_side_when_it_fits(tmp_path, monkeypatch):
    """--calibrate-out PATH with --unit, --calibrate-every, --adapt, --adapt-time-constant, --noise-v and
    --device: each reaches the online calibration; its model is the run's nominal physics (forward_for, kept
    here) for the first hand's side as it is when a fit starts (a both-hands run's side is chosen after the
    first frames) and the noise given."""
    import maghand.live.session as session_module
    from maghand.live.session import open_calibration
    from maghand.live.settings import AdapterSettings

    monkeypatch.setattr(session_module, "forward_for", lambda meta, side, noise_v: (meta, side, noise_v))
    settings = AdapterSettings(
        "loop://", unit="unit-7", calibrate_every=12.0, adapt=True, adapt_time_constant=45.0, noise_v=3e-6
    )
    live = _calibration_live(["right", "left"])
    cal = open_calibration(tmp_path / "unit.json", settings, live)
    assert cal.path == tmp_path / "unit.json" and cal.unit == "unit-7" and cal.applied is live.device
    assert (cal.interval_s, cal.adapt, cal.time_constant_s) == (12.0, True, 45.0)
    meta, side, noise_v = cal.model_of()
    assert meta is META and side == "right" and noise_v == 3e-6
    live.hands[0].side = "left"  # the fit chose the left hand
    assert cal.model_of()[1] == "left"


def test_the_calibration_defaults_name_the_port_and_fit_nominal(monkeypatch):
    import maghand.live.session as session_module
    from maghand.live.session import open_calibration
    from maghand.live.settings import AdapterSettings

    monkeypatch.setattr(session_module, "forward_for", lambda meta, side, noise_v: (meta, side, noise_v))
    live = _calibration_live(["left"])
    live.device = None
    cal = open_calibration(Path("unit.json"), AdapterSettings("/dev/ttyACM3"), live)
    assert cal.unit == "/dev/ttyACM3" and cal.applied is None
    assert (cal.interval_s, cal.adapt, cal.time_constant_s) == (30.0, False, 30.0)
    assert cal.model_of() == (META, "left", None)


def test_the_calibrations_model_is_the_runs_nominal_physics(tmp_path):
    """Unpatched once: the model the fit starts from has the run's marker frequencies and coil pitch."""
    from maghand.live.session import open_calibration
    from maghand.live.settings import AdapterSettings

    cal = open_calibration(tmp_path / "u.json", AdapterSettings("p", noise_v=3e-6), _calibration_live(["left"]))
    model = cal.model_of()
    assert model.hand.side == "left" and model.noise_v == 3e-6
    assert model.tracker.coils.pitch == META["coil_layout"]["pitch_m"]
    np.testing.assert_allclose(model.tracker.markers.frequencies_hz, META["marker_frequencies_hz"])


def _bare_session(monkeypatch, now, **settings):
    """A Session with only what done(), stop() and log_status() read; the session module's clock reads ``now``."""
    import maghand.live.session as session_module
    from maghand.io.frames import LiveCounters
    from maghand.live.session import Session
    from maghand.live.settings import AdapterSettings

    clock = {"now": now}
    monkeypatch.setattr(session_module, "time", SimpleNamespace(monotonic=lambda: clock["now"]))
    session = object.__new__(Session)
    session.settings = AdapterSettings("p", **settings)
    session.stopping, session.stop_event, session.deadline = False, None, None
    session.live = SimpleNamespace(counters=LiveCounters(frames_in=12, poses_out=9))
    return session, clock


def test_a_signal_stops_the_session(monkeypatch):
    import signal

    session, _ = _bare_session(monkeypatch, 0.0)
    assert not session.done()
    session.stop(signal.SIGTERM, None)
    assert session.stopping is True and session.done()


@pytest.mark.parametrize("fmt", ["json", "text"])
def test_the_status_line_comes_every_status_seconds_not_at_the_boundary_and_in_the_format_asked(
    monkeypatch, maghand_logs, fmt
):
    """--status 5: nothing 5 s after the last line (the interval must have passed), a line 5.5 s after it, then
    nothing again until 5 s more; the line is the counters as JSON (--status-format json) or the readable line."""
    session, clock = _bare_session(monkeypatch, 100.0, status=5.0, status_format=fmt)
    session.last_status = 95.0
    session.log_status()  # exactly 5 s: not yet
    assert maghand_logs.records == []
    clock["now"] = 100.5
    session.log_status()
    (line,) = [r.getMessage() for r in maghand_logs.records]
    if fmt == "json":
        counters = json.loads(line)
        assert counters["frames_in"] == 12 and counters["poses_out"] == 9
    else:
        assert line.startswith("12 frames in, 9 poses out")
    assert session.last_status == 100.5
    clock["now"] = 104.0
    session.log_status()
    assert len(maghand_logs.records) == 1


def test_no_status_line_with_status_0(monkeypatch, maghand_logs):
    session, clock = _bare_session(monkeypatch, 1e6)
    session.last_status = 0.0  # long ago: only --status 0 keeps it quiet
    session.log_status()
    assert maghand_logs.records == []


# --- the outputs: the sides recorded at the end, what the frame outputs are handed -------------------------------


def test_a_recording_closes_with_the_sides_the_fit_chose_and_the_side_the_adapter_was_told():
    """At the end (``settled``, the default) ``hand`` and ``hands`` are the sides the refined fit chose; ``live_hand``
    is the side the adapter was told: ``auto`` for a both-hands run, else the side itself."""
    from maghand.live.outputs import recorded_sides

    live = SimpleNamespace(
        hands=[SimpleNamespace(side="left", hand="both"), SimpleNamespace(side="right", hand="both")]
    )
    assert recorded_sides(live) == {"hand": "left", "live_hand": "auto", "hands": ["left", "right"]}
    assert recorded_sides(live, settled=False) == {"hand": "both", "live_hand": "auto", "hands": ["both", "both"]}
    told = SimpleNamespace(hands=[SimpleNamespace(side="left", hand="left")])
    assert recorded_sides(told) == {"hand": "left", "live_hand": "left"}
    assert recorded_sides(SimpleNamespace(hands=[SimpleNamespace(side="right", hand="right")]))["live_hand"] == "right"


class SpyOutput:
    """A frame output (an LSL outlet, the web view) that keeps what each emit was handed."""

    def __init__(self):
        self.emitted, self.closed = [], 0

    def emit(self, records, volts, arrival_s, device_time_us):
        self.emitted.append((records, volts, arrival_s, device_time_us))

    def close(self):
        self.closed += 1


def test_the_frame_outputs_are_handed_each_frames_records_voltages_arrival_and_device_time(tmp_path):
    """Every frame output gets the records, the newest frame's voltages, its arrival (s) and device time (µs); the
    lagged tail at the end, no voltages and no device time; each output is closed once."""
    from maghand.live.outputs import FrameOutputs, SessionOutputs
    from maghand.live.settings import AdapterSettings

    live = _fake_live(["right"])
    outputs = SessionOutputs(AdapterSettings("loop://", out=tmp_path / "p.jsonl"), live)
    spies = [SpyOutput(), SpyOutput()]
    outputs.frames = FrameOutputs(spies)
    volts = np.full((7, 32), 2e-3)
    records = [{"seq": 4, "valid": True}]
    outputs.emit(records, volts, 12.5, 40_000)
    tail = [{"seq": 5, "valid": True}]
    outputs.finish(live, [tail])
    for spy in spies:
        (first_records, first_volts, arrival, device_us), (tail_records, tail_volts, _, tail_us) = spy.emitted
        assert first_records == records and first_volts is volts and arrival == 12.5 and device_us == 40_000
        assert tail_records == tail and tail_volts is None and tail_us is None
        assert spy.closed == 1


# --- the estimate stage: a unit's profile reaches each hand's fit on its own markers -------------------------------


def test_a_profile_set_while_tracking_reaches_each_hands_fit_on_its_own_markers_and_none_restores_nominal():
    """A 14-marker unit's profile: the left hand (channels 7-13) is told markers 7-13 of it (their gains and
    backgrounds, every coil's gains); no profile gives the fit the nominal unit (None); the network alone (no
    fit) takes a profile without a word."""
    from maghand.forward.device import DeviceProfile
    from maghand.live.estimate import HandEstimator

    rng = np.random.default_rng(9)
    marker = 1 + 0.05 * rng.standard_normal(14)
    background = 1e-6 * rng.standard_normal((14, 32))
    profile = DeviceProfile(1 + 0.05 * rng.standard_normal(32), marker, background, np.zeros((14, 32)))
    told = []
    left = object.__new__(HandEstimator)  # use_device alone: no run opened
    left.channels, left.refined = slice(7, 14), SimpleNamespace(use_device=told.append)
    left.use_device(profile)
    left.use_device(None)
    (mine, nominal) = told
    np.testing.assert_array_equal(mine.marker_gains, marker[7:])
    np.testing.assert_array_equal(mine.background_v, background[7:])
    np.testing.assert_array_equal(mine.coil_gains, profile.coil_gains)
    assert nominal is None
    net = object.__new__(HandEstimator)
    net.channels, net.refined = slice(0, 7), None
    net.use_device(profile)  # nothing to tell


# --- a whole session: the faked network on the faked port ----------------------------------------------------------


def _packets(n, first=0):
    from maghand.io import protocol

    return [protocol.encode_demodulated(k, 10_000 * k, np.full((7, 32), 1e-3 * (1 + k))) for k in range(first, n)]


class FailingLink(FakeLink):
    """A port that cannot be opened (a wrong path): open fails with an error to report."""

    def __init__(self):
        super().__init__([])
        self.last_error = "no such port"

    def open(self, done):
        return False


class SpyCalibration:
    """The online calibration's calls as the session makes them; its second poll returns ``correction``."""

    def __init__(self, correction):
        self.offered, self.polled, self.closed, self.correction = [], [], 0, correction

    def offer(self, volts, pose, residual, valid, device_s):
        self.offered.append((volts.copy(), pose.copy(), residual, valid, device_s))

    def poll(self, device_s):
        self.polled.append(device_s)
        return self.correction if len(self.polled) == 2 else None

    def close(self):
        self.closed += 1


@pytest.fixture
def session_of(request, monkeypatch):
    """A Session of the faked paper run (the network alone, no field check: no physics fit) reading ``link``;
    the signal handlers it installs are kept in ``handlers``, not installed."""
    import signal

    import maghand.live.session as session_module
    from maghand.live.settings import AdapterSettings

    request.getfixturevalue("fake_net")
    handlers = {}
    monkeypatch.setattr(signal, "signal", lambda number, handler: handlers.__setitem__(number, handler))

    def make(link, on_pose=None, stop_event=None, **options):
        settings = AdapterSettings(
            "loop://", model=PAPER, estimator="net", field_check=False, runtime="litert", **options
        )
        session = session_module.Session(settings, on_pose, stop_event)
        session.source.link = link
        session.handlers = handlers
        return session

    return make


def test_a_session_serves_each_frame_to_every_output_until_max_poses_and_keeps_its_files(session_of, tmp_path):
    """Four frames on the port, --max-poses 3: three poses (seq 0-2) to the JSON lines file and the view, each
    frame's records with its device time (µs) to the frame outputs, each frame as measured to the recording
    (device time in s, its sequence, arrival times from 0 s on); SIGINT and SIGTERM stop it; the files are
    renamed into place; the session's options reach its stages."""
    import signal
    import time

    from maghand.io import recording
    from maghand.live.outputs import FrameOutputs

    seen = []
    before = time.monotonic()
    session = session_of(
        CountingLink(_packets(4)),
        seen.append,
        out=tmp_path / "p.jsonl",
        record=tmp_path / "live.h5",
        max_poses=3,
        duration=100.0,
        lag=0,
    )
    after = time.monotonic()
    assert before + 100.0 <= session.deadline <= after + 100.0
    assert session.calibration is None and session.stopping is False and session.lagger.lag == 0
    assert session.live.may_add_hand is False  # a recording is shaped by the count of hands
    spy = SpyOutput()
    session.outputs.frames = FrameOutputs([spy])
    started = time.monotonic()
    assert session.run() == 0
    assert session.handlers == {signal.SIGINT: session.stop, signal.SIGTERM: session.stop}
    assert session.source.link.told == [session.done]  # the port's open stops waiting when the session ends
    lines = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in lines] == [0, 1, 2] and [r["seq"] for r in seen] == [0, 1, 2]
    assert [(records[0]["seq"], device_us) for records, _, _, device_us in spy.emitted] == [
        (0, 0),
        (1, 10_000),
        (2, 20_000),
    ]
    np.testing.assert_allclose(spy.emitted[2][1], np.full((7, 32), 3e-3), rtol=1e-6)  # float32 on the wire
    rec = recording.load(tmp_path / "live.h5")
    np.testing.assert_array_equal(rec.extras["sequence"], [0, 1, 2])
    np.testing.assert_allclose(rec.extras["device_time_s"], [0.0, 0.01, 0.02])
    np.testing.assert_allclose(rec.voltages[:, 0, 0], [1e-3, 2e-3, 3e-3], rtol=1e-6)  # float32 on disk
    assert 0 <= rec.time[0] < rec.time[2] <= time.monotonic() - started
    assert not list(tmp_path.glob("*.partial-*"))


def test_a_session_without_an_output_shaped_by_hands_may_split_a_both_hands_run(session_of, tmp_path):
    session = session_of(FakeLink([]), out=tmp_path / "p.jsonl", lag=2, status=5.0)
    assert session.live.may_add_hand is True and session.lagger.lag == 2 and session.deadline is None
    session.outputs.finish(session.live, [])
    calibrating = session_of(FakeLink([]), out=tmp_path / "q.jsonl", calibrate_out=tmp_path / "unit.json", unit="u1")
    assert calibrating.calibration.path == tmp_path / "unit.json" and calibrating.calibration.unit == "u1"
    assert calibrating.live.may_add_hand is False  # the profile is of one hand's markers
    calibrating.outputs.finish(calibrating.live, [])
    calibrating.calibration.close()


def test_a_sessions_calibration_is_offered_each_frame_and_its_correction_applied(session_of, tmp_path):
    """--calibrate-out: each frame as measured, its emitted pose, residual, validity and device time (s) are
    offered; the correction a poll returns becomes the unit's profile; the calibration is closed at the end."""
    from maghand.forward.device import DeviceProfile

    session = session_of(FakeLink(_packets(3)), out=tmp_path / "p.jsonl", max_poses=3)
    correction = DeviceProfile.nominal(7, 32)
    session.calibration = spy = SpyCalibration(correction)
    assert session.run() == 0
    assert [device_s for *_, device_s in spy.offered] == [0.0, 0.01, 0.02] and spy.polled == [0.0, 0.01, 0.02]
    volts, pose, residual, valid, _ = spy.offered[1]
    np.testing.assert_allclose(volts, np.full((7, 32), 2e-3), rtol=1e-6)  # float32 on the wire
    np.testing.assert_array_equal(pose, NET_POSE)  # the network's pose (the fake's), no fit
    assert residual is None and valid is True
    assert session.live.device is correction and spy.closed == 1


class HoldingLag:
    """A lag stage that holds the first frame and releases it with the second (two frames from one push); keeps
    the filter states each push was given."""

    def __init__(self):
        self.held, self.states = [], []

    def push(self, records, states):
        self.states.append(states)
        self.held.append(records)
        if len(self.held) < 2:
            return []
        out, self.held = self.held, []
        return out

    def flush(self):
        return []


def test_the_lag_stage_gets_each_frames_filter_states_and_only_the_newest_frame_its_device_time(session_of, tmp_path):
    """The lag stage is given the estimator's filter states with each frame's records; when it releases two
    frames at once, the frame outputs get the device time (µs) with the first only (the view's clock), each
    with the arrival (s); a rejected frame (non-finite) skips to the next frame of the same read; the
    calibration is offered the first hand's pose (32 values of a two-hands estimate) and residual."""
    import time

    from maghand.io import protocol
    from maghand.live.outputs import FrameOutputs

    bad = protocol.encode_demodulated(1, 10_000, np.full((7, 32), np.nan))
    good = _packets(3)
    session = session_of(FakeLink([good[0] + bad + good[2]]), out=tmp_path / "p.jsonl", max_poses=2)
    session.lagger = lag = HoldingLag()
    session.live.filter_states = lambda: ["states"]
    process = session.live.process

    def two_hands_process(frame, arrival):  # as a two-hands estimator's: 64 values, a residual
        result = process(frame, arrival)
        if result is None:
            return None
        records, volts, estimate = result
        records[0]["residual"] = 0.5 + frame.sequence
        return records, volts, np.r_[estimate, estimate + 1.0]

    session.live.process = two_hands_process
    session.calibration = calibration = SpyCalibration(None)
    session.outputs.frames = FrameOutputs([spy := SpyOutput()])
    before = time.monotonic()
    assert session.run() == 0
    assert lag.states == [["states"], ["states"]]
    assert [(records[0]["seq"], device_us) for records, _, _, device_us in spy.emitted] == [(0, 20_000), (2, None)]
    assert all(isinstance(t, float) and before <= t <= time.monotonic() for _, _, t, _ in spy.emitted)
    assert [residual for _, _, residual, _, _ in calibration.offered] == [0.5, 2.5]
    assert all(np.array_equal(pose, NET_POSE) for _, pose, *_ in calibration.offered)


def test_a_vanished_device_flushes_the_recording_and_restarts_every_hands_window(session_of, tmp_path):
    """Frames 0, 1, the device gone (frame 2 lost meanwhile), then 3, 4: what arrived is flushed to disk before
    the wait; the window starts afresh at frame 3 (no gap bridged over the old frames)."""
    import serial

    session = session_of(
        FakeLink([*_packets(2), serial.SerialException("gone"), *_packets(5, first=3)]),
        out=tmp_path / "p.jsonl",
        record=tmp_path / "live.h5",
        max_poses=4,
    )
    recorder = session.outputs.recorder
    recorder.flush_interval_s = 1e9  # only an explicit flush writes
    written_at_flush = []
    flush = recorder.flush
    recorder.flush = lambda: (flush(), written_at_flush.append(recorder.frames_written))
    assert session.run() == 0
    assert written_at_flush[0] == 2 and recorder.frames_written == 4  # the vanishing flushed frames 0 and 1
    lines = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in lines] == [0, 1, 3, 4]
    assert lines[2]["gap_before"] == 0 and "gap bridged" not in lines[2]["warnings"]


def test_a_port_that_cannot_be_opened_exits_2_and_leaves_the_old_files_as_they_were(session_of, tmp_path):
    """A wrong port: exit 2, the old poses file untouched, no partial file left; a session stopped before any
    frame (exit 0) keeps its (empty) file."""
    import threading

    old = tmp_path / "p.jsonl"
    old.write_text("old\n")
    session = session_of(FailingLink(), out=old, overwrite=True)
    assert session.run() == 2
    assert old.read_text() == "old\n" and not list(tmp_path.glob("*.partial-*"))
    stop = threading.Event()
    stop.set()
    stopped = session_of(FakeLink([]), stop_event=stop, out=old, overwrite=True)
    assert stopped.done() and stopped.run() == 0
    assert old.read_text() == ""


def test_a_session_whose_start_fails_discards_its_files_and_closes_the_calibration(session_of, tmp_path):
    """An error before any frame (not an exit code): the error passes on, nothing is kept, everything closed."""

    class Broken(FakeLink):
        def open(self, done):
            raise RuntimeError("driver fault")

    old = tmp_path / "p.jsonl"
    old.write_text("old\n")
    session = session_of(Broken([]), out=old, overwrite=True)
    session.calibration = spy = SpyCalibration(None)
    with pytest.raises(RuntimeError, match="driver fault"):
        session.run()
    assert old.read_text() == "old\n" and not list(tmp_path.glob("*.partial-*")) and spy.closed == 1


def test_a_session_that_fails_after_its_first_pose_keeps_what_it_wrote(session_of, tmp_path):
    """An error after one pose (here the view's): the error passes on, and the one pose is kept in place."""

    def on_pose(record):
        raise RuntimeError("view closed")

    out = tmp_path / "p.jsonl"
    session = session_of(FakeLink(_packets(3)), on_pose, out=out)
    with pytest.raises(RuntimeError, match="view closed"):
        session.run()
    assert [json.loads(line)["seq"] for line in out.read_text().splitlines()] == [0]


@pytest.mark.usefixtures("fake_net")
def test_run_serves_the_settings_to_the_view_until_the_stop_event(monkeypatch, tmp_path):
    """maghand.live.session.run(settings, on_pose, stop_event): the poses reach ``on_pose``, and setting the
    event from it (as the viewer's thread does) ends the session after 2 poses, not at --max-poses 5."""
    import signal
    import threading

    import maghand.live.session as session_module
    from maghand.live.settings import AdapterSettings
    from maghand.live.source import FrameSource

    class FakePort(FrameSource):
        def __init__(self, settings, counters):
            super().__init__(settings, counters)
            self.link = FakeLink(_packets(6))

    monkeypatch.setattr(session_module, "FrameSource", FakePort)
    monkeypatch.setattr(signal, "signal", lambda number, handler: None)
    stop, seen = threading.Event(), []

    def on_pose(record):
        seen.append(record["seq"])
        if len(seen) == 2:
            stop.set()

    out = tmp_path / "p.jsonl"
    settings = AdapterSettings(
        "loop://", model=PAPER, estimator="net", field_check=False, runtime="litert", out=out, max_poses=5
    )
    assert session_module.run(settings, on_pose, stop) == 0
    assert seen == [0, 1] and len(out.read_text().splitlines()) == 2


def test_a_session_is_done_after_its_duration_not_at_it_and_when_its_stop_event_is_set(monkeypatch):
    import threading

    session, clock = _bare_session(monkeypatch, 10.0)
    session.deadline = 10.0
    assert not session.done()  # exactly at the deadline: one more frame
    clock["now"] = 10.001
    assert session.done()
    session.deadline, session.stop_event = None, threading.Event()
    assert not session.done()
    session.stop_event.set()
    assert session.done()


# --- marker counts: a both-hands run on a two-hands device ----------------------------------------------------------


class FakeHand:
    """A HandEstimator as serve_both_hands sees one: made from (run, first channel, side, settings)."""

    def __init__(self, run, first_channel, hand, settings, n_markers=7):
        self.run, self.hand, self.settings = run, hand, settings
        self.channels = slice(first_channel, first_channel + n_markers)
        self.frequencies = [1e3 * (first_channel + k) for k in range(n_markers)]


def _both_hands_live(hand="both", runs=None, device=None):
    from maghand.live.markers import MarkerCountNotice

    runs = {"auto": "runs/g"} if runs is None else runs
    only = FakeHand("runs/g", 0, hand, "settings")
    return SimpleNamespace(
        hands=[only], device=device, n_markers=7, marker_notice=MarkerCountNotice(runs, 7), settings="settings"
    )


def test_a_both_hands_run_on_twice_its_markers_serves_right_on_the_first_channels_and_left_on_the_rest(
    maghand_logs,
):
    """14 markers on a one-hand session of a ``hand: both`` run: right on channels 0-6, left on 7-13, both of
    that run with the session's settings; 14 markers, every hand's frequencies in channel order, the notice now
    of two runs (so that a 7-marker frame gets the one-hand hint); said once, with the channels."""
    from maghand.live.markers import serve_both_hands

    live = _both_hands_live()
    assert serve_both_hands(live, 14) is True
    right, left = live.hands
    assert (right.run, right.hand, right.channels, right.settings) == ("runs/g", "right", slice(0, 7), "settings")
    assert (left.run, left.hand, left.channels, left.settings) == ("runs/g", "left", slice(7, 14), "settings")
    assert live.n_markers == 14 and live.frequencies == [1e3 * k for k in range(14)]
    assert live.marker_notice.runs == {"right": "runs/g", "left": "runs/g"} and live.marker_notice.n_markers == 14
    assert "one hand: give --model" in live.marker_notice.hint(7)
    assert "14 markers: two hands; serving both with runs/g (right: channels 0-6, left: 7-13)" in maghand_logs.text


@pytest.mark.parametrize(
    "case",
    ["21 markers", "13 markers", "a profile", "a side given", "two runs", "two hands already"],
)
def test_a_run_is_split_into_two_hands_only_on_exactly_twice_its_markers_without_a_profile_or_a_side(case):
    from maghand.live.markers import serve_both_hands

    n = {"21 markers": 21, "13 markers": 13}.get(case, 14)
    live = _both_hands_live(
        hand="right" if case == "a side given" else "both",
        runs={"right": "runs/g"} if case == "two runs" else None,
        device=SimpleNamespace() if case == "a profile" else None,
    )
    if case == "two hands already":
        live.hands.append(FakeHand("runs/g", 7, "left", "settings"))
    hands = list(live.hands)
    assert serve_both_hands(live, n) is False
    assert live.hands == hands and live.n_markers == 7


def test_a_frame_of_a_marker_count_not_served_is_said_once_per_count_with_its_sequence(maghand_logs):
    from maghand.live.markers import MarkerCountNotice

    notice = MarkerCountNotice({"auto": "runs/g"}, 7)
    for sequence in (5, 6, 7):
        notice.rejected(sequence, 14)
    notice.rejected(8, 3)
    warnings = [r.getMessage() for r in maghand_logs.records if r.levelno == logging.WARNING]
    assert len(warnings) == 2
    assert warnings[0].startswith("frame 5: 14 markers, expected 7; two hands: give --model-right runs/g")
    assert warnings[1].startswith("frame 8: 3 markers, expected 7; is --model the run")
    assert all("rejected_shape" in w for w in warnings)
    two = MarkerCountNotice({"right": "a", "left": "b"}, 14)
    two.rejected(9, 7)
    said = maghand_logs.records[-1].getMessage()  # the hint joins the sentence: "expected 14; one hand: ..."
    assert said.startswith("frame 9: 7 markers, expected 14; one hand: give --model instead of --model-right")
    assert "--model-left; every such frame is rejected" in said


def test_the_marker_hint_for_twice_the_markers_needs_one_run_and_for_half_needs_two():
    from maghand.live.markers import MarkerCountNotice

    two = MarkerCountNotice({"right": "a", "left": "b"}, 14)
    assert "is --model the run" in two.hint(28) and "is --model the run" in two.hint(8)
    one = MarkerCountNotice({"auto": "a"}, 7)
    assert "is --model the run" in one.hint(7) and "is --model the run" in one.hint(15)


# --- the start-up: the warm-up and the backlog -------------------------------------------------------------------


class WarmUpHand:
    """A hand whose calls the warm-up makes are kept; its run's metadata the paper run's."""

    def __init__(self, hand, with_check=False):
        self.hand, self.calls = hand, []
        self.runtime = SimpleNamespace(metadata=META)
        # the network estimator's field check: its coarse search readied by the warm-up (FieldConsistency.prepare)
        self.consistency = SimpleNamespace(prepare=lambda: self.calls.append(("prepare",))) if with_check else None

    def estimate(self, sequence, volts):
        self.calls.append(("estimate", sequence, volts.shape))

    def refine(self, volts, pose, device_time_s):
        self.calls.append(("refine", pose.copy(), device_time_s, volts.shape))

    def reset(self):
        self.calls.append(("reset",))


def test_the_warm_up_runs_three_frames_through_every_hand_and_the_record_path_then_resets_them(maghand_logs):
    """Each hand: the network on frames 0-2, the fit from the warm-up pose (palm 5 cm above the centre, flat) at
    0, 10 and 20 ms, its field check's search readied (where it has one), then a reset; the record path on sequences 3-5 at 0, 10 000 and 20 000 µs; the time it took."""
    from maghand.live.startup import warm_up

    frames = []
    hands = [WarmUpHand("right", with_check=True), WarmUpHand("left")]
    live = SimpleNamespace(hands=hands, estimate_frame=lambda *args: frames.append(args))
    seconds = warm_up(live)
    assert [(seq, us, volts.shape) for seq, us, volts, _ in frames] == [
        (3, 0, (14, 32)),
        (4, 10_000, (14, 32)),
        (5, 20_000, (14, 32)),
    ]
    assert all(isinstance(arrival, float) for *_, arrival in frames)  # the monotonic clock's, s
    for hand in hands:
        kinds = [c[0] for c in hand.calls]
        readied = ["prepare"] if hand.consistency is not None else []  # only a hand with a field check
        assert kinds == ["estimate", "refine"] * 3 + readied + ["reset"]
        assert [c[1] for c in hand.calls if c[0] == "estimate"] == [0, 1, 2]
        assert [c[2] for c in hand.calls if c[0] == "refine"] == pytest.approx([0.0, 0.01, 0.02])
        assert all(c[3] == (14, 32) for c in hand.calls if c[0] == "refine")  # every hand's channels
        pose = hand.calls[1][1]
        np.testing.assert_array_equal(pose[:7], [0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0])
        np.testing.assert_array_equal(pose[7:], np.zeros(25))
    assert 0 <= seconds < 60
    assert "preparing the estimator" in maghand_logs.text and "estimator ready in" in maghand_logs.text


def test_the_warm_up_frame_is_each_hands_nominal_field_on_its_own_channels():
    """Right on channels 0-6, left on 7-13: each the nominal model of its side at the warm-up pose; a both-hands
    run's (``hand: both``) is the right hand's."""
    from maghand.live.nominal import forward_for
    from maghand.live.startup import warm_up_volts

    pose = np.r_[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0, np.zeros(25)]
    volts, poses = warm_up_volts(SimpleNamespace(hands=[WarmUpHand("both"), WarmUpHand("left")]))
    assert volts.shape == (14, 32) and len(poses) == 2
    np.testing.assert_allclose(volts[:7], forward_for(META, "right").voltages(pose)[0], rtol=1e-12)
    np.testing.assert_allclose(volts[7:], forward_for(META, "left").voltages(pose)[0], rtol=1e-12)
    assert not np.allclose(volts[:7], volts[7:])  # the sides differ: the side reached the model


class BacklogPort:
    """A port holding ``chunks`` (read without waiting); keeps the timeout of each read."""

    def __init__(self, chunks, timeout=0.05):
        self.chunks, self.timeout, self.read_timeouts = list(chunks), timeout, []

    def read(self, n):
        self.read_timeouts.append(self.timeout)
        return self.chunks.pop(0)[:n] if self.chunks else b""


def test_the_backlog_is_read_without_waiting_dropped_and_counted_and_leaves_the_decoders_counts(tmp_path):
    """Three stale frames and a corrupt packet in the port: 3 dropped, every read without waiting (timeout 0), the
    port's timeout restored; the decoder's counts as before except its bytes (a fault in stale bytes is not
    the session's)."""
    from maghand.io import protocol
    from maghand.live.startup import drop_backlog

    packets = _packets(3)
    corrupt = bytearray(packets[1])
    corrupt[10] ^= 0xFF
    chunks = [packets[0] + packets[1], bytes(corrupt) + packets[2]]
    port = BacklogPort(chunks)
    decoder = protocol.CobsFrameDecoder()
    decoder.counters.frames = 4  # counted earlier in the session
    assert drop_backlog(SimpleNamespace(port=port), decoder) == 3
    assert port.read_timeouts == [0, 0, 0] and port.timeout == 0.05
    assert decoder.counters.frames == 4 and decoder.counters.crc_errors + decoder.counters.cobs_errors == 0
    assert decoder.counters.bytes_in == sum(len(c) for c in chunks)


# --- the Python API: Tracker and estimate's options ---------------------------------------------------------------


class BothHandsRuntime(FakeRuntime):
    """The faked network of a run that serves either hand (``hand: both``, as models/general)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.metadata = {**self.metadata, "hand": "both"}


@pytest.mark.usefixtures("fake_net")
def test_the_trackers_options_reach_its_estimator(tmp_path):
    """Tracker(model, hand, device, runtime, free_gains, hand_scale, noise_v, residual_threshold): each reaches
    the refined fit or the field check it builds; without them, the commands' defaults."""
    from maghand.forward.device import DeviceProfile
    from maghand.forward.hand import HandModel
    from maghand.live.api import Tracker

    device = DeviceProfile(np.ones(32), np.ones(7), np.zeros((7, 32)), np.zeros((7, 32))).save(tmp_path / "u.json")
    tracker = Tracker(
        PAPER, hand="left", device=device, runtime="onnx", free_gains=True, hand_scale=1.1, noise_v=3e-6,
        residual_threshold=7.0,
    )  # fmt: skip
    hand = tracker.live.hands[0]
    assert tracker.model == PAPER and tracker.estimator == "refined" and tracker.live.device is not None
    assert hand.runtime.name == "onnx" and hand.side == "left" and hand.threshold == 7.0
    assert hand.refined.free_gains and hand.refined.sigma == pytest.approx(3e-6)
    np.testing.assert_allclose(hand.refined.model.hand.bone_lengths, 1.1 * HandModel("left").bone_lengths)
    net = Tracker(str(PAPER), estimator="net", noise_v=3e-6, residual_threshold=7.0)
    check = net.live.hands[0].consistency
    assert net.model == PAPER and net.estimator == "net" and net.live.hands[0].refined is None
    assert check.threshold == 7.0 and check.sigma == pytest.approx(3e-6) and net.live.device is None
    plain = Tracker(PAPER)
    assert plain.live.hands[0].runtime.name == "auto" and plain.live.hands[0].refined.fixed_scale is None
    assert not Tracker(PAPER, hand_scale=1.0).live.hands[0].refined.free_gains


@pytest.mark.usefixtures("fake_net")
def test_a_tracker_without_a_model_serves_the_shipped_general_run_and_announces_what_it_derives(monkeypatch):
    """No model: the run ``default_run("general")`` finds (here the paper run); the runtime asked for is the
    one whose files are checked before the first use (_announce_derivation, kept here)."""
    import maghand.live.api as api
    import maghand.net.run

    asked, announced = [], []
    monkeypatch.setattr(maghand.net.run, "default_run", lambda name: asked.append(name) or PAPER)
    monkeypatch.setattr(api, "_announce_derivation", lambda run, runtime: announced.append((str(run), runtime)))
    tracker = api.Tracker(estimator="net", runtime="onnx")
    assert asked == ["general"] and tracker.model == PAPER and announced == [(str(PAPER), "onnx")]


@pytest.mark.usefixtures("fake_net")
def test_a_trackers_hand_names_a_side_of_a_both_hands_run_and_auto_leaves_both(monkeypatch):
    import maghand.net.runtimes
    from maghand.live.api import Tracker

    monkeypatch.setattr(maghand.net.runtimes, "open_runtime", BothHandsRuntime)
    assert Tracker(PAPER, hand="right").live.hands[0].hand == "right"
    assert Tracker(PAPER, hand="left").live.hands[0].hand == "left"
    assert Tracker(PAPER, hand="auto").live.hands[0].hand == "both"
    assert Tracker(PAPER).live.hands[0].hand == "both"


@pytest.mark.usefixtures("fake_net")
def test_a_trackers_frames_count_on_from_the_last_sequence_and_time_from_its_start():
    """No sequence: the previous one plus one (from 0, and on from one given); no time: seconds since the
    tracker was made (µs in the record); a frame of another shape is refused, naming both shapes."""
    import time

    from maghand.live.api import Tracker

    made = time.monotonic()
    tracker = Tracker(PAPER, estimator="net")
    volts = _volts(tracker.live)
    first = tracker.update(volts)  # no time: since the tracker was made
    assert first["seq"] == 0 and 0 <= first["device_time_us"] <= (time.monotonic() - made) * 1e6 + 1
    tracker._sequence = -1
    assert [tracker.update(volts, time_s=0.01 * k)["seq"] for k in range(2)] == [0, 1]
    assert tracker.update(volts, time_s=0.03, sequence=7)["seq"] == 7
    assert tracker.update(volts.tolist(), time_s=0.04)["seq"] == 8  # a list of lists is a frame too
    made = time.monotonic()
    tracker._start = made - 2.0  # made 2 s ago
    record = tracker.update(volts)
    assert 2_000_000 <= record["device_time_us"] <= (time.monotonic() - made + 2.0) * 1e6 + 1
    assert tracker.update(volts, time_s=1.0000004)["device_time_us"] == 1_000_000  # rounded to the µs
    assert tracker.update(volts, time_s=1.0000006)["device_time_us"] == 1_000_001
    with pytest.raises(ValueError, match=r"\(7, 32\), got \(7, 31\)"):
        tracker.update(volts[:, :31])


def _recording(n=4, **attrs):
    from maghand.io.recording import Recording

    volts = np.full((n, 7, 32), 1e-3)
    layout = META["coil_layout"]
    attrs = {
        "hand": "right",
        "marker_frequencies_hz": META["marker_frequencies_hz"],
        "coil_pitch_m": layout["pitch_m"],
        "coil_radius_m": layout["radius_m"],
        "source": "test",
        **attrs,
    }
    return Recording(np.arange(n) / 120, volts, np.tile(NET_POSE, (n, 1)), np.ones(n, bool), None, attrs)


@pytest.mark.usefixtures("fake_net")
@pytest.mark.parametrize("estimator, lag, passed", [("refined", 3, 3), ("refined", 0, 0), ("net", 3, 0)])
def test_estimate_smooths_over_the_lag_only_with_the_refined_fit_from_fresh_windows(
    monkeypatch, estimator, lag, passed
):
    """``lag`` reaches the offline estimate with the refined fit only (the network alone has no filter to
    smooth), and so does the hand chosen in hindsight (the default; False: as the adapter); every hand starts
    from a fresh window; the result is the fit's poses, validity, residual, position deviation and hand."""
    import maghand.live.offline
    from maghand.live.api import Tracker

    seen = {}
    fit = {
        "pose": np.zeros((4, 32)),
        "valid": np.array([True, False, True, True]),
        "residual": np.arange(4.0),
        "position_std_m": np.full(4, 1e-3),
        "hand": "left",
    }

    def estimate_recording(rec, live, lag, hindsight):
        seen.update(lag=lag, full=live.hands[0].window.filled_since_reset, hindsight=hindsight)
        return fit

    monkeypatch.setattr(maghand.live.offline, "estimate_recording", estimate_recording)
    tracker = Tracker(PAPER, estimator=estimator)
    tracker.update(_volts(tracker.live), time_s=0.0)  # a frame in the window before
    out = tracker.estimate(_recording(), lag=lag) if lag else tracker.estimate(_recording())  # 0: the default
    assert seen == {"lag": passed, "full": 0, "hindsight": estimator == "refined"}
    tracker.estimate(_recording(), lag=lag, hindsight=False)
    assert seen["hindsight"] is False
    assert out.pose is fit["pose"] and out.valid is fit["valid"] and out.hand == "left"
    assert out.extras == {"residual": fit["residual"], "position_std_m": fit["position_std_m"]}


@pytest.mark.usefixtures("fake_net")
def test_estimate_refuses_a_negative_lag_and_a_recording_of_another_device_naming_the_file(tmp_path):
    from maghand.io import recording
    from maghand.live.api import Tracker

    tracker = Tracker(PAPER, estimator="net")
    with pytest.raises(ValueError, match="lag must be 0 or more frames, got -1"):
        tracker.estimate(_recording(), lag=-1)
    other = tmp_path / "other.h5"
    recording.save(_recording(coil_pitch_m=0.05), other)
    with pytest.raises(recording.RecordingError, match="other.h5: field 'coil_pitch_m'"):
        tracker.estimate(other)
    with pytest.raises(recording.RecordingError, match="^recording: field 'coil_pitch_m'"):
        tracker.estimate(_recording(coil_pitch_m=0.05))


@pytest.mark.usefixtures("fake_net")
def test_maghand_estimate_passes_its_options_to_the_tracker(monkeypatch, tmp_path):
    import maghand.live.offline
    from maghand.live.api import estimate

    seen = {}

    def estimate_recording(rec, live, lag, hindsight):
        hand = live.hands[0]
        seen.update(lag=lag, runtime=hand.runtime.name, side=hand.side, threshold=hand.threshold)
        seen["hindsight"] = hindsight
        seen.update(run=str(hand.runtime.run_dir))
        n = rec.n_frames
        return {"pose": np.zeros((n, 32)), "valid": np.ones(n, bool), "residual": None, "position_std_m": None,
                "hand": hand.side}  # fmt: skip

    monkeypatch.setattr(maghand.live.offline, "estimate_recording", estimate_recording)
    estimate(_recording(hand="left"), PAPER, lag=2, runtime="onnx", residual_threshold=6.0)
    assert seen == {"lag": 2, "runtime": "onnx", "side": "left", "threshold": 6.0, "run": str(PAPER), "hindsight": True}
    estimate(_recording(hand="left"), PAPER, hindsight=False)
    assert seen["hindsight"] is False
    estimate(_recording(hand="left"), PAPER, estimator="net", hand="right", lag=2)
    assert seen["lag"] == 0 and seen["side"] == "right" and seen["runtime"] == "auto"
    from maghand.io import recording

    path = tmp_path / "session.h5"
    recording.save(_recording(hand="left"), path)
    estimate(path, PAPER)  # a file, read; no lag by default
    assert seen["lag"] == 0 and seen["side"] == "left"


def test_a_runs_first_use_is_announced_before_its_files_are_derived_except_for_tensorflow(maghand_logs):
    from maghand.live.api import _announce_derivation

    class Run:
        def __init__(self, missing):
            self.missing_files, self.asked = missing, []

        def missing(self, files):
            self.asked.append(files)
            return [f for f in files if f in self.missing_files]

        def __str__(self):
            return "runs/g"

    run = Run(["model.onnx"])
    _announce_derivation(run, "onnx")
    assert run.asked == [["model.onnx"]]
    assert "runs/g: first use: deriving model.onnx from its weights" in maghand_logs.text
    maghand_logs.clear()
    _announce_derivation(Run(["model.tflite", "model.onnx"]), "auto")
    assert "deriving model.tflite, model.onnx from" in maghand_logs.text
    maghand_logs.clear()
    _announce_derivation(Run([]), "auto")
    _announce_derivation(Run(["model.onnx"]), "tf")
    assert maghand_logs.records == []


# --- the estimate stage: one hand's fit, check and window, and the record ---------------------------------------


class SpyTracker:
    """A refined fit or field check: keeps its resets; ``step`` returns the frames given, ``check`` the scores."""

    def __init__(self, frames=(), scores=()):
        self.frames, self.scores, self.resets, self.stepped, self.checked = list(frames), list(scores), 0, [], []

    def step(self, volts, pose, device_time_s):
        self.stepped.append((volts.copy(), device_time_s, pose.copy()))
        return self.frames.pop(0)

    def check(self, volts, pose):
        self.checked.append((volts.copy(), pose.copy()))
        return SimpleNamespace(score=self.scores.pop(0))

    def reset(self):
        self.resets += 1


def _hand(refined=None, consistency=None, channels=slice(7, 14), max_fill=2):
    from maghand.live.estimate import HandEstimator
    from maghand.live.window import FrameWindow

    hand = object.__new__(HandEstimator)  # its logic alone: no run opened
    hand.refined, hand.consistency, hand.channels = refined, consistency, channels
    hand.window, hand.states, hand.settling = FrameWindow(5, max_fill), None, False
    hand.runtime = SimpleNamespace(pose=lambda window: window[-1, 0, :3].copy())
    return hand


def _fit(residual=1.5, pose=None, track="track", settling=False):
    pose = np.full(32, 0.1) if pose is None else pose
    return SimpleNamespace(
        pose=pose, residual=residual, position_std_m=2e-4, track=track, prediction="prediction", settling=settling
    )


def test_a_hands_fit_reads_its_own_channels_keeps_its_track_and_a_degenerate_fit_falls_back_to_the_network():
    """The fit: this hand's channels (7-13) at the device time given; its pose, residual, deviation, settling
    and filter states; a track of None leaves no states. A fit with a non-finite residual or pose: the
    network's pose (a copy), no residual, no deviation, and the fit restarted."""
    fits = [_fit(settling=True), _fit(track=None), _fit(residual=np.nan), _fit(pose=np.full(32, np.inf))]
    refined = SpyTracker(frames=fits)
    hand = _hand(refined)
    volts = np.arange(14 * 32, dtype=float).reshape(14, 32)
    net = np.full(32, 0.2)
    pose, residual, std = hand.refine(volts, net, 1.25)
    np.testing.assert_array_equal(refined.stepped[0][0], volts[7:])
    assert refined.stepped[0][1] == 1.25 and pose is fits[0].pose and (residual, std) == (1.5, 2e-4)
    np.testing.assert_array_equal(refined.stepped[0][2], net)  # the fit starts from the network's pose
    assert hand.settling is True and hand.states == ("track", "prediction")
    hand.states = None
    hand.refine(volts, net, 1.26)
    assert hand.settling is False and hand.states is None and refined.resets == 0
    for _ in range(2):
        pose, residual, std = hand.refine(volts, net, 1.27)
        assert pose is not net and np.array_equal(pose, net) and residual is None and std is None
    assert refined.resets == 2


def test_the_network_alones_residual_is_the_field_checks_score_and_none_when_it_cannot_say():
    """No fit: the network's pose (a copy) with the field check's score of this hand's channels; a non-finite
    score restarts the check and gives no residual; without a check, no residual."""
    check = SpyTracker(scores=[3.25, np.inf])
    hand = _hand(consistency=check)
    volts, net = np.arange(14 * 32, dtype=float).reshape(14, 32), np.full(32, 0.2)
    hand.settling = True  # the last frame's, of a fit: never carried over
    pose, residual, std = hand.refine(volts, net)
    assert hand.settling is False
    np.testing.assert_array_equal(check.checked[0][0], volts[7:])
    np.testing.assert_array_equal(check.checked[0][1], net)
    assert pose is not net and np.array_equal(pose, net) and residual == 3.25 and std is None
    assert hand.refine(volts, net)[1] is None and check.resets == 1
    assert _hand().refine(volts, net)[1] is None


def test_a_gap_beyond_max_fill_restarts_the_hands_fit_and_check_one_within_it_does_not():
    """max_fill 2: a gap of 2 lost frames is held over (the track goes on), a gap of 3 restarts the window and
    the tracked poses; every estimate forgets the last filter states; reset restarts all three."""
    refined, check = SpyTracker(), SpyTracker()
    hand = _hand(refined, check, channels=slice(0, 7))
    volts = np.ones((7, 32))
    hand.states = "old"
    for seq in (0, 1, 4):  # 2 lost before 4
        _, gap = hand.estimate(seq, volts)
    assert gap == 2 and (refined.resets, check.resets) == (0, 0) and hand.states is None
    _, gap = hand.estimate(8, volts)  # 3 lost
    assert gap == 3 and (refined.resets, check.resets) == (1, 1)
    hand.reset()
    assert (refined.resets, check.resets) == (2, 2) and hand.window.filled_since_reset == 0


@pytest.mark.usefixtures("fake_net")
def test_a_record_rounds_each_value_as_documented_and_says_when_the_fit_settles(monkeypatch):
    """residual to 3 decimals, position deviation to 7 (m), palm position and quaternion to 6, finger angles
    to 3; a non-finite deviation is null; "settling" warns but leaves the pose valid; the latency is arrival to
    emission in ms; the device time reaches the fit in s."""
    import time

    live = _live(estimator="net", field_check=False)
    hand = live.hands[0]
    pose = NET_POSE.copy()
    pose[:3] = [0.0123456789, -0.0234567891, 0.0512345678]
    pose[3:7] = [0.0, 0.0, 0.3826834324, 0.9238795325]  # 45° about z, unit
    pose[7] = 12.3456789
    seen = []

    def refine(volts, net_pose, device_time_s, std=1.23456789e-4):
        seen.append(device_time_s)
        hand.settling = len(seen) == 1
        return pose.copy(), 1.23456789, std if len(seen) == 1 else np.inf

    monkeypatch.setattr(hand, "refine", refine)
    volts = _volts(live)
    arrival = time.monotonic() - 0.25  # arrived 250 ms ago
    before_us = time.monotonic_ns() // 1000
    (record,), estimates, gap = live.estimate_frame(3, 1_500_000, volts, arrival)
    after = time.monotonic()
    assert seen == [1.5] and gap == 0 and record["seq"] == 3 and record["device_time_us"] == 1_500_000
    assert record["residual"] == 1.235 and record["position_std_m"] == 0.0001235
    assert record["palm_position"] == [0.012346, -0.023457, 0.051235] and record["finger_angles"][0] == 12.346
    assert record["palm_quaternion"] == [0.0, 0.0, 0.382683, 0.92388]
    assert record["warnings"] == ["settling"] and record["valid"] is True and record["hand"] == "right"
    assert 250.0 <= record["latency_ms"] <= (after - arrival) * 1e3 + 1e-3
    assert isinstance(record["latency_ms"], float) and record["latency_ms"] == round(record["latency_ms"], 3)
    assert isinstance(record["emitted_monotonic_us"], int)
    assert before_us <= record["emitted_monotonic_us"] <= time.monotonic_ns() // 1000
    np.testing.assert_array_equal(estimates, pose)
    (record,), _, _ = live.estimate_frame(4, 1_510_000, volts, time.monotonic())
    assert record["position_std_m"] is None and record["warnings"] == [] and seen[1] == pytest.approx(1.51)


@pytest.mark.usefixtures("fake_net")
@pytest.mark.parametrize("may_add_hand, poses_out, asked", [(True, 0, True), (True, 1, False), (False, 0, False)])
def test_frames_of_another_marker_count_ask_for_two_hands_only_before_the_first_pose_and_when_allowed(
    monkeypatch, may_add_hand, poses_out, asked
):
    import maghand.live.markers
    from maghand.io import protocol

    live = _live(estimator="net")
    live.may_add_hand, live.counters.poses_out = may_add_hand, poses_out
    calls = []
    monkeypatch.setattr(maghand.live.markers, "serve_both_hands", lambda to, n: calls.append((to is live, n)))
    frame = protocol.Frame(2, 0, protocol.FRAME_DEMODULATED, 14, voltages=np.full((14, 32), 1e-3))
    assert live.voltages_of(frame) is None and live.counters.rejected_shape == 1
    assert calls == ([(True, 14)] if asked else [])
    same = protocol.Frame(3, 0, protocol.FRAME_DEMODULATED, 7, voltages=np.full((7, 32), 1e-3))
    assert live.voltages_of(same).shape == (7, 32) and len(calls) == asked


# --- the outputs opened as the settings ask ---------------------------------------------------------------------


def test_the_frame_outputs_open_an_outlet_and_a_web_view_only_when_asked_with_their_settings(monkeypatch, tmp_path):
    """--lsl NAME (with --lsl-scope): an outlet of that name with every hand's side, the port as its source id;
    --web PORT (0 included: any free port) on --web-host: a view of the session's marker count; neither: none."""
    import maghand.live.lsl
    import maghand.live.webview
    from maghand.live.outputs import FrameOutputs, SessionOutputs
    from maghand.live.settings import AdapterSettings

    made = []
    monkeypatch.setattr(
        maghand.live.lsl,
        "PoseOutlet",
        lambda name, sides, source_id, scope: made.append((name, sides, source_id, scope)) or SpyOutput(),
    )
    monkeypatch.setattr(maghand.live.webview, "LiveWebView", lambda port, host, n: made.append((port, host, n)))
    live = _fake_live(["right", "left"])
    settings = AdapterSettings("loop://", lsl="maghand", lsl_scope="link", web=0, web_host="127.0.0.2")
    assert len(FrameOutputs.open(settings, live).outputs) == 2
    assert made == [("maghand", ["right", "left"], "loop://", "link"), (0, "127.0.0.2", 14)]
    made.clear()
    assert FrameOutputs.open(AdapterSettings("loop://"), live).outputs == [] and made == []
    SessionOutputs(AdapterSettings("loop://", lsl="maghand", out=tmp_path / "p.jsonl"), live).finish(live, [])
    assert made == [("maghand", ["right", "left"], "loop://", "machine")]


def test_poses_go_to_stdout_without_out_and_as_datagrams_to_the_udp_port(tmp_path, monkeypatch, capsys):
    """No --out: each pose a line on stdout; --udp PORT (--udp-host): the same line as a datagram."""
    import socket

    from maghand.live.outputs import SessionOutputs
    from maghand.live.settings import AdapterSettings

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5)
    live = _fake_live(["right"])
    outputs = SessionOutputs(AdapterSettings("loop://", udp=receiver.getsockname()[1], udp_host="127.0.0.1"), live)
    assert outputs.out_file is None
    outputs.emit([{"seq": 3, "valid": True}], np.zeros((7, 32)), 0.0, 0)
    datagram, _ = receiver.recvfrom(65536)
    receiver.close()
    outputs.finish(live, [])
    assert json.loads(datagram) == {"seq": 3, "valid": True}
    assert capsys.readouterr().out.splitlines()[0] == '{"seq":3,"valid":true}'


def test_the_end_of_a_session_writes_the_chosen_sides_keeps_or_removes_its_files_and_logs_its_summary(
    tmp_path, maghand_logs
):
    """finish: the recording gets the sides the fit chose (``both`` at the start, ``left`` now); kept by default
    (the files named in the summary, which starts with the frames in), removed with keep=False when nothing was
    written; the counters logged as JSON; the lagged tail reaches the frame outputs with an arrival time (s)."""
    import time

    import h5py

    from maghand.live.outputs import FrameOutputs, SessionOutputs
    from maghand.live.settings import AdapterSettings

    live = _fake_live(["left"])
    live.hands[0].hand = "both"
    live.counters.frames_in = 5
    settings = AdapterSettings("loop://", out=tmp_path / "p.jsonl", record=tmp_path / "live.h5")
    outputs = SessionOutputs(settings, live)
    outputs.frames = FrameOutputs([spy := SpyOutput()])
    before = time.monotonic()
    outputs.finish(live, [[{"seq": 9, "valid": True}]])
    ((_, _, arrival, _),) = spy.emitted
    assert isinstance(arrival, float) and before <= arrival <= time.monotonic()
    assert (tmp_path / "p.jsonl").exists() and (tmp_path / "live.h5").exists()
    with h5py.File(tmp_path / "live.h5", "r") as f:
        assert f.attrs["hand"] == "left" and f.attrs["live_hand"] == "auto"
    said = [r.getMessage() for r in maghand_logs.records]
    assert said[0].startswith("5 frames; 1 poses")
    assert f"wrote {tmp_path / 'p.jsonl'}, {tmp_path / 'live.h5'}" in said
    assert json.loads(said[-1].removeprefix("counters "))["frames_in"] == 5

    nothing = SessionOutputs(AdapterSettings("loop://", out=tmp_path / "q.jsonl", record=tmp_path / "q.h5"), live)
    nothing.finish(live, [], keep=False)
    assert not (tmp_path / "q.jsonl").exists() and not (tmp_path / "q.h5").exists()
    assert not list(tmp_path.glob("*.partial-*"))


def test_the_port_is_opened_as_the_settings_say_and_a_failure_is_said_with_its_reason(maghand_logs):
    """--port, --baud, --wait reach the serial link (no --wait: fail at once); opening says the port and baud;
    a port that cannot be opened is exit 2 with the port and the reason; stopped while waiting, exit 0; an open
    port's backlog is dropped, counted and said."""
    from maghand.io.frames import LiveCounters
    from maghand.live.settings import AdapterSettings
    from maghand.live.source import FrameSource

    waiting = FrameSource(AdapterSettings("/dev/ttyX", baud=115_200, wait=True), LiveCounters()).link
    assert (waiting.url, waiting.baudrate, waiting.wait) == ("/dev/ttyX", 115_200, True)
    assert FrameSource(AdapterSettings("/dev/ttyX"), LiveCounters()).link.wait is False

    source = FrameSource(AdapterSettings("/dev/ttyX", baud=115_200), LiveCounters())
    source.link = FailingLink()
    assert source.open(lambda: False) == 2
    assert "opening /dev/ttyX at 115200 baud" in maghand_logs.text
    assert "/dev/ttyX: no such port" in maghand_logs.text
    source.link.last_error = None  # nothing failed: the session was stopped while waiting
    assert source.open(lambda: True) == 0

    counters = LiveCounters()
    ready = FrameSource(AdapterSettings("loop://"), counters)
    ready.link = FakeLink([])
    ready.link.port = BacklogPort([b"".join(_packets(2))])
    assert ready.open(lambda: False) is None and counters.backlog_dropped == 2
    assert ready.link.wait is True  # once open, a vanished device is waited for whatever --wait said
    assert "reading loop://: ready" in maghand_logs.text
    assert "dropped 2 frames the device sent before the port was read" in maghand_logs.text


class KeptRuntime(FakeRuntime):
    """The faked network, keeping how it was opened (trust, threads) and, with ``meta``, other metadata."""

    opened: list = []
    meta: dict = {}

    def __init__(self, source, kind="auto", trust_model="not given", threads="not given"):
        super().__init__(source, kind, trust_model, threads)
        self.metadata = {k: v for k, v in {**self.metadata, **self.meta}.items() if v is not None}
        KeptRuntime.opened.append((trust_model, threads))


@pytest.mark.usefixtures("fake_net")
def test_each_hand_opens_its_run_on_its_own_channels_with_a_6_frame_window_and_the_runs_side(monkeypatch):
    """A hand's runtime is opened with --trust-model and one thread; the second hand reads channels 7-13; a
    6-frame network keeps 5 frames of history; no states, no settling before the first frame; a run that names
    no side is a right hand; an unknown estimator is refused, naming it."""
    import maghand.net.runtimes

    monkeypatch.setattr(maghand.net.runtimes, "open_runtime", KeptRuntime)
    monkeypatch.setattr(KeptRuntime, "opened", [])
    live = _live(runs={"right": PAPER, "left": PAPER}, estimator="net", field_check=False, trust_model=True)
    right, left = live.hands
    assert KeptRuntime.opened == [(True, 1), (True, 1)]
    assert right.channels == slice(0, 7) and left.channels == slice(7, 14) and live.n_markers == 14
    assert left.window.history == 5 and left.states is None and left.settling is False
    import maghand.live.estimate as estimate

    monkeypatch.setattr(estimate, "consistency_for", lambda meta, hand, settings: hand)  # the side it is built for
    assert [h.consistency for h in _live(runs={"left": PAPER}, estimator="net").hands] == ["left"]
    monkeypatch.setattr(KeptRuntime, "meta", {"hand": None})  # no side in the metadata
    assert _live(estimator="net", field_check=False).hands[0].hand == "right"
    with pytest.raises(ValueError, match="unknown estimator 'magic'; expected one of"):
        _live(estimator="magic")


def test_the_fit_and_the_check_are_built_for_the_hands_side_with_the_settings(monkeypatch):
    """refined_for: the run's nominal physics (right-hand kinematics, the noise given), the side where one is
    named (else None: both tried), --hand-scale, --free-gains and --frame-calls; consistency_for: the side's
    physics (a both-hands run's: the right hand's), the noise and the threshold. The builders are kept here."""
    import maghand.classical.refined
    import maghand.live.consistency
    import maghand.live.estimate as estimate
    from maghand.live.settings import EstimateSettings

    monkeypatch.setattr(estimate, "forward_for", lambda meta, side="right", noise_v=None: (side, noise_v))
    monkeypatch.setattr(maghand.classical.refined, "refined_estimator", lambda *args, **kw: (args, kw))
    monkeypatch.setattr(maghand.live.consistency, "FieldConsistency", lambda model, **kw: (model, kw))
    settings = EstimateSettings(noise_v=3e-6, hand_scale=1.1, free_gains=True, frame_calls=40, residual_threshold=6.0)
    for hand, side in (("left", "left"), ("right", "right"), ("both", None)):
        args, kw = estimate.refined_for(META, hand, settings)
        assert args == (("right", 3e-6), side, 1.1) and kw == {"free_gains": True, "frame_calls": 40}
    for hand, side in (("left", "left"), ("right", "right"), ("both", "right")):
        model, kw = estimate.consistency_for(META, hand, settings)
        assert model == (side, None) and kw == {"noise_v": 3e-6, "threshold": 6.0}


def test_two_runs_of_different_arrays_are_both_named():
    from maghand.live.estimate import check_one_device
    from maghand.net.run import ModelError

    with pytest.raises(ModelError, match="a: pitch 0.04 m, radius 0.015 m, b: pitch 0.04 m, radius 0.012 m"):
        check_one_device([_runtime(0.04, 0.015, "a"), _runtime(0.04, 0.012, "b")])


@pytest.mark.usefixtures("fake_net")
def test_the_estimator_puts_the_right_hand_first_and_loads_a_profile_of_its_marker_count(tmp_path):
    """Runs given left first still serve right on channels 0-6; a two-hands session may not split hands until
    the adapter says so; --saturation-v rejects a frame above it; a --device profile of another marker count is
    refused naming the file."""
    from maghand.forward.device import DeviceProfile, DeviceProfileError
    from maghand.io import protocol

    live = _live(runs={"left": PAPER, "right": PAPER}, estimator="net", field_check=False, saturation_v=0.5)
    assert [(h.hand, h.channels.start) for h in live.hands] == [("right", 0), ("left", 7)]
    assert live.may_add_hand is False and live.saturation_v == 0.5
    hot = np.full((14, 32), 1e-3)
    hot[3, 3] = 0.6
    assert live.voltages_of(protocol.Frame(0, 0, protocol.FRAME_DEMODULATED, 14, voltages=hot)) is None
    assert live.counters.rejected_saturated == 1
    fourteen = DeviceProfile(np.ones(32), np.ones(14), np.zeros((14, 32)), np.zeros((14, 32)))
    with pytest.raises(DeviceProfileError, match=r"fourteen.json: .marker_gains. has shape \(14,\), expected \(7,\)"):
        _live(estimator="net", device=fourteen.save(tmp_path / "fourteen.json"))


@pytest.mark.usefixtures("fake_net")
def test_each_pose_and_each_rejected_frame_is_counted_once_and_a_one_frame_gap_is_bridged(maghand_logs):
    """Three frames estimated: 3 poses out; two frames of 14 markers: 2 rejected, said once naming the first's
    sequence and marker count; a single lost frame (gap 1) is bridged."""
    from maghand.io import protocol

    live = _live(estimator="net", field_check=False)
    volts = _volts(live)
    out = [live.process(protocol.Frame(s, 10_000 * s, protocol.FRAME_DEMODULATED, 7, voltages=volts), 0.0)
           for s in (0, 1, 3)]  # fmt: skip
    assert live.counters.poses_out == 3
    assert out[2][0][0]["gap_before"] == 1 and "gap bridged" in out[2][0][0]["warnings"]
    assert "gap bridged" not in out[1][0][0]["warnings"]
    wide = np.full((14, 32), 1e-3)
    for s in (4, 5):
        assert live.process(protocol.Frame(s, 10_000 * s, protocol.FRAME_DEMODULATED, 14, voltages=wide), 0.0) is None
    assert live.counters.rejected_shape == 2 and live.counters.poses_out == 3
    assert "frame 4: 14 markers, expected 7" in maghand_logs.text


@pytest.mark.usefixtures("fake_net")
def test_a_raw_frame_is_demodulated_at_the_runs_marker_frequencies():
    """A raw ADC block synthesised from known voltages at the run's marker frequencies (as the emulator sends):
    the estimator's voltages are those voltages, within the ADC's quantisation."""
    from maghand.io import protocol
    from maghand.live.emulator import packets

    live = _live(estimator="net")
    volts = _volts(live)
    (frame,) = protocol.CobsFrameDecoder().feed(packets(volts, live.frequencies, protocol.FRAME_RAW, 3, 1000))
    assert frame.frame_type == protocol.FRAME_RAW
    out = live.voltages_of(frame)
    assert out is not None and out.shape == volts.shape
    np.testing.assert_allclose(out, volts, atol=4 * protocol.RAW_VOLTS_PER_LSB)


@pytest.mark.usefixtures("fake_net")
def test_an_implausible_device_profile_is_refused_naming_its_file(tmp_path):
    """A profile of another tracker (a background of a volt, far above this tracker's signal): refused before the
    port opens, the message naming the file given to --device."""
    from maghand.forward.device import DeviceProfile, DeviceProfileError

    loud = replace(DeviceProfile.nominal(7), background_v=np.full((7, 32), 1.0))
    path = tmp_path / "other_tracker.json"
    loud.save(path)
    with pytest.raises(DeviceProfileError, match=r"other_tracker\.json: a background of 1e\+03 mV"):
        _live(device=path)
