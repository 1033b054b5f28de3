"""Signs and units of the time corrections on the less-taken paths, each against a hand computation: the device
times the offline estimate and the chunked reader give the live estimator (microseconds, from seconds), the
fixed lag of ``maghand estimate --lag`` at lags 0, 1 and 3, and the LSL outlet's time stamps (the device time
mapped to the host clock: offset added, the LSL clock's difference from the monotonic clock added, each record
stamped with its own frame's time)."""

from __future__ import annotations

import sys
import time
import types
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from maghand.io.recording import Recording, save
from maghand.live import chunked, lsl
from maghand.live.offline import estimate_recording

N = 12


def small_recording(device: bool = True, sequence: bool = True) -> Recording:
    """N frames of one marker; the host's times 0.5 s after the device's (which step 1/120 s); sequence 7... ."""
    device_s = 3.0 + np.arange(N) / 120.0
    pose = np.zeros((N, 32))
    pose[:, 6] = 1.0
    extras: dict[str, Any] = {}
    if device:
        extras["device_time_s"] = device_s
    if sequence:
        extras["sequence"] = 7 + np.arange(N)
    attrs = {
        "marker_frequencies_hz": [1000.0],
        "coil_pitch_m": 0.02,
        "coil_radius_m": 0.005,
        "source": "test",
        "hand": "right",
    }
    return Recording(device_s + 0.5, np.zeros((N, 1, 32)), pose, np.zeros(N, bool), None, attrs, extras)


class Recorder:
    """A stand-in live estimator: records what each frame gave it; frame k's palm x is ``xs[k]``, valid where
    ``valid[k]``; its records round the pose as the adapter's do, its estimate does not."""

    def __init__(self, xs: np.ndarray | None = None, valid: np.ndarray | None = None) -> None:
        self.calls: list[tuple[int, int]] = []
        self.xs = np.zeros(N) if xs is None else xs
        self.valid = np.ones(N, bool) if valid is None else valid

    def estimate_frame(self, sequence: int, device_time_us: int, volts: np.ndarray, arrival_s: float) -> tuple:
        k = len(self.calls)
        self.calls.append((sequence, device_time_us))
        pose = np.r_[self.xs[k], 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, np.full(25, 10.0 * self.xs[k])]
        record = {
            "seq": sequence,
            "hand": "right",
            "valid": bool(self.valid[k]),
            "gap_before": 0,
            "device_time_us": device_time_us,
            "palm_position": [round(float(v), 6) for v in pose[:3]],  # rounded as the adapter's records are
            "palm_quaternion": [round(float(v), 6) for v in pose[3:7]],
            "finger_angles": [round(float(v), 3) for v in pose[7:]],
            "residual": 1.0,
            "position_std_m": 0.001,
        }
        return [record], pose, None

    def filter_states(self) -> list:
        return [None]  # no tracking filter: the lag is Savitzky-Golay


def test_the_offline_estimate_gives_device_times_in_microseconds_else_the_recordings_time():
    """extras/device_time_s (s) reaches the estimator as whole microseconds, the frame counter as given; without
    them, the recording's time and the frame index."""
    rec = small_recording()
    live = Recorder()
    estimate_recording(rec, live)  # type: ignore[arg-type]
    expected_us = [round((3.0 + k / 120.0) * 1e6) for k in range(N)]
    assert live.calls == list(zip(range(7, 7 + N), expected_us))
    bare = Recorder()
    estimate_recording(small_recording(device=False, sequence=False), bare)  # type: ignore[arg-type]
    assert bare.calls == [(k, round((3.5 + k / 120.0) * 1e6)) for k in range(N)]


def test_the_chunked_reader_gives_the_same_microseconds_for_any_slice(tmp_path):
    path = save(small_recording(), tmp_path / "r.h5")
    sequence, device_us, volts = chunked.read_frames(path, 4, 9)
    assert list(sequence) == list(range(11, 16)) and volts.shape == (5, 1, 32)
    assert list(device_us) == [round((3.0 + k / 120.0) * 1e6) for k in range(4, 9)]
    bare = save(small_recording(device=False, sequence=False), tmp_path / "bare.h5")
    sequence, device_us, _ = chunked.read_frames(bare, N - 1, N)  # the last frame alone
    assert list(sequence) == [N - 1] and list(device_us) == [round((3.5 + (N - 1) / 120.0) * 1e6)]


def test_run_frames_estimates_the_warmup_and_keeps_only_the_frames_after_it():
    live = Recorder(xs=np.arange(N) * 0.01)
    out = chunked.run_frames(live, np.arange(N), np.arange(N) * 8333, np.zeros((N, 1, 32)), keep_from=3)  # type: ignore[arg-type]
    assert len(live.calls) == N and len(out["records"]) == N - 3
    np.testing.assert_array_equal(out["pose"][:, 0], np.arange(3, N) * 0.01)
    assert [r["seq"] for r in out["records"]] == list(range(3, N))


def test_run_frames_with_a_lag_gives_the_records_of_the_kept_frames_only():
    """With --lag 2 and 3 warm-up frames: the fixed lag sees every frame (the warm-up is its context) but the
    records given back are those of frames 3... , one each, in order, each smoothed over the frames within 2 of it
    (numpy's polyfit here)."""
    live = Recorder(xs=0.001 * np.arange(N) ** 2)
    out = chunked.run_frames(live, np.arange(N), np.arange(N) * 8333, np.zeros((N, 1, 32)), keep_from=3, lag=2)  # type: ignore[arg-type]
    assert [r["seq"] for r in out["records"]] == list(range(3, N))
    assert [r["lag_frames"] for r in out["records"]] == [2] * (N - 3)
    smoothed = polyfit_lag(live.xs, np.ones(N, bool), 2)[3:]  # the window cut at the last frame, not the third
    np.testing.assert_allclose([r["palm_position"][0] for r in out["records"]], smoothed, atol=2e-6)
    np.testing.assert_array_equal(out["pose"][:, 0], 0.001 * np.arange(3, N) ** 2)  # the estimator's own poses


def test_chunks_at_the_sessions_edges_one_frame_over_and_a_warmup_longer_than_a_chunk():
    """One frame more than a chunk: a last chunk of that frame alone (its warm-up the chunk before it, the first
    chunk's seam cut at the end); a warm-up longer than a chunk starts at frame 0, never before."""
    assert chunked.plan_chunks(101, 100, 30, seam=5) == [
        chunked.Chunk(0, 0, 100, 101),
        chunked.Chunk(70, 100, 101, 101),
    ]
    assert chunked.plan_chunks(250, 100, 150, seam=0) == [
        chunked.Chunk(0, 0, 100, 100),
        chunked.Chunk(0, 100, 200, 200),
        chunked.Chunk(50, 200, 250, 250),
    ]


def polyfit_lag(xs: np.ndarray, valid: np.ndarray, lag: int) -> np.ndarray:
    """Each valid frame's palm x smoothed by numpy's polyfit over its run's frames within ``lag`` (quadratic from
    4 frames, a line through 3, itself below); an invalid frame's as it was."""
    out = xs.copy()
    for k in np.flatnonzero(valid):
        lo, hi = k, k
        while lo > k - lag and lo > 0 and valid[lo - 1]:
            lo -= 1
        while hi < k + lag and hi + 1 < len(xs) and valid[hi + 1]:
            hi += 1
        frames = np.arange(lo, hi + 1)
        if len(frames) >= 3:
            out[k] = np.polyval(np.polyfit(frames, xs[lo : hi + 1], 2 if len(frames) >= 4 else 1), k)
    return out


@pytest.mark.parametrize("lag", [0, 1, 3])
def test_maghand_estimate_lag_smooths_each_valid_run_over_its_own_frames(lag):
    """First frames and a middle frame invalid: each valid frame's pose is the polyfit over its run within the
    lag; an invalid frame's is the estimator's own; lag 0 changes nothing."""
    rng = np.random.default_rng(lag)
    xs = 0.003 * np.arange(N) ** 1.5 + rng.normal(0, 1e-4, N)
    valid = np.ones(N, bool)
    valid[[0, 1, 7]] = False
    out = estimate_recording(small_recording(), Recorder(xs, valid), lag)  # type: ignore[arg-type]
    assert "records" not in out
    np.testing.assert_allclose(out["pose"][:, 0], polyfit_lag(xs, valid, lag), atol=2e-6)  # the records' 1 um
    np.testing.assert_array_equal(out["valid"], valid)
    kept = ~valid if lag else np.ones(N, bool)  # the estimator's own pose, not its record's rounded one
    np.testing.assert_array_equal(out["pose"][kept, 0], xs[kept])
    if lag:
        assert not np.allclose(out["pose"][:, 0], xs, atol=1e-5)  # it did smooth


@pytest.mark.parametrize("lag", [0, 1, 3])
def test_a_whole_trajectory_is_smoothed_over_the_frames_within_the_lag_cut_at_its_ends(lag):
    """maghand.classical.smoothing.smooth_trajectory (the refined estimator's smooth_poses): every frame's value
    the polyfit over the frames within ``lag`` of it, the window cut at the first and last frames."""
    from maghand.classical.smoothing import smooth_trajectory

    rng = np.random.default_rng(10 + lag)
    poses = np.zeros((N, 32))
    poses[:, 6] = 1.0
    xs = 0.002 * np.arange(N) ** 1.5 + rng.normal(0, 1e-4, N)
    poses[:, 0], poses[:, 20] = xs, 100 * xs
    out = smooth_trajectory(poses, lag)
    expected = polyfit_lag(xs, np.ones(N, bool), lag)
    np.testing.assert_allclose(out[:, 0], expected, atol=1e-12)
    np.testing.assert_allclose(out[:, 20], 100 * expected, atol=1e-10)
    np.testing.assert_allclose(out[:, 3:7], poses[:, 3:7], atol=1e-12)


# -- LSL time stamps ---------------------------------------------------------------------------------------------

LSL_MINUS_MONOTONIC_S = 1000.0


class FakeOutlet:
    opened: list[FakeOutlet] = []

    def __init__(self, info: Any, chunk_size: int = 1, max_buffered: int = 360) -> None:
        self.info = info
        self.pushed: list[tuple[list[float], float]] = []
        FakeOutlet.opened.append(self)

    def push_sample(self, sample: list[float], stamp: float) -> None:
        self.pushed.append((sample, stamp))


def fake_pylsl() -> types.ModuleType:
    """pylsl without liblsl: its clock LSL_MINUS_MONOTONIC_S ahead of time.monotonic, outlets that keep what
    they are given, StreamInfo's arguments kept."""
    from unittest import mock

    module = types.ModuleType("pylsl")
    module.local_clock = lambda: time.monotonic() + LSL_MINUS_MONOTONIC_S  # type: ignore[attr-defined]
    module.resolve_byprop = lambda *args, **kwargs: []  # type: ignore[attr-defined]
    module.cf_float32 = 1  # type: ignore[attr-defined]
    module.StreamInfo = mock.MagicMock(name="StreamInfo")  # type: ignore[attr-defined]
    module.StreamOutlet = FakeOutlet  # type: ignore[attr-defined]
    return module


