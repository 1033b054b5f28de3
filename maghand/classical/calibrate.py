"""Calibration to one device: per-coil gains, per-marker gains and background offsets from a recording.

Model of every channel (marker i, coil j) over the frames n of a recording
with ground truth:

    V[n, i, j] = b_i a_j P[n, i, j] + o_ij + noise,

where P is the nominal simulator's voltage at the recorded pose (the optical
ground truth, never the simulator's exact pose), a_j the coil gains, b_i the
marker gains and o_ij the in-phase background. Each channel is a straight
line fitted in closed form (slope s_ij = b_i a_j, intercept o_ij, both with
standard errors); the slopes are then factored into coil and marker gains by
weighted least squares on log s_ij = log b_i + log a_j (the gauge: the coil
gains' geometric mean is 1, the common scale goes to the markers; a
correction only ever uses the products). Drift, jitter and crosstalk are not
fitted: they show up in the report's residual, in units of the noise.
"""

from __future__ import annotations

from maghand.errors import MaghandError
import logging
from dataclasses import dataclass

import numpy as np

from maghand.io.recording import Recording, RecordingError
from maghand.io.recording import check_compatible
from maghand.forward.device import DeviceProfile, DeviceProfileError
from maghand.forward.model import forward_of, reference_peak_v
from maghand.forward.physics import Tracker

log = logging.getLogger(__name__)

#: Fewest valid ground-truth frames a calibration accepts (10 s at 30 Hz).
MIN_FRAMES = 300
#: A channel's signal must vary over the recording by this many noise sigmas, or slope and offset are confounded.
MIN_SIGNAL_SPREAD_SIGMAS = 5.0


class CalibrationError(MaghandError, ValueError):
    """A recording cannot calibrate the device; the message says why."""


def fit_slopes(measured: np.ndarray, predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slope (M, 32) and its standard error of the line measured = slope * predicted + offset per channel, over
    axis 0 (frames); the offset (the background) is fitted afterwards against the factored gains.

    Fitted as the reverse regression (predicted on measured), inverted: the
    predicted voltages carry the ground truth's error (a few degrees of Leap
    noise move a fingertip by millimetres), the measured ones only the
    tracker's white noise. Ordinary least squares of measured on predicted
    would shrink the slope by var(error) / var(signal) (errors in the
    regressor); the reverse regression is biased only by the tracker noise.
    """
    n = measured.shape[0]
    x_mean, y_mean = predicted.mean(axis=0), measured.mean(axis=0)
    dx, dy = predicted - x_mean, measured - y_mean
    syy = np.sum(dy * dy, axis=0)
    reverse = np.sum(dx * dy, axis=0) / syy  # predicted per measured volt
    residual = dx - reverse * dy
    reverse_se = np.sqrt(np.sum(residual**2, axis=0) / (n - 2) / syy)
    return 1.0 / reverse, reverse_se / reverse**2


def factor_gains(slope: np.ndarray, slope_se: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Marker gains (M,), coil gains (32,) and their standard errors from slopes s_ij = b_i a_j (weighted, in log)."""
    m, c = slope.shape
    usable = slope > 0
    if not usable.all():
        log.warning(f"{np.sum(~usable)} channels with a non-positive slope left out of the gain fit")
    weight = np.where(usable, (slope / np.where(usable, slope_se, 1.0)) ** 2, 0.0)  # 1 / var(log s)
    rows, cols = np.nonzero(usable)
    design = np.zeros((len(rows) + 1, m + c))
    design[np.arange(len(rows)), rows] = 1.0
    design[np.arange(len(rows)), m + cols] = 1.0
    design[-1, m:] = 1.0  # gauge: sum of log coil gains = 0
    target = np.append(np.log(slope[rows, cols]), 0.0)
    w = np.append(weight[rows, cols], weight.max() * 1e3)
    sqrt_w = np.sqrt(w)[:, None]
    solution, *_ = np.linalg.lstsq(design * sqrt_w, target * sqrt_w[:, 0], rcond=None)
    covariance = np.linalg.pinv((design * sqrt_w).T @ (design * sqrt_w))
    se = np.sqrt(np.clip(np.diag(covariance), 0, None))
    # A marker or coil none of whose channels carried signal is not determined: gain 1, infinite uncertainty.
    seen = np.concatenate([weight.sum(axis=1), weight.sum(axis=0)]) > 0
    solution, se = np.where(seen, solution, 0.0), np.where(seen, se, np.inf)
    marker, coil = np.exp(solution[:m]), np.exp(solution[m:])
    return marker, coil, marker * se[:m], coil * se[m:]


