"""Calibration while tracking (maghand.live.autocal.OnlineCalibration) on the sides the default session does not
take: which frames it keeps (validity, the residual at its bound, the thinning to one frame per KEEP_EVERY_S,
a clock that ran back), and the correction with and without ``adapt``, from a calibrated or a nominal start,
when time stands still or runs back; the fit (self-calibration stood in) in its one spawned worker (a stand-in
pool), a fit's arrival, a worker that died, a reason said once, the fit at exit, close() with a fit still running;
the refusals of --calibrate-out. No worker process is started and nothing is fitted for real."""

from __future__ import annotations

import json
import logging
from concurrent.futures import Future
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from maghand.forward.device import DeviceProfile
from maghand.io.outputs import OutputError
from maghand.live import autocal
from maghand.live.autocal import CAPACITY, FIRST_FIT_FRAMES, KEEP_EVERY_S, MAX_RESIDUAL, OnlineCalibration
from maghand.sim.units import planted_unit

SIGMA_V = 8.2e-5
VOLTS, POSE = np.zeros((7, 32)), np.r_[np.zeros(6), 1.0, np.zeros(25)]


def calibration(**options) -> OnlineCalibration:
    return OnlineCalibration(Path("unused.json"), lambda: None, "u", **options)


def test_a_frame_is_kept_only_valid_with_a_finite_residual_up_to_the_bound():
    online = calibration()
    for k, (residual, valid) in enumerate(
        [(MAX_RESIDUAL, True), (MAX_RESIDUAL * 1.001, True), (1.0, False), (None, True), (float("nan"), True)]
    ):
        online.offer(VOLTS + k, POSE, residual, valid, device_time_s=float(k))
    assert len(online.volts) == 1 and online.volts[0][0, 0] == 0.0  # only the first: at the bound, valid


def test_frames_are_thinned_to_one_per_keep_interval_and_a_clock_that_ran_back_restarts_it():
    online = calibration()
    times = [0.0, KEEP_EVERY_S * 0.99, KEEP_EVERY_S, KEEP_EVERY_S * 1.5, 2 * KEEP_EVERY_S, 0.5 * KEEP_EVERY_S]
    for k, t in enumerate(times):
        online.offer(VOLTS + k, POSE, 1.0, True, t)
    assert [v[0, 0] for v in online.volts] == [0.0, 2.0, 4.0, 5.0]  # the last: device time went back


def test_without_adapt_or_a_target_no_correction_is_applied():
    target = planted_unit(3, SIGMA_V)
    still = calibration(start=target)
    assert still.poll(0.0) is None and still.poll(100.0) is None  # adapt off: the start stays as it is
    waiting = calibration(adapt=True, time_constant_s=10.0)
    assert waiting.poll(0.0) is None and waiting.poll(50.0) is None  # nothing fitted yet
    waiting.target = target  # the first fit arrives: the correction moves from the last poll's time on
    half_way = waiting.poll(50.0 + 10.0 * np.log(2.0))
    np.testing.assert_allclose(np.log(half_way.coil_gains), 0.5 * np.log(target.coil_gains), rtol=1e-9)


def test_an_uncalibrated_start_moves_from_the_nominal_unit_and_time_running_back_does_not_move_it():
    target = planted_unit(3, SIGMA_V)
    online = calibration(adapt=True, time_constant_s=10.0)
    online.target = target
    first = online.poll(5.0)
    np.testing.assert_allclose(first.coil_gains, 1.0)  # no time elapsed before the first poll: nominal
    half_way = online.poll(5.0 + 10.0 * np.log(2.0))  # half of the log gain in ln 2 time constants
    np.testing.assert_allclose(np.log(half_way.coil_gains), 0.5 * np.log(target.coil_gains), rtol=1e-9)
    back = online.poll(1.0)  # the device clock ran back: no step
    np.testing.assert_allclose(back.coil_gains, half_way.coil_gains, rtol=1e-12)
    after = online.poll(1.0 + 1e6)  # long after: the target
    np.testing.assert_allclose(after.marker_gains, target.marker_gains, rtol=1e-9)