@pytest.fixture
def outlet(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylsl", fake_pylsl())
    monkeypatch.setattr(lsl, "configure_liblsl", lambda scope: None)
    monkeypatch.setattr(lsl.time, "sleep", lambda s: None)
    monkeypatch.setattr(FakeOutlet, "opened", [])
    return lsl.PoseOutlet("test", ["right"])


def pushed() -> list[tuple[list[float], float]]:
    """What the one outlet opened was given: (sample, stamp) each."""
    (only,) = FakeOutlet.opened
    return only.pushed


def lsl_record(device_us: int) -> dict:
    return {
        "valid": True,
        "residual": 1.5,
        "device_time_us": device_us,
        "palm_position": [0.01, 0.02, 0.1],
        "palm_quaternion": [0.0, 0.0, 0.0, 1.0],
        "finger_angles": [5.0] * 25,
    }


def test_lsl_stamps_are_device_times_plus_the_fastest_offset_on_the_lsl_clock(outlet):
    """Frames stamped by the device every 1/120 s (in us) arrive 50 s later on the monotonic clock plus a delay
    of 1 to 5 ms (exactly 1 ms for every fourth): each sample's stamp is its device time + 50.001 s + the LSL
    clock's 1000 s lead; the outlet opens after RATE_FRAMES frames at the device's nominal 120 Hz."""
    device_us = np.round(2.0e6 + np.arange(80) * 1e6 / 120).astype(np.int64)
    delays = np.where(np.arange(80) % 4 == 0, 0.001, np.random.default_rng(0).uniform(0.002, 0.005, 80))
    for us, delay in zip(device_us, delays):
        outlet.emit([lsl_record(int(us))], None, us * 1e-6 + 50.0 + delay, int(us))
    outlet.close()
    assert outlet.pylsl.StreamInfo.call_args.args[3] == 120.0  # the nominal rate, 1/s
    stamps = np.array([stamp for _, stamp in pushed()])
    assert len(stamps) == 80
    expected = device_us * 1e-6 + 50.001 + LSL_MINUS_MONOTONIC_S
    np.testing.assert_allclose(stamps, expected, atol=1e-4)  # the first ones too (sent when the outlet opens)
    sample = pushed()[0][0]
    assert len(sample) == 34 and sample[:3] == [0.01, 0.02, 0.1] and sample[32:] == [1.0, 1.5]


def test_a_lagged_record_is_stamped_with_its_own_frames_time_not_the_newest(outlet):
    """With --lag the records that leave are older than the frame that just arrived: each sample's stamp is its
    own record's device time mapped, 3 frames (25 ms) before the newest's."""
    device_us = np.round(np.arange(70) * 1e6 / 120).astype(np.int64)
    for k, us in enumerate(device_us):
        records = [lsl_record(int(device_us[k - 3]))] if k >= 3 else []
        if records:
            outlet.emit(records, None, us * 1e-6 + 7.0, int(us))
        else:
            outlet.clock.map(us * 1e-6, us * 1e-6 + 7.0)
    outlet.close()
    stamps = np.array([stamp for _, stamp in pushed()])
    np.testing.assert_allclose(stamps, device_us[:-3] * 1e-6 + 7.0 + LSL_MINUS_MONOTONIC_S, atol=1e-4)


def test_a_session_shorter_than_the_rate_frames_is_sent_at_close(outlet):
    for k in range(5):
        outlet.emit([lsl_record(k * 10_000)], None, k * 0.01 + 1.0, k * 10_000)
    assert outlet.outlet is None  # still learning the rate
    outlet.close()
    assert outlet.pylsl.StreamInfo.call_args.args[3] == 100.0
    np.testing.assert_allclose(
        [stamp for _, stamp in pushed()], np.arange(5) * 0.01 + 1.0 + LSL_MINUS_MONOTONIC_S, atol=1e-4
    )


def test_the_outlet_opens_at_the_rate_frames_th_frame_and_then_sends_each_frame_as_it_comes(outlet):
    """Frames every 1/50 s: the first RATE_FRAMES - 1 are held (the rate is not known yet), the RATE_FRAMES-th
    opens the outlet at 50 Hz and all of them leave; every later frame leaves at once, before close."""
    for k in range(lsl.RATE_FRAMES - 1):
        outlet.emit([lsl_record(k * 20_000)], None, k * 0.02 + 1.0, k * 20_000)
    assert outlet.outlet is None and FakeOutlet.opened == []
    k = lsl.RATE_FRAMES - 1
    outlet.emit([lsl_record(k * 20_000)], None, k * 0.02 + 1.0, k * 20_000)
    assert outlet.outlet is not None and len(pushed()) == lsl.RATE_FRAMES
    assert outlet.pylsl.StreamInfo.call_args.args[3] == 50.0
    for k in range(lsl.RATE_FRAMES, lsl.RATE_FRAMES + 3):
        outlet.emit([lsl_record(k * 20_000)], None, k * 0.02 + 1.0, k * 20_000)
        assert len(pushed()) == k + 1  # sent with its frame, not kept for close


def test_the_nominal_rate_counts_a_repeated_time_once_and_skips_a_time_that_is_not_finite():
    """60 Hz frames, ten of them given twice (a frame resent) and one NaN: the median period over distinct
    finite times is 1/60 s still. Counted twice, the repeats' pairs would pull the median of the pair periods
    down (a zero step over one frame) and read a higher rate."""
    times = list(np.arange(32) / 60.0)
    repeated = sorted(times + times[:10])
    assert lsl.nominal_rate_hz(repeated) == 60.0
    assert lsl.nominal_rate_hz(times[:16] + [float("nan")] + times[16:]) == 60.0
    assert lsl.nominal_rate_hz([float("nan"), 2.0]) == 0.0  # one finite time: no rate


def test_channel_labels_carry_the_side_only_with_two_hands():
    one, two = lsl.channel_descriptions(["right"]), lsl.channel_descriptions(["left", "right"])
    assert len(one) == 34 and len(two) == 68
    assert one[0] == {"label": "palm_x", "marker": "right_hand", "type": "PositionX", "unit": "meters"}
    assert one[6]["type"] == "OrientationD" and one[7]["type"] == "JointAngle" and one[7]["unit"] == "degrees"
    assert [c["label"] for c in one[32:]] == ["valid", "residual"] and one[32]["type"] == "Valid"
    assert [c["label"] for c in two[:1] + two[34:35]] == ["left_palm_x", "right_palm_x"]
    assert two[33]["label"] == "left_residual" and two[67]["marker"] == "right_hand"


def test_a_sample_gives_nan_for_what_a_record_lacks_and_each_hand_in_order():
    """Two hands: the first valid with a residual, the second invalid with no pose and no residual: 34 values
    each, the missing ones NaN (not 0, a value a consumer would take for a pose), valid 1 then 0."""
    first = lsl_record(0)
    second = {"valid": False, "residual": None, "device_time_us": 0}
    second.update(palm_position=None, palm_quaternion=None, finger_angles=[None] * 25)
    sample = np.array(lsl.sample_of([first, second]))
    assert sample.shape == (68,)
    np.testing.assert_array_equal(sample[:32], [0.01, 0.02, 0.1, 0.0, 0.0, 0.0, 1.0] + [5.0] * 25)
    assert sample[32] == 1.0 and sample[33] == 1.5
    assert np.all(np.isnan(sample[34:66])) and sample[66] == 0.0 and np.isnan(sample[67])


def test_a_session_without_frames_opens_no_outlet_and_two_frames_give_a_rate(outlet):
    """close() after no frame at all: nothing to send, so no stream is announced (a consumer would see an empty
    stream of rate 0). Two frames 1/90 s apart are enough to tell the rate: 90 Hz."""
    outlet.close()
    assert FakeOutlet.opened == [] and not outlet.pylsl.StreamInfo.called
    assert lsl.nominal_rate_hz([5.0, 5.0 + 1 / 90]) == 90.0


# -- device-clock rates (maghand.io.timeline) --------------------------------------------------------------------


def timeline_of(host_s: np.ndarray, device_s: np.ndarray | None = None, sequence: np.ndarray | None = None) -> Any:
    from types import SimpleNamespace

    from maghand.io.timeline import timeline

    extras = {} if device_s is None else {"device_time_s": device_s}
    if sequence is not None:
        extras["sequence"] = sequence
    return timeline(SimpleNamespace(time=host_s, extras=extras, n_frames=len(host_s)))


def test_device_times_start_at_the_hosts_first_time_and_step_as_the_device_does():
    """Times: the host's first time plus the device's steps since its first frame (not the device's own origin,
    not the host's steps); the period the device's median step; a counter's gap two empty slots."""
    host = 100.0 + np.cumsum(np.r_[0, np.random.default_rng(1).uniform(0.001, 0.02, 9)])  # bursty arrivals
    device = 5.0 + np.r_[0:4, 6:12] / 120.0
    frames = timeline_of(host, device, (np.r_[0:4, 6:12] + 2**32 - 3) % 2**32)  # the counter wraps at frame 3
    np.testing.assert_allclose(frames.times_s, 100.0 + np.r_[0:4, 6:12] / 120.0, atol=1e-12)
    assert frames.source == "device" and frames.period_s == pytest.approx(1 / 120.0, abs=1e-12)
    assert list(frames.slots) == [0, 1, 2, 3, 6, 7, 8, 9, 10, 11] and frames.n_slots == 12
    assert frames.duration_s == pytest.approx(12 / 120.0)
    placed = frames.on_grid(np.arange(10.0), np.nan)
    assert np.isnan(placed[4:6]).all() and placed[6] == 4.0 and placed[-1] == 9.0


def test_host_times_give_the_mean_step_and_a_repeated_counter_falls_back_to_the_stamps():
    host = np.r_[0.0, 0.001, 0.002, 0.1, 0.101, 0.3]
    frames = timeline_of(host)
    assert frames.source == "host" and frames.period_s == pytest.approx(0.3 / 5) and frames.n_slots == 6
    device = np.r_[0:3, 4:7] / 50.0
    repeated = timeline_of(host, device, np.array([0, 1, 2, 2, 3, 4]))  # a restarted counter: the stamps' grid
    assert list(repeated.slots) == [0, 1, 2, 4, 5, 6] and repeated.period_s == pytest.approx(0.02)
    with pytest.raises(ValueError, match="fewer than two frames"):
        timeline_of(np.array([1.0]))


def test_a_clock_whose_median_step_drifts_from_its_span_takes_the_span():
    """12 steps of 10 ms but three of 12.33 ms (late stamps, one slot each): the median (10 ms) would put the last
    slot 0.7 frames from the span's end, beyond half a frame: the period is the span over the slots; three of
    11.33 ms (0.4 frames) keep the median."""
    from maghand.io.timeline import device_period

    slots = np.arange(13)
    for late, drifts in ((0.01 + 0.007 / 3, True), (0.01 + 0.004 / 3, False)):
        device = np.r_[0.0, np.cumsum(np.r_[np.full(9, 0.010), np.full(3, late)])]
        assert device_period(device, slots) == pytest.approx(device[-1] / 12 if drifts else 0.010, abs=1e-12)


def test_the_median_step_is_taken_over_consecutive_slots_only():
    """Most frames lost one in two (steps of 20 ms over two slots), the last three consecutive (10 ms, the last
    stamped 3 ms late): the period is 10 ms, the median of the one-slot steps, not 20 ms or the span's 10.23."""
    from maghand.io.timeline import device_period

    slots = np.r_[0:10:2, 10:14]
    device = slots * 0.010 + np.r_[np.zeros(8), 0.003]
    assert device_period(device, slots) == pytest.approx(0.010, abs=1e-12)


# -- the recorder's stream clock (maghand.io.clock.StreamClock) ----------------------------------------------------


def test_the_hold_ends_at_hold_s_after_the_first_arrival_and_a_stream_that_stops_inside_it_is_released():
    """Arrivals 1/32 s apart, 1 s after the device times (binary-exact): held until an arrival hold_s (2/32 s)
    after the first, that one included, then each as it arrives; a stream that stops inside the hold gets its
    samples from release()."""
    from maghand.io.clock import StreamClock

    clock: StreamClock[int] = StreamClock(hold_s=2 / 32)
    out = [clock.push(k / 32, 1.0 + k / 32, k) for k in range(5)]
    assert [len(o) for o in out] == [0, 0, 3, 1, 1]
    np.testing.assert_allclose([t for o in out for t, _ in o], 1.0 + np.arange(5) / 32, atol=1e-12)
    short: StreamClock[int] = StreamClock(hold_s=1.0)
    assert short.push(0.0, 5.0, 0) == [] and short.push(0.01, 5.01, 1) == []
    np.testing.assert_allclose([t for t, _ in short.release()], [5.0, 5.01], atol=1e-12)
    assert short.push(0.02, 5.02, 2) == [(pytest.approx(5.02, abs=1e-12), 2)]  # after the hold: as it arrives


def test_a_mapped_time_that_would_repeat_is_nudged_by_one_microsecond():
    from maghand.io.streaming import StrictlyIncreasing

    increasing = StrictlyIncreasing()
    assert [increasing(t) for t in (1.0, 1.0, 0.5, 2.0)] == [1.0, pytest.approx(1.000001), pytest.approx(1.000002), 2.0]


def test_a_device_clock_jump_is_a_change_beyond_jump_s_not_at_it():
    """Arrivals 5 s after the device (binary-exact times): a sample 1 s later than that (jump_s) is a late
    arrival, the minimum stays; one a microsecond beyond re-anchors the mapping at once, counted."""
    from maghand.io.clock import DeviceClock

    clock = DeviceClock(jump_s=1.0)
    assert clock.map(0.5, 5.5) == 5.5
    assert clock.map(1.0, 7.0) == 6.0 and clock.jumps == 0  # 1 s late: mapped on the 5 s offset
    clock = DeviceClock(jump_s=1.0)
    assert clock.map(0.5, 5.5) == 5.5
    assert clock.map(1.0, 7.000001) == pytest.approx(7.000001, abs=1e-9) and clock.jumps == 1  # its own lag
    assert clock.offset_s == pytest.approx(6.000001, abs=1e-9)


def test_a_backlog_grown_beyond_jump_s_one_sample_at_a_time_is_no_jump():
    """The same lag beyond jump_s reached by a microsecond more than the previous sample's (a receiver falling
    behind) is no jump: the mapping stays on the 5 s offset."""
    from maghand.io.clock import DeviceClock

    clock = DeviceClock(jump_s=1.0)
    clock.map(0.5, 5.5)
    assert clock.map(1.0, 7.0) == 6.0
    assert clock.map(1.5, 7.500001) == pytest.approx(6.5, abs=1e-9) and clock.jumps == 0


def test_two_frames_are_enough_for_the_devices_clock_and_one_is_no_rate():
    """Two frames with device times 10 ms apart (the host's 0.5 s apart): the device's period and times, on the
    host's first time; one frame has no rate on either clock."""
    frames = timeline_of(np.array([2.0, 2.5]), np.array([7.0, 7.01]))
    assert frames.source == "device" and frames.period_s == pytest.approx(0.01, abs=1e-12)
    np.testing.assert_allclose(frames.times_s, [2.0, 2.01], atol=1e-12)
    assert list(frames.slots) == [0, 1] and frames.duration_s == pytest.approx(0.02)
    with pytest.raises(ValueError, match="fewer than two frames"):
        timeline_of(np.array([2.0]), np.array([7.0]))


def test_a_repeated_device_stamp_falls_back_to_the_hosts_times():
    """Device stamps that repeat once (not strictly increasing: a device that restarted at the same count, or a
    stuck clock) are not the device's clock: host times, their mean step, one slot per frame."""
    host = np.arange(6) * 0.02
    frames = timeline_of(host, np.r_[0.0, 0.01, 0.02, 0.02, 0.03, 0.04])
    assert frames.source == "host" and frames.period_s == pytest.approx(0.02) and list(frames.slots) == list(range(6))
    steady = timeline_of(host, np.r_[0.0, 0.01, 0.02, 0.0201, 0.03, 0.04])  # just increasing: the device's
    assert steady.source == "device"


def test_stamps_two_of_which_round_to_one_slot_give_one_slot_per_frame():
    """Stamps 0, 10, 20, 24, 40, 50 ms and no counter: the median step (10 ms) puts 20 and 24 ms in one slot, so
    the stamps are no grid and each frame has its own slot (none overwritten on the grid); the period is still the
    median of those consecutive steps, 10 ms."""
    device = np.r_[0.0, 0.010, 0.020, 0.024, 0.040, 0.050]
    frames = timeline_of(np.arange(6) * 0.02, device)
    assert frames.source == "device" and list(frames.slots) == [0, 1, 2, 3, 4, 5]
    assert frames.period_s == pytest.approx(0.010, abs=1e-12)
    np.testing.assert_array_equal(frames.on_grid(np.arange(6.0), np.nan), np.arange(6.0))


# -- a recording's chunks assembled (maghand.live.chunked.ChunkedJob, a stand-in for the estimator) -------------


class Done:
    def __init__(self, value: Any) -> None:
        self.value = value

    def result(self) -> Any:
        return self.value


def chunk_pose(k: np.ndarray, first: int) -> np.ndarray:
    """Frame k's pose as a chunk estimated from frame ``first`` gives it: palm x k mm and every finger angle k/10
    degrees, plus the chunk's own offset (first x 1 um of palm, first x 0.01 degrees of finger): two chunks'
    estimates of a frame differ by their firsts' difference times those."""
    pose = np.zeros((len(k), 32))
    pose[:, 6] = 1.0
    pose[:, 0] = 0.001 * k + 1e-6 * first
    pose[:, 7:] = (0.1 * k + 0.01 * first)[:, None]
    return pose


def fake_submit(calls: list, carried: Any = None):
    """``submit`` of an executor that runs nothing: decide_hand gives ``carried``; estimate_span gives frames
    [start, stop) as :func:`chunk_pose` with the span's first frame; every call's arguments kept."""

    def submit(fn, *args):
        calls.append((fn.__name__, args))
        if fn is chunked.decide_hand:
            return Done(carried)
        _, _, first, start, stop, _, records, *_ = args
        k = np.arange(start, stop)
        return Done(
            {
                "pose": chunk_pose(k, first),
                "valid": k % 7 != 3,
                "residual": k * 1.0,
                "position_std_m": k * 1e-5,
                "records": [{"seq": int(j)} for j in k] if records else [],
                "hand": "right",
            }
        )

    return submit


@pytest.mark.parametrize("lag", [0, 30])
def test_a_chunked_job_estimates_each_chunk_past_its_end_and_keeps_its_own_frames(lag):
    """250 frames in chunks of 100, warm-up 10, seam SEAM_FRAMES (24) or the lag where longer (30): each chunk is
    estimated from max(warm-up, lag) before it to max(seam, lag) past it (the last to the end); the output is each
    frame once, from its own chunk; the seams are the chunks' largest differences on the frames past each end (the
    last two chunks' firsts 100 apart: 100 um of palm and 1 degree of finger), palm and fingers each their own."""
    calls: list = []
    job = chunked.ChunkedJob(fake_submit(calls), None, "r.h5", 250, chunk_frames=100, warmup=10, lag=lag)  # type: ignore[arg-type]
    out = job.assemble()
    spans = [args[2:5] for name, args in calls if name == "estimate_span"]
    before, after = max(10, lag), max(chunked.SEAM_FRAMES, lag)
    assert spans == [(0, 0, 100 + after), (100 - before, 100, 200 + after), (200 - before, 200, 250)]
    assert [args[7] for name, args in calls if name == "estimate_span"] == [lag] * 3
    assert [args[8] for name, args in calls if name == "estimate_span"] == [False] * 3  # as the adapter
    k = np.arange(250)
    firsts = np.repeat([0, 100 - before, 200 - before], [100, 100, 50])
    assert len(out["pose"]) == 250 and len(out["records"]) == 250 and [r["seq"] for r in out["records"]] == list(k)
    np.testing.assert_allclose(out["pose"], chunk_pose(k, firsts), atol=1e-15)
    np.testing.assert_array_equal(out["valid"], k % 7 != 3)
    np.testing.assert_array_equal(out["residual"], k * 1.0)
    assert out["chunks"] == 3 and out["hand"] == "right"
    # the largest seam: chunk 2 against chunk 1, their firsts 100 apart (chunk 1 against chunk 0: 100 - warm-up)
    assert out["seam_position_m"] == pytest.approx(1e-6 * 100, abs=1e-12)
    assert out["seam_angle_deg"] == pytest.approx(0.01 * 100, abs=1e-9)


def test_a_one_chunk_recording_has_no_seam_and_later_chunks_get_the_starts_choice():
    """A recording no longer than a chunk: one span, no choice asked, no seam. Longer: the choice goes to every
    later chunk, and a warm-up that would start before the size settled (frame 170 here: the third chunk's warm-up
    from 150, its own frames from 200) starts at frame 0; one from 250 where it is."""
    calls: list = []
    out = chunked.ChunkedJob(fake_submit(calls), None, "r.h5", 100, chunk_frames=100, warmup=10).assemble()  # type: ignore[arg-type]
    assert [name for name, _ in calls] == ["estimate_span"] and out["chunks"] == 1
    assert out["seam_position_m"] == 0.0 and out["seam_angle_deg"] == 0.0 and len(out["pose"]) == 100
    carried = chunked.Carried("left", 1.1, 5, settled_at=170)
    calls = []
    chunked.ChunkedJob(fake_submit(calls, carried), None, "r.h5", 400, chunk_frames=100, warmup=50).assemble()  # type: ignore[arg-type]
    spans = [args for name, args in calls if name == "estimate_span"]
    assert [(a[2], a[3], a[5]) for a in spans] == [
        (0, 0, None),
        (0, 100, carried),
        (0, 200, carried),
        (250, 300, carried),
    ]


#: A stand-in's spec: the submit of fake_submit never builds an estimator.
NO_SPEC: Any = None


def test_in_hindsight_the_choice_comes_first_and_every_chunk_is_that_hand_from_its_own_warm_up():
    """``hindsight``: the choice asked first (taken as it stands at a short recording's end: final=True), then every
    chunk, the first too, given it and estimated from its own warm-up (none reaches back to frame 0 for a size still
    refined: there is no refining). One chunk asks the choice too; no choice (the hand given): the chunks as they are."""
    carried = chunked.Carried("left", 1.1, 0, settled_at=170)
    for n, expected in (
        (400, [(0, 0, carried), (50, 100, carried), (150, 200, carried), (250, 300, carried)]),
        (100, [(0, 0, carried)]),
    ):
        calls: list = []
        job = chunked.ChunkedJob(
            fake_submit(calls, carried), NO_SPEC, "r.h5", n, chunk_frames=100, warmup=50, hindsight=True
        )
        assert [name for name, _ in calls] == ["decide_hand"] and calls[0][1][2:] == (n, True)  # nothing before it
        job.assemble()
        spans = [args for name, args in calls if name == "estimate_span"]
        assert [(a[2], a[3], a[5]) for a in spans] == expected and all(a[8] is True for a in spans)
        # backward from warm-up frames past each chunk's end (SEAM_FRAMES past its own), the last from the end
        ends = [min(a[3] + 100 + chunked.SEAM_FRAMES, n) for a in spans]
        assert [a[9:] for a in spans] == [(min(end + 50, n), n) for end in ends]
    calls = []
    chunked.ChunkedJob(
        fake_submit(calls, None), NO_SPEC, "r.h5", 250, chunk_frames=100, warmup=50, hindsight=True
    ).assemble()
    assert [(a[2], a[5]) for name, a in calls if name == "estimate_span"] == [(0, None), (50, None), (150, None)]


# -- what a worker builds and carries (maghand.live.chunked, a stand-in for the LiveEstimator) --------------------


class FakeLive(Recorder):
    """A LiveEstimator stand-in: the keyword arguments it was built with, one hand whose trackers hold a count
    (``refined.state``, ``consistency.state``) and whose window counts its resets; frames as :class:`Recorder`."""

    def __init__(self, models: dict, **kwargs: Any) -> None:
        super().__init__()
        self.models, self.kwargs = models, kwargs
        window = types.SimpleNamespace(resets=0)
        window.reset = lambda: setattr(window, "resets", window.resets + 1)
        refined = types.SimpleNamespace(state=0, frame_count=0)
        self.hands = [types.SimpleNamespace(refined=refined, consistency=types.SimpleNamespace(state=0), window=window)]


@pytest.fixture
def fake_live(monkeypatch):
    monkeypatch.setattr(chunked, "LiveEstimator", FakeLive)
    monkeypatch.setattr(chunked._BUILT, "cache", {}, raising=False)


def test_the_spec_builds_the_estimator_it_names_and_a_chunk_its_carried_side_and_size(fake_live, tmp_path):
    """Every option of the spec reaches the estimator; the start's side and size, where carried, replace the
    spec's; without them the spec's own."""
    from maghand.live.settings import FieldCheck

    check = FieldCheck()
    spec = chunked.EstimatorSpec(tmp_path / "m", "auto", True, tmp_path / "d.json", "numpy", "net", True, 1.05, check)
    live = spec.build()
    assert live.models == {"auto": tmp_path / "m"}
    assert live.kwargs == {
        "trust_model": True,
        "device": tmp_path / "d.json",
        "runtime": "numpy",
        "estimator": "net",
        "free_gains": True,
        "hand_scale": 1.05,
        "field_check": check,
    }
    carried = spec.build("left", 1.2)
    assert carried.models == {"left": tmp_path / "m"} and carried.kwargs["hand_scale"] == 1.2


def test_each_chunk_gets_its_sides_estimator_with_every_tracker_as_new(fake_live, tmp_path):
    """One estimator per (spec, carried side and size), built once; each chunk's trackers are copies of the
    pristine ones (what an earlier chunk did to them is gone) and its window reset."""
    spec = chunked.EstimatorSpec(tmp_path / "m")
    first = chunked._worker_estimator(spec, None)
    first.hands[0].refined.state = 5  # a chunk ran on it
    first.hands[0].consistency.state = 3
    again = chunked._worker_estimator(spec, None)
    assert again is first and again.hands[0].refined.state == 0 and again.hands[0].consistency.state == 0
    assert again.hands[0].window.resets == 2
    left = chunked._worker_estimator(spec, chunked.Carried("left", 1.1, 0))
    assert left is not first and left.models == {"left": tmp_path / "m"} and left.kwargs["hand_scale"] == 1.1


def test_a_later_chunk_starts_the_frame_counter_at_its_first_frame_plus_the_starts_phase(fake_live, tmp_path):
    """A one-side refined estimator (no hypotheses) given frames from 3 of a recording: its counter is set to 3 +
    the carried phase (7), as the sequential pass's would be at frame 3; the frames before ``start`` (5) are
    estimated and dropped. A span from the recording's start leaves the counter alone."""
    path = save(small_recording(), tmp_path / "r.h5")
    spec = chunked.EstimatorSpec(tmp_path / "m")
    live = chunked._worker_estimator(spec, chunked.Carried("right", 1.0, 7))
    out = chunked.estimate_span(spec, path, 3, 5, 9, chunked.Carried("right", 1.0, 7), records=True)
    assert live.hands[0].refined.frame_count == 10
    assert [seq for seq, _ in live.calls] == list(range(7 + 3, 7 + 9)) and len(out["pose"]) == 4
    plain = chunked._worker_estimator(spec, None)  # the estimator (cached) a span without a choice runs on
    assert chunked.estimate_span(spec, path, 4, 5, 9, None)["pose"].shape == (4, 32)
    assert plain.hands[0].refined.frame_count == 4  # no phase carried: the frame index
    chunked.estimate_span(spec, path, 0, 0, 4, None)
    assert plain.hands[0].refined.frame_count == 0  # from the start: as built


def test_the_starts_choice_carries_the_counters_phase_and_the_frame_it_settled_at(monkeypatch, tmp_path):
    """A size-choosing estimator whose counter stood at 100 before the recording's first frame and that settles
    after its 5th frame: the phase carried is 100 (counter minus frames seen), settled from frame 5, with its side
    and size; one that never settles in the frames read chooses nothing."""
    path = save(small_recording(), tmp_path / "r.h5")
    hypothesis = types.SimpleNamespace(frame_count=100)
    refined = types.SimpleNamespace(
        side="left", scale=1.07, hypotheses={("left", 1.07): hypothesis}, size_settled=False
    )
    frames = {"seen": 0}

    def estimate_frame(sequence, device_us, volts, arrival_s):
        frames["seen"] += 1
        hypothesis.frame_count += 1
        refined.size_settled = frames["seen"] >= 5
        return [], None, None

    resets = []
    hand = types.SimpleNamespace(refined=refined, reset=lambda: resets.append(frames["seen"]))
    live = types.SimpleNamespace(hands=[hand], estimate_frame=estimate_frame)
    monkeypatch.setattr(chunked, "_worker_estimator", lambda spec, carried: live)
    assert chunked.decide_hand(None, path, N) == chunked.Carried("left", 1.07, 100, 5)  # type: ignore[arg-type]
    assert resets == [0, 5]  # reset before the first frame and after the choice
    refined.size_settled, frames["seen"] = False, -100  # settles only after frame 105: beyond the recording
    assert chunked.decide_hand(None, path, N) is None  # type: ignore[arg-type]
    # final: a choice the recording ends before it settles, taken as it stands (no phase: a pass from frame 0)
    refined.size_settled, frames["seen"] = False, -100
    assert chunked.decide_hand(None, path, N, final=True) == chunked.Carried("left", 1.07, 0, N)  # type: ignore[arg-type]
    refined.size_settled, frames["seen"], refined.scale = False, -100, None  # the size not chosen yet: nothing
    assert chunked.decide_hand(None, path, N, final=True) is None  # type: ignore[arg-type]


# -- the device clock's drift bound and the kernel's time stamps (maghand.io.clock) --------------------------------


def held_envelope(points):
    """A DeviceClock (bucket 0.5 s, 1000 ppm bound) fed ``points`` (device time s, arrival - device time s)."""
    from maghand.io.clock import DeviceClock

    clock = DeviceClock(bucket_s=0.5, min_buckets=4, max_drift=1e-3)
    for d, lag in points:
        clock.map(d, d + lag)
    return clock


@pytest.mark.parametrize(
    "points, slope",
    [
        # rising 5 ms/s overall (a growing backlog), the first two within 400 ppm of each other
        ([(0.0, 0.0), (0.5, 0.0002), (5.0, 0.025), (10.0, 0.05)], 1e-3),
        # falling 5 ms/s (a clock 5000 ppm fast): held at -1000 ppm
        ([(0.0, 0.0), (0.5, -0.0025), (5.0, -0.025), (10.0, -0.05)], -1e-3),
    ],
)
def test_a_drift_beyond_the_bound_is_held_at_it_with_its_sign_below_every_sample(points, slope):
    """The lower envelope of samples drifting 5000 ppm either way: its slope is the bound with the drift's own
    sign, and the line lies below every sample and touches one (the one lowest at that slope)."""
    clock = held_envelope(points)
    assert clock.offset_at(1.0) - clock.offset_at(0.0) == pytest.approx(slope, rel=1e-9)
    above = [lag - clock.offset_at(d) for d, lag in points]
    assert min(above) == pytest.approx(0.0, abs=1e-12) and min(above) >= -1e-12


class Datagrams:
    """A UDP socket stand-in whose ``recvmsg`` gives one datagram with a kernel time stamp ``age_s`` before now
    (CLOCK_REALTIME seconds and nanoseconds, as Linux's SO_TIMESTAMPNS), or with ``ancillary`` as given."""

    def __init__(self, age_s: float | None, ancillary=None):
        self.age_s, self.ancillary = age_s, ancillary

    def recvmsg(self, bufsize, ancbufsize):
        import socket
        import struct

        from maghand.io.clock import SO_TIMESTAMPNS

        ancillary = self.ancillary
        if ancillary is None:
            stamp = time.time() - self.age_s
            seconds = int(stamp)
            payload = struct.pack("qq", seconds, int((stamp - seconds) * 1e9))
            ancillary = [(socket.SOL_SOCKET, SO_TIMESTAMPNS, payload)]
        return b"frame", ancillary, 0, ("127.0.0.1", 1511)

    def setsockopt(self, *args):
        pass


def test_a_datagrams_age_is_now_less_its_kernel_stamp_and_zero_without_one():
    from maghand.io.clock import recv_with_age

    start = time.time()
    data, addr, age = recv_with_age(Datagrams(0.4))
    assert data == b"frame" and addr == ("127.0.0.1", 1511)
    assert 0.4 - 1e-6 <= age <= 0.4 + (time.time() - start) + 1e-6
    assert recv_with_age(Datagrams(None, ancillary=[]))[2] == 0.0
    assert recv_with_age(Datagrams(-5.0))[2] == 0.0  # a stamp ahead of now (a clock step): no negative age


def test_the_natnet_socket_wrapper_stamps_the_read_time_less_the_age_on_its_clock():
    """Read at 100 s on the recorder's clock, 0.25 s after the kernel stamped it: arrived at 99.75 s (the age
    subtracted; added, every OptiTrack sample would be stamped twice its age late); each read is counted in one
    order over all wrapped sockets."""
    from maghand.io.clock import KernelStampedSocket

    first = KernelStampedSocket(Datagrams(0.25), clock=lambda: 100.0)
    second = KernelStampedSocket(Datagrams(0.0), clock=lambda: 50.0)
    assert first.recvfrom(65536) == (b"frame", ("127.0.0.1", 1511))
    assert 99.75 - 0.02 < first.last_arrival <= 99.75 + 1e-6
    second.recvfrom(65536)
    assert 50.0 - 0.02 < second.last_arrival <= 50.0 and second.read_count > first.read_count


def test_the_clock_uncertainty_is_how_far_the_two_fastest_samples_hold_the_envelope():
    """Six buckets 10 ms late but two 1 ms late: the envelope rests on those two (1 ms); without them it would be
    at 10 ms, so the newest sample's mapping is uncertain by 9 ms. On an exact line it is 0; before min_buckets
    buckets there is none."""
    from maghand.io.clock import DeviceClock

    lags = [0.010, 0.010, 0.001, 0.001, 0.010, 0.010]
    clock = DeviceClock(bucket_s=0.5, min_buckets=4)
    for k, lag in enumerate(lags):
        clock.map(0.25 + k, 0.25 + k + lag)
        if k < 3:
            assert clock.uncertainty_s is None
    assert clock.offset_s == pytest.approx(0.001, abs=1e-12)
    assert clock.uncertainty_s == pytest.approx(0.009, abs=1e-12)
    line = DeviceClock(bucket_s=0.5, min_buckets=4)
    for k in range(6):
        line.map(0.25 + k, 0.25 + k + 0.002 + 1e-4 * k)  # a drift of 100 ppm, every sample on it
    assert line.uncertainty_s == pytest.approx(0.0, abs=1e-12)
    assert line.offset_at(10.25) == pytest.approx(0.002 + 1e-3, abs=1e-12)


def test_the_round_trip_offset_forgets_exchanges_beyond_the_last_keep():
    """The fastest exchange (offset 5 s, 0.2 ms round trip) is used only while it is among the last ``keep``."""
    from maghand.io.clock import HostClock, RoundTripOffset

    est = RoundTripOffset(keep=2)
    est.add(0.0, 5.0001, 0.0002)
    est.add(1.0, 6.002, 1.002)  # offset 5.001 s, 2 ms round trip
    assert est.offset_s == pytest.approx(5.0, abs=1e-12) and est.uncertainty_s == pytest.approx(1e-4)
    est.add(2.0, 7.003, 2.004)  # offset 5.001 s, 4 ms: the fastest has gone
    assert est.offset_s == pytest.approx(5.001, abs=1e-12) and est.uncertainty_s == pytest.approx(1e-3)
    before = time.monotonic()
    shifted = HostClock(offset_s=-86400.0).now()
    assert before - 86400.0 <= shifted <= time.monotonic() - 86400.0


# -- the LSL outlet's close, its counts, a record without fingers (issue 39: mutmut of maghand.live.lsl) ------------


def test_close_sends_what_is_held_waits_200_ms_once_for_the_inlets_and_a_second_close_does_nothing(outlet, monkeypatch):
    """close(): the held frames leave, then one pause of 0.2 s lets connected inlets take the last samples before
    the outlet goes; ``sent`` counts the samples pushed; a second close() sends and waits for nothing."""
    slept: list = []
    monkeypatch.setattr(lsl.time, "sleep", slept.append)
    for k in range(3):
        outlet.emit([lsl_record(k * 10_000)], None, k * 0.01 + 1.0, k * 10_000)
    outlet.close()
    assert len(pushed()) == 3 and outlet.sent == 3 and slept == [0.2] and outlet.outlet is None
    outlet.close()
    assert len(pushed()) == 3 and outlet.sent == 3 and slept == [0.2]


def test_a_record_without_finger_angles_or_pose_gives_nan_for_each_of_its_values():
    """A record whose pose keys are absent (not even None lists): 3 + 4 + 25 NaN, then valid 0 and NaN residual:
    34 values, the next hand's first value at index 34."""
    sample = lsl.sample_of([{"valid": False}, lsl_record(0)])
    assert len(sample) == 68
    assert np.all(np.isnan(sample[:32])) and sample[32] == 0.0 and np.isnan(sample[33])
    assert sample[34:37] == [0.01, 0.02, 0.1] and sample[66:] == [1.0, 1.5]


def test_remove_if_there_removes_the_configuration_and_a_file_already_gone_is_no_error(tmp_path):
    """The liblsl configuration written for the process is removed at exit; one already removed is fine."""
    path = tmp_path / "maghand-lsl-x.cfg"
    path.write_text("[log]\n")
    lsl.remove_if_there(str(path))
    assert not path.exists()
    lsl.remove_if_there(str(path))  # gone already: no error


def test_the_nominal_rate_is_rounded_to_whole_hz_from_10_hz_up_and_to_0_1_hz_below():
    """Frames 1/60.4 s apart read 60 Hz and 1/10.4 s apart 10 Hz (whole Hz from 10 Hz on); 1/7.53 s apart 7.5 Hz
    (to 0.1 Hz below 10 Hz), 1/9.96 s apart 10.0 Hz either way."""
    for rate, expected in ((60.4, 60.0), (10.4, 10.0), (7.53, 7.5), (9.96, 10.0)):
        assert lsl.nominal_rate_hz(list(np.arange(32) / rate)) == expected, rate


def test_the_offline_estimate_applies_no_lag_unless_asked():
    """estimate_recording(rec, live) with no ``lag``: each pose the estimator's own (not smoothed, not its record's
    rounded one), as the adapter without --lag emits them."""
    xs = 0.003 * np.arange(N) ** 1.5 + np.random.default_rng(4).normal(0, 1e-4, N)
    out = estimate_recording(small_recording(), Recorder(xs))  # type: ignore[arg-type]
    np.testing.assert_array_equal(out["pose"][:, 0], xs)


# -- the LSL outlet's stream description, liblsl's configuration, a name already taken (issue 39) ------------------


class Element:
    """An XML element of a stream description as pylsl builds one: children in order, a value for a leaf."""

    def __init__(self, name: Any) -> None:
        self.name, self.value, self.children = name, None, []

    def append_child(self, name: str) -> Element:
        child = Element(name)
        self.children.append(child)
        return child

    def append_child_value(self, name: str, value: str) -> Element:
        self.append_child(name).value = value
        return self

    def tree(self) -> Any:
        """The element as nested (name, value or children) lists."""
        return [(c.name, c.value if not c.children else c.tree()) for c in self.children]


class Info:
    def __init__(self, *args: Any) -> None:
        self.args, self.root = args, Element("desc")

    def desc(self) -> Element:
        return self.root


class Outlet:
    made: list = []

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        Outlet.made.append((args, kwargs))


@pytest.fixture
def described(monkeypatch):
    """pylsl stood in (StreamInfo keeps its arguments and description, StreamOutlet its arguments); the scope each
    configure_liblsl was given; what resolve_byprop was asked and gives (``found``)."""
    state: dict = {"scopes": [], "asked": [], "found": []}
    module = types.ModuleType("pylsl")
    module.local_clock = lambda: time.monotonic() + LSL_MINUS_MONOTONIC_S  # type: ignore[attr-defined]
    module.cf_float32 = "cf_float32"  # type: ignore[attr-defined]
    module.StreamInfo = Info  # type: ignore[attr-defined]
    module.StreamOutlet = Outlet  # type: ignore[attr-defined]

    def resolve_byprop(*args, **kwargs):
        state["asked"].append((args, kwargs))
        return state["found"]

    module.resolve_byprop = resolve_byprop  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "pylsl", module)
    monkeypatch.setattr(lsl, "configure_liblsl", state["scopes"].append)
    monkeypatch.setattr(Outlet, "made", [])
    return state