def calibrate(rec: Recording, model=None, source: str = "<recording>") -> tuple[DeviceProfile, dict]:
    """Fit a device profile to a recording with ground truth; returns it and a fit report (JSON-ready).

    Raises CalibrationError for a recording that cannot do it: too few valid
    frames, or a hand that hardly moved (see MIN_FRAMES, MIN_SIGNAL_SPREAD_SIGMAS). ``model``: the nominal
    forward model (a ForwardModel, or a Simulator's; default the paper's tracker, right hand, 40 dB).
    """
    model = forward_of(model)
    if rec.n_markers != model.n_markers:
        raise CalibrationError(f"{source}: {rec.n_markers} markers, the nominal tracker has {model.n_markers}")
    nominal = {  # a recording of another device (frequencies, coil pitch) is not calibrated against this tracker
        "input_shape": [1, model.n_markers, 32],
        "marker_frequencies_hz": list(model.tracker.markers.frequencies_hz),
        "coil_layout": {"pitch_m": model.tracker.coils.pitch, "radius_m": model.tracker.coils.radius},
    }
    try:
        check_compatible(rec, nominal, source)
    except RecordingError as err:
        raise CalibrationError(str(err).replace("the model", "the nominal tracker")) from None
    valid = rec.valid & np.all(np.isfinite(rec.pose), axis=1)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise CalibrationError(f"{source}: no frame has valid ground truth; calibration needs the optical pose")
    if n_valid < MIN_FRAMES:
        raise CalibrationError(
            f"{source}: {n_valid} frames with valid ground truth; calibration needs at least "
            f"{MIN_FRAMES} (10 s at 30 Hz; 60 s of varied motion is recommended)"
        )
    measured = rec.voltages[valid].astype(float)
    check_signal(measured, float(model.noise_v), source)
    predicted = model.voltages(rec.pose[valid])
    noise = float(model.noise_v)
    spread = predicted.std(axis=0)
    weak = spread < MIN_SIGNAL_SPREAD_SIGMAS * noise
    if weak.mean() > 0.5:
        raise CalibrationError(
            f"{source}: the hand hardly moved: {weak.sum()} of {weak.size} channels vary by less than "
            f"{MIN_SIGNAL_SPREAD_SIGMAS:g} noise sigmas over the recording, so gain and background cannot be told "
            "apart; record the hand moving over the whole array"
        )
    slope, slope_se = fit_slopes(measured, predicted)
    marker, coil, marker_se, coil_se = factor_gains(np.where(weak, 1.0, slope), np.where(weak, np.inf, slope_se))
    # The background with the factored gains (each line's own offset belongs to its own slope).
    deviation = measured - marker[:, None] * coil[None, :] * predicted
    # No drift is fitted here (selfcal's fitted_drift): this deviation holds the ground truth's own error through
    # the forward model, which follows the pose and so the motion's slow wander; a ramp fitted to it read 6 noise
    # sigmas of drift on a unit without any, and moved the background further from the unit's (0.27 against 0.22
    # sigma, measured on tests/test_calibration's unit).
    background = deviation.mean(axis=0)
    residual_sigma = deviation.std(axis=0)
    profile = fitted_profile(
        coil,
        marker,
        background,
        (coil_se, marker_se, residual_sigma / np.sqrt(n_valid)),
        model.tracker,
        source,
        hint=f"scale of the voltages against the nominal tracker: {float(np.median(slope)):.3g}; wrong units "
        "or another tracker?",
    )
    report = {
        "source": source,
        "frames": int(rec.n_frames),
        "frames_used": n_valid,
        "duration_s": float(rec.time[valid][-1] - rec.time[valid][0]),
        "nominal_noise_sigma_v": noise,
        "residual_sigma_v_median": float(np.median(residual_sigma)),
        "residual_over_noise_median": float(np.median(residual_sigma) / noise),
        "residual_over_noise_p95": float(np.percentile(residual_sigma / noise, 95)),
        "weak_channels": int(weak.sum()),
        "uncalibrated_markers": [int(i) for i in np.nonzero(~np.isfinite(marker_se))[0]],
        "uncalibrated_coils": [int(j) for j in np.nonzero(~np.isfinite(coil_se))[0]],
        "marker_gain_range": [float(marker.min()), float(marker.max())],
        "coil_gain_range": [float(coil.min()), float(coil.max())],
        "coil_gain_se_median": float(np.median(coil_se)),
        "marker_gain_se_median": float(np.median(marker_se)),
        "note": "the residual includes the ground truth's own error (optical noise through the forward model); "
        "much above 1 means effects the profile does not model (drift, crosstalk, coupling, a wrong "
        "nominal tracker)",
    }
    return profile, report


@dataclass(frozen=True)
class Drift:
    """Each channel's background ramp over a recording, fitted to a joint fit's residuals.

    Attributes:
        rate_v_per_frame: (M, 32) V a frame.
        shift_v: (M, 32) V: the ramp's value at the frame asked for less its mean over the fitted frames (what
            the fitted constant took of it); added to the constant background.
        shift_se_v: (M, 32) V: the shift's standard error.
    """

    rate_v_per_frame: np.ndarray
    shift_v: np.ndarray
    shift_se_v: np.ndarray


