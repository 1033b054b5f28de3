"""Calibration without ground truth (maghand.classical.selfcal): a planted unit is recovered from its voltages
alone, and recordings that cannot determine a unit are refused with the reason."""

import json
import subprocess
import sys

import numpy as np
import pytest

from maghand.classical.calibrate import CalibrationError
from maghand.classical.refined import RefinedEstimator
from maghand.classical.selfcal import MIN_HEIGHT_SPREAD_M, MIN_PALM_SPREAD_M, check_motion, self_calibrate
from maghand.forward.device import DeviceProfile
from maghand.forward.model import ForwardModel
from maghand.io.recording import Recording, save
from maghand.sim.motion import free_motion
from maghand.sim.units import planted_unit, unit_session, without_truth
from tests.conftest import ROOT


def unit_frames(model: ForwardModel, unit: DeviceProfile, poses: np.ndarray, seed: int) -> np.ndarray:
    """The unit's measured voltages: b_i a_j P + o_ij + white noise (the model the fit assumes, built here)."""
    rng = np.random.default_rng(seed)
    clean = model.voltages(poses)
    gains = unit.marker_gains[:, None] * unit.coil_gains[None, :]
    return clean * gains + unit.background_v + model.noise_v * rng.standard_normal(clean.shape)


def rough_starts(poses: np.ndarray, seed: int) -> np.ndarray:
    """What a network and a nominal fit give: the poses a few mm and degrees off."""
    rng = np.random.default_rng(seed)
    starts = poses.copy()
    starts[:, :3] += rng.normal(0, 0.003, (len(poses), 3))
    starts[:, 7:] += rng.normal(0, 3.0, (len(poses), 25))
    return starts


@pytest.fixture(scope="module")
def session():
    model = ForwardModel()
    poses = free_motion(400, np.random.default_rng(5), model.hand, rate_hz=30.0)
    return model, poses


def gain_products(profile: DeviceProfile) -> np.ndarray:
    return profile.marker_gains[:, None] * profile.coil_gains[None, :]


def test_a_planted_unit_is_recovered_without_truth(session):
    """A unit whose markers resonate (Q 100, with mutual coupling), fitted from the nominal model (Q none): its
    quality factor is chosen and the joint fit goes on at it (fitted at none, the gain products came out 0.86 %
    off and the reduced chi-square 1.10; at the chosen Q 0.25 % and 1.03)."""
    from maghand.classical.selfcal import told_quality

    model, poses = session
    unit = planted_unit(1, model.noise_v)
    volts = unit_frames(told_quality(model, 100.0), unit, poses, seed=2)
    result = self_calibrate(volts, rough_starts(poses, 3), model, frames=90)
    truth = gain_products(unit)
    error = np.abs(gain_products(result.profile) / truth - 1)
    assert np.median(error) < 0.25 * np.median(np.abs(truth - 1)), np.median(error)  # 4x better than uncalibrated
    assert np.median(error) < 0.005 and result.report["reduced_chi2"] < 1.06  # the fit went on at the Q chosen
    assert 80 <= result.profile.quality_factor <= 125 and result.profile.mutual_coupling
    assert result.report["quality_factor"] == result.profile.quality_factor
    scores = result.report["quality_factor_chi2"]
    assert scores[f"{result.profile.quality_factor:g}"] < 0.97 * scores["0"]
    geo = np.exp(np.mean(np.log(unit.coil_gains)))  # the gauge: the coil gains' geometric mean is 1
    np.testing.assert_allclose(np.exp(np.mean(np.log(result.profile.coil_gains))), 1.0, atol=1e-6)
    assert np.median(np.abs(result.profile.coil_gains / (unit.coil_gains / geo) - 1)) < 0.01
    background_error = np.abs(result.profile.background_v - unit.background_v) / model.noise_v
    assert np.median(background_error) < 0.7  # the planted background is 2 sigma: recovered to a fraction
    assert result.report["unexcited_coils"] == []
    se = np.array(result.profile.uncertainty["marker_gains"], dtype=float)
    z = (result.profile.marker_gains - unit.marker_gains * geo) / se
    assert np.all(np.isfinite(se)) and np.max(np.abs(z)) < 5  # stated uncertainties cover the actual errors
    palm = np.linalg.norm(result.poses[:, :3] - poses[result.frames, :3], axis=1)
    start = np.linalg.norm(rough_starts(poses, 3)[result.frames, :3] - poses[result.frames, :3], axis=1)
    assert np.median(palm) < 0.6 * np.median(start)  # the poses were fitted too (the prior follows them: no anchor)