def by_hand(prefix: str, side: str) -> list:
    """One hand's 34 channel descriptions, written out: palm position (m), quaternion, 25 angles (degrees), valid,
    residual."""
    kinds = [("PositionX", "meters"), ("PositionY", "meters"), ("PositionZ", "meters")]
    kinds += [(f"Orientation{c}", "normalized") for c in "ABCD"]
    kinds += [("JointAngle", "degrees")] * 25 + [("Valid", "boolean"), ("Residual", "noise variances")]
    labels = ["palm_x", "palm_y", "palm_z", "palm_qx", "palm_qy", "palm_qz", "palm_qw"]
    labels += list(lsl.FINGER_NAMES) + ["valid", "residual"]
    return [
        ("channel", [("label", prefix + label), ("marker", f"{side}_hand"), ("type", kind), ("unit", unit)])
        for label, (kind, unit) in zip(labels, kinds)
    ]


@pytest.mark.parametrize("sides", [["right"], ["left", "right"]])
def test_the_outlet_describes_every_channel_the_acquisition_and_the_hands_after_the_xdf_mocap_conventions(
    described, caplog, sides
):
    """open(rate): a float32 MoCap stream of the outlet's name, 34 channels a hand at ``rate``, source id
    maghand:<source_id>:<name>; desc/channels/channel (label, marker, type, unit) for each, desc/acquisition,
    desc/setup/hands/hand/side in hand order; an outlet sending each sample at once (chunk 1) that buffers 360 s."""
    import logging

    outlet = lsl.PoseOutlet("hands", sides, source_id="dev0")
    with caplog.at_level(logging.INFO, logger="maghand.live.lsl"):
        outlet.open(120.0)
    ((info,), kwargs) = Outlet.made[0]
    assert info.args == ("hands", "MoCap", 34 * len(sides), 120.0, "cf_float32", "maghand:dev0:hands")
    assert kwargs == {"chunk_size": 1, "max_buffered": 360}
    channels = [c for side in sides for c in by_hand(f"{side}_" if len(sides) > 1 else "", side)]
    assert info.root.tree() == [
        ("channels", channels),
        ("acquisition", [("manufacturer", "maghand"), ("model", "IM3D-style magnetic hand tracker")]),
        ("setup", [("hands", [("hand", [("side", side)]) for side in sides])]),
    ]
    assert f"LSL outlet 'hands': {34 * len(sides)} channels at 120 Hz" in caplog.text