def test_a_calibrated_start_moves_from_its_own_gains():
    start, target = planted_unit(1, SIGMA_V), planted_unit(2, SIGMA_V)
    online = calibration(start=start, adapt=True, time_constant_s=4.0)
    online.target = target
    online.poll(0.0)
    moved = online.poll(4.0)
    fraction = 1 - np.exp(-1.0)
    expected = (1 - fraction) * np.log(start.coil_gains) + fraction * np.log(target.coil_gains)
    np.testing.assert_allclose(np.log(moved.coil_gains), expected, rtol=1e-9)
    assert not np.allclose(start.coil_gains, DeviceProfile.nominal(7).coil_gains)


def test_the_first_fit_starts_at_first_fit_frames_and_the_next_exactly_one_interval_later(monkeypatch):
    """Fits stood in (no worker): with FIRST_FIT_FRAMES - 1 frames kept none starts; the FIRST_FIT_FRAMES-th frame
    lets the next poll start one; the next starts at exactly ``interval_s`` of device time after it, not before."""
    from maghand.live.autocal import FIRST_FIT_FRAMES

    online = calibration(interval_s=30.0)
    started: list[int] = []
    monkeypatch.setattr(online, "_submit", lambda: started.append(len(online.volts)))
    for k in range(FIRST_FIT_FRAMES - 1):
        online.offer(VOLTS, POSE, 1.0, True, device_time_s=k * 0.05)
    online.poll(20.0)
    assert started == []
    online.offer(VOLTS, POSE, 1.0, True, device_time_s=FIRST_FIT_FRAMES * 0.05)
    online.poll(20.0)
    assert started == [FIRST_FIT_FRAMES]
    online.poll(20.0 + 30.0 * (1 - 1e-9))
    assert len(started) == 1
    online.poll(50.0)  # 30 s after the first: due
    assert len(started) == 2


def test_a_kept_frame_is_a_copy_of_the_callers_buffer():
    """The adapter reuses one buffer per frame: what was kept must not change when the buffer is overwritten."""
    online = calibration()
    buffer = np.full((7, 32), 1e-3)
    online.offer(buffer, POSE, 1.0, True, device_time_s=0.0)
    buffer[:] = 5e-3
    online.offer(buffer, POSE, 1.0, True, device_time_s=1.0)
    assert [v[0, 0] for v in online.volts] == [1e-3, 5e-3]


def test_blend_stays_between_its_ends_and_moves_the_quadrature_background_too():
    """A fraction beyond [0, 1] is held at the end it passed (no extrapolation past the fit); half way, each
    background (in phase and quadrature) is the mean of the two, each gain the geometric mean."""
    from maghand.live.autocal import blend

    from dataclasses import replace

    a, b = planted_unit(1, SIGMA_V), planted_unit(2, SIGMA_V)
    quadrature = np.random.default_rng(3).normal(0.0, SIGMA_V, (2, *a.background_v.shape))  # V
    a, b = replace(a, background_quadrature_v=quadrature[0]), replace(b, background_quadrature_v=quadrature[1])
    np.testing.assert_allclose(blend(a, b, 1.7).coil_gains, b.coil_gains, rtol=1e-12)
    np.testing.assert_allclose(blend(a, b, -0.4).marker_gains, a.marker_gains, rtol=1e-12)
    half = blend(a, b, 0.5)
    np.testing.assert_allclose(
        half.background_quadrature_v, (a.background_quadrature_v + b.background_quadrature_v) / 2
    )
    np.testing.assert_allclose(half.marker_gains, np.sqrt(a.marker_gains * b.marker_gains))


def test_a_session_that_ends_before_its_first_fit_fits_once_at_exit_from_first_fit_frames_on(monkeypatch):
    """close() with no fit taken: FIRST_FIT_FRAMES frames kept are enough for the fit at exit, one fewer is not."""
    from maghand.live.autocal import FIRST_FIT_FRAMES

    for kept, fitted in ((FIRST_FIT_FRAMES - 1, False), (FIRST_FIT_FRAMES, True)):
        online = calibration()
        calls: list[int] = []
        monkeypatch.setattr(online, "_take_now", lambda: calls.append(len(online.volts)))
        for k in range(kept):
            online.offer(VOLTS, POSE, 1.0, True, device_time_s=k * 0.05)
        online.close()
        assert calls == ([FIRST_FIT_FRAMES] if fitted else [])


