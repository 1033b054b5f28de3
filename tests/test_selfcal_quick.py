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


def calibrate(recording, **options):
    model, _, _, volts, starts = recording
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(selfcal, "BACKGROUND_FRAMES", BACKGROUND)
        return self_calibrate(volts, starts, model, **{"frames": FITTED, "iterations": 4, **options})


@pytest.fixture(scope="module")
def held(recording):
    """Q held at the model's (none) and the hand at its told size, the source named."""
    return calibrate(recording, fit_quality=False, hand_scale=1.0, source="cal.h5")


@pytest.fixture(scope="module")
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
    assert report["reduced_chi2_start"] > 2.0 and report["reduced_chi2"] < 1.2
    assert 1 <= report["iterations_accepted"] <= 4 and report["frames_left_out"] == 0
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
    model = recording[0]
    report = held.report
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


def test_the_defaults_are_the_first_frames_background_and_a_fitted_quality_factor(recording, fitted):
    explicit = calibrate(recording, background_at_frame=0, fit_quality=True, source="<recording>")
    np.testing.assert_array_equal(explicit.profile.background_v, fitted.profile.background_v)
    np.testing.assert_array_equal(explicit.profile.marker_gains, fitted.profile.marker_gains)
    assert explicit.report == fitted.report


def test_the_background_is_given_at_the_frame_asked_for(recording):
    """A unit whose background ramps by 6 noise sigmas RMS over the recording: the profile's background at its last
    frame differs from the one at its first by the planted ramp over the frames between."""
    model, poses, unit, volts, starts = recording
    rate = np.random.default_rng(9).normal(0, 6 * model.noise_v / N_FRAMES, (7, 32))  # V a frame
    ramped = volts + np.arange(N_FRAMES)[:, None, None] * rate
    held = {"fit_quality": False, "hand_scale": 1.0}
    first = calibrate((*recording[:3], ramped, starts), **held)
    last = calibrate((*recording[:3], ramped, starts), background_at_frame=N_FRAMES - 1, **held)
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
    and physics, 1e-6^2 for the backgrounds, in noise units), every channel's residual 1 and signal as given."""
    model = ForwardModel(noise_v=8e-5)
    problem = _Problem(model, np.zeros((k, 7, 32)), np.zeros((k, 32)), fit_scale=fit_scale, fit_quality=fit_quality)
    n_unit = problem.n_unit()
    variance = np.full(n_unit, 1e-4)
    variance[problem.background] = 1e-12
    signal = np.full((k, 7, 32), signal_level)
    zeros = np.zeros((7, 32))
    return problem, variance, signal, Drift(zeros, zeros, zeros)


def run_result(problem, variance, signal, drift, unit=None, residual=0.5):
    """``_result`` on the made-up fit (every residual ``residual`` noise units: below 1, the errors as told)."""
    k = problem.k
    return _result(
        problem,
        np.arange(k) * 2,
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


def test_fewer_residuals_than_parameters_count_one_degree_of_freedom():
    """One frame (224 residuals, 31 + 262 parameters): the reduced chi-square is the sum of squares itself."""
    problem, variance, signal, drift = made_up_fit(1, False, False)
    out = run_result(problem, variance, signal, drift, residual=1.0)
    assert out.report["reduced_chi2"] == pytest.approx(224.0)