def test_channel_descriptions_are_the_xdf_mocap_types_and_units_of_each_value():
    """channel_descriptions(["right"]): the 34 of one hand as written out by hand (no side prefix)."""
    got = [("channel", list(c.items())) for c in lsl.channel_descriptions(["right"])]
    assert got == by_hand("", "right")


def test_an_outlet_discovers_on_this_machine_by_default_with_a_source_id_of_its_name(described):
    """PoseOutlet(name, sides): liblsl configured for the ``machine`` scope (another when given), the source id
    maghand::<name> without a source, the sides kept as a list; no outlet is open and nothing sent yet."""
    outlet = lsl.PoseOutlet("solo", ("right",))
    lsl.PoseOutlet("wide", ["right"], scope="site")
    assert described["scopes"] == ["machine", "site"]
    assert outlet.source_id == "maghand::solo" and outlet.name == "solo" and outlet.sides == ["right"]
    assert outlet.outlet is None and outlet.sent == 0 and outlet.pending == [] and outlet.first_device_times == []


def test_a_name_already_on_the_network_is_warned_of_with_its_source_or_unnamed(described, caplog):
    """warn_if_taken asks liblsl for a stream of the name (at least one, waiting 0.3 s); one found: a warning
    naming it and its source, 'unnamed' for a source id that is empty; none found: no warning."""
    import logging

    with caplog.at_level(logging.WARNING, logger="maghand.live.lsl"):
        lsl.PoseOutlet("free", ["right"])
        assert caplog.text == ""
        described["found"] = [SimpleNamespace(source_id=lambda: "")]
        lsl.PoseOutlet("taken", ["right"])
        assert "an LSL stream named 'taken' is already open (source unnamed)" in caplog.text
        described["found"] = [SimpleNamespace(source_id=lambda: "maghand:x:taken")]
        lsl.PoseOutlet("taken", ["right"])
        assert "(source maghand:x:taken)" in caplog.text and "give --lsl another NAME" in caplog.text
    assert described["asked"][0] == (("name", "free"), {"minimum": 1, "timeout": 0.3})


