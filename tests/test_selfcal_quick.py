"""A self-calibration small enough to run in a second (maghand.classical.selfcal.self_calibrate: 300 frames, 20
fitted jointly, a few iterations, the background pass on 40 frames), run whole: what it returns and reports, each
of its options on both sides, its defaults, and its refusals naming the recording. The full-size fits, which judge
how well a unit is recovered, are in tests/test_selfcal.py; these see every step of the path at once."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.classical import selfcal
from maghand.classical.calibrate import CalibrationError, Drift
from maghand.classical.selfcal import EXCITED_SIGMAS, _Problem, _result, quality_of, self_calibrate
from maghand.forward.model import ForwardModel
from maghand.pose import N_PARAMS
from maghand.sim.motion import free_motion
from maghand.sim.units import planted_unit
from tests.test_selfcal import gain_products, rough_starts, unit_frames

N_FRAMES = 300  # selfcal.MIN_FRAMES: the fewest it accepts
FITTED = 20
BACKGROUND = 40
REPORT_KEYS = {
    "source",
    "method",
    "frames_fitted",
    "frames_left_out",
    "frame_indices_first_last",
    "palm_span_m",
    "reduced_chi2_start",
    "reduced_chi2",
    "iterations_accepted",
    "remaining_step_se_max",
    "nominal_noise_sigma_v",
    "marker_gain_range",
    "hand_scale",
    "hand_scale_se",
    "hand_scale_fitted",
    "quality_factor",
    "inverse_quality_factor",
    "inverse_quality_factor_se",
    "quality_factor_fitted",
    "coil_gain_range",
    "coil_gain_se_median",
    "marker_gain_se_median",
    "unexcited_coils",
    "unexcited_markers",
    "unexcited_channels",
    "background_drift_sigmas_rms",
    "note",
    "background_frames",
}


@pytest.fixture(scope="module")
def recording():
    """A planted unit (gains of the documented spread, a 2-sigma background) worn through 10 s of free motion at 30
    frames/s, and start poses a few mm and degrees off."""
    model = ForwardModel()
    poses = free_motion(N_FRAMES, np.random.default_rng(5), model.hand, rate_hz=30.0)
    unit = planted_unit(1, model.noise_v)
    return model, poses, unit, unit_frames(model, unit, poses, seed=2), rough_starts(poses, 3)


def with_volts(recording, volts):
    """``recording`` with other voltages (N, M, 32) V: the same model, poses, unit and starts."""
    return (*recording[:3], volts, recording[4])


def calibrate(recording, **options):
    model, _, _, volts, starts = recording
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(selfcal, "BACKGROUND_FRAMES", BACKGROUND)
        return self_calibrate(volts, starts, model, **{"frames": FITTED, "iterations": 4, **options})


# function-scoped: mutmut runs, for a mutant of a function, the tests that call it (a module-scoped fixture's
# fit would be seen as called by its first test only)
@pytest.fixture
def held(recording):
    """Q held at the model's (none) and the hand at its told size, the source named."""
    return calibrate(recording, fit_quality=False, hand_scale=1.0, source="cal.h5")


@pytest.fixture
def fitted(recording):
    """Q and the hand's size fitted with the unit (the defaults), no source named."""
    return calibrate(recording)