def test_the_quality_factor_candidates_score_least_at_the_units_own():
    """A simulated unit whose markers resonate with Q 100 and couple, 80 frames across 40 s of its free motion, its
    own gains and background held: of the candidates, Q 100 explains them to the noise (a reduced chi-square under
    1: the poses are refitted), the plain physics (0) and the neighbours worse by the crosstalk and coupling that
    no gain absorbs."""
    from dataclasses import replace

    from maghand.classical.selfcal import _Problem, quality_scores
    from maghand.config import load_config
    from maghand.forward.model import forward_of
    from maghand.sim.sessions import simulator_from_config

    sim = simulator_from_config(load_config())
    model = forward_of(sim)
    unit = replace(planted_unit(4, model.noise_v), quality_factor=100.0, mutual_coupling=True)
    sim.device = unit
    rec = sim.session("free", 1200, seed=8)
    frames = np.arange(0, 1200, 15)
    held = np.r_[np.log(unit.coil_gains), np.log(unit.marker_gains), unit.background_v.ravel()]
    problem = _Problem(model, rec.voltages[frames], rec.pose_true[frames])
    scores = quality_scores(problem, rec.pose_true[frames], held, (0.0, 50.0, 100.0, 200.0))
    assert min(scores, key=scores.get) == 100.0 and scores[100.0] < 1.0
    assert scores[0.0] > 1.1 * scores[100.0] and scores[50.0] > scores[200.0] > scores[100.0]


@pytest.mark.parametrize("least_at", [80.0, 250.0, 0.0, 50.0])
def test_the_quality_factor_between_the_candidates_is_the_vertex_in_one_over_q(least_at):
    """Scores exactly quadratic in 1/Q (Q "none" is 1/Q = 0) with their least at 1/80 or 1/250: the vertex is
    found between the candidates, worked out as 1/x0; least at an end of the candidates (none, 50): no vertex."""
    from maghand.classical.selfcal import between_candidates

    x0 = 0.0 if least_at == 0 else 1.0 / least_at
    scores = {q: 1.0 + 3e3 * ((0.0 if q == 0 else 1.0 / q) - x0) ** 2 for q in (0.0, 50.0, 100.0, 200.0, 400.0)}
    between = between_candidates(scores)
    if least_at in (80.0, 250.0):
        assert between == pytest.approx(least_at, rel=1e-9)
    else:
        assert between is None
    assert between_candidates({0.0: 1.0, 100.0: 0.8, 200.0: 0.9}) is None  # least at the end: 1/Q 0, 1/200, 1/100


def test_the_candidates_misfit_is_what_each_channels_weighted_line_leaves():
    """line_misfit against numpy's weighted polyfit channel by channel (weights of 0 leave a frame out)."""
    from maghand.classical.selfcal import line_misfit

    rng = np.random.default_rng(12)
    x = rng.normal(size=(9, 2, 3))
    y = 1.7 * x + 0.3 + rng.normal(size=x.shape)
    weights = np.r_[np.ones(7), 0.0, 2.0]
    expected = 0.0
    for i in range(2):
        for j in range(3):
            line = np.polyfit(x[:, i, j], y[:, i, j], 1, w=np.sqrt(weights))
            expected += np.sum(weights * (y[:, i, j] - np.polyval(line, x[:, i, j])) ** 2)
    assert line_misfit(x, y, weights) == pytest.approx(expected, rel=1e-10)