def test_without_pylsl_the_outlet_is_unavailable_saying_what_it_needs(monkeypatch):
    """No pylsl (or no loadable liblsl): OutputUnavailable naming --lsl and pylsl, not an ImportError."""
    from maghand.io.outputs import OutputUnavailable

    monkeypatch.setitem(sys.modules, "pylsl", None)  # import pylsl raises ImportError
    monkeypatch.setattr(lsl, "configure_liblsl", lambda scope: None)
    with pytest.raises(OutputUnavailable, match="--lsl needs pylsl with liblsl"):
        lsl.PoseOutlet("x", ["right"])


def test_the_outlets_clock_names_itself_in_a_jump_warning(outlet, caplog):
    """The device clock of the outlet says 'LSL device clock jumped' when the device's time jumps (so that the
    log tells it from the adapter's own clock)."""
    import logging

    for k in range(8):
        outlet.clock.map(k * 0.25, k * 0.25 + 5.0)
    with caplog.at_level(logging.WARNING, logger="maghand"):
        outlet.clock.map(2.0, 2.0 + 50.0)
    assert "LSL device clock jumped" in caplog.text


def test_liblsl_is_configured_for_the_scope_in_a_file_of_its_own_removed_at_exit(tmp_path, monkeypatch):
    """configure_liblsl(scope): a maghand-lsl-*.cfg in the temporary folder with ResolveScope = scope and liblsl's
    logging off, named by LSLAPICFG, removed at exit (registered with atexit); a user's own LSLAPICFG is kept and
    nothing written; a scope that is not liblsl's is refused naming it and the ones there are."""
    from maghand.io.outputs import OutputUnavailable

    monkeypatch.delenv("LSLAPICFG", raising=False)
    monkeypatch.setattr(lsl.tempfile, "tempdir", str(tmp_path))
    registered: list = []
    monkeypatch.setattr(lsl.atexit, "register", lambda *args: registered.append(args))
    lsl.configure_liblsl("site")
    (path,) = tmp_path.iterdir()
    assert path.name.startswith("maghand-lsl-") and path.suffix == ".cfg"
    assert path.read_text() == "[multicast]\nResolveScope = site\n[log]\nlevel = -2\n"
    assert lsl.os.environ["LSLAPICFG"] == str(path) and registered == [(lsl.remove_if_there, str(path))]
    own = str(tmp_path / "own.cfg")
    monkeypatch.setenv("LSLAPICFG", own)
    lsl.configure_liblsl("machine")
    assert lsl.os.environ["LSLAPICFG"] == own and len(list(tmp_path.iterdir())) == 1 and len(registered) == 1
    with pytest.raises(OutputUnavailable, match="LSL scope 'planet' is not one of .*'machine'"):
        lsl.configure_liblsl("planet")


# issue 39, mutmut live.chunked (mchunk)


def distinct_volts() -> np.ndarray:
    """N frames of one marker's 32 channels, each value its own (k x 1 mV, k the value's place), float32 as a
    recording stores them."""
    return (1e-3 * np.arange(N * 32).reshape(N, 1, 32)).astype(np.float32)


class Spy(Recorder):
    """A Recorder that keeps each frame's voltages and arrival time and the record it gave; its residual is None on
    frames 0, 3, 6, 9 (else 0.5 k), its position deviation None on frames 0, 4, 8 (else k x 0.1 mm), its hand
    ``left``; its tracking-filter states ``("states of", k)``."""

    def __init__(self) -> None:
        super().__init__(xs=0.01 * np.arange(N), valid=np.arange(N) % 5 != 2)
        self.got: list = []
        self.records: list = []

    def estimate_frame(self, sequence: int, device_time_us: int, volts: np.ndarray, arrival_s: float) -> tuple:
        k = len(self.calls)
        records, pose, gap = super().estimate_frame(sequence, device_time_us, volts, arrival_s)
        records[0].update(
            residual=None if k % 3 == 0 else 0.5 * k,
            position_std_m=None if k % 4 == 0 else 1e-4 * k,
            hand="left",
        )
        self.got.append((volts, arrival_s))
        self.records.append(records[0])
        return records, pose, gap

    def filter_states(self) -> list:
        return [("states of", len(self.calls) - 1)]


def test_run_frames_gives_each_frames_volts_as_float64_and_keeps_each_records_own_values(monkeypatch):
    """Frame k's float32 voltages reach the estimator as float64 (the same values), with an arrival time read
    then; the kept frames (2...) give their records' validity (booleans), residuals and deviations (NaN where the
    record has None), the records themselves (no lag by default) and the last record's hand."""
    live = Spy()
    volts = distinct_volts()
    before = time.monotonic()
    out = chunked.run_frames(live, 7 + np.arange(N), 8333 * np.arange(N), volts, keep_from=2)  # type: ignore[arg-type]
    after = time.monotonic()
    assert live.calls == [(7 + k, 8333 * k) for k in range(N)] and len(live.got) == N
    for k, (given, arrival_s) in enumerate(live.got):
        assert given.dtype == np.float64 and np.array_equal(given, volts[k].astype(np.float64)), k
        assert isinstance(arrival_s, float) and before <= arrival_s <= after
    k = np.arange(2, N)
    assert out["valid"].dtype == bool and out["valid"].tolist() == (k % 5 != 2).tolist()
    assert out["residual"].dtype == np.float64 and out["position_std_m"].dtype == np.float64
    np.testing.assert_array_equal(out["residual"], np.where(k % 3 == 0, np.nan, 0.5 * k))
    np.testing.assert_array_equal(out["position_std_m"], np.where(k % 4 == 0, np.nan, 1e-4 * k))
    assert out["hand"] == "left"
    assert out["records"] == live.records[2:]  # the estimator's own records: no lag_frames, no smoothing


def test_run_frames_gives_the_lag_each_frames_filter_states_and_no_lag_without_records(monkeypatch):
    """With --lag 2 the fixed lag gets every frame's record with that frame's tracking-filter states (the warm-up
    included) and gives the kept frames' records, smoothed where valid; without records (``records=False``) there
    is no lag at all and no record."""
    pushed_states: list = []

    class SpyLag(chunked.FixedLag):
        def push(self, records, states=None):
            pushed_states.append(states)
            return super().push(records, None)  # the Savitzky-Golay lag: the spy's states are labels only

    monkeypatch.setattr(chunked, "FixedLag", SpyLag)
    args = (7 + np.arange(N), 8333 * np.arange(N), distinct_volts())
    assert chunked.run_frames(Spy(), *args, keep_from=2, records=False, lag=2)["records"] == []  # type: ignore[arg-type]
    assert pushed_states == []
    out = chunked.run_frames(Spy(), *args, keep_from=2, lag=2)  # type: ignore[arg-type]
    assert pushed_states == [[("states of", k)] for k in range(N)]
    assert [r["seq"] for r in out["records"]] == list(range(9, 7 + N))
    # runs 3-6 and 8-11 (frames 2 and 7 invalid): each valid frame's window holds 3 or 4 frames, so smoothed
    assert [r["lag_frames"] for r in out["records"]] == [0 if k % 5 == 2 else 2 for k in range(2, N)]


def test_run_frames_of_no_kept_frames_gives_empty_estimates_and_no_hand():
    """Three frames all warm-up, or none at all: empty estimates, no records, hand None (what assemble reads)."""
    for n, keep_from in ((3, 3), (0, 0)):
        out = chunked.run_frames(Recorder(), np.arange(n), np.arange(n), np.zeros((n, 1, 32)), keep_from=keep_from)  # type: ignore[arg-type]
        assert out["pose"].shape == (0, 32) and out["valid"].shape == (0,) and out["records"] == []
        assert out["hand"] is None


def test_the_chunked_reader_gives_int64_counters_and_microseconds_and_names_a_missing_recording(tmp_path):
    """A recording's uint32 frame counter and its device times come back as int64 (sequence, whole us); a path
    with no file is a RecordingError saying there is no such recording file."""
    from maghand.io.recording import RecordingError

    rec = small_recording()
    rec.extras["sequence"] = rec.extras["sequence"].astype(np.uint32)
    sequence, device_us, _ = chunked.read_frames(save(rec, tmp_path / "r.h5"), 2, 5)
    assert sequence.dtype == np.int64 and device_us.dtype == np.int64
    assert sequence.tolist() == [9, 10, 11] and device_us.tolist() == [round((3.0 + k / 120) * 1e6) for k in (2, 3, 4)]
    with pytest.raises(RecordingError, match="gone.h5: no such recording file"):
        chunked.read_frames(tmp_path / "gone.h5", 0, 1)


def test_a_recording_left_open_by_a_writer_that_died_in_swmr_mode_is_read(tmp_path):
    """A streaming recorder killed with its file open (SWMR write, never closed): the plain open refuses the file,
    the chunked reader reads it in SWMR mode (frame index as the counter, the recording's time 2 s + k x 10 ms)."""
    import subprocess

    import h5py

    path = tmp_path / "open.h5"
    writer = (
        "import os, sys, h5py, numpy as np\n"
        "f = h5py.File(sys.argv[1], 'w', libver='latest')\n"
        "f.create_dataset('voltages', data=np.ones((3, 1, 32), np.float32))\n"
        "f.create_dataset('time', data=2.0 + np.arange(3) / 100)\n"
        "f.swmr_mode = True\n"
        "f.flush()\n"
        "os._exit(0)\n"
    )
    subprocess.run([sys.executable, "-c", writer, str(path)], check=True, timeout=60)
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(path, "r")
    sequence, device_us, volts = chunked.read_frames(path, 0, 3)
    assert sequence.tolist() == [0, 1, 2] and device_us.tolist() == [2_000_000, 2_010_000, 2_020_000]
    assert volts.shape == (3, 1, 32)