@pytest.mark.parametrize("which", ["held", "fitted"])
def test_a_short_fit_recovers_the_unit_the_poses_and_reports_every_field(recording, which, request):
    model, poses, unit, _, starts = recording
    result = request.getfixturevalue(which)
    report = result.report
    assert set(report) == REPORT_KEYS
    # the frames: spread evenly over the recording, first and last included; their poses fitted
    np.testing.assert_array_equal(result.frames, np.round(np.linspace(0, N_FRAMES - 1, FITTED)).astype(int))
    assert report["frames_fitted"] == FITTED and report["frame_indices_first_last"] == [0, N_FRAMES - 1]
    assert result.poses.shape == (FITTED, 32)
    palm = np.linalg.norm(result.poses[:, :3] - poses[result.frames, :3], axis=1)
    start = np.linalg.norm(starts[result.frames, :3] - poses[result.frames, :3], axis=1)
    assert np.median(palm) < 0.6 * np.median(start)
    # the unit: the gain products 4x closer than the nominal unit's, the background to a fraction of its 2 sigma
    truth = gain_products(unit)
    error = np.median(np.abs(gain_products(result.profile) / truth - 1))
    assert error < 0.25 * np.median(np.abs(truth - 1)), error
    background = np.abs(result.profile.background_v - unit.background_v) / model.noise_v
    assert np.median(background) < 1.0
    # what it did: from a poor start (rough poses, the nominal unit) to the noise, in steps it took
    assert 2.0 < report["reduced_chi2_start"] < 20.0 and report["reduced_chi2"] < 1.2
    assert report["iterations_accepted"] == 4 and report["frames_left_out"] == 0  # far from converged: each step taken
    assert report["remaining_step_se_max"] > 0.0  # the step still to go, in the parameters' errors
    assert report["background_frames"] == BACKGROUND
    assert report["nominal_noise_sigma_v"] == model.noise_v
    assert report["method"] == "joint fit of poses and unit parameters, no ground truth"
    assert "gauge" in report["note"] and "unexcited" in report["note"]
    # the ranges and the errors' medians are the profile's
    profile = result.profile
    assert report["marker_gain_range"] == [profile.marker_gains.min(), profile.marker_gains.max()]
    assert report["coil_gain_range"] == [profile.coil_gains.min(), profile.coil_gains.max()]
    coil_se = np.array(profile.uncertainty["coil_gains"], dtype=float)
    marker_se = np.array(profile.uncertainty["marker_gains"], dtype=float)
    assert report["coil_gain_se_median"] == pytest.approx(np.median(coil_se), rel=1e-12)
    assert report["marker_gain_se_median"] == pytest.approx(np.median(marker_se), rel=1e-12)
    assert 0 < np.median(coil_se) < 0.02 and 0 < np.median(marker_se) < 0.02
    # every coil and marker seen; a few far channels of the palm's markers at most are not
    assert report["unexcited_coils"] == [] and report["unexcited_markers"] == []
    assert 0 <= report["unexcited_channels"] < 32
    assert 0 <= report["background_drift_sigmas_rms"] < 1.0  # none planted
    assert len(profile.uncertainty["background_v"]) == 7 * 32


def test_held_physics_are_reported_as_told(held, recording):
    """Q and the hand's size held; the start's reduced chi-square is that of the start poses refitted with the
    nominal unit (the first linearisation's residual)."""
    model, _, _, volts, starts = recording
    report = held.report
    problem = _Problem(model, volts[held.frames], starts[held.frames])
    unit = problem.start()
    refitted = problem.refit(starts[held.frames], unit, np.arange(problem.k), free_gains=False)
    first = problem.linearise(refitted, unit)[0]
    assert report["reduced_chi2_start"] == pytest.approx(np.mean(first**2), rel=1e-9)
    assert report["source"] == "cal.h5"
    assert report["hand_scale"] == 1.0 and report["hand_scale_se"] is None and report["hand_scale_fitted"] is False
    assert report["quality_factor"] == model.device.quality_factor == held.profile.quality_factor == 0.0
    assert report["inverse_quality_factor"] is None and report["inverse_quality_factor_se"] is None
    assert report["quality_factor_fitted"] is False and held.profile.mutual_coupling is False


def test_fitted_physics_are_reported_with_their_errors(fitted):
    report = fitted.report
    assert report["source"] == "<recording>"
    assert report["hand_scale_fitted"] is True
    assert 0 < report["hand_scale_se"] < 0.05 and abs(report["hand_scale"] - 1.0) < 3 * report["hand_scale_se"]
    assert report["quality_factor_fitted"] is True
    inverse, se = report["inverse_quality_factor"], report["inverse_quality_factor_se"]
    assert 0.0 <= inverse <= 1.0 / selfcal.QUALITY_LOW and 0 < se < 0.05
    assert report["quality_factor"] == quality_of(inverse) == fitted.profile.quality_factor
    assert fitted.profile.mutual_coupling is (fitted.profile.quality_factor > 0)


def test_the_hand_told_a_size_is_fitted_at_that_size(recording, held):
    larger = calibrate(recording, fit_quality=False, hand_scale=1.05)
    assert larger.report["hand_scale"] == 1.05 and larger.report["hand_scale_fitted"] is False
    # the markers sit elsewhere on a larger hand: the poses and gains that explain the frames differ
    assert not np.allclose(larger.poses, held.poses)
    assert not np.allclose(larger.profile.marker_gains, held.profile.marker_gains, rtol=1e-4)


