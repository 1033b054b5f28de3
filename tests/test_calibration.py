"""Calibration to one device: the fit recovers a known simulated unit; bad recordings are refused by name."""

import json
import re
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from maghand.classical.calibrate import CalibrationError, apply_profile, calibrate
from maghand.io import recording
from maghand.io.recording import Recording
from maghand.forward.device import DeviceProfile, DeviceProfileError
from maghand.sim.simulator import Simulator, SimulatorConfig
from maghand.sim.units import planted_unit, without_truth

from tests.conftest import COMMITTED, ROOT

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)


def _unit(tmp_path, seed=5):
    """A unit with uniform +-3 % coil and +-10 % marker gains and a background of 2 noise sigmas."""
    profile = planted_unit(seed, Simulator().noise_std[0, 0])
    return profile, profile.save(tmp_path / "true_device.json")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cal")
    true, path = _unit(tmp)
    unit = Simulator(SimulatorConfig(device_profile=str(path)))
    return true, unit.session("free", 1800, seed=11), tmp  # 60 s at 30 Hz, recorded (noisy) ground truth


def test_the_fit_recovers_the_unit_from_its_recorded_ground_truth(session):
    true, rec, _ = session
    fitted, report = calibrate(rec, Simulator())
    product = fitted.marker_gains[:, None] * fitted.coil_gains
    true_product = true.marker_gains[:, None] * true.coil_gains
    error = np.abs(product / true_product - 1)
    assert np.median(error) < 0.03 and np.median(np.abs(true_product - 1)) > 0.04  # better than not calibrating
    sigma = Simulator().noise_std[0, 0]
    assert np.median(np.abs(fitted.background_v - true.background_v)) < sigma
    assert report["frames_used"] == int(rec.valid.sum()) and report["uncalibrated_markers"] == []
    assert all(u is not None and u > 0 for u in fitted.uncertainty["coil_gains"])
    # corrected voltages are the nominal tracker's, to within the fit's accuracy
    corrected = apply_profile(rec, fitted).voltages
    nominal = Simulator().voltages(rec.pose_true, noise=False)

    def excess_rms(v):  # what is left beyond the white noise, V
        return np.sqrt(max(np.mean((v - nominal) ** 2) - sigma**2, 0.0))

    assert excess_rms(corrected) < 0.75 * excess_rms(rec.voltages)  # the rest: the ground truth's error biases the fit


def test_bad_recordings_are_refused_with_the_reason(session):
    _, rec, _ = session
    with pytest.raises(CalibrationError, match="at least 300"):
        calibrate(rec.subset(slice(0, 200)), Simulator())
    none_valid = without_truth(rec)
    with pytest.raises(CalibrationError, match="no frame has valid ground truth"):
        calibrate(none_valid, Simulator())
    still = np.repeat(rec.pose_true[:1], 600, axis=0)
    volts = Simulator().voltages(still, rng=np.random.default_rng(0)).astype(np.float32)
    frozen = recording.Recording(np.arange(600) / 30.0, volts, still, np.ones(600, bool), attrs=rec.attrs)
    with pytest.raises(CalibrationError, match="hardly moved"):
        calibrate(frozen, Simulator())