# --- the fit, its worker and what a fit's arrival does (issue 39: mutmut of maghand.live.autocal) -------------------


#: A fit's report as maghand.classical.selfcal gives it (the keys the adapter's log line reads).
REPORT = {"reduced_chi2": 1.234, "coil_gain_range": [0.9, 1.1], "marker_gain_range": [0.8, 1.2]}


def done(result=None, error: Exception | None = None) -> Future:
    """A finished worker future: its result, or the error the worker died with."""
    future = Future()
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)
    return future


class FakePool:
    """A stand-in for the ProcessPoolExecutor: records how it was made, what was submitted and how it was shut."""

    made: list = []
    results: list = []  # what each submit's future gives, in order

    def __init__(self, **kwargs):
        FakePool.made.append(kwargs)
        self.submitted: list = []
        self.shut: list = []

    def submit(self, fn, *args):
        self.submitted.append((fn, args))
        return done(FakePool.results.pop(0))

    def shutdown(self, wait=True, *, cancel_futures=False):
        self.shut.append({"wait": wait, "cancel_futures": cancel_futures})


def fill(online: OnlineCalibration, n: int, start_s: float = 0.0) -> None:
    """``n`` kept frames, 0.05 s of device time apart (each one kept), the k-th frame's volts all k."""
    for k in range(n):
        online.offer(VOLTS + k, POSE * (k + 1), 1.0, True, device_time_s=start_s + 0.05 * k)


def test_fit_hands_the_frames_to_self_calibration_with_the_background_at_the_newest_frame(monkeypatch):
    """_fit (the worker's job) passes the frames, starts, model and frame count through, names the live session as
    the source, and asks for the background at the newest frame (the profile corrects the frames that follow)."""
    from maghand.classical import selfcal

    calls = []
    profile = planted_unit(3, SIGMA_V)

    def fake(volts, poses, model, **kwargs):
        calls.append((volts, poses, model, kwargs))
        return SimpleNamespace(profile=profile, report=REPORT)

    monkeypatch.setattr(selfcal, "self_calibrate", fake)
    volts, poses, model = np.ones((5, 7, 32)), np.ones((5, 32)), object()
    assert autocal._fit(volts, poses, model, 17) == (profile, REPORT)
    (got_volts, got_poses, got_model, kwargs) = calls[0]
    assert got_volts is volts and got_poses is poses and got_model is model
    assert kwargs == {"frames": 17, "source": "the live session", "background_at_frame": 4}  # 5 frames: index 4


def test_fit_of_frames_that_cannot_determine_the_unit_returns_the_reason_naming_the_live_session():
    """A recording self-calibration refuses (here 5 markers against a 7-marker tracker) is no profile and the
    reason, which names the live session and what was wrong, for the adapter's log."""
    model = SimpleNamespace(n_markers=7)
    profile, reason = autocal._fit(np.ones((3, 5, 32)), np.ones((3, 32)), model, 240)
    assert profile is None
    assert reason.startswith("the live session") and "5 markers" in reason and "7" in reason


