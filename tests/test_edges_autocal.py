"""Calibration while tracking (maghand.live.autocal.OnlineCalibration) on the sides the default session does not
take: which frames it keeps (validity, the residual at its bound, the thinning to one frame per KEEP_EVERY_S,
a clock that ran back), and the correction with and without ``adapt``, from a calibrated or a nominal start,
when time stands still or runs back. No fit is started (fewer frames than FIRST_FIT_FRAMES)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from maghand.forward.device import DeviceProfile
from maghand.live.autocal import KEEP_EVERY_S, MAX_RESIDUAL, OnlineCalibration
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