def test_the_starts_choice_reads_the_first_frames_as_recorded_and_no_more_than_decide_frames(monkeypatch, tmp_path):
    """The choice runs the spec's own estimator (no choice carried) on frames 0... of the recording (frame index
    and the recording's times in us where it has no counter or device times, the voltages as float64): at most
    min(n_frames, DECIDE_FRAMES) frames (6 of 12, then 7 of 12 with DECIDE_FRAMES 20), so a size that settles after
    frame 8 is no choice; read 9 frames it is (phase 40: the counter 48 after 8 frames). A one-side estimator and
    the network alone choose nothing and read nothing."""
    rec = small_recording(device=False, sequence=False)
    rec.voltages = distinct_volts()
    path = save(rec, tmp_path / "bare.h5")
    hypothesis = SimpleNamespace(frame_count=40)
    refined = SimpleNamespace(side="right", scale=0.95, hypotheses={("right", 0.95): hypothesis}, size_settled=False)
    seen: list = []

    def estimate_frame(sequence, device_us, volts, arrival_s):
        seen.append((sequence, device_us, volts, arrival_s))
        hypothesis.frame_count += 1
        refined.size_settled = len(seen) >= 8
        return [], None, None

    live = SimpleNamespace(hands=[SimpleNamespace(refined=refined, reset=lambda: None)], estimate_frame=estimate_frame)
    asked: list = []
    monkeypatch.setattr(chunked, "_worker_estimator", lambda spec, carried: asked.append((spec, carried)) or live)
    monkeypatch.setattr(chunked, "DECIDE_FRAMES", 6)
    before = time.monotonic()
    assert chunked.decide_hand("the spec", path, N) is None  # type: ignore[arg-type]
    assert asked == [("the spec", None)] and len(seen) == 6
    for k, (sequence, device_us, volts, arrival_s) in enumerate(seen):
        assert (sequence, device_us) == (k, round((3.5 + k / 120) * 1e6)), k
        assert volts.dtype == np.float64 and np.array_equal(volts, rec.voltages[k].astype(np.float64)), k
        assert isinstance(arrival_s, float) and before <= arrival_s <= time.monotonic()
    monkeypatch.setattr(chunked, "DECIDE_FRAMES", 20)
    seen.clear()
    assert chunked.decide_hand("the spec", path, 7) is None and len(seen) == 7  # type: ignore[arg-type]
    seen.clear()
    hypothesis.frame_count = 40
    assert chunked.decide_hand("the spec", path, 9) == chunked.Carried("right", 0.95, 40, 8)  # type: ignore[arg-type]
    seen.clear()
    for one in (SimpleNamespace(frame_count=0), None):  # one side and size given; the network alone
        live.hands[0].refined = one
        assert chunked.decide_hand("the spec", path, N) is None and seen == []  # type: ignore[arg-type]


class WorkerLive(FakeLive):
    """A FakeLive for many frames, of 3 markers, that runs in ``numpy``, whose trackers hold lists (changed in
    place by a chunk)."""

    def __init__(self, models: dict, **kwargs: Any) -> None:
        super().__init__(models, **kwargs)
        self.xs, self.valid = np.zeros(100), np.ones(100, bool)
        self.n_markers = 3
        self.hands[0].runtime = SimpleNamespace(name="numpy")
        self.hands[0].refined.seen = []
        self.hands[0].consistency.seen = []


class NetworkLive(WorkerLive):
    """The network alone: no refined estimator."""

    def __init__(self, models: dict, **kwargs: Any) -> None:
        super().__init__(models, **kwargs)
        self.hands[0].refined = None


class ChoosingLive(WorkerLive):
    """A refined estimator that chooses the side and size itself (it has hypotheses)."""

    def __init__(self, models: dict, **kwargs: Any) -> None:
        super().__init__(models, **kwargs)
        self.hands[0].refined = SimpleNamespace(hypotheses={}, frame_count=0)


def test_check_run_resolves_the_runtime_and_its_chunks_reuse_the_estimator_each_as_new_each_thread_its_own(
    fake_live, monkeypatch
):
    """check_run(spec): the markers and the runtime ``auto`` resolved to; the chunks' spec (that runtime named)
    finds the same estimator, built once; one for each carried side and size (not phase). What a chunk changed in
    place in its trackers is gone for the next; forget_built() builds anew; another thread (a threaded Dask worker)
    builds its own."""
    import threading
    from dataclasses import replace
    from pathlib import Path

    monkeypatch.setattr(chunked, "LiveEstimator", WorkerLive)
    spec = chunked.EstimatorSpec(Path("m"))
    assert chunked.check_run(spec) == (3, "numpy")
    live = chunked._worker_estimator(spec, None)
    assert chunked._worker_estimator(replace(spec, runtime="numpy"), None) is live
    live.hands[0].refined.seen.append("a chunk")
    live.hands[0].consistency.seen.append("a chunk")
    again = chunked._worker_estimator(spec, None)
    assert again is live and again.hands[0].refined.seen == [] and again.hands[0].consistency.seen == []
    small = chunked._worker_estimator(spec, chunked.Carried("left", 1.1, 0))
    large = chunked._worker_estimator(spec, chunked.Carried("left", 1.2, 0))  # another recording's size
    assert large is not small and (small.kwargs["hand_scale"], large.kwargs["hand_scale"]) == (1.1, 1.2)
    assert chunked._worker_estimator(spec, chunked.Carried("left", 1.1, 9, 40)) is small  # its phase: no new one
    chunked.forget_built()
    assert chunked._worker_estimator(spec, None) is not live
    other: list = []
    thread = threading.Thread(target=lambda: other.append(chunked._worker_estimator(spec, None)))
    thread.start()
    thread.join()
    assert len(other) == 1 and isinstance(other[0], WorkerLive) and other[0] is not live


def test_a_span_from_frame_0_is_the_sequential_pass_even_given_the_choice_and_one_from_frame_1_carries_it(
    fake_live, monkeypatch, tmp_path
):
    """A span from frame 0 (a warm-up moved to the start) runs the spec's own estimator, its counter as built,
    though given the choice; from frame 1 the carried side's, its counter 1 + the phase (5). Its records by
    default are the estimator's own (no lag); ``records`` and ``lag`` reach the frames. The network alone, and an
    estimator choosing itself, get no counter set."""
    path = save(small_recording(), tmp_path / "r.h5")
    spec = chunked.EstimatorSpec(tmp_path / "m")
    carried = chunked.Carried("left", 1.1, 5)
    monkeypatch.setattr(chunked, "LiveEstimator", WorkerLive)
    plain, left = chunked._worker_estimator(spec, None), chunked._worker_estimator(spec, carried)
    out = chunked.estimate_span(spec, path, 0, 2, 6, carried)
    assert [seq for seq, _ in plain.calls] == list(range(7, 13)) and left.calls == []
    assert plain.hands[0].refined.frame_count == 0
    assert [r["seq"] for r in out["records"]] == list(range(9, 13)) and all(
        "lag_frames" not in r for r in out["records"]
    )
    chunked.estimate_span(spec, path, 1, 2, 6, carried)
    assert [seq for seq, _ in left.calls] == list(range(8, 13)) and left.hands[0].refined.frame_count == 6
    assert chunked.estimate_span(spec, path, 1, 2, 6, carried, records=False)["records"] == []
    lagged = chunked.estimate_span(spec, path, 1, 2, 6, carried, records=True, lag=2)["records"]
    assert [r["seq"] for r in lagged] == list(range(9, 13)) and [r["lag_frames"] for r in lagged] == [2] * 4
    for kind in (NetworkLive, ChoosingLive):
        monkeypatch.setattr(chunked, "LiveEstimator", kind)
        monkeypatch.setattr(chunked._BUILT, "cache", {})
        live = chunked._worker_estimator(spec, None)  # the estimator (cached) the spans run on
        for first in (0, 3):
            assert chunked.estimate_span(spec, path, first, 4, 6, None)["pose"].shape == (2, 32)
            refined = live.hands[0].refined  # the span's own trackers
            assert refined is None or refined.frame_count == 0, (kind, first)


def test_a_recording_of_a_chunks_length_or_none_is_one_chunk_from_frame_0():
    assert chunked.plan_chunks(100, 100, 30, seam=5) == [chunked.Chunk(0, 0, 100, 100)]
    assert chunked.plan_chunks(0) == [chunked.Chunk(0, 0, 0, 0)]


def test_a_two_chunk_job_asks_the_choice_of_its_recording_and_reports_a_seam_under_a_degree():
    """150 frames in chunks of 100, warm-up 10: the choice asked of (spec, path, 150) and given to chunk 2; no
    lag by default; the chunks' firsts 0 and 90 apart make the 24 seam frames differ by 90 um of palm and
    0.9 degrees of finger (chunk_pose)."""
    calls: list = []
    carried = chunked.Carried("left", 1.1, 5)
    out = chunked.ChunkedJob(fake_submit(calls, carried), "spec", "r.h5", 150, chunk_frames=100, warmup=10).assemble()  # type: ignore[arg-type]
    assert calls[1] == ("decide_hand", ("spec", "r.h5", 150))
    spans = [args for name, args in calls if name == "estimate_span"]
    assert [a[2:6] for a in spans] == [(0, 0, 124, None), (90, 100, 150, carried)]
    assert [(a[0], a[1], a[6], a[7]) for a in spans] == [("spec", "r.h5", True, 0)] * 2
    assert out["seam_position_m"] == pytest.approx(90e-6, abs=1e-12)
    assert out["seam_angle_deg"] == pytest.approx(0.9, abs=1e-9)


def test_a_warmup_from_the_frame_the_size_settled_at_stays_there_and_a_seam_of_no_frames_is_0(monkeypatch):
    """Settled at frame 150: the warm-up from 150 starts there (only one from before it moves to 0). With no
    seam frames (SEAM_FRAMES 0) each chunk ends at its own end and the seams are 0."""
    calls: list = []
    carried = chunked.Carried("left", 1.1, 5, settled_at=150)
    chunked.ChunkedJob(fake_submit(calls, carried), None, "r.h5", 400, chunk_frames=100, warmup=50).assemble()  # type: ignore[arg-type]
    assert [args[2] for name, args in calls if name == "estimate_span"] == [0, 0, 150, 250]
    monkeypatch.setattr(chunked, "SEAM_FRAMES", 0)
    calls = []
    out = chunked.ChunkedJob(fake_submit(calls), None, "r.h5", 250, chunk_frames=100, warmup=10).assemble()  # type: ignore[arg-type]
    assert [args[4] for name, args in calls if name == "estimate_span"] == [100, 200, 250]
    assert out["seam_position_m"] == 0.0 and out["seam_angle_deg"] == 0.0 and len(out["pose"]) == 250


def test_the_seam_is_the_largest_difference_over_seams_and_frames_nan_aside_and_the_hand_the_last_chunks():
    """250 frames in chunks of 100 (warm-up 10): chunk c gives frame k palm x 1 mm k + a_c (k mod 3) and fingers
    0.1 k + b_c (k mod 3) degrees (a = 0, 10, 50 um; b = 0, 0.35, 0.45 degrees), so two chunks differ on a seam
    frame by (k mod 3) times their a's and b's difference: at most 2 x 40 um (the second seam) and 2 x 0.35
    degrees (the first), each measured on its own (the quaternions, 0.9 apart, in neither); a NaN frame in a seam
    is left aside. The hand is the last chunk's; launch() before assemble() submits each chunk once."""
    a, b, hands = (
        {0: 0.0, 100: 1e-5, 200: 5e-5},
        {0: 0.0, 100: 0.35, 200: 0.45},
        {0: "right", 100: "right", 200: "left"},
    )
    calls: list = []

    def submit(fn, *args):
        calls.append(fn.__name__)
        if fn is chunked.decide_hand:
            return Done(None)
        _, _, first, start, stop, *_ = args
        k = np.arange(start, stop)
        pose = np.zeros((len(k), 32))
        pose[:, 0] = 0.001 * k + a[start] * (k % 3)
        pose[:, 7:] = (0.1 * k + b[start] * (k % 3))[:, None]
        pose[:, 3] = 0.9 * start / 100  # the quaternion: in neither seam
        pose[(k == 104) & (start == 0)] = np.nan  # a lost frame on the first seam, in the first chunk's estimate
        part = {"pose": pose, "valid": np.ones(len(k), bool), "residual": np.zeros(len(k))}
        return Done({**part, "position_std_m": np.zeros(len(k)), "records": [], "hand": hands[start]})

    job = chunked.ChunkedJob(submit, None, "r.h5", 250, chunk_frames=100, warmup=10)  # type: ignore[arg-type]
    job.launch()
    out = job.assemble()
    assert calls.count("estimate_span") == 3 and calls.count("decide_hand") == 1
    assert out["seam_position_m"] == pytest.approx(2 * 4e-5, abs=1e-15)
    assert out["seam_angle_deg"] == pytest.approx(2 * 0.35, abs=1e-12)
    assert out["hand"] == "left"
    k = np.arange(250)
    np.testing.assert_allclose(out["pose"][:, 0], 0.001 * k + np.repeat([0.0, 1e-5, 5e-5], [100, 100, 50]) * (k % 3))


# issue 39, mutmut io/clock, io/timeline, io/streaming (mclock)

#: A binary-exact lag unit (s, ~1 ms): lags and device times of the clock tests below add without rounding.
U = 2.0**-10