def test_the_defaults_are_the_first_frames_background_and_a_fitted_quality_factor(recording):
    """On a recording whose background ramps: the defaults give what background_at_frame=0 and fit_quality=True
    (and the source "<recording>") give, to the last bit."""
    model, _, _, volts, starts = recording
    ramped = volts + np.arange(N_FRAMES)[:, None, None] * ramp(model)
    default = calibrate(with_volts(recording, ramped))
    explicit = calibrate(with_volts(recording, ramped), background_at_frame=0, fit_quality=True, source="<recording>")
    np.testing.assert_array_equal(explicit.profile.background_v, default.profile.background_v)
    np.testing.assert_array_equal(explicit.profile.marker_gains, default.profile.marker_gains)
    assert explicit.report == default.report


def ramp(model):
    """A background ramp of 6 noise sigmas RMS over the recording, V a frame (M, 32)."""
    return np.random.default_rng(9).normal(0, 6 * model.noise_v / N_FRAMES, (7, 32))


def test_the_background_is_given_at_the_frame_asked_for(recording):
    """A unit whose background ramps by 6 noise sigmas RMS over the recording: the profile's background at its last
    frame differs from the one at its first by the planted ramp over the frames between."""
    model, poses, unit, volts, starts = recording
    rate = ramp(model)
    ramped = volts + np.arange(N_FRAMES)[:, None, None] * rate
    held = {"fit_quality": False, "hand_scale": 1.0}
    first = calibrate(with_volts(recording, ramped), **held)
    last = calibrate(with_volts(recording, ramped), background_at_frame=N_FRAMES - 1, **held)
    moved = (last.profile.background_v - first.profile.background_v) / model.noise_v
    truth = (N_FRAMES - 1) * rate / model.noise_v
    assert np.median(np.abs(moved - truth)) < 0.3 * np.median(np.abs(truth))
    assert first.report["background_drift_sigmas_rms"] == pytest.approx(6.0, rel=0.3)


def test_refusals_name_the_recording(recording):
    model, poses, _, volts, starts = recording
    still = np.repeat(starts[:1], N_FRAMES, axis=0)
    with pytest.raises(CalibrationError, match=r"^cal\.h5: the hand hardly moved"):
        self_calibrate(volts, still, model, frames=FITTED, source="cal.h5")
    with pytest.raises(CalibrationError, match=r"^cal\.h5: every voltage is zero"):
        self_calibrate(np.zeros_like(volts), starts, model, frames=FITTED, source="cal.h5")
    with pytest.raises(CalibrationError, match=r"^cal\.h5: 299 frames with a start pose"):
        self_calibrate(volts[:299], starts[:299], model, frames=FITTED, source="cal.h5")


def made_up_fit(k: int, fit_scale: bool, fit_quality: bool, signal_level: float = 2 * EXCITED_SIGMAS):
    """A finished fit made up around ``_result``: K frames, every parameter's variance told (0.01^2 for the gains
    and physics, 1e-6^2 for the backgrounds, in noise units) and every channel's signal as given."""
    model = ForwardModel(noise_v=8e-5)
    problem = _Problem(model, np.zeros((k, 7, 32)), np.zeros((k, 32)), fit_scale=fit_scale, fit_quality=fit_quality)
    n_unit = problem.n_unit()
    variance = np.full(n_unit, 1e-4)
    variance[problem.background] = 1e-12
    signal = np.full((k, 7, 32), signal_level)
    zeros = np.zeros((7, 32))
    return problem, variance, signal, Drift(zeros, zeros, zeros)


def run_result(problem, variance, signal, drift, unit=None, residual=0.5, first=0):
    """``_result`` on the made-up fit (every residual ``residual`` noise units: below 1, the errors as told), its
    frames every second one from ``first``."""
    k = problem.k
    return _result(
        problem,
        first + np.arange(k) * 2,
        np.zeros((k, 32)),
        np.zeros(problem.n_unit()) if unit is None else unit,
        np.full((k, 7, 32), residual),
        signal,
        np.linalg.inv(np.diag(variance)) if variance.ndim == 1 else variance,
        {"palm_span_m": [0.1, 0.1, 0.05]},
        3.0,
        2,
        "rec.h5",
        np.ones(k),
        drift,
    )