def test_cli_fits_and_applies_and_refuses_a_profile_for_another_tracker(session):
    _, rec, tmp = session
    source = recording.save(rec, tmp / "rec.h5")
    run = [sys.executable, str(ROOT / "reproduce" / "calibrate.py"), "--quiet"]
    # the unit's markers do not resonate (a planted unit): told so, the quality factor is not fitted
    fit = subprocess.run(
        run
        + ["--recording", str(source), "--out", str(tmp / "device.json"), "--quality-factor", "none", "--frames", "80"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert fit.returncode == 0, fit.stderr
    profile = json.loads((tmp / "device.json").read_text())
    assert profile["fit_report"]["frames_used"] > 300 and len(profile["coil_gains"]) == 32
    assert profile["quality_factor"] == 0 and not profile["fit_report"]["quality_factor_fitted"]
    applied = subprocess.run(
        run + ["--apply", str(tmp / "device.json"), "--recording", str(source), "--out", str(tmp / "corrected.h5")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert applied.returncode == 0, applied.stderr
    corrected = recording.load(tmp / "corrected.h5")
    np.testing.assert_allclose(
        corrected.voltages, DeviceProfile.load(tmp / "device.json").correct(rec.voltages), rtol=1e-5, atol=1e-9
    )
    assert corrected.attrs["device_corrected"] is True or corrected.attrs["device_corrected"] == 1
    five = dict(
        profile, marker_gains=[1.0] * 5, background_v=[[0.0] * 32] * 5, background_quadrature_v=[[0.0] * 32] * 5
    )
    (tmp / "five.json").write_text(json.dumps(five))
    refused = subprocess.run(
        run + ["--apply", str(tmp / "five.json"), "--recording", str(source), "--out", str(tmp / "x.h5")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert refused.returncode == 2 and "marker_gains" in refused.stderr and not (tmp / "x.h5").exists()


def test_a_profile_can_be_the_training_target(session, tmp_path):
    from maghand.config import load_config
    from maghand.sim.sessions import simulator_from_config

    true, _, tmp = session
    config = load_config()
    config["simulator"]["device_profile"] = str(tmp / "true_device.json")
    np.testing.assert_array_equal(simulator_from_config(config).device.coil_gains, true.coil_gains)


def test_the_adapter_refuses_a_profile_that_does_not_fit_its_model(tmp_path):
    from maghand.live.estimate import LiveEstimator

    bad = DeviceProfile.nominal(5)
    bad.save(tmp_path / "five.json")
    with pytest.raises(DeviceProfileError, match="shape"):
        LiveEstimator({"auto": COMMITTED / "paper"}, device=tmp_path / "five.json")


def test_the_adapter_corrects_each_frame_before_the_network(session):
    """The network reads the frames corrected by the profile (tests/test_device_fit.py: the refined fit is told the
    unit instead)."""
    from maghand.io import protocol
    from maghand.live.estimate import LiveEstimator

    true, rec, tmp = session
    plain = LiveEstimator({"auto": COMMITTED / "paper"}, estimator="net")
    corrected = LiveEstimator({"auto": COMMITTED / "paper"}, device=tmp / "true_device.json", estimator="net")
    for k in range(8):
        raw = rec.voltages[k]
        a = corrected.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=raw), k / 30)
        fixed = true.correct(raw).astype(np.float32)
        b = plain.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=fixed), k / 30)
        np.testing.assert_allclose(a[0][0]["palm_position"], b[0][0]["palm_position"], atol=1e-6)
        np.testing.assert_array_equal(a[1], raw)  # what is recorded is the measurement, uncorrected


def test_a_profile_that_shrinks_every_frame_reads_no_signal(tmp_path):
    """The no-signal check looks at what the model sees (after the correction): gains of 3 x 3 (the largest a
    profile may hold) divide a weak frame below the threshold, and no record is valid."""
    from maghand.live.estimate import LiveEstimator
    from maghand.live.plausibility import MIN_SIGNAL_V

    nominal = DeviceProfile.nominal(7)
    DeviceProfile(np.full(32, 3.0), np.full(7, 3.0), nominal.background_v, nominal.background_quadrature_v).save(
        tmp_path / "strong.json"
    )
    live = LiveEstimator({"auto": COMMITTED / "general"}, runtime="litert", device=tmp_path / "strong.json")
    rec = Simulator().session("paper", 3, seed=1)
    for k, volts in enumerate(rec.voltages):
        weak = volts * (4 * MIN_SIGNAL_V / np.abs(volts).max())  # 4x the threshold as measured, 4/9 after it
        records, _, _ = live.estimate_frame(k, k * 33_333, weak.astype(float), 0.0)
        assert not records[0]["valid"] and "no signal" in records[0]["warnings"]


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda d: d.update(coil_gains=[1000.0] * 32), "coil_gains'[0] is 1000.0"),
        (lambda d: d.update(coil_gains=[1e300] * 32), "coil_gains'[0] is 1e+300"),
        (lambda d: d.update(marker_gains=[1.0] * 6 + [0.2]), "marker_gains'[6] is 0.2"),
        (lambda d: d.update(marker_gains=[3.0] * 7, coil_gains=[3.0] * 31 + [3.01]), "coil_gains'[31] is 3.01"),
        (lambda d: d.update(drift_std_v_per_s=-1e-6), "'drift_std_v_per_s' must be a finite number >= 0"),
        (lambda d: d.update(mutual_coupling="yes"), "'mutual_coupling' must be true or false"),
    ],
)
def test_a_profile_outside_the_physical_range_is_refused_by_the_adapter(tmp_path, change, words):
    """Gains beyond GAIN_RANGE of nominal would make poses up from any input: refused, naming key and value."""
    from maghand.live.estimate import LiveEstimator

    data = DeviceProfile.nominal(7).to_dict()
    change(data)
    (tmp_path / "p.json").write_text(json.dumps(data))
    with pytest.raises(DeviceProfileError, match=re.escape(words)):
        LiveEstimator({"auto": COMMITTED / "general"}, runtime="litert", device=tmp_path / "p.json")


