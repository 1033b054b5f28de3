"""Calibration without ground truth (maghand.classical.selfcal): a planted unit is recovered from its voltages
alone, and recordings that cannot determine a unit are refused with the reason."""

import json
import subprocess
import sys
from dataclasses import replace
from types import SimpleNamespace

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
    """The unit's measured voltages: its gains (a marker's inside its crosstalk into the others' channels and its
    coupling, where ``model`` is told a quality factor: the simulator's DeviceProfile.signals, which
    tests/test_coupling_model.py holds the forward model to), its background and white noise."""
    rng = np.random.default_rng(seed)
    told = replace(unit, quality_factor=model.device.quality_factor, mutual_coupling=model.device.mutual_coupling)
    clean = model.with_device(told).voltages(poses)  # gains and resonance: the forward model holds no background
    return clean + unit.background_v + model.noise_v * rng.standard_normal(clean.shape)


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
    1 / Q is fitted with the gains, within 3 of its stated standard error (held at none, the gain products came out
    0.86 % off and the reduced chi-square 1.10)."""
    from maghand.classical.selfcal import told_quality

    model, poses = session
    unit = planted_unit(1, model.noise_v)
    volts = unit_frames(told_quality(model, 100.0), unit, poses, seed=2)
    result = self_calibrate(volts, rough_starts(poses, 3), model, frames=90)
    truth = gain_products(unit)
    error = np.abs(gain_products(result.profile) / truth - 1)
    assert np.median(error) < 0.25 * np.median(np.abs(truth - 1)), np.median(error)  # 4x better than uncalibrated
    assert np.median(error) < 0.005 and result.report["reduced_chi2"] < 1.06  # the fit with its Q
    report = result.report
    assert report["quality_factor_fitted"] and result.profile.mutual_coupling
    assert report["quality_factor"] == result.profile.quality_factor == pytest.approx(100, rel=0.05)
    assert 0 < report["inverse_quality_factor_se"] < 0.001  # Q 100 +- 10 at most
    assert abs(report["inverse_quality_factor"] - 0.01) < 3 * report["inverse_quality_factor_se"]
    assert report["hand_scale_fitted"] and 0 < report["hand_scale_se"] < 0.01  # the default hand's size, fitted
    assert abs(report["hand_scale"] - 1.0) < 3 * report["hand_scale_se"]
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


@pytest.mark.parametrize("told", [None, 1.0, 1.06], ids=["size fitted", "default size told", "its size told"])
def test_a_larger_hand_is_fitted_with_the_unit_not_taken_into_its_palm_gains(told):
    """A hand 6 % larger than the default wears a unit (no resonance, Q held at none): fitted with the unit, its size
    comes back within 3 standard errors and every marker gain within 3 of its own, as when its size is told;
    told the default size, the palm markers' gains take up the size (measured: 13-16 % low, 10 standard errors)
    -- the trade of a marker's gain against where it sits on the hand that issue 37 found."""
    from maghand.classical.handsize import scaled_model

    model = ForwardModel()
    larger = scaled_model(model, "right", 1.06)
    poses = free_motion(400, np.random.default_rng(5), larger.hand, rate_hz=30.0)
    unit = planted_unit(1, model.noise_v)
    volts = unit_frames(larger, unit, poses, seed=2)
    result = self_calibrate(volts, rough_starts(poses, 3), model, frames=90, fit_quality=False, hand_scale=told)
    geo = np.exp(np.mean(np.log(unit.coil_gains)))
    error = result.profile.marker_gains / (unit.marker_gains * geo) - 1
    se = np.array(result.profile.uncertainty["marker_gains"], dtype=float) / result.profile.marker_gains
    report = result.report
    if told is None:
        assert report["hand_scale_fitted"] and 0 < report["hand_scale_se"] < 0.01
        assert abs(report["hand_scale"] - 1.06) < 3 * report["hand_scale_se"]
        assert np.max(np.abs(error) / se) < 3 and np.max(np.abs(error)) < 0.03
    elif told == 1.06:
        assert report["hand_scale"] == 1.06 and report["hand_scale_se"] is None and not report["hand_scale_fitted"]
        assert np.max(np.abs(error) / se) < 3 and np.max(np.abs(error)) < 0.02
    else:
        assert report["hand_scale"] == 1.0 and report["hand_scale_se"] is None and not report["hand_scale_fitted"]
        assert np.all(error[5:] < -0.05) and np.max(np.abs(error[:5])) < 0.01  # the palm markers (5, 6) took it