def test_a_marker_no_frame_excites_keeps_gain_1_is_named_and_has_no_stated_error():
    problem, variance, signal, drift = made_up_fit(30, False, False)
    signal[:, 6, :] = EXCITED_SIGMAS  # exactly at the threshold: not above it, so not excited
    unit = np.zeros(problem.n_unit())
    unit[: 32 + 7] = 0.05  # every gain fitted 5 % up
    out = run_result(problem, variance, signal, drift, unit)
    assert out.report["unexcited_markers"] == [6] and out.report["unexcited_coils"] == []
    assert out.report["unexcited_channels"] == 32
    gains = out.profile.marker_gains
    np.testing.assert_allclose(gains[:6], np.exp(0.05))
    assert gains[6] == 1.0
    assert out.report["marker_gain_range"] == [1.0, pytest.approx(np.exp(0.05))]
    se = out.profile.uncertainty["marker_gains"]
    assert se[6] is None and se[0] == pytest.approx(0.01 * np.exp(0.05), rel=1e-9)
    assert out.report["marker_gain_se_median"] == pytest.approx(0.01 * np.exp(0.05), rel=1e-9)  # of the seen ones
    np.testing.assert_array_equal(out.frames, np.arange(30) * 2)
    assert out.poses.shape == (30, 32)


def test_nothing_excited_reports_no_median_and_no_drift():
    problem, variance, signal, drift = made_up_fit(30, False, False, signal_level=0.0)
    out = run_result(problem, variance, signal, drift)
    assert out.report["coil_gain_se_median"] is None and out.report["marker_gain_se_median"] is None
    assert out.report["unexcited_channels"] == 7 * 32 and out.report["background_drift_sigmas_rms"] == 0.0
    assert out.report["unexcited_coils"] == list(range(32)) and out.report["unexcited_markers"] == list(range(7))


def test_the_fitted_physics_take_their_own_errors():
    problem, variance, signal, drift = made_up_fit(30, True, True)
    variance[problem.index("log_hand_scale")] = 0.02**2
    variance[problem.index("inverse_quality")] = 0.003**2
    unit = np.zeros(problem.n_unit())
    unit[problem.index("log_hand_scale")] = np.log(1.04)
    unit[problem.index("inverse_quality")] = 0.01
    out = run_result(problem, variance, signal, drift, unit)
    report = out.report
    assert report["hand_scale"] == pytest.approx(1.04) and report["hand_scale_se"] == pytest.approx(1.04 * 0.02)
    assert report["inverse_quality_factor"] == 0.01 and report["inverse_quality_factor_se"] == pytest.approx(0.003)
    assert report["quality_factor"] == pytest.approx(100.0) and out.profile.quality_factor == pytest.approx(100.0)
    assert out.profile.mutual_coupling is True


def test_a_parameter_of_no_positive_variance_is_stated_undetermined_not_exact():
    """A reduced Hessian that is not positive definite in one coil's direction (rounding where the frames barely
    see it): that coil's error is stated as unknown (None), not as zero; the others keep theirs."""
    problem, variance, signal, drift = made_up_fit(30, False, False)
    variance[4] = -1e-4
    out = run_result(problem, variance, signal, drift)
    se = out.profile.uncertainty["coil_gains"]
    assert se[4] is None and se[3] == pytest.approx(0.01)
    # a variance of exactly zero (coils 6 and 7 seen only as their difference: [[0, 1], [1, 0]]) likewise
    reduced = np.linalg.inv(np.diag(variance))
    reduced[6:8, 6:8] = [[0.0, 1.0], [1.0, 0.0]]
    se = run_result(problem, reduced, signal, drift).profile.uncertainty["coil_gains"]
    assert se[6] is None and se[7] is None and se[3] == pytest.approx(0.01)


def test_the_drift_over_the_recording_is_its_rate_times_the_fitted_frames_span():
    """Frames 10 to 68: a drift of 1e-7 V a frame on every channel is 58 x 1e-7 / sigma over them."""
    problem, variance, signal, _ = made_up_fit(30, False, False)
    rate = np.full((7, 32), 1e-7)
    out = run_result(problem, variance, signal, Drift(rate, np.zeros((7, 32)), np.zeros((7, 32))), first=10)
    assert out.report["frame_indices_first_last"] == [10, 68]
    assert out.report["background_drift_sigmas_rms"] == pytest.approx(58 * 1e-7 / 8e-5, rel=1e-12)