def clock_fed(lags, **options):
    """A DeviceClock fed one sample per 1 s bucket at device times 0.25, 1.25, ... s with these lags (s)."""
    from maghand.io.clock import DeviceClock

    clock = DeviceClock(bucket_s=0.5, **options)
    for k, lag in enumerate(lags):
        clock.map(0.25 + k, 0.25 + k + lag)
    return clock


def test_a_device_clock_before_any_sample_knows_nothing_and_then_the_fastest_so_far():
    """Before any sample: no offset, no uncertainty, device times map onto themselves (offset 0, no drift). Then,
    with fewer than min_buckets (default 4) buckets, the offset is the smallest lag so far (3, 1, 2 ms: 3, 1, 1 ms,
    never the first or the newest) without uncertainty; at the fourth bucket the envelope has one."""
    from maghand.io.clock import DeviceClock

    clock = DeviceClock()
    assert clock.offset_s is None and clock.uncertainty_s is None
    assert clock.offset_at(3.0) == 0.0 and clock.offset_at(-7.0) == 0.0
    offsets = []
    for k, lag in enumerate((3 * U, 1 * U, 2 * U, 5 * U)):
        clock.map(0.25 + k, 0.25 + k + lag)
        offsets.append(clock.offset_s)
        assert (clock.uncertainty_s is None) == (k < 3)
    assert offsets[:3] == [3 * U, 1 * U, 1 * U]


def test_the_default_clock_re_anchors_a_jump_beyond_1_s_and_says_by_how_much_the_device_time_jumped(caplog):
    """Default jump_s 1 s: a device clock reset from 0.5 s to 0 while the host's advanced 1 s changes the lag
    from 5 s to 6.5 s (1.5 s): re-anchored at once (mapped on its own lag, not the old 5 s) and warned of as
    'device clock jumped by -1.500 s' (old envelope 5 s less the new lag 6.5 s: the device's time went back)."""
    import logging

    from maghand.io.clock import DeviceClock

    clock = DeviceClock()
    assert clock.map(0.5, 5.5) == 5.5
    with caplog.at_level(logging.WARNING, logger="maghand"):
        assert clock.map(0.0, 6.5) == 6.5
    assert clock.jumps == 1 and clock.offset_s == 6.5
    assert "device clock jumped by -1.500 s" in caplog.text


def test_a_jump_needs_both_changes_beyond_jump_s_each_at_its_own_boundary():
    """Samples within one bucket (the envelope stays the first's 5 s lag). A lag exactly jump_s (1 s) from the
    previous sample's but 1.5 s above the envelope is no jump (a backlog), nor is one 1.25 s from the previous
    but exactly jump_s above the envelope; and a fast sample 1.5 s below a long backlog (the receiver caught up)
    but within jump_s of the envelope is none either: the mapping stays on the 5 s offset."""
    from maghand.io.clock import DeviceClock

    for lags in ((5.0, 5.5, 6.5), (5.0, 5.75, 6.5, 7.25, 6.0), (5.0, 5.75, 6.5, 5.0 + U)):
        clock = DeviceClock(jump_s=1.0)
        mapped = [clock.map(k / 16, k / 16 + lag) for k, lag in enumerate(lags)]
        assert clock.jumps == 0 and clock.offset_s == 5.0, lags
        assert mapped[-1] == (len(lags) - 1) / 16 + 5.0


def test_a_bucket_exactly_window_s_old_is_kept_and_one_older_dropped():
    """Default window 20 s (and StreamClock's): the fast sample (lag 5 s) at device time 0 still holds the
    envelope for a sample at 20 s (lag 5.5 s: mapped at 20 + 5 s); a sample at 20.5 s opens a bucket that drops
    it (the window is 20 s), and the envelope is 5.5 s."""
    from maghand.io.clock import DeviceClock, StreamClock

    device = DeviceClock()
    assert [device.map(d, d + lag) for d, lag in ((0.0, 5.0), (20.0, 5.5), (20.5, 5.5))] == [5.0, 25.0, 26.0]
    stream: StreamClock[int] = StreamClock(hold_s=0.0)
    pushed = [stream.push(d, d + lag, k) for k, (d, lag) in enumerate(((0.0, 5.0), (20.0, 5.5), (20.5, 5.5)))]
    assert pushed == [[(5.0, 0)], [(25.0, 1)], [(26.0, 2)]]


def test_the_envelope_rests_on_the_lower_hull_below_a_slower_second_bucket():
    """Lags 1, 10, 2, 1 ms (binary units): the slow second bucket is not on the lower hull; the envelope is the
    1 ms line of the first and last (offset 1 ms at the newest, below every sample). Without those two, the 10 and
    2 ms buckets give a line falling 8 ms/s, held at -1000 ppm through the 2 ms one at 2.25 s: 2 ms - 1e-3 s at
    3.25 s, so the uncertainty is 1e-3 s less 1 ms (one unit)."""
    lags = [1 * U, 10 * U, 2 * U, 1 * U]
    clock = clock_fed(lags)
    assert clock.offset_s == pytest.approx(U, abs=1e-15)
    assert all(clock.offset_at(0.25 + k) <= lag + 1e-15 for k, lag in enumerate(lags))
    assert clock.uncertainty_s == pytest.approx(1e-3 - U, abs=1e-12)


def test_the_uncertainty_is_at_the_newest_sample_of_the_others_drift_bounded_envelope():
    """Lags 10, 10, 1, 1, 20, 20 ms (binary units) at 0.25 ... 5.25 s: the envelope is the 1 ms pair's flat
    line. Without them the others' hull edge under their mean time (1.25 s to 5.25 s) rises 2.5 ms/s, held at
    1000 ppm through the 1.25 s bucket (10 ms): at the newest, 5.25 s, it is 10 ms + 4 ms; the uncertainty is
    that less 1 ms (not taken at an older bucket's time, nor with the others' drift unbounded)."""
    clock = clock_fed([10 * U, 10 * U, 1 * U, 1 * U, 20 * U, 20 * U])
    assert clock.offset_s == pytest.approx(U, abs=1e-15)
    assert clock.uncertainty_s == pytest.approx(10 * U + 4e-3 - U, abs=1e-12)


def test_a_drift_exactly_at_the_bound_is_followed_on_its_two_samples():
    """max_drift 1 unit/s and lags 5, 1, 2, 8 units: the hull edge under the mean time (1.25 s to 2.25 s) rises
    exactly at the bound, so it is the envelope as it is, resting on both (held, it would rest on one): without
    them the first and last give a line rising 1 unit/s, 8 units at the newest against the envelope's 3:
    uncertainty 5 units."""
    clock = clock_fed([5 * U, 1 * U, 2 * U, 8 * U], max_drift=U)
    assert clock.offset_s == pytest.approx(3 * U, abs=1e-15)
    assert clock.uncertainty_s == pytest.approx(5 * U, abs=1e-15)


def test_with_three_buckets_the_one_left_gives_a_flat_line():
    """min_buckets 3, lags 1, 5, 1 units: the envelope rests on the two 1-unit buckets; the one left (5 units,
    at 1.25 s) is a flat line, not one held at the drift bound: uncertainty 4 units at the newest."""
    three = clock_fed([1 * U, 5 * U, 1 * U], min_buckets=3)
    assert three.offset_s == pytest.approx(U, abs=1e-15) and three.uncertainty_s == pytest.approx(4 * U, abs=1e-15)


def test_with_two_buckets_both_on_the_envelope_there_is_no_uncertainty():
    """min_buckets 2 with two buckets on a flat line: the envelope rests on both and nothing is left to move it:
    the offset, no uncertainty (it divided by zero: an empty set of others has no mean time)."""
    two = clock_fed([2 * U, 2 * U], min_buckets=2)
    assert two.offset_s == pytest.approx(2 * U, abs=1e-15) and two.uncertainty_s is None


def test_the_stream_clocks_default_hold_is_150_ms_from_the_first_arrival():
    """StreamClock(): samples 50 ms apart from arrival 0 are held until the one 0.15 s after the first (below the
    client's 0.25 s staleness limit), which releases all four."""
    from maghand.io.clock import StreamClock

    clock: StreamClock[int] = StreamClock()
    out = [clock.push(k * 0.05, k * 0.05, k) for k in range(4)]
    assert [len(o) for o in out] == [0, 0, 0, 4] and [p for _, p in out[-1]] == [0, 1, 2, 3]


def test_the_host_clock_is_the_monotonic_clock_and_the_round_trip_keeps_the_last_32_exchanges():
    """HostClock() adds nothing to time.monotonic(); RoundTripOffset() uses its fastest exchange (offset 5 s,
    0.2 ms) while it is among the last 32 and forgets it at the 33rd after it."""
    from maghand.io.clock import HostClock, RoundTripOffset

    before = time.monotonic()
    assert before <= HostClock().now() <= time.monotonic()
    est = RoundTripOffset()
    est.add(0.0, 5.0001, 0.0002)
    for k in range(1, 32):
        est.add(float(k), k + 5.002, k + 0.002)  # offset 5.001 s, 2 ms round trip
    assert est.offset_s == pytest.approx(5.0, abs=1e-12)
    est.add(32.0, 37.002, 32.002)
    assert est.offset_s == pytest.approx(5.001, abs=1e-9) and est.uncertainty_s == pytest.approx(1e-3, abs=1e-9)


class Socket:
    """A socket stand-in: setsockopt recorded (or refused with OSError), recvmsg giving one datagram with
    ``ancillary`` and the buffer sizes it was asked for recorded, anything else a plain attribute."""

    def __init__(self, ancillary=(), refuse=False):
        self.ancillary, self.refuse, self.options, self.asked = list(ancillary), refuse, [], []
        self.timeout = 0.1

    def setsockopt(self, *args):
        if self.refuse:
            raise OSError("not supported")
        self.options.append(args)

    def recvmsg(self, bufsize, ancbufsize):
        self.asked.append(bufsize)
        return b"frame", self.ancillary, 0, ("127.0.0.1", 1511)

    def fileno(self):
        return 42


def kernel_stamp(age_s: float, pad: int = 0) -> bytes:
    """SO_TIMESTAMPNS's payload for a datagram stamped ``age_s`` before now (seconds, nanoseconds), padded."""
    import struct

    stamp = time.time() - age_s
    return struct.pack("qq", int(stamp), int((stamp - int(stamp)) * 1e9)) + bytes(pad)


def test_the_kernel_stamp_is_the_sockets_own_message_and_other_messages_are_not_read_as_one():
    """Ancillary messages of another level (IP) or of another kind at the socket level, each 16 bytes of a
    time 1000 s ago, come before the kernel's stamp of 0.25 s ago (padded to 24 bytes): the age is 0.25 s."""
    import socket

    from maghand.io.clock import SO_TIMESTAMPNS, recv_with_age

    old = kernel_stamp(1000.0)
    ancillary = [
        (socket.IPPROTO_IP, SO_TIMESTAMPNS, old),
        (socket.SOL_SOCKET, SO_TIMESTAMPNS + 1, old),
        (socket.SOL_SOCKET, SO_TIMESTAMPNS, kernel_stamp(0.25, pad=8)),
    ]
    start = time.time()
    _, _, age = recv_with_age(Socket(ancillary))
    assert 0.25 - 1e-6 <= age <= 0.25 + (time.time() - start) + 1e-6


def test_kernel_stamps_are_asked_for_on_linux_only_and_a_refusal_is_no_stamp(monkeypatch):
    """On Linux the socket is asked for SO_TIMESTAMPNS (stamped True); a socket that refuses it (OSError) is not
    stamped; elsewhere the socket is not asked (False)."""
    from maghand.io import clock as module
    from maghand.io.clock import SO_TIMESTAMPNS, KernelStampedSocket, enable_kernel_timestamps

    monkeypatch.setattr(module, "sys", SimpleNamespace(platform="linux"))
    accepting = Socket()
    assert KernelStampedSocket(accepting).stamped is True and accepting.options[0][1] == SO_TIMESTAMPNS
    assert KernelStampedSocket(Socket(refuse=True)).stamped is False
    assert enable_kernel_timestamps(Socket(refuse=True)) is False
    monkeypatch.setattr(module, "sys", SimpleNamespace(platform="darwin"))
    elsewhere = Socket()
    assert enable_kernel_timestamps(elsewhere) is False and elsewhere.options == []


def test_the_stamped_socket_reads_with_the_callers_buffer_and_orders_reads_from_the_first(monkeypatch):
    """Unread, a wrapped socket has no arrival (nan) and comes before any read one; natnet's buffer size reaches
    recvmsg; the socket's other attributes are the socket's; with the process's first read on the second of two
    sockets, that one is the latest read."""
    import itertools
    import math

    from maghand.io import clock as module
    from maghand.io.clock import KernelStampedSocket

    monkeypatch.setattr(module, "_READ_ORDER", itertools.count(1))
    command, data = Socket(), Socket([])
    wrapped = [KernelStampedSocket(command, clock=lambda: 10.0), KernelStampedSocket(data, clock=lambda: 10.0)]
    assert math.isnan(wrapped[0].last_arrival) and wrapped[0].read_count == 0
    assert wrapped[1].recvfrom(32768) == (b"frame", ("127.0.0.1", 1511)) and data.asked == [32768]
    assert max(wrapped, key=lambda sock: sock.read_count) is wrapped[1] and wrapped[1].last_arrival == 10.0
    assert wrapped[0].fileno() == 42 and wrapped[0].timeout == 0.1