def test_a_fit_runs_in_one_spawned_worker_and_its_arrival_is_the_target_written_with_unit_and_counts(
    tmp_path, monkeypatch, caplog
):
    """Through poll: FIRST_FIT_FRAMES frames start a fit in a worker pool of one spawned process (made once) with
    the kept frames, the model of model_of and the frame count; the finished fit is taken at the next poll, becomes
    the target, and is written with the unit, the fit's number and the frames kept; the next fit starts an interval
    later and counts 2. close() shuts the pool without waiting, cancelling what was queued."""
    FakePool.made = []
    monkeypatch.setattr(autocal, "ProcessPoolExecutor", FakePool)
    model = object()
    path = tmp_path / "device.json"
    online = OnlineCalibration(path, lambda: model, "bench-7", interval_s=10.0, frames=123)
    first, second = planted_unit(1, SIGMA_V), planted_unit(2, SIGMA_V)
    FakePool.results = [(first, dict(REPORT)), (second, {**REPORT, "reduced_chi2": 2.5})]
    fill(online, FIRST_FIT_FRAMES)
    caplog.set_level(logging.INFO, logger="maghand.live.autocal")
    online.poll(100.0)  # starts the first fit
    pool = online._pool
    assert len(FakePool.made) == 1 and FakePool.made[0]["max_workers"] == 1
    assert FakePool.made[0]["mp_context"].get_start_method() == "spawn"
    fn, (volts, poses, got_model, frames) = pool.submitted[0]
    assert fn is autocal._fit and got_model is model and frames == 123
    assert volts.shape == (FIRST_FIT_FRAMES, 7, 32) and volts.dtype == float
    np.testing.assert_array_equal(volts[:, 0, 0], np.arange(FIRST_FIT_FRAMES))  # frame k: volts k
    np.testing.assert_array_equal(poses[:, 6], np.arange(1, FIRST_FIT_FRAMES + 1))  # frame k: pose (k + 1) POSE
    assert not path.exists()
    online.poll(101.0)  # takes the first: done
    assert online.target is first and online.fits == 1
    data = json.loads(path.read_text())
    assert data["fit_report"]["unit"] == "bench-7" and data["fit_report"]["online_fits"] == 1
    assert data["fit_report"]["frames_kept"] == FIRST_FIT_FRAMES and data["fit_report"]["reduced_chi2"] == 1.234
    np.testing.assert_allclose(data["coil_gains"], first.coil_gains)
    message = caplog.records[-1].getMessage()
    assert "online calibration 1" in message and "1.23" in message and str(path) in message
    assert "0.900-1.100" in message and "0.800-1.200" in message  # coil, then marker gain range
    online.poll(105.0)  # no fit running, none due: nothing happens
    assert len(pool.submitted) == 1
    online.poll(110.0)  # an interval after the first started: the second starts
    online.poll(110.5)  # and is taken
    assert len(FakePool.made) == 1 and len(pool.submitted) == 2
    assert online.target is second and online.fits == 2
    assert json.loads(path.read_text())["fit_report"]["online_fits"] == 2
    online.close()
    assert pool.shut == [{"wait": False, "cancel_futures": True}]


def test_a_worker_that_died_is_said_and_the_fit_that_cannot_yet_determine_the_unit_is_said_once(tmp_path, caplog):
    """A future that raised: a warning naming the error, nothing written, no target. A reason (no profile): said
    at INFO once while it stays the same, again when it changes; nothing written either."""
    path = tmp_path / "device.json"
    online = OnlineCalibration(path, lambda: None, "u")
    caplog.set_level(logging.INFO, logger="maghand.live.autocal")
    online._pending = done(error=RuntimeError("worker exploded"))
    online.poll(0.0)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "failed" in warnings[0] and "worker exploded" in warnings[0]
    for reason in ("one height only", "one height only", "no motion"):
        online._pending = done((None, reason))
        online.poll(0.0)
    said = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert len(said) == 2 and said[0].endswith("one height only") and said[1].endswith("no motion")
    assert online.target is None and online.fits == 0 and not path.exists()


def test_write_writes_only_a_fitted_profile_never_the_start_alone(tmp_path):
    """write() before any fit writes nothing, even with a --device start (its report is not this adapter's)."""
    online = OnlineCalibration(tmp_path / "device.json", lambda: None, "u", start=planted_unit(1, SIGMA_V))
    online.write()
    assert not (tmp_path / "device.json").exists()


def test_close_takes_a_finished_fit_and_writes_it(tmp_path):
    """A fit that finished after the last poll is taken at close and written (no fit at exit is then needed)."""
    path = tmp_path / "device.json"
    online = OnlineCalibration(path, lambda: None, "u")
    profile = planted_unit(1, SIGMA_V)
    online._pending = done((profile, dict(REPORT)))
    online.close()
    assert online.fits == 1 and online._pending is None
    np.testing.assert_allclose(json.loads(path.read_text())["marker_gains"], profile.marker_gains)


class StuckFit(Future):
    """A fit still running: result(timeout) records the wait it was given and times out."""

    def __init__(self):
        super().__init__()
        self.waits: list = []

    def result(self, timeout=None):
        self.waits.append(timeout)
        raise TimeoutError