def test_an_implausible_fit_is_refused_naming_the_recording():
    problem, variance, signal, drift = made_up_fit(30, False, False)
    unit = np.zeros(problem.n_unit())
    unit[32:39] = 3.0  # marker gains of e^3
    with pytest.raises(CalibrationError, match=r"not a plausible unit.*rec\.h5"):
        run_result(problem, variance, signal, drift, unit)


def test_fewer_residuals_than_parameters_count_one_degree_of_freedom():
    """One frame (224 residuals, 31 + 262 parameters): the reduced chi-square is the sum of squares itself."""
    problem, variance, signal, drift = made_up_fit(1, False, False)
    out = run_result(problem, variance, signal, drift, residual=1.0)
    assert out.report["reduced_chi2"] == pytest.approx(224.0)


def test_frames_the_unit_cannot_explain_are_left_out_of_its_gains_and_its_background(recording):
    """Every 10th frame carries 50 noise sigmas more on every channel (metal passing by): those of the fitted
    frames are left out of the unit's estimate and counted, those of the background pass out of the offsets, and
    the unit comes out as without them."""
    model, _, unit, volts, starts = recording
    bent = volts.copy()
    bent[::10] += 50 * model.noise_v
    result = calibrate(with_volts(recording, bent), fit_quality=False, hand_scale=1.0)
    assert result.report["frames_left_out"] == int(np.isin(result.frames, np.arange(0, N_FRAMES, 10)).sum()) > 0
    assert result.report["background_frames"] < BACKGROUND
    background = np.abs(result.profile.background_v - unit.background_v) / model.noise_v
    assert np.median(background) < 1.0  # kept in, the outliers would move every offset by ~5 sigmas
    truth = gain_products(unit)
    assert np.median(np.abs(gain_products(result.profile) / truth - 1)) < 0.25 * np.median(np.abs(truth - 1))


@pytest.mark.parametrize("free", ["size", "Q"])
def test_the_background_pass_refits_its_frames_with_the_fitted_size_and_q(recording, free):
    """A hand 6 % larger than the default wearing markers of Q 100 (with their coupling), the unit at its truth
    with the size or Q fitted (the other told): the background pass refits its frames with the fitted one and gives
    every channel's background within a fraction of its 2 sigmas; refitted at the default size or without
    resonance, the offsets would take up the difference."""
    from maghand.classical.handsize import scaled_model
    from maghand.classical.selfcal import background_pass, told_quality

    model, _, unit, _, _ = recording
    larger = scaled_model(model, "right", 1.06)
    poses = free_motion(N_FRAMES, np.random.default_rng(7), larger.hand, rate_hz=30.0)
    volts = unit_frames(told_quality(larger, 100.0), unit, poses, seed=8)
    fit_scale = free == "size"
    origin = told_quality(model if fit_scale else larger, 0.0 if free == "Q" else 100.0)
    problem = _Problem(origin, volts[:FITTED], poses[:FITTED], fit_scale=fit_scale, fit_quality=not fit_scale)
    truth = problem.start()
    truth[:32], truth[32:39] = np.log(unit.coil_gains), np.log(unit.marker_gains)
    truth[problem.index("log_hand_scale" if fit_scale else "inverse_quality")] = np.log(1.06) if fit_scale else 0.01
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(selfcal, "BACKGROUND_FRAMES", BACKGROUND)
        fitted, _, used = background_pass(problem, truth, volts, poses, np.ones(N_FRAMES, bool), 0)
    assert used == BACKGROUND
    background = fitted[problem.background].reshape(7, 32)
    assert np.median(np.abs(background - unit.background_v)) / model.noise_v < 0.5


def test_the_joint_fit_stops_once_converged():
    """Started at the truth (the nominal unit, exact poses, noise alone): the first steps change the objective by
    less than CONVERGED_CHI2, so the fit stops long before its 30 iterations."""
    model = ForwardModel()
    poses = free_motion(N_FRAMES, np.random.default_rng(5), model.hand, rate_hz=30.0)
    noise = model.noise_v * np.random.default_rng(3).standard_normal((N_FRAMES, 7, 32))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(selfcal, "BACKGROUND_FRAMES", BACKGROUND)
        result = self_calibrate(
            model.voltages(poses) + noise, poses, model, frames=FITTED, iterations=30, fit_quality=False, hand_scale=1.0
        )
    assert 1 <= result.report["iterations_accepted"] <= 5
    assert result.report["reduced_chi2"] < 1.1