@pytest.mark.parametrize("off_sigmas", [1.0, 0.0])
def test_the_background_pass_takes_each_channels_offset_from_the_residuals_of_many_frames(session, off_sigmas):
    """After the joint fit, background_pass refits every usable frame (400 here, under BACKGROUND_FRAMES) with the
    unit held and moves each channel's background by its residuals' mean: a background 1 sigma off on every channel
    (the gains exact) comes back within 0.3 sigma RMS (measured 0.22: the refitted poses take up a share of the
    error, the noise 0.05 over 400 frames); one already right stays within 0.1 and, without drift, is given none."""
    from maghand.classical.selfcal import _Problem, background_pass

    model, poses = session
    unit = planted_unit(1, model.noise_v)
    volts = unit_frames(model, unit, poses, seed=2)
    off = off_sigmas * model.noise_v * np.random.default_rng(4).choice([-1.0, 1.0], (7, 32))
    held = np.r_[np.log(unit.coil_gains), np.log(unit.marker_gains), (unit.background_v + off).ravel()]
    problem = _Problem(model, volts[:5], poses[:5])  # the joint fit's problem: its model and unit layout
    usable = np.ones(len(poses), bool)
    moved, drift, used = background_pass(problem, held, volts, rough_starts(poses, 3), usable, 0)
    error = np.sqrt(np.mean(((moved[problem.background].reshape(7, 32) - unit.background_v) / model.noise_v) ** 2))
    np.testing.assert_array_equal(moved[: problem.background.start], held[: problem.background.start])  # gains kept
    assert used == len(poses) and error < (0.3 if off_sigmas else 0.1), error
    if not off_sigmas:
        assert np.sqrt(np.mean(drift.shift_v**2)) < 0.05 * model.noise_v


def test_the_voltages_are_smooth_in_one_over_q_and_continuous_at_none():
    """What fitting 1 / Q as a parameter from 0 rests on: near none the markers' crosstalk and coupling (the
    simulator's physics, maghand.forward.model) change the voltages in proportion to 1 / Q (Q 1e4 and 1e6: their
    first order), so Q 1e6 differs from none by 1e-6 of Q 50's change and the parameter's 0 is none; at low Q the
    change bends away from that line (the fit iterates), and it is far above the noise."""
    from maghand.classical.selfcal import told_quality

    model = ForwardModel()
    poses = free_motion(60, np.random.default_rng(3), model.hand, rate_hz=30.0)
    none = model.voltages(poses)
    change = {q: told_quality(model, q).voltages(poses) - none for q in (50.0, 1e4, 1e6)}
    np.testing.assert_allclose(change[1e6], change[1e4] / 100, rtol=0, atol=0.01 * np.abs(change[1e6]).max())
    assert np.abs(change[1e6]).max() < 1e-4 * np.abs(change[50.0]).max()
    assert np.sqrt(np.mean(change[50.0] ** 2)) > model.noise_v  # Q 50 moves the channels by over 1 sigma RMS