def test_close_waits_for_a_running_fit_at_most_wait_s_then_drops_it_with_a_warning_once(tmp_path, caplog):
    """A fit still running at exit is waited for at most ``wait_s`` (default 120 s), then dropped with a warning;
    a second close() says nothing more."""
    for wait_s, expected in (((), 120.0), ((0.25,), 0.25)):
        online = OnlineCalibration(tmp_path / "device.json", lambda: None, "u")
        stuck = online._pending = StuckFit()
        caplog.clear()
        online.close(*wait_s)
        assert stuck.waits == [expected]
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "did not finish" in warnings[0]
        online.close()
        assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 1
    assert not (tmp_path / "device.json").exists()


def test_a_session_too_short_to_fit_says_how_many_frames_it_kept_and_needs(tmp_path, caplog):
    """close() with fewer than FIRST_FIT_FRAMES kept frames and no fit: an INFO line with both counts, no
    warning, no file."""
    online = OnlineCalibration(tmp_path / "device.json", lambda: None, "u")
    fill(online, 12)
    caplog.set_level(logging.INFO, logger="maghand.live.autocal")
    online.close()
    assert [r.levelno for r in caplog.records] == [logging.INFO]
    message = caplog.records[0].getMessage()
    assert "no profile written" in message and "12 frames" in message and str(FIRST_FIT_FRAMES) in message
    assert not (tmp_path / "device.json").exists()


def test_the_fit_at_exit_fits_the_kept_frames_once_and_writes_it_or_says_why_not(tmp_path, monkeypatch, caplog):
    """A session that ended before its first fit: close() fits the kept frames here (model_of's model, the
    frame count) and writes the profile with its report; a fit that cannot determine the unit is said, and
    nothing is written."""
    calls = []
    model, profile = object(), planted_unit(2, SIGMA_V)
    outcome = [(profile, dict(REPORT))]
    monkeypatch.setattr(autocal, "_fit", lambda *args: calls.append(args) or outcome[0])
    path = tmp_path / "device.json"
    online = OnlineCalibration(path, lambda: model, "bench-2", frames=77)
    fill(online, FIRST_FIT_FRAMES)
    online.close()
    (volts, poses, got_model, frames) = calls[0]
    assert got_model is model and frames == 77 and volts.shape == (FIRST_FIT_FRAMES, 7, 32)
    np.testing.assert_array_equal(volts[:, 0, 0], np.arange(FIRST_FIT_FRAMES))
    np.testing.assert_array_equal(poses[:, 6], np.arange(1, FIRST_FIT_FRAMES + 1))
    data = json.loads(path.read_text())
    assert data["fit_report"]["unit"] == "bench-2" and data["fit_report"]["online_fits"] == 1
    np.testing.assert_allclose(data["coil_gains"], profile.coil_gains)
    outcome[0] = (None, "the live session: no motion")
    other = OnlineCalibration(tmp_path / "other.json", lambda: model, "u")
    fill(other, FIRST_FIT_FRAMES)
    caplog.set_level(logging.INFO, logger="maghand.live.autocal")
    other.close()
    assert other.fits == 0 and not (tmp_path / "other.json").exists()
    assert "no profile written" in caplog.records[-1].getMessage()
    assert caplog.records[-1].getMessage().endswith("no motion")


def test_the_window_keeps_the_last_capacity_frames_as_float64_copies_one_per_device_instant():
    """At most CAPACITY frames (the oldest dropped); each kept as float64 (a float32 stream is not fitted at
    float32) with its pose; a second frame at the same device time as the last kept one is not kept."""
    online = calibration()
    small = np.zeros((1, 2), dtype=np.float32)
    for k in range(CAPACITY + 5):
        online.offer(small + k, np.float32([k]), 1.0, True, device_time_s=k * 0.05)
    assert len(online.volts) == len(online.poses) == CAPACITY
    assert online.volts[0][0, 0] == 5.0 and online.poses[0][0] == 5.0 and online.poses[-1][0] == CAPACITY + 4
    assert online.volts[0].dtype == np.float64 and online.poses[0].dtype == np.float64
    again = calibration()
    again.offer(VOLTS, POSE, 1.0, True, device_time_s=3.0)
    again.offer(VOLTS + 1, POSE, 1.0, True, device_time_s=3.0)
    assert len(again.volts) == 1 and again.volts[0][0, 0] == 0.0