def problem_of(k=3, **physics):
    model = ForwardModel()
    poses = free_motion(k, np.random.default_rng(1), model.hand, rate_hz=30.0)
    return _Problem(model, model.voltages(poses), poses.copy(), **physics), poses


@pytest.mark.parametrize("physics", [{}, {"fit_scale": True, "fit_quality": True}], ids=["held", "fitted"])
def test_the_objective_is_the_weighted_data_and_every_prior_in_closed_form(physics):
    """cost = sum_k w_k sum r^2 + sum ((angle - start) / 30 deg)^2 + the unit's priors (log gains / 0.3, backgrounds
    / 100 sigma, the gauge row sqrt(1e6) sum log a, each physics parameter over its width)^2."""
    problem, poses = problem_of(**physics)
    rng = np.random.default_rng(2)
    residual = rng.normal(0, 1, (3, 7, 32))
    moved = poses.copy()
    moved[:, 7:] += rng.normal(0, 4.0, (3, 25))
    unit = rng.normal(0, 0.02, problem.n_unit())
    weights = np.array([1.0, 0.0, 0.5])
    c, m, sigma = problem.c, problem.m, problem.sigma
    expected = (
        np.sum(weights * np.sum(residual**2, axis=(1, 2)))
        + np.sum(((moved[:, 7:] - poses[:, 7:]) / selfcal.PRIOR_FINGER_DEG) ** 2)
        + np.sum((unit[: c + m] / selfcal.PRIOR_LOG_GAIN) ** 2)
        + np.sum((unit[c + m : c + m + m * c] / (selfcal.PRIOR_BACKGROUND_SIGMAS * sigma)) ** 2)
        + selfcal.GAUGE_WEIGHT * np.sum(unit[:c]) ** 2
        + sum((unit[problem.index(n)] / selfcal.PRIOR_PHYSICS[n]) ** 2 for n in problem.physics)
    )
    assert problem.cost(residual, moved, unit, weights) == pytest.approx(expected, rel=1e-12)


def test_each_frames_step_is_shortened_to_the_refined_estimators_caps():
    """A step over one cap (palm 12 mm, rotation 0.3 rad, a finger 25 degrees) is scaled down whole until that one
    is at its cap; a step within every cap is taken as it is."""
    from maghand.classical.refined import MAX_STEP_DEG, MAX_STEP_M, apply_step

    problem, poses = problem_of(k=4)
    step = np.zeros((4, N_PARAMS))
    step[:, 6:] = 0.5  # every frame's fingers a little
    step[0, :3] = [0.012, 0.0, 0.0]
    step[1, 3:6] = [0.0, 0.3, 0.0]
    step[2, 10] = -25.0
    step[3, :3] = [0.001, 0.0, 0.0]  # within every cap
    factor = np.array([MAX_STEP_M / 0.012, selfcal.MAX_STEP_RAD / 0.3, MAX_STEP_DEG / 25.0, 1.0])
    out = problem.moved(poses, step)
    for k in range(4):
        expected = apply_step(poses[k], step[k] * factor[k], problem.lower, problem.upper)
        np.testing.assert_allclose(out[k], expected, rtol=0, atol=1e-12)


def test_the_poses_bounds_are_the_refined_estimators():
    from maghand.classical.refined import RefinedEstimator

    problem, _ = problem_of()
    reference = RefinedEstimator(problem.model)
    np.testing.assert_array_equal(problem.lower, reference.lower)
    np.testing.assert_array_equal(problem.upper, reference.upper)


def test_the_physics_columns_step_each_way_and_one_over_q_not_below_none():
    """At 1 / Q = 0 (no resonance) its difference is one-sided, [0, 1e-4]; the hand's log size steps 1e-4 each
    way; each marker gain's log 1e-4 each way."""
    problem, _ = problem_of(fit_scale=True, fit_quality=True)
    unit = problem.start()
    assert unit[problem.index("inverse_quality")] == 0.0  # the model's Q: none
    _, around = problem.models_at(unit)
    gains, (size_low, size_high, size_step), (q_low, q_high, q_step) = around[:7], around[7], around[8]
    assert [g[2] for g in gains] == [2 * selfcal.GAIN_STEP] * 7
    assert size_step == pytest.approx(2e-4) and q_step == pytest.approx(1e-4)
    assert q_low.device.quality_factor == 0.0 and q_high.device.quality_factor == pytest.approx(1e4)
    assert q_high.device.mutual_coupling and not q_low.device.mutual_coupling
    default = ForwardModel().hand.bone_lengths
    np.testing.assert_allclose(size_low.hand.bone_lengths, default * np.exp(-1e-4))
    np.testing.assert_allclose(size_high.hand.bone_lengths, default * np.exp(1e-4))
    assert problem.quality_factor(unit) == 0.0 and problem.hand_scale(unit) == 1.0
    held, _ = problem_of()
    assert (
        held.quality_factor(held.start()) == held.model.device.quality_factor and held.hand_scale(held.start()) == 1.0
    )