def test_the_drift_is_each_channels_least_squares_line_shrunk_by_the_channels_spread():
    """fitted_drift against numpy's polyfit, channel by channel, over the frames of weight 1 only: each slope times
    the empirical-Bayes share tau^2 / (tau^2 + its variance), tau^2 the slopes' spread less their variances."""
    from maghand.classical.calibrate import fitted_drift

    rng = np.random.default_rng(4)
    frames = np.sort(rng.choice(1000, 60, replace=False))
    weights = (rng.random(60) > 0.1).astype(float)
    residual = rng.normal(0, 1e-6, (60, 4, 8)) + frames[:, None, None] * rng.normal(0, 1e-9, (4, 8))
    drift = fitted_drift(residual, frames, weights, at_frame=999)
    kept = weights > 0
    slope, variance, line_mean = np.empty((4, 8)), np.empty((4, 8)), np.empty((4, 8))
    for i, j in np.ndindex(4, 8):
        (slope[i, j], intercept), unscaled = np.polyfit(frames[kept], residual[kept, i, j], 1, cov="unscaled")
        scatter = residual[kept, i, j] - (slope[i, j] * frames[kept] + intercept)
        variance[i, j] = unscaled[0, 0] * np.sum(scatter**2) / (kept.sum() - 2)
        line_mean[i, j] = np.mean(frames[kept])
    tau2 = max(np.mean(slope**2 - variance), 0.0)
    share = tau2 / (tau2 + variance)
    assert 0.2 < np.median(share) < 0.95  # drift and noise both count here
    np.testing.assert_allclose(drift.rate_v_per_frame, share * slope, rtol=1e-9)
    np.testing.assert_allclose(drift.shift_v, share * slope * (999 - line_mean), rtol=1e-9)
    assert np.all(drift.shift_se_v > 0)
    noise_only = fitted_drift(rng.normal(0, 1e-6, (60, 4, 8)), frames, weights, at_frame=0)
    assert np.abs(noise_only.shift_v).max() < 0.1e-6  # no drift in the data: (nearly) none taken out
    still = fitted_drift(residual, np.full(60, 5), weights, at_frame=0)  # one instant: no ramp
    assert not still.rate_v_per_frame.any() and not still.shift_v.any()


@pytest.mark.parametrize("at", ["first", "last"])
def test_a_drifting_background_is_given_at_the_frame_asked_for(session, at):
    """A unit whose background ramps by 2 noise sigmas RMS over the recording: the profile holds it at the first
    frame (a profile for later sessions) or the last (for the frames that follow), where the constant alone
    was off by the ramp's half."""
    model, poses = session
    unit = planted_unit(1, model.noise_v)
    rate = np.random.default_rng(9).normal(0, 2 * model.noise_v / len(poses), (7, 32))  # V a frame
    ramp = np.arange(len(poses))[:, None, None] * rate
    volts = unit_frames(model, unit, poses, seed=2) + ramp
    frame = 0 if at == "first" else len(poses) - 1
    search = {} if at == "first" else {"quality_factors": None}  # the quality factor's search on, and off
    result = self_calibrate(volts, rough_starts(poses, 3), model, frames=90, background_at_frame=frame, **search)
    assert ("quality_factor_chi2" in result.report) == (at == "first")
    assert result.report["quality_factor"] == result.profile.quality_factor == 0  # the model's, or chosen: none
    assert not result.profile.mutual_coupling  # no resonance in these frames: none is kept
    truth = unit.background_v + frame * rate
    error = np.abs(result.profile.background_v - truth) / model.noise_v
    constant = np.abs(unit.background_v + rate * (len(poses) - 1) / 2 - truth) / model.noise_v  # the ramp's mean
    assert np.median(error) < 0.5 * np.median(constant), (np.median(error), np.median(constant))
    assert result.report["background_drift_sigmas_rms"] == pytest.approx(2.0, rel=0.3)


#: How far every finger angle of the biased starts is bent (degrees): the old fit, its finger prior centred on such
#: starts, gave palm gains 3.0 % and 1.9 % low on this unit.
BIAS_DEG = 15.0