# -- maghand.io.timeline: the grid's own functions on both sides of each refusal (mclock) --


def test_regular_times_give_the_span_over_whole_steps_from_the_first_time_and_integer_slots():
    """Times from 5 s every 10 ms with frame 3 lost: period 10 ms (span 50 ms over 5 steps), slots 0 1 2 4 5 as
    integers (they index the grid); steps of 10, 10, 11, 11, 11 ms: the span from the first time over 5 steps
    (10.6 ms, not the 11 ms median); two frames are enough; one frame, a time that is not finite, or a repeated
    time is no grid."""
    from maghand.io.timeline import regular

    period, slots = regular(5.0 + np.r_[0, 1, 2, 4, 5] * 0.01)
    assert period == pytest.approx(0.01, abs=1e-12) and list(slots) == [0, 1, 2, 4, 5]
    assert np.issubdtype(slots.dtype, np.integer)
    steps = np.r_[0.0, 0.010, 0.010, 0.011, 0.011, 0.011]  # a clock of 10 and 11 ms steps: its mean, not median
    assert regular(5.0 + np.cumsum(steps))[0] == pytest.approx(0.053 / 5, abs=1e-12)
    two = regular(np.array([5.0, 5.01]))
    assert two is not None and two[0] == pytest.approx(0.01, abs=1e-12) and list(two[1]) == [0, 1]
    for times in ([5.0], [5.0, np.nan, 5.02], [5.0, 5.01, np.inf], [5.0, 5.01, 5.01, 5.02]):
        assert regular(np.array(times)) is None, times


def test_a_counter_counts_its_steps_across_the_wrap_and_a_repeat_or_a_run_back_is_no_count():
    """Counter 7 8 10: slots 0 1 3; wrapping (2^32-2, 2^32-1, 0, 2): 0 1 2 4; a forward step of 2^31-1 is a
    count, one of 2^31 (half the modulus: as likely a run back) is not, nor a repeat or a step back."""
    from maghand.io.timeline import counted_slots

    assert list(counted_slots(np.array([7, 8, 10]))) == [0, 1, 3]
    assert list(counted_slots(np.array([2**32 - 2, 2**32 - 1, 0, 2]))) == [0, 1, 2, 4]
    assert list(counted_slots(np.array([0, 2**31 - 1]))) == [0, 2**31 - 1]
    for sequence in ([0, 2**31], [5, 6, 6], [5, 4], [9, 10, 3]):
        assert counted_slots(np.array(sequence)) is None, sequence


def test_the_median_period_is_kept_at_exactly_half_a_frame_of_drift():
    """Steps 1, 1, 1, 1.5 (units of 1/128 s) on slots 0..4: the median (1/128 s) puts the last slot exactly half
    a frame before the span's end (4.5 against 4): kept; a hair more and it would be the span over the slots."""
    from maghand.io.timeline import device_period

    device = np.r_[0.0, np.cumsum([1.0, 1.0, 1.0, 1.5])] / 128
    assert device_period(device, np.arange(5)) == 1 / 128
    device[-1] += 1e-9
    assert device_period(device, np.arange(5)) == pytest.approx(device[-1] / 4, abs=1e-15)


def test_the_counter_not_the_stamps_gives_the_slots():
    """A counter 100..103, 105, 106 (frame 104 lost) and stamps 0, 10, 20, 24, 50, 60 ms (one 6 ms early): the
    stamps are no grid (20 and 24 ms share a slot), the counter is: slots 0 1 2 3 5 6, period the 10 ms median
    (6 x 10 ms is the span), 7 slots; an empty slot holds the fill."""
    device = np.r_[0.0, 0.010, 0.020, 0.024, 0.050, 0.060]
    frames = timeline_of(np.arange(6) * 0.02, device, np.r_[100:104, 105, 106])
    assert list(frames.slots) == [0, 1, 2, 3, 5, 6] and frames.n_slots == 7
    assert frames.period_s == pytest.approx(0.010, abs=1e-12)
    assert list(frames.on_grid(np.arange(6), -1)) == [0, 1, 2, 3, -1, 4, 5]


def test_host_times_two_frames_give_their_step_and_times_that_end_where_they_began_no_rate():
    """Without device times, two frames 0.5 s apart give a 0.5 s period, one slot each; times that do not end
    after they began (repeated, or back at the start) are refused naming the cause."""
    from maghand.io.timeline import TimelineError

    frames = timeline_of(np.array([2.0, 2.5]))
    assert frames.source == "host" and frames.period_s == 0.5 and list(frames.slots) == [0, 1]
    for host in ([1.0, 1.0], [2.0, 1.5], [0.0, 0.5, 0.0]):
        with pytest.raises(TimelineError, match="fewer than two frames with increasing times"):
            timeline_of(np.array(host))


def test_values_on_the_grid_keep_their_own_type_and_the_gaps_hold_the_fill():
    """Slots 0 1 3: valid flags with False stay booleans (False in the gap); poses with 0.0 keep their values,
    0.0 in the gap; fractional values with an integer fill -1 are not truncated to integers; counts with a nan fill
    become floats, nan in the gap."""
    from maghand.io.timeline import Timeline

    frames = Timeline(np.r_[0.0, 0.1, 0.3], 0.1, np.array([0, 1, 3]), "device")
    valid = frames.on_grid(np.array([True, True, True]), False)
    assert valid.dtype == bool and list(valid) == [True, True, False, True]
    np.testing.assert_array_equal(frames.on_grid(np.array([[0.5], [1.5], [2.5]]), 0.0), [[0.5], [1.5], [0.0], [2.5]])
    placed = frames.on_grid(np.array([0.25, 0.5, 0.75]), -1)
    assert placed.dtype == float and list(placed) == [0.25, 0.5, -1.0, 0.75]
    counts = frames.on_grid(np.array([7, 8, 9]), np.nan)
    assert counts.dtype == float and np.isnan(counts[2]) and list(counts[[0, 1, 3]]) == [7.0, 8.0, 9.0]


# -- maghand.io.streaming: its count, attributes and flush interval (mclock) --


def test_the_streaming_writer_counts_every_flush_and_stores_a_mapping_attribute_as_json(tmp_path):
    """Three frames flushed, then two: 5 written (not the last flush's 2); an attribute given at the start that is
    a mapping (the calibration) reads back as that mapping."""
    from maghand.io import recording
    from maghand.io.streaming import StreamingRecordingWriter

    attrs = {**STREAM_ATTRS_TIME, "calibration": {"gain": 2.0, "coils": [1, 2]}}
    writer = StreamingRecordingWriter(tmp_path / "s.h5", 1, attrs, flush_interval_s=60.0)
    pose = np.r_[np.zeros(6), 1.0, np.zeros(25)]
    for batch in (range(3), range(3, 5)):
        for k in batch:
            writer.append(time=k / 10, voltages=np.zeros((1, 32)), pose=pose, valid=True)
        writer.flush()
    assert writer.frames_written == 5
    writer.close()
    rec = recording.load(tmp_path / "s.h5")
    assert rec.n_frames == 5 and rec.attrs["calibration"] == {"gain": 2.0, "coils": [1, 2]}


def test_the_streaming_writer_flushes_by_default_once_half_a_second_has_passed(tmp_path, monkeypatch):
    """On a stand-in clock: a frame 0.25 s after the writer opened waits; at exactly 0.5 s (the default interval)
    flush_if_due writes it."""
    from maghand.io import streaming

    now = [100.0]
    monkeypatch.setattr(streaming, "time", SimpleNamespace(monotonic=lambda: now[0]))
    writer = streaming.StreamingRecordingWriter(tmp_path / "s.h5", 1, STREAM_ATTRS_TIME)
    now[0] = 100.25
    writer.append(time=0.0, voltages=np.zeros((1, 32)), pose=np.r_[np.zeros(6), 1.0, np.zeros(25)], valid=True)
    assert writer.frames_pending == 1
    now[0] = 100.5
    writer.flush_if_due()
    assert writer.frames_pending == 0 and writer.frames_written == 1
    writer.close()


STREAM_ATTRS_TIME = {
    "marker_frequencies_hz": [1e5],
    "coil_pitch_m": 0.04,
    "coil_radius_m": 0.015,
    "source": "test",
    "hand": "right",
}


def test_in_hindsight_the_offline_estimate_chooses_first_then_estimates_every_frame_as_that_hand(monkeypatch):
    """estimate_recording(hindsight=True): the choice (final: a short recording's as it stands) over the first
    DECIDE_FRAMES frames as the estimator reads them, then every frame forward and every frame backward, each pass
    in its own ``hand_known`` block for that side and size; no choice (the hand given): both passes as the hand
    is, reset before each; the network alone: one pass forward; without hindsight: one pass, no choice asked."""
    import contextlib

    import maghand.live.offline as offline

    asked, blocks, resets = [], [], []
    choice: dict[str, Any] = {"value": chunked.Carried("left", 0.93, 0, 5)}

    def choose(live, sequence, device_us, volts, final):
        asked.append((list(sequence), list(device_us), volts.shape, final))
        return choice["value"]

    class Hand:
        inside = False
        refined: Any = "a refined fit"

        @contextlib.contextmanager
        def hand_known(self, side, scale):
            blocks.append((side, scale))
            Hand.inside = True
            yield
            Hand.inside = False

        def reset(self):
            resets.append(len(frames))

    frames: list = []

    def estimator() -> Recorder:
        live = Recorder(xs=np.zeros(2 * N), valid=np.ones(2 * N, bool))  # two passes' frames
        live.hands = [Hand()]  # type: ignore[attr-defined]
        original = live.estimate_frame
        live.estimate_frame = lambda *a: (frames.append((Hand.inside, a[0], float(a[2][0, 0]))), original(*a))[1]  # type: ignore[method-assign]
        return live

    monkeypatch.setattr(offline, "choose_hand", choose)
    monkeypatch.setattr(offline, "DECIDE_FRAMES", 4)
    rec = small_recording()
    rec.voltages = np.arange(N, dtype=float)[:, None, None] * np.ones((N, 1, 32))  # frame k's voltages k
    out = offline.estimate_recording(rec, estimator(), hindsight=True)  # type: ignore[arg-type]
    assert asked == [(list(range(7, 11)), [round((3.0 + k / 120.0) * 1e6) for k in range(4)], (4, 1, 32), True)]
    assert blocks == [("left", 0.93)] * 2 and [inside for inside, _, _ in frames] == [True] * 2 * N
    assert [seq for _, seq, _ in frames] == 2 * list(range(7, 7 + N))  # backward: mirrored counters, still rising
    assert [v for _, _, v in frames] == list(range(N)) + list(range(N))[::-1]  # the frames forward, then backward
    assert len(out["pose"]) == N and out["backward_frames"] == 0  # equal residuals: the forward poses
    choice["value"], asked[:], blocks[:], frames[:] = None, [], [], []
    offline.estimate_recording(rec, estimator(), hindsight=True)  # type: ignore[arg-type]
    assert len(asked) == 1 and blocks == [] and resets == [0, N] and len(frames) == 2 * N
    choice["value"], frames[:] = chunked.Carried("left", 0.93, 0, 5), []
    lagged = offline.estimate_recording(rec, estimator(), lag=2, hindsight=True)  # type: ignore[arg-type]
    assert len(frames) == 2 * N and "records" not in lagged and lagged["valid"].all()  # both passes lagged
    Hand.refined, frames[:] = None, []
    offline.estimate_recording(rec, estimator(), hindsight=True)  # type: ignore[arg-type]
    assert len(frames) == N  # the network alone: forward only
    frames[:] = []
    lagged = offline.estimate_recording(rec, estimator(), lag=2, hindsight=True)  # type: ignore[arg-type]
    assert len(frames) == N and "records" not in lagged and lagged["valid"].all()  # its one pass lagged
    asked[:], frames[:] = [], []
    offline.estimate_recording(rec, estimator())  # type: ignore[arg-type]
    assert asked == [] and len(frames) == N  # the adapter's pass: no choice asked


def test_a_hand_known_is_used_inside_its_block_and_the_choosing_estimator_comes_back_after():
    """HandEstimator.hand_known: the choosing estimator's ``decided`` estimator inside (the hand reset on entry
    and exit, an error inside too), the choosing one after; a hand whose side and size are given is refused."""
    from maghand.live.estimate import HandEstimator

    resets = []
    decided = SimpleNamespace(reset=lambda: resets.append("decided"))
    choosing = SimpleNamespace(decided=lambda side, scale: (resets.append((side, scale)), decided)[1],
                               reset=lambda: resets.append("choosing"))  # fmt: skip
    hand = object.__new__(HandEstimator)
    hand.refined, hand.consistency = choosing, None
    hand.window = SimpleNamespace(reset=lambda: resets.append("window"))
    with pytest.raises(RuntimeError, match="inside"):
        with hand.hand_known("left", 1.04):
            assert hand.refined is decided
            raise RuntimeError("inside")
    assert hand.refined is choosing
    assert resets == [("left", 1.04), "window", "decided", "window", "choosing"]
    hand.refined = decided  # no choice to make
    with pytest.raises(ValueError, match="nothing to choose"):
        with hand.hand_known("left", 1.0):
            pass