@pytest.mark.parametrize("free_gains", [False, True])
def test_the_refits_are_the_refined_estimators_frame_fits_to_the_tight_tolerance(monkeypatch, free_gains):
    """Each frame refitted by the refined estimator's frame motion, told REFIT_TOLERANCE, REFIT_ITERATIONS, the
    30-degree finger prior and the free gains as asked, around the frame's own start angles."""
    told, centres = [], []
    real = selfcal.RefinedEstimator

    class Recorded(real):
        def __init__(self, *args, **kwargs):
            told.append(kwargs)
            super().__init__(*args, **kwargs)

        def fit_frame(self, pose, volts, centre):
            centres.append(np.array(centre))
            return super().fit_frame(pose, volts, centre)

    monkeypatch.setattr(selfcal, "RefinedEstimator", Recorded)
    problem, poses = problem_of()
    problem.starts = poses.copy()
    problem.starts[:, 7:] += 3.0
    problem.refit(poses, problem.start(), np.array([0, 2]), free_gains=free_gains)
    assert told == [
        {
            "free_gains": free_gains,
            "motion": "frame",
            "prior_deg": selfcal.PRIOR_FINGER_DEG,
            "tolerance": selfcal.REFIT_TOLERANCE,
            "max_iterations": selfcal.REFIT_ITERATIONS,
        }
    ]
    np.testing.assert_array_equal(np.array(centres), problem.starts[[0, 2], 7:])


@pytest.mark.parametrize("remaining_se", [0.5, 3.0])
def test_a_fit_stopped_short_states_errors_that_include_the_step_still_to_go(caplog, remaining_se):
    """The unit's Gauss-Newton step still to go from where the fit stopped, ``remaining_se`` of each gain's and the
    size's error from the information: their stated errors sqrt(1 + remaining_se^2) times it; the backgrounds' (refitted
    after) as they were; the largest step in the report, a warning naming the recording above 1 error and none
    at or below."""
    import logging

    problem, variance, signal, drift = made_up_fit(30, True, False)
    remaining = np.zeros(problem.n_unit())
    general = np.ones(problem.n_unit(), bool)
    general[problem.background] = False
    remaining[general] = remaining_se * np.sqrt(variance[general])
    remaining[problem.background] = 1.0  # a step of the backgrounds: not theirs to count
    k = problem.k
    with caplog.at_level(logging.WARNING, logger="maghand.classical.selfcal"):
        out = _result(
            problem,
            np.arange(k) * 2,
            np.zeros((k, 32)),
            np.zeros(problem.n_unit()),
            np.full((k, 7, 32), 0.5),
            signal,
            np.linalg.inv(np.diag(variance)),
            {"palm_span_m": [0.1, 0.1, 0.05]},
            3.0,
            2,
            "rec.h5",
            np.ones(k),
            drift,
            remaining,
        )
    factor = np.sqrt(1 + remaining_se**2)
    assert out.report["remaining_step_se_max"] == pytest.approx(remaining_se, rel=1e-9)
    np.testing.assert_allclose(out.profile.uncertainty["coil_gains"], 0.01 * factor, rtol=1e-9)
    np.testing.assert_allclose(out.profile.uncertainty["marker_gains"], 0.01 * factor, rtol=1e-9)
    assert out.report["hand_scale_se"] == pytest.approx(0.01 * factor, rel=1e-9)
    np.testing.assert_allclose(out.profile.uncertainty["background_v"], 1e-6, rtol=1e-9)
    warnings = [r.getMessage() for r in caplog.records]
    if remaining_se > 1:
        assert warnings == [
            "rec.h5: the joint fit stopped 3.0 standard errors short of its optimum (after 2 steps); the errors "
            "stated include the step still to go (more --iterations, or more frames, bring it closer)"
        ]
    else:
        assert warnings == []
