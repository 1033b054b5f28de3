"""Calibration without truth's frame count at its boundary (maghand.classical.selfcal.self_calibrate): MIN_FRAMES
usable frames pass on to the next check (here: zero voltages, refused for that), one fewer is refused naming the
count; a frame without a start pose or with a non-finite voltage is not usable; a marker count of another
tracker is refused first."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.classical.calibrate import CalibrationError
from maghand.classical.selfcal import MIN_FRAMES, self_calibrate
from maghand.forward import ForwardModel


def frames(n: int, markers: int = 7) -> tuple[np.ndarray, np.ndarray]:
    poses = np.zeros((n, 32))
    poses[:, 6], poses[:, 2] = 1.0, 0.1
    return np.zeros((n, markers, 32)), poses


def test_min_frames_usable_frames_pass_and_one_fewer_is_refused():
    model = ForwardModel(noise_v=8e-5)
    volts, poses = frames(MIN_FRAMES)
    with pytest.raises(CalibrationError, match="every voltage is zero"):  # past the count: the signal check
        self_calibrate(volts, poses, model)
    poses[7, 3] = np.nan  # one frame without a start pose
    with pytest.raises(CalibrationError, match=f"{MIN_FRAMES - 1} frames with a start pose; .* at least {MIN_FRAMES}"):
        self_calibrate(volts, poses, model)
    volts, poses = frames(MIN_FRAMES)
    volts[0, 2, 5] = np.inf  # one frame with a voltage that is not finite
    with pytest.raises(CalibrationError, match=f"{MIN_FRAMES - 1} frames with a start pose"):
        self_calibrate(volts, poses, model)
    with pytest.raises(CalibrationError, match="6 markers, the nominal tracker has 7"):
        self_calibrate(*frames(MIN_FRAMES, markers=6), model)


def palms(x_m: np.ndarray, z_m: np.ndarray) -> np.ndarray:
    """Poses (N, 32) with the palm at x (N,), y = 0, height z (N,), m."""
    poses = np.zeros((len(x_m), 32))
    poses[:, 0], poses[:, 2], poses[:, 6] = x_m, z_m, 1.0
    return poses


def test_the_motion_check_spans_the_5th_to_95th_percentile_so_a_few_stray_frames_do_not_count():
    """196 frames sweep x over 30 mm (under MIN_PALM_SPREAD_M) and 4 frames (2 %) lie 200 mm away: the 5th-95th
    percentile span is still 30 mm, refused; the same sweep over 50 mm is accepted. Heights likewise: 4 stray
    frames do not make a recording at one height span enough."""
    from maghand.classical.selfcal import check_motion

    sweep = np.where(np.arange(196) % 2 == 0, -0.015, 0.015)
    x = np.r_[sweep, np.full(4, 0.2)]
    z = np.r_[np.where(np.arange(196) % 4 < 2, 0.10, 0.13), np.full(4, 0.1)]
    with pytest.raises(CalibrationError, match="hardly moved"):
        check_motion(palms(x, z), "rec.h5")
    assert check_motion(palms(np.r_[sweep * 5 / 3, np.full(4, 0.2)], z), "rec.h5")["palm_span_m"][0] == pytest.approx(
        0.05
    )
    flat = np.r_[np.full(196, 0.12), np.full(4, 0.3)]
    with pytest.raises(CalibrationError, match="one height"):
        check_motion(palms(x * 3, flat), "rec.h5")


def test_a_span_exactly_at_each_bound_is_accepted():
    """'At least' MIN_PALM_SPREAD_M across and MIN_HEIGHT_SPREAD_M in height: spans of exactly the bounds (the
    palm alternating between 0 and each bound, exact in binary) pass."""
    from maghand.classical.selfcal import MIN_HEIGHT_SPREAD_M, MIN_PALM_SPREAD_M, check_motion

    on = np.arange(100) % 2 == 0
    report = check_motion(palms(np.where(on, 0.0, MIN_PALM_SPREAD_M), np.where(on, 0.0, MIN_HEIGHT_SPREAD_M)), "r")
    assert report["palm_span_m"] == [MIN_PALM_SPREAD_M, 0.0, MIN_HEIGHT_SPREAD_M]


def test_a_frame_is_an_outlier_above_the_larger_of_factor_times_the_median_and_the_floor():
    """frame_weights: reduced chi-square (the mean squared residual, exact here) at most
    max(OUTLIER_FACTOR x median, OUTLIER_FLOOR) keeps weight 1, above it 0. A median of 1 puts the line at 4
    (a frame at 4 kept, 4.5 left out); a median of 0.25 at the floor, 3 (2.25 kept, 4 left out)."""
    from maghand.classical.selfcal import OUTLIER_FACTOR, OUTLIER_FLOOR, _Problem

    assert (OUTLIER_FACTOR, OUTLIER_FLOOR) == (4.0, 3.0)  # the values the cases below are worked out for

    def weights(chi2):
        residual = np.sqrt(np.asarray(chi2))[:, None, None] * np.ones((1, 7, 32))
        return _Problem.frame_weights(residual)

    np.testing.assert_array_equal(weights([1.0, 1.0, 1.0, 1.0, 1.0, 4.0, 4.5]), [1, 1, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(weights([0.25, 0.25, 0.25, 0.25, 0.25, 2.25, 4.0]), [1, 1, 1, 1, 1, 1, 0])


def test_the_fitted_frames_are_spread_over_the_whole_recording():
    """select_frames: ``count`` usable frames from the first usable to the last, evenly spaced; every usable frame
    when there are no more than ``count``; never an unusable one."""
    from maghand.classical.selfcal import select_frames

    usable = np.ones(1000, bool)
    usable[:10] = usable[-7:] = usable[500:520] = False
    chosen = select_frames(usable, 50)
    index = np.flatnonzero(usable)
    assert len(chosen) == 50 and chosen[0] == index[0] and chosen[-1] == index[-1]
    assert usable[chosen].all() and np.all(np.diff(chosen) > 0)
    np.testing.assert_allclose(np.diff(np.searchsorted(index, chosen)), (len(index) - 1) / 49, atol=1)
    np.testing.assert_array_equal(select_frames(usable[:30], 50), np.arange(10, 30))


def test_the_result_states_errors_in_noise_units_scaled_up_only_by_a_chi_square_above_one():
    """_result on a made-up finished fit (40 frames, the unit at nominal, each parameter's inverse reduced
    Hessian known): the reduced chi-square is the kept frames' squared residuals over 224 K - 31 K - 262 degrees
    of freedom; the gains' standard errors are the Hessian's, multiplied by sqrt(chi-square) where that exceeds
    1 and never shrunk below them where the frames fit better than the noise; a frame of weight 0 is counted as
    left out, and a coil no kept frame excites above EXCITED_SIGMAS is named and keeps gain 1 with no error (its
    channels' backgrounds are fitted all the same); the background drift's shift, its error and its size over the
    recording as stated."""
    from maghand.classical.calibrate import Drift
    from maghand.classical.selfcal import EXCITED_SIGMAS, _Problem, _result

    model = ForwardModel(noise_v=8e-5)
    k = 40
    problem = _Problem(model, np.zeros((k, 7, 32)), np.zeros((k, 32)))
    n_unit = problem.n_unit()
    se = np.r_[np.full(39, 0.01), np.full(n_unit - 39, 1e-6)]
    reduced = np.diag(1 / se**2)
    signal = np.full((k, 7, 32), 2 * EXCITED_SIGMAS)
    signal[:, :, 31] = 0.5 * EXCITED_SIGMAS  # coil 31 never excited ...
    weights = np.ones(k)
    weights[3] = 0.0
    signal[3, :, 31] = 100 * EXCITED_SIGMAS  # ... but in the frame left out
    rate, shift, shift_se = np.full((7, 32), 1e-7), np.full((7, 32), 2e-6), np.full((7, 32), 3e-7)
    for level in (0.5, 1.5):  # the residual of every channel, noise units: chi-square below and above 1
        residual = np.full((k, 7, 32), level)
        out = _result(
            problem,
            np.arange(k) * 3,
            np.zeros((k, 32)),
            np.zeros(n_unit),
            residual,
            signal,
            reduced,
            {"palm_span_m": [0.1, 0.1, 0.05]},
            1.0,
            5,
            "rec.h5",
            weights,
            Drift(rate, shift, shift_se),
        )
        dof = 39 * 224 - 39 * 31 - 262
        chi2 = 39 * 224 * level**2 / dof
        assert out.report["reduced_chi2"] == pytest.approx(chi2, rel=1e-12)
        assert out.report["frames_left_out"] == 1 and out.report["unexcited_coils"] == [31]
        expected = 0.01 * np.sqrt(max(chi2, 1.0))
        assert out.report["coil_gain_se_median"] == pytest.approx(expected, rel=1e-9)
        assert out.report["marker_gain_se_median"] == pytest.approx(expected, rel=1e-9)
        coil_se = out.profile.uncertainty["coil_gains"]
        assert coil_se[31] is None and coil_se[0] == pytest.approx(expected, rel=1e-9)
        assert out.profile.coil_gains[31] == 1.0
        # the drift: its shift added to every channel's background (coil 31's too), its error to every channel's,
        # and its ramp over the fitted frames (0 to 117) in noise sigmas reported
        np.testing.assert_array_equal(out.profile.background_v, 2e-6)
        background_se = np.array(out.profile.uncertainty["background_v"]).reshape(7, 32)
        np.testing.assert_allclose(background_se, np.hypot(1e-6 * np.sqrt(max(chi2, 1.0)), 3e-7), rtol=1e-9)
        assert out.report["background_drift_sigmas_rms"] == pytest.approx(1e-7 * 117 / 8e-5, rel=1e-12)
        assert out.report["frame_indices_first_last"] == [0, 117]


def test_the_span_is_between_the_5th_and_the_95th_percentiles_exactly():
    """The palm swept evenly (101 frames, 1 mm apart): the 5th to 95th percentile span is 90 mm of the 100, and
    one height likewise; so a sweep whose 5-95 span is just over the bound passes and one just under is refused
    (the 6th or the 96th percentile would move it by 1 mm)."""
    from maghand.classical.selfcal import MIN_HEIGHT_SPREAD_M, MIN_PALM_SPREAD_M, check_motion

    ramp = np.linspace(0.0, 1.0, 101)
    height = 0.1 + ramp * MIN_HEIGHT_SPREAD_M / 0.9 * 1.001  # 5-95 span: just over the height bound
    over = check_motion(palms(ramp * MIN_PALM_SPREAD_M / 0.9 * 1.001, height), "r")["palm_span_m"]
    assert over[0] == pytest.approx(MIN_PALM_SPREAD_M * 1.001, rel=1e-9)
    assert over[2] == pytest.approx(MIN_HEIGHT_SPREAD_M * 1.001, rel=1e-9)
    with pytest.raises(CalibrationError, match="hardly moved"):
        check_motion(palms(ramp * MIN_PALM_SPREAD_M / 0.9 * 0.999, height), "r")
    with pytest.raises(CalibrationError, match="one height"):
        check_motion(palms(ramp * 0.1, 0.1 + ramp * MIN_HEIGHT_SPREAD_M / 0.9 * 0.999), "r")


def test_the_motion_refusals_state_the_spans_and_the_bounds_in_millimetres():
    """x swept over 30.6 mm, y over 20.4 mm (5-95): '31 x 20 mm ... at least 40 mm'; then height over 10.6 mm: '11
    mm; at least 20 mm'."""
    from maghand.classical.selfcal import check_motion

    ramp = np.linspace(0.0, 1.0, 101)
    poses = palms(ramp * 0.0306 / 0.9, 0.1 + ramp * 0.05)
    poses[:, 1] = ramp * 0.0204 / 0.9
    with pytest.raises(CalibrationError) as refused:
        check_motion(poses, "rec.h5")
    assert str(refused.value) == (
        "rec.h5: the hand hardly moved (palm spans 31 x 20 mm across the array; at least 40 mm are needed): move "
        "the hand over the whole array"
    )
    with pytest.raises(CalibrationError) as refused:
        check_motion(palms(ramp * 0.1, 0.1 + ramp * 0.0106 / 0.9), "rec.h5")
    assert str(refused.value) == (
        "rec.h5: the hand stayed at one height (palm height spans 11 mm; at least 20 mm are needed to tell a "
        "marker's gain from its distance): raise and lower the hand as it moves"
    )