def test_starts_that_trade_palm_height_for_gain_do_not_bias_the_palm_gains(session):
    """Start poses biased as the live estimator's are (every finger bent the same way, then each frame fitted with its
    marker gains free, which trades the palm's height against its gains): the planted palm markers' gains come out
    within 1.5 %, and every marker gain within 3 stated standard errors of the planted unit."""
    model, poses = session
    unit = planted_unit(11, model.noise_v)
    volts = unit_frames(model, unit, poses, seed=12)
    lo, hi = model.hand.joint_limits_deg.T
    bent = rough_starts(poses, 13)
    bent[:, 7:] = np.clip(bent[:, 7:] + BIAS_DEG, lo, hi)
    fitter = RefinedEstimator(model, free_gains=True, motion="frame")
    starts = np.array([fitter.fit_frame(p, v, c[7:])[0] for p, v, c in zip(bent, volts, bent)])
    result = self_calibrate(volts, starts, model, frames=90)
    geo = np.exp(np.mean(np.log(unit.coil_gains)))
    planted = unit.marker_gains * geo  # in the fit's gauge
    se = np.array(result.profile.uncertainty["marker_gains"], dtype=float)
    palm = slice(-len(model.hand.palm_sites), None)
    error = result.profile.marker_gains[palm] / planted[palm] - 1
    assert np.all(np.abs(error) < 0.015), error
    assert np.all(np.abs(result.profile.marker_gains - planted) < 3 * se), (result.profile.marker_gains - planted) / se


def test_a_still_hand_or_one_height_is_refused_with_the_reason(session):
    model, poses = session
    unit = planted_unit(4, model.noise_v)
    still = np.repeat(poses[:1], 400, axis=0)
    with pytest.raises(CalibrationError, match="hardly moved|carry no motion"):
        self_calibrate(unit_frames(model, unit, still, 5), still, model, frames=60)
    flat = poses.copy()
    flat[:, 2] = 0.12
    with pytest.raises(CalibrationError, match="one height"):
        self_calibrate(unit_frames(model, unit, flat, 6), flat, model, frames=60)
    few = poses.copy()
    few[100:] = np.nan  # the estimator had a pose for 100 frames only
    with pytest.raises(CalibrationError, match="100 frames with a start pose"):
        self_calibrate(unit_frames(model, unit, poses, 7), few, model, frames=60)
    with pytest.raises(CalibrationError, match="every voltage is zero"):
        self_calibrate(np.zeros((400, 7, 32)), poses, model, frames=60)


def spanning(x_m: float, y_m: float, z_m: float) -> np.ndarray:
    """Poses (100, 32) whose palm alternates between +-half of each span (the 5th-95th percentile span exactly)."""
    poses = np.zeros((100, 32))
    sign = np.where(np.arange(100) % 2 == 0, -0.5, 0.5)
    poses[:, :3] = sign[:, None] * np.array([x_m, y_m, z_m]) + np.array([0.0, 0.0, 0.12])
    poses[:, 6] = 1.0
    return poses


@pytest.mark.parametrize("wide", [0, 1])
def test_the_motion_check_takes_the_larger_of_the_x_and_y_spans_at_its_boundary(wide):
    """A hand that swept the array along x only (or y only) is enough: the larger span decides, just above the
    bound accepted, just below refused; the height bound likewise."""
    spans = [0.005, 0.005, 0.03]
    spans[wide] = MIN_PALM_SPREAD_M * 1.02
    report = check_motion(spanning(*spans), "rec.h5")
    assert report["palm_span_m"][wide] == pytest.approx(spans[wide])
    spans[wide] = MIN_PALM_SPREAD_M * 0.98
    with pytest.raises(CalibrationError, match="rec.h5: the hand hardly moved"):
        check_motion(spanning(*spans), "rec.h5")
    spans[wide] = 0.1
    spans[2] = MIN_HEIGHT_SPREAD_M * 1.02
    check_motion(spanning(*spans), "rec.h5")
    spans[2] = MIN_HEIGHT_SPREAD_M * 0.98
    with pytest.raises(CalibrationError, match="one height"):
        check_motion(spanning(*spans), "rec.h5")