def test_defaults_fit_every_30_s_and_move_the_correction_with_a_30_s_time_constant(monkeypatch):
    """interval_s and time_constant_s default to 30 s of device time (the docs' defaults)."""
    online = calibration()
    started = []
    monkeypatch.setattr(online, "_submit", lambda: started.append(1))
    fill(online, FIRST_FIT_FRAMES)
    online.poll(100.0)
    online.poll(129.99)
    assert len(started) == 1
    online.poll(130.0)
    assert len(started) == 2
    target = planted_unit(3, SIGMA_V)
    moving = calibration(adapt=True)
    moving.target = target
    moving.poll(0.0)
    applied = moving.poll(30.0)  # one time constant: 1 - 1/e of the log gain
    np.testing.assert_allclose(np.log(applied.coil_gains), np.log(target.coil_gains) * (1 - np.exp(-1.0)))


def test_a_start_profile_is_the_target_from_the_first_frame_and_a_non_32_coil_unit_starts_nominal():
    """With --device and --adapt, the start is applied from the first poll (no fit needed); an uncalibrated start
    of a unit with another coil count starts at that unit's nominal (its coil count, not 32)."""
    start = planted_unit(1, SIGMA_V)
    online = calibration(start=start, adapt=True)
    applied = online.poll(0.0)
    np.testing.assert_allclose(applied.coil_gains, start.coil_gains)
    np.testing.assert_allclose(applied.background_v, start.background_v)
    from dataclasses import replace

    eight = replace(DeviceProfile.nominal(7, 8), coil_gains=np.linspace(0.9, 1.1, 8), marker_gains=np.full(7, 1.05))
    small = calibration(adapt=True, time_constant_s=10.0)
    small.target = eight
    first = small.poll(0.0)
    assert first.coil_gains.shape == (8,)
    np.testing.assert_allclose(first.coil_gains, 1.0)
    half = small.poll(10.0 * np.log(2.0))
    np.testing.assert_allclose(np.log(half.coil_gains), 0.5 * np.log(eight.coil_gains), rtol=1e-9)


def test_unit_of_reads_only_a_profile_files_named_unit(tmp_path):
    """None for a missing file, bad JSON, a JSON list, a report that is not a mapping; the unit otherwise. A JSON
    list at --calibrate-out is refused as not this adapter's."""
    cases = {"missing.json": None, "bad.json": "{", "list.json": "[1, 2]", "odd.json": '{"fit_report": [1]}'}
    for name, text in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        assert autocal.unit_of(tmp_path / name) is None, name
    (tmp_path / "ok.json").write_text('{"fit_report": {"unit": "A"}}')
    assert autocal.unit_of(tmp_path / "ok.json") == "A"
    with pytest.raises(OutputError, match="not a profile of this adapter's making"):
        autocal.check_calibration_output(tmp_path / "list.json", "A")


def test_calibrate_out_refusals_name_the_option_and_say_what_to_do(tmp_path):
    """A directory, or the path of another output of the command: refused naming --calibrate-out (and the other
    option); a file of no unit: 'give another file'; another unit's: 'give another file' or '--unit'."""
    with pytest.raises(OutputError, match="--calibrate-out is a directory"):
        autocal.check_calibration_output(tmp_path, "A")
    shared = tmp_path / "out.json"
    with pytest.raises(OutputError, match="--calibrate-out is also --out"):
        autocal.check_calibration_output(shared, "A", [("--out", shared)])
    autocal.check_calibration_output(shared, "A", [("--out", tmp_path / "poses.jsonl")])  # distinct: accepted
    (tmp_path / "none.json").write_text("{}")
    with pytest.raises(OutputError, match="unit named in it\\); give another file$"):
        autocal.check_calibration_output(tmp_path / "none.json", "A")
    planted_unit(4, SIGMA_V).save(tmp_path / "b.json", {"unit": "B"})
    with pytest.raises(OutputError, match="give another file \\(or --unit if it is the same unit\\)$"):
        autocal.check_calibration_output(tmp_path / "b.json", "A")