def test_gains_at_the_edge_of_the_range_are_accepted_and_a_background_as_large_as_the_signal_is_not(tmp_path):
    """GAIN_RANGE is inclusive; the background limit is MAX_BACKGROUND_FRACTION of the reference peak."""
    from maghand.forward.device import GAIN_RANGE, MAX_BACKGROUND_FRACTION
    from maghand.forward.model import reference_peak_v

    low, high = GAIN_RANGE
    edge = DeviceProfile(np.r_[low, np.full(31, high)], np.full(7, high), np.zeros((7, 32)), np.zeros((7, 32)))
    peak = reference_peak_v(Simulator().tracker)
    edge.check_plausible(peak)
    limit = MAX_BACKGROUND_FRACTION * peak
    background = np.zeros((7, 32))
    background[3, 17] = 0.999 * limit
    replace(edge, background_v=background).check_plausible(peak)
    background[3, 17] = 1.001 * limit
    with pytest.raises(DeviceProfileError, match="not far below the signal"):
        replace(edge, background_v=background).check_plausible(peak)
    quadrature = np.zeros((7, 32))
    quadrature[0, 0] = -1.001 * limit
    with pytest.raises(DeviceProfileError, match="not far below the signal"):
        replace(edge, background_quadrature_v=quadrature).check_plausible(peak)


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda v: np.zeros_like(v), "every voltage is zero"),
        (lambda v: np.full_like(v, 1e-3), "constant voltages carry no motion"),
        (lambda v: v * 1e30, "not a plausible unit"),
        (lambda v: v * 0.1, "not a plausible unit"),
    ],
)
def test_calibration_refuses_voltages_that_carry_nothing(session, tmp_path, make, words):
    """All-zero, constant, x1e30 or x1e-3 voltages gave exit 0 and a meaningless profile; now exit 2, no file."""
    _, rec, _ = session
    bad = Recording(rec.time, make(rec.voltages).astype(np.float32), rec.pose, rec.valid, attrs=rec.attrs)
    path = tmp_path / "bad.h5"
    recording.save(bad, path)
    out = tmp_path / "device.json"
    result = subprocess.run(
        [sys.executable, "reproduce/calibrate.py", "--recording", str(path), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2 and words in result.stderr and "bad.h5" in result.stderr, result.stderr[-500:]
    assert not out.exists()


def test_fit_slopes_alone_is_exact_for_noise_free_lines_with_distinct_slopes_and_offsets():
    from maghand.classical.calibrate import fit_slopes

    rng = np.random.default_rng(8)
    predicted = rng.normal(size=(400, 3, 4))
    slope = rng.uniform(0.5, 2.0, size=(3, 4))
    offset = rng.normal(size=(3, 4))
    fitted, se = fit_slopes(slope * predicted + offset, predicted)
    np.testing.assert_allclose(fitted, slope, rtol=1e-10)
    assert np.all(se < 1e-8)
    # with noise on the measurement only, the standard error is the spread of the fitted slope over repeats
    draws = np.array(
        [
            fit_slopes(slope * predicted + offset + 0.05 * rng.normal(size=predicted.shape), predicted)
            for _ in range(200)
        ]
    )
    np.testing.assert_allclose(draws[:, 0].std(axis=0) / draws[:, 1].mean(axis=0), 1.0, atol=0.2)


def test_factor_gains_alone_recovers_each_factor_in_its_documented_gauge():
    """Slopes that are exactly b_i a_j: the coil gains come back divided by their geometric mean (the gauge:
    geometric mean 1), the marker gains carry the common scale; each factor checked, not their product."""
    from maghand.classical.calibrate import factor_gains

    rng = np.random.default_rng(9)
    marker, coil = rng.uniform(0.8, 1.3, 7), rng.uniform(0.9, 1.2, 32)
    slopes = marker[:, None] * coil[None, :]
    se = np.full_like(slopes, 1e-3) * rng.uniform(0.5, 2.0, slopes.shape)
    m, c, m_se, c_se = factor_gains(slopes, se)
    geometric_mean = np.exp(np.mean(np.log(coil)))
    np.testing.assert_allclose(c, coil / geometric_mean, rtol=1e-6)
    np.testing.assert_allclose(m, marker * geometric_mean, rtol=1e-6)
    assert abs(np.mean(np.log(c))) < 1e-9
    assert np.all(m_se > 0) and np.all(c_se > 0) and np.all(np.isfinite(m_se)) and np.all(np.isfinite(c_se))
    # a marker whose channels carried nothing: gain 1, infinite uncertainty; the others unchanged
    se[2] = np.inf
    m2, c2, m2_se, _ = factor_gains(slopes, se)
    assert m2[2] == 1.0 and np.isinf(m2_se[2])
    np.testing.assert_allclose(np.delete(m2, 2), np.delete(m, 2), rtol=1e-6)


def test_the_calibrated_factors_follow_the_gauge_on_a_simulated_unit(session):
    """The fitted coil gains are the unit's divided by their geometric mean, the marker gains the unit's times it."""
    true, rec, _ = session
    fitted, _ = calibrate(rec, Simulator())
    geometric_mean = np.exp(np.mean(np.log(true.coil_gains)))
    assert abs(np.mean(np.log(fitted.coil_gains))) < 1e-6
    assert np.median(np.abs(fitted.coil_gains / (true.coil_gains / geometric_mean) - 1)) < 0.01
    assert np.median(np.abs(fitted.marker_gains / (true.marker_gains * geometric_mean) - 1)) < 0.03


def test_factor_gains_uncertainties_match_their_monte_carlo_spread():
    """The standard errors factor_gains returns are the spread of its estimates over repeated noisy slopes
    (an independent check of the weights, the covariance and the chain rule to the gains)."""
    from maghand.classical.calibrate import factor_gains

    rng = np.random.default_rng(10)
    marker, coil = rng.uniform(0.8, 1.3, 7), rng.uniform(0.9, 1.2, 32)
    truth = marker[:, None] * coil[None, :]
    relative = rng.uniform(0.005, 0.03, truth.shape)  # each slope's own relative error
    se = relative * truth
    draws = [factor_gains(truth * np.exp(relative * rng.standard_normal(truth.shape)), se) for _ in range(300)]
    m_hat, c_hat = np.array([d[0] for d in draws]), np.array([d[1] for d in draws])
    m_se, c_se = factor_gains(truth, se)[2:]
    np.testing.assert_allclose(m_hat.std(axis=0) / m_se, 1.0, atol=0.2)
    np.testing.assert_allclose(c_hat.std(axis=0) / c_se, 1.0, atol=0.25)


def test_calibration_uses_exactly_the_valid_frames_and_reports_them(session):
    """300 valid frames (the least accepted) are used, the others (their poses finite but flagged invalid) are
    not; 299 are refused; the report's counts and span are those frames'."""
    from maghand.classical.calibrate import MIN_FRAMES

    _, rec, _ = session
    usable = np.flatnonzero(rec.valid & np.all(np.isfinite(rec.pose), axis=1))
    chosen = usable[:: max(len(usable) // MIN_FRAMES, 1)][:MIN_FRAMES]
    valid = np.zeros(rec.n_frames, bool)
    valid[chosen] = True
    pose = np.where(np.isfinite(rec.pose), rec.pose, rec.pose_true)  # every pose finite, most of them flagged
    flagged = recording.Recording(rec.time, rec.voltages, pose, valid, pose_true=rec.pose_true, attrs=rec.attrs)
    _, report = calibrate(flagged, Simulator())
    assert report["frames_used"] == MIN_FRAMES and report["frames"] == rec.n_frames
    assert report["duration_s"] == pytest.approx(rec.time[chosen[-1]] - rec.time[chosen[0]])
    assert report["residual_over_noise_median"] == pytest.approx(
        report["residual_sigma_v_median"] / report["nominal_noise_sigma_v"]
    )
    valid[chosen[-1]] = False
    with pytest.raises(CalibrationError, match=f"{MIN_FRAMES - 1} frames with valid ground truth"):
        calibrate(recording.Recording(rec.time, rec.voltages, pose, valid, attrs=rec.attrs), Simulator())


def test_the_report_states_what_the_fit_used_and_found(session):
    """Each field of the fit report against an independent computation from the recording and the profile."""
    true, rec, _ = session
    rec = rec.subset(slice(150, None))  # a recording that does not start at t = 0
    fitted, report = calibrate(rec, Simulator(), source="unit-7")
    used = rec.valid & np.all(np.isfinite(rec.pose), axis=1)
    noise = Simulator().noise_std[0, 0]
    assert report["source"] == "unit-7" and report["frames"] == rec.n_frames
    assert report["frames_used"] == used.sum()
    assert report["duration_s"] == pytest.approx(rec.time[used][-1] - rec.time[used][0])
    assert report["nominal_noise_sigma_v"] == pytest.approx(noise)
    deviation = rec.voltages[used] - fitted.marker_gains[
        :, None
    ] * fitted.coil_gains * Simulator().forward_model().voltages(rec.pose[used])
    sigma = deviation.std(axis=0)
    assert report["residual_sigma_v_median"] == pytest.approx(np.median(sigma), rel=1e-4)
    assert report["residual_over_noise_median"] == pytest.approx(np.median(sigma) / noise, rel=1e-4)
    assert report["residual_over_noise_p95"] == pytest.approx(np.percentile(sigma / noise, 95), rel=1e-4)
    assert report["marker_gain_range"] == pytest.approx([fitted.marker_gains.min(), fitted.marker_gains.max()])
    assert report["coil_gain_range"] == pytest.approx([fitted.coil_gains.min(), fitted.coil_gains.max()])
    assert report["coil_gain_se_median"] == pytest.approx(np.median(fitted.uncertainty["coil_gains"]))
    assert report["marker_gain_se_median"] == pytest.approx(np.median(fitted.uncertainty["marker_gains"]))
    assert report["uncalibrated_markers"] == [] and report["uncalibrated_coils"] == []
    assert 0 <= report["weak_channels"] < 224 and "residual" in report["note"]
    np.testing.assert_allclose(fitted.uncertainty["background_v"], sigma / np.sqrt(used.sum()), rtol=1e-4)
    assert len(fitted.uncertainty["marker_gains"]) == 7 and len(fitted.uncertainty["coil_gains"]) == 32


def test_applying_a_profile_keeps_everything_but_the_voltages_and_says_so(session):
    true, rec, _ = session
    corrected = apply_profile(rec, true)
    assert corrected.voltages.dtype == np.float32 and corrected.attrs["device_corrected"] is True
    assert {k: v for k, v in corrected.attrs.items() if k != "device_corrected"} == rec.attrs
    np.testing.assert_array_equal(corrected.pose_true, rec.pose_true)
    assert set(corrected.extras) == set(rec.extras)
    np.testing.assert_allclose(corrected.voltages, true.correct(rec.voltages), rtol=1e-6, atol=1e-9)


def test_refusals_name_the_source_and_count_what_is_wrong(session):
    from maghand.classical.calibrate import check_signal

    _, rec, _ = session
    volts = rec.voltages[:50].astype(float)
    volts[[3, 7, 9]] = np.nan
    with pytest.raises(CalibrationError, match=r"^rec-9: 3 frames hold non-finite voltages"):
        check_signal(volts, 1e-4, "rec-9")
    flat = np.full((50, 7, 32), 1e-3)
    flat[:, 0, :10] += np.linspace(0, 1, 50)[:, None]  # 10 channels move, 214 do not
    with pytest.raises(CalibrationError, match=r"^rec-9: 214 of 224 channels do not change .* \(100 uV\)"):
        check_signal(flat, 1e-4, "rec-9")
    moving = np.repeat(np.linspace(0, 1, 50)[:, None, None], 224, axis=1).reshape(50, 7, 32) * 1e-3
    check_signal(moving, 1e-4, "rec-9")  # every channel changes by more than the noise: accepted
    with pytest.raises(CalibrationError, match=r"^rec-9: every voltage is zero"):
        check_signal(np.zeros((50, 7, 32)), 1e-4, "rec-9")
    five = Recording(
        rec.time,
        rec.voltages[:, :5],
        rec.pose,
        rec.valid,
        attrs={**rec.attrs, "marker_frequencies_hz": rec.attrs["marker_frequencies_hz"][:5]},
    )
    with pytest.raises(CalibrationError, match=r"^cal: 5 markers, the nominal tracker has 7"):
        calibrate(five, Simulator(), source="cal")


def test_a_non_positive_slope_is_left_out_of_the_gain_fit_and_uncertainties_are_strict_json():
    from maghand.classical.calibrate import factor_gains, fitted_profile
    from maghand.forward.physics import Tracker

    rng = np.random.default_rng(12)
    marker, coil = rng.uniform(0.8, 1.3, 7), rng.uniform(0.9, 1.2, 32)
    slopes = marker[:, None] * coil[None, :] * np.exp(0.01 * rng.standard_normal((7, 32)))
    se = 0.01 * slopes
    reference = factor_gains(
        np.where(np.arange(224).reshape(7, 32) == 40, 1.0, slopes),
        np.where(np.arange(224).reshape(7, 32) == 40, np.inf, se),
    )
    bad = slopes.copy()
    bad[1, 8] = -0.5  # channel 40: a slope of the wrong sign carries no gain
    result = factor_gains(bad, se)
    for a, b in zip(result[:2], reference[:2]):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    coil_se = np.r_[1.5, np.inf, np.nan, -2.0, np.zeros(28)]
    errors = (coil_se, np.full(7, np.inf), np.full((7, 32), 1e-7))
    profile = fitted_profile(np.ones(32), np.ones(7), np.zeros((7, 32)), errors, Tracker(), "cal")
    assert profile.uncertainty["coil_gains"][:4] == [1.5, None, None, -2.0]
    assert profile.uncertainty["marker_gains"] == [None] * 7
    assert np.array(profile.uncertainty["background_v"]).shape == (7, 32)


@pytest.mark.parametrize(
    "hint, ending", [("", r"failed calibration$"), ("another tracker?", r" \(another tracker\?\)$")]
)
def test_an_implausible_fitted_profile_is_refused_with_the_hint(hint, ending):
    from maghand.classical.calibrate import fitted_profile
    from maghand.forward.physics import Tracker

    errors = (np.zeros(32), np.zeros(7), np.zeros((7, 32)))
    fitted_profile(np.ones(32), np.ones(7), np.zeros((7, 32)), errors, Tracker(), "cal", hint)  # plausible
    with pytest.raises(CalibrationError, match=r"^the fit is not a plausible unit.*" + ending):
        fitted_profile(np.ones(32), np.ones(7), np.full((7, 32), 1.0), errors, Tracker(), "cal", hint)  # 1 V


def test_calibration_uses_the_nominal_model_it_is_given(session):
    true, rec, _ = session
    quieter = Simulator(SimulatorConfig(snr_db=46.0))
    _, report = calibrate(rec, quieter)
    assert report["nominal_noise_sigma_v"] == pytest.approx(quieter.noise_std[0, 0])
    assert report["nominal_noise_sigma_v"] < Simulator().noise_std[0, 0]


def test_markers_the_motion_never_excited_are_named_and_keep_gain_one():
    """In the paper's motion the two back-of-hand markers hardly move (docs/simulator.md): they are listed as
    uncalibrated, their gains stay 1 with no uncertainty, the others are fitted."""
    rec = Simulator().session("paper", 900, seed=2)
    profile, report = calibrate(rec, Simulator())
    assert report["uncalibrated_markers"] == [5, 6] and report["uncalibrated_coils"] == []
    assert all(isinstance(i, int) for i in report["uncalibrated_markers"])
    assert profile.marker_gains[5] == profile.marker_gains[6] == 1.0
    assert profile.uncertainty["marker_gains"][5] is None and profile.uncertainty["marker_gains"][6] is None
    assert all(u is not None for u in profile.uncertainty["marker_gains"][:5])


def test_in_process_refusals_name_the_source(session):
    """The same refusals as the command line's, called directly (so that a mutation tool tracing this process
    sees which test covers them): the source named first."""
    _, rec, _ = session
    zero = Recording(rec.time, np.zeros_like(rec.voltages), rec.pose, rec.valid, attrs=rec.attrs)
    with pytest.raises(CalibrationError, match=r"^lab-3: every voltage is zero"):
        calibrate(zero, Simulator(), source="lab-3")
    huge = Recording(rec.time, (rec.voltages * 1e30).astype(np.float32), rec.pose, rec.valid, attrs=rec.attrs)
    hint = (
        r"\(scale of the voltages against the nominal tracker: [0-9.]+e\+(29|30); wrong units or another tracker\?\)$"
    )
    with pytest.raises(CalibrationError, match=r"not a plausible unit, so no profile is written: lab-3: .*" + hint):
        calibrate(huge, Simulator(), source="lab-3")
    other = dict(rec.attrs, marker_frequencies_hz=[1e5 + 1e3 * k for k in range(7)])
    elsewhere = Recording(rec.time, rec.voltages, rec.pose, rec.valid, attrs=other)
    words = r"^lab-3: field 'marker_frequencies_hz': .* Hz, the nominal tracker expects .* Hz \(another device\)$"
    with pytest.raises(CalibrationError, match=words):
        calibrate(elsewhere, Simulator(), source="lab-3")
    for key in ("coil_pitch_m", "coil_radius_m"):
        wider = Recording(rec.time, rec.voltages, rec.pose, rec.valid, attrs=dict(rec.attrs, **{key: 0.5}))
        words = rf"^lab-3: field '{key}': 0.5 m, the nominal tracker was trained for .* m \(another device\)$"
        with pytest.raises(CalibrationError, match=words):
            calibrate(wider, Simulator(), source="lab-3")


def test_a_marker_whose_every_slope_is_non_positive_is_not_calibrated():
    from maghand.classical.calibrate import factor_gains

    rng = np.random.default_rng(13)
    slopes = rng.uniform(0.9, 1.1, (7, 32))
    slopes[4] = -rng.uniform(0.5, 1.0, 32)
    marker, coil, marker_se, coil_se = factor_gains(slopes, 0.01 * np.abs(slopes))
    assert marker[4] == 1.0 and np.isinf(marker_se[4])
    assert np.all(np.isfinite(np.delete(marker_se, 4))) and np.all(np.isfinite(coil_se))


def test_a_slopes_standard_error_is_the_reverse_regressions_over_n_minus_2():
    """fit_slopes' standard error against numpy's own: the reverse regression (predicted on measured) by
    np.polyfit with its covariance (scaled by the residuals over n - 2 degrees of freedom), its slope b and error
    s_b carried to the slope 1 / b as s_b / b^2. Few frames (12), so that n - 1 or n would differ by 5-10 %."""
    from maghand.classical.calibrate import fit_slopes

    rng = np.random.default_rng(4)
    predicted = rng.normal(size=(12, 2, 3))
    measured = 1.3 * predicted + 0.2 + 0.1 * rng.normal(size=predicted.shape)
    slope, se = fit_slopes(measured, predicted)
    for i in range(2):
        for j in range(3):
            (b, _), cov = np.polyfit(measured[:, i, j], predicted[:, i, j], 1, cov=True)
            assert slope[i, j] == pytest.approx(1 / b, rel=1e-10)
            assert se[i, j] == pytest.approx(np.sqrt(cov[0, 0]) / b**2, rel=1e-10)


def test_half_the_channels_changing_is_enough_signal_and_one_fewer_is_not():
    """check_signal refuses when fewer than half the channels change by more than the noise: 32 of 64 changing
    pass, 31 are refused naming the 33 that do not."""
    from maghand.classical.calibrate import check_signal

    rng = np.random.default_rng(0)
    measured = np.full((50, 2, 32), 1e-3)
    measured[:, 0, :] += 1e-2 * rng.normal(size=(50, 32))  # marker 0's 32 channels change, marker 1's do not
    check_signal(measured, 1e-4, "rec.h5")
    measured[:, 0, 5] = 1e-3
    with pytest.raises(CalibrationError, match="rec.h5: 33 of 64 channels do not change"):
        check_signal(measured, 1e-4, "rec.h5")


def test_a_drift_needs_three_frames_and_a_ramp_without_scatter_is_taken_whole():
    """fitted_drift: with fewer than 3 frames of weight 1 there is no ramp to tell from the constant (every term
    zero, not the 0/0 of a line through two points); from 3 frames on a ramp common to the channels is found. A
    ramp exact in every channel (no scatter, so no doubt) is kept whole, and its shift at the frame asked for is
    the ramp's value there less its mean over the frames: rate x (at - mean index)."""
    from maghand.classical.calibrate import fitted_drift

    frames = np.array([0, 10, 20, 40])
    rate = np.linspace(1e-6, 4e-6, 14).reshape(2, 7)
    ramp = (frames - frames.mean())[:, None, None] * rate
    for weights in ([1, 1, 0, 0], [0, 1, 0, 1]):
        drift = fitted_drift(ramp, frames, np.array(weights, float), 40)
        for part in (drift.rate_v_per_frame, drift.shift_v, drift.shift_se_v):
            np.testing.assert_array_equal(part, 0.0)
    kept = np.array([1, 1, 0, 1], float)
    used = frames[kept > 0]
    exact = (used - used.mean())[:, None, None] * rate
    residual = np.zeros((4, 2, 7))
    residual[kept > 0] = exact
    drift = fitted_drift(residual, frames, kept, 0)
    np.testing.assert_allclose(drift.rate_v_per_frame, rate, rtol=1e-9)
    np.testing.assert_allclose(drift.shift_v, (0 - used.mean()) * rate, rtol=1e-9)
    np.testing.assert_allclose(drift.shift_se_v, 0.0, atol=1e-15)


def test_a_channel_whose_slope_is_exactly_zero_adds_no_drift_and_no_uncertainty():
    """Residuals symmetric in time (a, b, b, a over equally spaced frames: the least-squares slope exactly 0) in
    every channel: the channels' rates are all noise, the shrinkage keeps none of them, so neither a shift nor its
    standard error is added to the background (an error of the unshrunk rate would be |lever| x its spread)."""
    from maghand.classical.calibrate import fitted_drift

    rng = np.random.default_rng(2)
    a, b = rng.normal(0, 1e-4, (2, 3, 32))
    residual = np.stack([a, b, b, a])
    drift = fitted_drift(residual, np.arange(4) * 30, np.ones(4), 0)
    np.testing.assert_allclose(drift.rate_v_per_frame, 0.0, atol=1e-18)  # V a frame: zero but for rounding
    np.testing.assert_array_equal(drift.shift_v, 0.0)
    np.testing.assert_array_equal(drift.shift_se_v, 0.0)


def _gain_product_error(profile: DeviceProfile, unit: DeviceProfile) -> float:
    """Median relative error of the coil x marker gain products (the gauge-free part) against the unit's."""
    fitted = np.outer(profile.marker_gains, profile.coil_gains)
    return float(np.median(np.abs(fitted / np.outer(unit.marker_gains, unit.coil_gains) - 1)))


def test_the_command_with_truth_refines_the_closed_form_by_the_joint_fit_from_the_optical_poses(session):
    """``maghand calibrate`` on a recording with (noisy optical) truth: the joint fit of the unit and the poses,
    started from the optical poses, recovers the planted unit's gain products and background better than the
    closed form on the same poses, whose error the optical noise sets; the report says which fit it is."""
    from maghand.cli.calibrate import calibrate_with_truth

    true, rec, _ = session
    closed, _ = calibrate(rec, Simulator())
    profile, report = calibrate_with_truth(rec, Simulator(), "cal", frames=120)  # 120 of the default 240: faster
    assert report["method"].startswith("joint fit") and "optical" in report["method"]
    assert report["quality_factor"] == 0 and report["quality_factor_fitted"]  # auto: fitted, none
    assert report["frames_used"] == int(np.sum(rec.valid & np.all(np.isfinite(rec.pose), axis=1)))
    assert report["closed_form"]["marker_gain_range"] == [
        float(closed.marker_gains.min()),
        float(closed.marker_gains.max()),
    ]
    joint_error, closed_error = _gain_product_error(profile, true), _gain_product_error(closed, true)
    assert joint_error < 0.01 and joint_error < closed_error, (joint_error, closed_error)
    sigma = Simulator().noise_std[0, 0]
    background = lambda p: float(np.sqrt(np.mean((p.background_v - true.background_v) ** 2)) / sigma)  # noqa: E731
    assert background(profile) < background(closed), (background(profile), background(closed))
    coverage = report["coverage"]  # of the optical poses (maghand.classical.coverage; tests/test_coverage.py)
    assert coverage["frames"] == 120 and coverage["hand_scale_se"] > 0 and "inverse_quality_se" in coverage


def test_with_truth_a_recording_the_joint_fit_refuses_keeps_the_closed_form_and_says_why(session, monkeypatch, caplog):
    """Where the joint fit refuses the recording (a motion it cannot separate the unit with), the closed form
    against the optical poses is the profile, with the refusal in the report and the log."""
    import logging

    from maghand.classical import selfcal
    from maghand.classical.calibrate import CalibrationError
    from maghand.cli.calibrate import calibrate_with_truth

    true, rec, _ = session

    def refuse(*args, **kwargs):
        raise CalibrationError("cal: the palm moved 12 mm across the array")

    monkeypatch.setattr(selfcal, "self_calibrate", refuse)
    with caplog.at_level(logging.WARNING, logger="maghand"):
        profile, report = calibrate_with_truth(rec, Simulator(), "cal")
    closed, _ = calibrate(rec, Simulator())
    np.testing.assert_array_equal(profile.marker_gains, closed.marker_gains)
    assert report["method"].startswith("closed form") and "12 mm" in report["joint_fit_refused"]
    assert "closed-form profile" in caplog.text and "12 mm" in caplog.text


def test_with_truth_a_left_hand_recording_is_fitted_with_left_hand_kinematics(tmp_path, monkeypatch):
    """The recording's ``hand`` attribute chooses the kinematics of both fits: a left hand's recording (the
    closed form alone, the joint fit refused) recovers the planted unit's gain products within 2 %, where the
    right hand's kinematics at the same poses put the markers elsewhere."""
    from maghand.classical import selfcal
    from maghand.classical.calibrate import CalibrationError
    from maghand.cli.calibrate import calibrate_with_truth

    true, path = _unit(tmp_path, seed=9)
    left = Simulator(SimulatorConfig(device_profile=str(path), hand_side="left"))
    rec = left.session("free", 600, seed=12)
    assert rec.attrs["hand"] == "left"

    def refuse(*args, **kwargs):
        raise CalibrationError("refused")

    monkeypatch.setattr(selfcal, "self_calibrate", refuse)
    profile, _ = calibrate_with_truth(rec, Simulator(), "left")
    assert _gain_product_error(profile, true) < 0.02
    try:
        right, _ = calibrate(rec, Simulator())
    except CalibrationError:
        return  # refused outright: as wrong as a fit can be
    assert _gain_product_error(right, true) > 2 * _gain_product_error(profile, true)


@pytest.mark.parametrize(
    "text, told",
    [
        ("auto", "auto"),
        ("none", 0.0),
        ("5", 5.0),
        ("80", 80.0),
        ("10000", 1e4),
        ("4.99", None),
        ("10001", None),
        ("nan", None),
        ("-80", None),
        ("Q80", None),
    ],
)
def test_the_quality_factor_option_is_auto_none_or_a_markers_q_within_its_range(text, told):
    """--quality-factor: auto fits it from the model as it is; none or a number is told to the
    model (with mutual coupling where it is a number) and held (not fitted); out of range or not a number: exit 2
    naming the range."""
    from maghand.cli.calibrate import build_parser, told_or_fitted
    from maghand.forward.model import ForwardModel

    argv = ["--recording", "r.h5", "--out", "d.json", "--quality-factor", text]
    if told is None:
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args(argv)
        assert exit_.value.code == 2
        return
    quality = build_parser().parse_args(argv).quality_factor
    assert quality == told
    model, fitted = told_or_fitted(ForwardModel(), quality)
    if told == "auto":
        assert fitted is True and model.device.quality_factor == ForwardModel().device.quality_factor
    else:
        assert fitted is False and model.device.quality_factor == told
        assert model.device.mutual_coupling == (told > 0)


def test_an_out_of_range_quality_factor_is_named_with_its_range(capsys):
    from maghand.cli.calibrate import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args(["--recording", "r.h5", "--out", "d.json", "--quality-factor", "2"])
    err = capsys.readouterr().err
    assert "--quality-factor" in err and "at least 5" in err and "auto, none" in err


@pytest.mark.parametrize(
    "text, told",
    [
        ("fit", None),
        ("0.5", 0.5),
        ("1.05", 1.05),
        ("2", 2.0),
        ("0.49", "refused"),
        ("2.01", "refused"),
        ("big", "refused"),
    ],
)
def test_the_hand_scale_option_is_fit_or_a_size_within_its_range(text, told, capsys):
    """--hand-scale: fit (None: the joint fit fits the size, the default) or a measured size held (0.5-2, the
    live estimator's range); outside it or not a number: exit 2 naming the range."""
    from maghand.cli.calibrate import build_parser

    argv = ["--recording", "r.h5", "--out", "d.json", "--hand-scale", text]
    if told == "refused":
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args(argv)
        assert exit_.value.code == 2 and "--hand-scale" in capsys.readouterr().err
        return
    assert build_parser().parse_args(argv).hand_scale == told
    assert build_parser().parse_args(argv[:4]).hand_scale is None  # the default: fitted


@pytest.mark.parametrize("quality, scale", [("auto", None), (80.0, 1.05)], ids=["fitted", "told"])
def test_with_truth_the_quality_factor_and_hand_scale_options_reach_both_fits(session, monkeypatch, quality, scale):
    """``calibrate_with_truth``'s ``quality`` and ``scale`` (``--quality-factor``, ``--hand-scale``): the closed form
    is made at the size told (the default where fitted) and the joint fit is handed both (stand-ins record what
    they were given; each fit is tested above)."""
    from maghand.classical import calibrate as closed_form
    from maghand.classical import selfcal
    from maghand.cli.calibrate import calibrate_with_truth

    _, rec, _ = session
    given = {}

    def closed(rec, model, source):
        given.update(closed_palm=model.hand.palm_sites[0].offset, closed_q=model.device.quality_factor)
        return "closed", {}

    def joint_fit(volts, poses, model, frames, source, fit_quality, hand_scale):
        given.update(fit_quality=fit_quality, hand_scale=hand_scale, joint_q=model.device.quality_factor)
        raise RuntimeError("stand-in")

    monkeypatch.setattr(closed_form, "calibrate", closed)
    monkeypatch.setattr(selfcal, "self_calibrate", joint_fit)
    with pytest.raises(RuntimeError, match="stand-in"):
        calibrate_with_truth(rec, Simulator(), "cal", quality=quality, scale=scale)
    default = np.asarray(Simulator().hand.palm_sites[0].offset)
    np.testing.assert_allclose(given["closed_palm"], default * (scale or 1.0))
    assert given["hand_scale"] == scale and given["fit_quality"] == (quality == "auto")
    assert given["closed_q"] == given["joint_q"] == (0.0 if quality == "auto" else quality)