@pytest.mark.parametrize("quality", [None, 0.0, 70.0], ids=["none", "q0 told", "q70"])
def test_one_over_q_is_held_at_its_bound_and_within_it(quality):
    """_Problem.bounded keeps 1 / Q in [0, 1 / QUALITY_LOW]: a step below 0 stops at none, above at Q 5; one
    within is kept as it is; a problem that does not fit Q leaves the vector alone."""
    from maghand.classical.selfcal import QUALITY_LOW, _Problem, told_quality

    model = told_quality(ForwardModel(), quality or 0.0)
    problem = _Problem(model, np.zeros((2, 7, 32)), np.zeros((2, 32)), fit_quality=quality is not None)
    unit = problem.start()
    if quality is None:
        assert unit.size == 263 and np.array_equal(problem.bounded(unit - 1.0), unit - 1.0)
        return
    i = problem.index("inverse_quality")
    assert unit[i] == (1 / quality if quality else 0.0) and problem.quality_factor(unit) == pytest.approx(quality)
    for value, kept in ((-0.01, 0.0), (0.0, 0.0), (0.02, 0.02), (1 / QUALITY_LOW, 1 / QUALITY_LOW), (0.3, 0.2)):
        unit[i] = value
        assert problem.bounded(unit)[i] == pytest.approx(kept)
    unit[i] = 0.0
    assert problem.quality_factor(unit) == 0.0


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
    fitted = at == "first"  # the quality factor fitted, and held at the model's
    result = self_calibrate(
        volts, rough_starts(poses, 3), model, frames=90, background_at_frame=frame, fit_quality=fitted
    )
    assert result.report["quality_factor_fitted"] == fitted
    assert (result.report["inverse_quality_factor_se"] is not None) == fitted
    assert result.report["quality_factor"] == result.profile.quality_factor == 0  # the model's, or fitted: none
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
    # the hand's size held at the default it is: fitted, it trades with the palm gains (1.6 % off, within their
    # wider stated errors), which is not what this test is about
    result = self_calibrate(volts, starts, model, frames=90, hand_scale=1.0)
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
    assert report["quality_factor_fitted"] and report["hand_scale_fitted"]  # --quality-factor auto, --hand-scale fit
    assert report["quality_factor"] == profile.quality_factor
    # the coverage of the start poses in the report; what it leaves undetermined said as a warning, and only then
    missing = report["coverage"]["undetermined"]
    assert bool(missing) == ("undetermined (predicted standard errors above the targets)" in result.stderr)
    assert all(name in result.stderr for name in missing)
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


@pytest.mark.parametrize("quality, told, fitted", [("auto", 0.0, True), (0.0, 0.0, False), (80.0, 80.0, False)])
def test_without_truth_the_quality_factor_option_reaches_the_joint_fit(
    derived_runs, monkeypatch, quality, told, fitted
):
    """``calibrate_without_truth``'s ``quality`` (``--quality-factor``): auto has the joint fit fit the quality factor
    from the nominal model's; none or a number is told to the model and held. The start poses and the
    joint fit are stand-ins that record what they were given (each is tested above)."""
    from maghand.classical import selfcal
    from maghand.cli.calibrate import calibrate_without_truth
    from maghand.live import offline

    sim, rec = unit_session(8, 60, seed=9)
    given = {}

    def start_poses(thinned, live):
        given.update(start_scale=live.settings.hand_scale)
        return {"pose": thinned.pose, "valid": np.ones(thinned.n_frames, bool), "hand": "right"}

    monkeypatch.setattr(offline, "estimate_recording", start_poses)

    def joint_fit(volts, poses, model, frames, source, fit_quality, hand_scale):
        given.update(model=model, fit_quality=fit_quality, hand_scale=hand_scale)
        return SimpleNamespace(profile=None, report={})

    monkeypatch.setattr(selfcal, "self_calibrate", joint_fit)
    scale = None if quality == "auto" else 1.04  # --hand-scale: fit (None) and a size told, alongside
    _, report = calibrate_without_truth(rec, sim, "unit", derived_runs / "general", quality=quality, scale=scale)
    assert given["model"].device.quality_factor == told and given["model"].device.mutual_coupling == (told > 0)
    assert given["fit_quality"] == fitted
    assert given["hand_scale"] == given["start_scale"] == scale  # a told size also starts the poses at it
    # the motion's coverage asks only for what the fit fits
    assert ("hand_scale_se" in report["coverage"]) == (scale is None)
    assert ("inverse_quality_se" in report["coverage"]) == fitted