def fitted_drift(residual_v: np.ndarray, frames: np.ndarray, weights: np.ndarray, at_frame: int) -> Drift:
    """Each channel's background ramp in the residuals (K, M, 32) V of a fit, against the frames' indices (K,), over
    the frames of weight 1.

    Least squares per channel (closed form: the ramp is linear and orthogonal to the constant the fit holds), then
    shrunk toward no drift by empirical Bayes across the channels: the drift model draws each channel's rate from a
    normal of zero mean (maghand.forward.device), whose variance is the rates' spread less their noise. A unit
    without drift keeps the plain constant (a ramp fitted to noise alone moved it by 0.04 sigma on 90 frames); a
    drifting one gets nearly all of its ramp.
    """
    kept = weights > 0
    index = frames[kept].astype(float)
    centred = index - index.mean()
    spread = float(np.sum(centred**2))
    m, c = residual_v.shape[1:]
    if kept.sum() < 3 or spread <= 0.0:  # one instant: no ramp to tell from the constant
        zero = np.zeros((m, c))
        return Drift(zero, zero, zero)
    rate = np.einsum("k,kmc->mc", centred, residual_v[kept]) / spread
    scatter = residual_v[kept] - residual_v[kept].mean(axis=0) - centred[:, None, None] * rate
    rate_var = np.sum(scatter**2, axis=0) / (kept.sum() - 2) / spread  # (M, 32) (V a frame)^2
    prior_var = max(float(np.mean(rate**2 - rate_var)), 0.0)
    keep = prior_var / (prior_var + rate_var)  # (M, 32): the posterior mean's share of the fitted rate
    lever = at_frame - index.mean()
    return Drift(keep * rate, lever * keep * rate, np.abs(lever) * np.sqrt(keep * rate_var))


def check_signal(measured: np.ndarray, noise_v: float, source: str) -> None:
    """CalibrationError unless the frames (N, M, 32) V carry a signal to fit: finite, not all zero, changing over
    the recording by more than the noise (``noise_v``, V) in most channels."""
    if not np.all(np.isfinite(measured)):
        bad = int(np.sum(~np.all(np.isfinite(measured), axis=(1, 2))))
        raise CalibrationError(f"{source}: {bad} frames hold non-finite voltages; calibration needs clean frames")
    if not np.any(measured):
        raise CalibrationError(f"{source}: every voltage is zero: the recording carries no signal")
    changing = measured.std(axis=0) > noise_v
    if changing.mean() < 0.5:
        raise CalibrationError(
            f"{source}: {int(np.sum(~changing))} of {changing.size} channels do not change over "
            f"the recording by more than the noise ({noise_v * 1e6:.3g} uV): constant voltages "
            "carry no motion to calibrate from"
        )


def _finite_or_none(values: np.ndarray) -> list:
    """``values`` (any shape) as nested lists of floats, None where not finite (strict JSON has no Infinity)."""
    array = np.asarray(values, dtype=float)
    out = array.astype(object)
    out[~np.isfinite(array)] = None
    return out.tolist()


def fitted_profile(
    coil_gains: np.ndarray,
    marker_gains: np.ndarray,
    background_v: np.ndarray,
    standard_errors: tuple[np.ndarray, np.ndarray, np.ndarray],
    tracker: Tracker,
    source: str,
    hint: str = "",
) -> DeviceProfile:
    """The profile a calibration fitted: coil gains (32,), marker gains (M,) and in-phase background (M, 32) V, no
    quadrature background, with the standard errors of each (as None where infinite: strict JSON has no
    Infinity) as its uncertainty; CalibrationError (``hint`` added in parentheses) unless it is plausible for
    ``tracker`` (DeviceProfile.check_plausible)."""
    coil_se, marker_se, background_se = standard_errors
    profile = DeviceProfile(
        coil_gains=coil_gains,
        marker_gains=marker_gains,
        background_v=background_v,
        background_quadrature_v=np.zeros_like(background_v),
        uncertainty={
            "coil_gains": _finite_or_none(coil_se),
            "marker_gains": _finite_or_none(marker_se),
            "background_v": _finite_or_none(background_se),
        },
    )
    try:
        profile.check_plausible(reference_peak_v(tracker), source)
    except DeviceProfileError as err:
        detail = f" ({hint})" if hint else ""
        raise CalibrationError(f"the fit is not a plausible unit, so no profile is written: {err}{detail}") from None
    return profile


def apply_profile(rec: Recording, profile: DeviceProfile) -> Recording:
    """The recording with every frame corrected by the profile (voltages only; attrs record that it was)."""
    corrected = profile.correct(rec.voltages).astype(np.float32)
    attrs = dict(rec.attrs, device_corrected=True)
    return Recording(
        rec.time, corrected, rec.pose, rec.valid, pose_true=rec.pose_true, attrs=attrs, extras=dict(rec.extras)
    )