@pytest.mark.slow
def test_calibrate_command_without_truth_writes_a_profile(tmp_path, derived_runs):
    sim, rec = unit_session(8, 450, seed=9)
    unit = sim.device
    bare = tmp_path / "unit.h5"
    save(without_truth(rec), bare)
    before = bare.read_bytes()
    out = tmp_path / "device.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "maghand.cli",
            "calibrate",
            "--recording",
            str(bare),
            "--out",
            str(out),
            "--frames",
            "80",
            "--model",
            str(derived_runs / "general"),  # the default run, as the tests serve it
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    profile = DeviceProfile.load(out, n_markers=7)
    report = json.loads(out.read_text())["fit_report"]
    assert "no ground truth" in report["method"] and report["frames_fitted"] == 80
    assert set(report["quality_factor_chi2"]) >= {"0", "50", "400"}  # --quality-factor auto: the candidates scored
    assert report["quality_factor"] == profile.quality_factor
    error = np.median(np.abs(gain_products(profile) / gain_products(unit) - 1))
    assert error < 0.5 * np.median(np.abs(gain_products(unit) - 1)), error
    assert bare.read_bytes() == before  # the input is never written over
    again = subprocess.run(
        [sys.executable, "-m", "maghand.cli", "calibrate", "--recording", str(bare), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert again.returncode == 2 and "--overwrite" in again.stderr


def test_a_planted_unit_has_the_documented_spread_and_draws_only_what_it_is_given():
    unit = planted_unit(1, 1e-4)
    assert np.all(np.abs(unit.coil_gains - 1) <= 0.03) and np.all(np.abs(unit.marker_gains - 1) <= 0.1)
    assert 1.6e-4 < unit.background_v.std() < 2.4e-4 and not unit.background_quadrature_v.any()
    rng = np.random.default_rng(1)
    with_quadrature = planted_unit(rng, 1e-4, 2.0, 10.0)
    np.testing.assert_array_equal(with_quadrature.background_v, unit.background_v)  # the same draws before it
    assert 0.8e-3 < with_quadrature.background_quadrature_v.std() < 1.2e-3
    again = np.random.default_rng(1)
    again.uniform(size=32), again.uniform(size=7), again.standard_normal((2, 7, 32))  # nothing else was drawn
    assert rng.random() == again.random()


def test_a_recording_without_truth_keeps_the_voltages_and_drops_every_pose():
    pose = np.zeros((3, 32))
    pose[:, 3] = 1.0  # a unit quaternion
    rec = Recording(np.arange(3.0), np.ones((3, 7, 32)), pose, np.ones(3, bool), pose)
    bare = without_truth(rec, unit="A")
    assert np.isnan(bare.pose).all() and not bare.valid.any() and bare.pose_true is None
    np.testing.assert_array_equal(bare.voltages, rec.voltages)
    assert bare.attrs == {"unit": "A"}


@pytest.mark.parametrize("quality, told, searched", [("auto", 0.0, True), (0.0, 0.0, False), (80.0, 80.0, False)])
def test_without_truth_the_quality_factor_option_reaches_the_joint_fit(
    derived_runs, monkeypatch, quality, told, searched
):
    """``calibrate_without_truth``'s ``quality`` (``--quality-factor``): auto hands the candidates to the joint fit
    with the nominal model; none or a number is told to the model and nothing is searched. The start poses and the
    joint fit are stand-ins that record what they were given (each is tested above)."""
    from maghand.classical import selfcal
    from maghand.cli.calibrate import calibrate_without_truth
    from maghand.live import offline

    sim, rec = unit_session(8, 60, seed=9)
    monkeypatch.setattr(
        offline,
        "estimate_recording",
        lambda thinned, live: {"pose": thinned.pose, "valid": np.ones(thinned.n_frames, bool), "hand": "right"},
    )
    given = {}

    def joint_fit(volts, poses, model, frames, source, quality_factors):
        given.update(model=model, quality_factors=quality_factors)
        raise RuntimeError("stand-in")

    monkeypatch.setattr(selfcal, "self_calibrate", joint_fit)
    with pytest.raises(RuntimeError, match="stand-in"):
        calibrate_without_truth(rec, sim, "unit", derived_runs / "general", quality=quality)
    assert given["model"].device.quality_factor == told and given["model"].device.mutual_coupling == (told > 0)
    assert given["quality_factors"] == (selfcal.QUALITY_FACTORS if searched else None)
