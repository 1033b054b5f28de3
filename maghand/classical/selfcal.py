"""Calibration without ground truth: a unit's gains and background fitted jointly with the poses of its frames.

Model of every channel (marker i, coil j) of frame n, as in maghand.classical.calibrate:

    V[n, i, j] = b_i a_j P(pose_n)[i, j] + o_ij + noise,

but the poses are unknown too. A bundle adjustment over K frames picked across the recording estimates the K
poses (31 parameters each), log a (32), log b (7) and o (7 x 32) together by Levenberg-Marquardt, the normal
equations reduced to the 263 unit parameters by the Schur complement of the block-diagonal pose part (the
structure of bundle adjustment, Triggs et al., "Bundle adjustment - a modern synthesis", 1999). Written here
because scipy's least-squares solvers do not exploit that structure: with K = 240 the dense system has 7700
unknowns, the reduced one 263. Fitting the poses first and the gains on them afterwards does not work: the poses
absorb the gain errors (measured: shared/NOTES.md).

The gauge: scaling every coil gain by s and every marker gain by 1/s changes nothing, so the geometric mean of
the coil gains is held at 1 (a penalty row), as in the calibration with truth. A weak prior keeps the finger angles
near where they were at the previous iteration (30 degrees, as the refined estimator's: a proximal term, zero at
the solution, so that the start poses do not bias the unit) and the gains near 1 (30 %); the data decide where
they can. Each iteration takes the unit's Gauss-Newton step and then fits every frame to convergence with the unit
fixed (variable projection). The uncertainties are the diagonal of the inverse reduced Hessian at the solution
(noise units, scaled by the reduced chi-square where it exceeds 1).

Whether a recording determines the unit: enough frames (``MIN_FRAMES``), a hand that moved (palm over at least
``MIN_PALM_SPREAD_M`` across the array) at more than one height (``MIN_HEIGHT_SPREAD_M``); every channel's signal
must exceed ``EXCITED_SIGMAS`` noise sigmas in some selected frame, else it is named as not excited and its gains
reported undetermined (kept at 1).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from maghand.classical.calibrate import CalibrationError, Drift, check_signal, fitted_drift, fitted_profile
from maghand.classical.handsize import scaled_model
from maghand.classical.refined import MAX_STEP_DEG, MAX_STEP_M, PALM_LOWER_M, PALM_UPPER_M, RefinedEstimator, apply_step
from maghand.forward.device import DeviceProfile
from maghand.forward.model import ForwardModel
from maghand.pose import (
    FINGER_SLICE,
    N_PARAMS,
    PALM_POSITION_SLICE,
    PARAM_FINGER_SLICE,
    PARAM_FINGER_START,
    PARAM_ROTATION_SLICE,
)

log = logging.getLogger(__name__)

#: Fewest usable frames (with a believable start pose) a recording must hold (10 s at 30 frames/s).
MIN_FRAMES = 300
#: The palm must range over at least this (m, the larger of the x and y spans between the 5th and 95th percentiles).
MIN_PALM_SPREAD_M = 0.04
#: ... and over at least this many metres of height (z): one height cannot separate a marker gain from distance.
MIN_HEIGHT_SPREAD_M = 0.02
#: A channel counts as excited where its signal exceeds this many noise sigmas in some fitted frame.
EXCITED_SIGMAS = 10.0
#: Frames fitted jointly (spread over the recording).
DEFAULT_FRAMES = 240
#: Prior widths: finger angles (degrees) around their starts, log gains around 0, background (noise sigmas).
PRIOR_FINGER_DEG = 30.0
PRIOR_LOG_GAIN = 0.3
PRIOR_BACKGROUND_SIGMAS = 100.0
#: ... and the physics parameters, where the fit has them: the log of the hand's size relative to the default
#: hand (a hand within ±8 % of the default is 1 sigma at most) and the markers' 1 / Q around 0 (none; 0.05 is Q 20).
PRIOR_PHYSICS = {"log_hand_scale": 0.1, "inverse_quality": 0.05}
#: Their central-difference steps: the columns' error ~1e-8 of themselves for the size (a forward difference's,
#: 3e-4, showed in tests/test_selfcal_errors.py); 1e-4 in 1 / Q is Q 100 +- 1 %.
PHYSICS_STEPS = {"log_hand_scale": 1e-4, "inverse_quality": 1e-4}
#: Central-difference step of the log marker gains (their columns reach the neighbours' channels through crosstalk
#: and coupling, which the model holds; the coupling is bilinear in two gains: the difference is exact to ~1e-9).
GAIN_STEP = 1e-4
#: The least Q a marker may be fitted at (an LC marker's; maghand calibrate --quality-factor's range too).
QUALITY_LOW = 5.0
#: Weight of the gauge row (sum of log coil gains = 0), relative to the data.
GAUGE_WEIGHT = 1e6
#: A frame whose reduced chi-square exceeds this many times the median (and OUTLIER_FLOOR) is left out of the
#: unit's estimate until it fits again: a start in another basin (a finger flipped) must not pull the gains.
OUTLIER_FACTOR = 4.0
OUTLIER_FLOOR = 3.0
#: The joint fit has converged when an accepted step lowered the objective by less than this (chi-square) and the
#: unit's step was under this in its own information (a fraction of one standard error).
CONVERGED_CHI2 = 0.5
#: The per-frame refits' stopping rule (chi-square the next step promises) and iteration cap: the refined estimator's
#: 0.5 per frame, summed over a few hundred frames, is more than the palm gains' whole determination (the joint
#: objective moves by ~60 between palm gains 3 % apart), so the fit stopped anywhere along that direction.
REFIT_TOLERANCE = 1e-3
REFIT_ITERATIONS = 60
#: Frames (spread over the recording) whose residuals give each channel's background and drift after the joint fit.
BACKGROUND_FRAMES = 900
#: Largest rotation of the palm in one step, rad.
MAX_STEP_RAD = 0.1


@dataclass
class SelfCalibration:
    """The result: the fitted profile, the poses of the fitted frames, and the report (JSON-ready)."""

    profile: DeviceProfile
    frames: np.ndarray
    poses: np.ndarray
    report: dict


def select_frames(usable: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` usable frames spread evenly over the recording (all of them if fewer)."""
    index = np.flatnonzero(usable)
    if index.size <= count:
        return index
    return index[np.round(np.linspace(0, index.size - 1, count)).astype(int)]


def check_motion(poses: np.ndarray, source: str) -> dict:
    """CalibrationError unless the start poses (N, 32) cover enough of the array at more than one height; the
    spans (m) for the report."""
    low, high = np.percentile(poses[:, PALM_POSITION_SLICE], [5, 95], axis=0)
    span = high - low
    if max(span[0], span[1]) < MIN_PALM_SPREAD_M:
        raise CalibrationError(
            f"{source}: the hand hardly moved (palm spans {span[0] * 1e3:.0f} x {span[1] * 1e3:.0f} "
            f"mm across the array; at least {MIN_PALM_SPREAD_M * 1e3:.0f} mm are needed): move the "
            "hand over the whole array"
        )
    if span[2] < MIN_HEIGHT_SPREAD_M:
        raise CalibrationError(
            f"{source}: the hand stayed at one height (palm height spans {span[2] * 1e3:.0f} mm; at "
            f"least {MIN_HEIGHT_SPREAD_M * 1e3:.0f} mm are needed to tell a marker's gain from its "
            "distance): raise and lower the hand as it moves"
        )
    return {"palm_span_m": [float(s) for s in span]}


class _Problem:
    """The joint least-squares problem of K frames: residuals, the reduced normal equations, a step."""

    def __init__(
        self,
        model: ForwardModel,
        measured: np.ndarray,
        starts: np.ndarray,
        fit_scale: bool = False,
        fit_quality: bool = False,
    ):
        self.model = model  # with fit_scale, its hand's side and mounting at the default size (the scale's origin)
        self.sigma = float(model.noise_v)
        self.measured = measured  # (K, M, 32) V
        self.starts = starts  # (K, 32): the finger prior's centre
        self.k, self.m, self.c = measured.shape
        self.fit_scale, self.fit_quality = bool(fit_scale), bool(fit_quality)
        #: the physics parameters fitted beside the gains and backgrounds, in the unit vector's order after them
        self.physics = tuple(
            name for name, on in (("log_hand_scale", fit_scale), ("inverse_quality", fit_quality)) if on
        )
        self.background = slice(self.c + self.m, self.c + self.m + self.m * self.c)
        self._models: tuple | None = None
        lo, hi = model.hand.joint_limits_deg.T
        self.lower = np.r_[PALM_LOWER_M, np.full(3, -np.inf), lo]
        self.upper = np.r_[PALM_UPPER_M, np.full(3, np.inf), hi]

    def n_unit(self) -> int:
        """Unit parameters: log coil gains (32), log marker gains (M), backgrounds (M x 32) V and the physics: with
        fit_scale the log of the hand's size relative to the default hand, with fit_quality the markers' 1 / Q."""
        return self.c + self.m + self.m * self.c + len(self.physics)

    def index(self, name: str) -> int:
        """Where the physics parameter ``name`` sits in the unit vector."""
        return self.c + self.m + self.m * self.c + self.physics.index(name)

    def start(self) -> np.ndarray:
        """The unit vector the fit starts from: gains 1, no background, the default hand, the model's Q."""
        unit = np.zeros(self.n_unit())
        q = float(self.model.device.quality_factor)
        if self.fit_quality:
            unit[self.index("inverse_quality")] = 1.0 / q if q > 0 else 0.0
        return unit

    def bounded(self, unit: np.ndarray) -> np.ndarray:
        """``unit`` with its 1 / Q kept within [0, 1 / QUALITY_LOW] (0: no resonance modelled)."""
        if self.fit_quality:
            unit = unit.copy()
            i = self.index("inverse_quality")
            unit[i] = float(np.clip(unit[i], 0.0, 1.0 / QUALITY_LOW))
        return unit

    def hand_scale(self, unit: np.ndarray) -> float:
        """The hand's size (relative to the default hand) that ``unit`` holds (1 without fit_scale: the model's)."""
        return float(np.exp(unit[self.index("log_hand_scale")])) if self.fit_scale else 1.0

    def quality_factor(self, unit: np.ndarray) -> float:
        """The markers' Q that ``unit`` holds (0: none modelled; the model's without fit_quality)."""
        if not self.fit_quality:
            return float(self.model.device.quality_factor)
        return quality_of(float(unit[self.index("inverse_quality")]))

    def _model_for(self, log_marker_gains: np.ndarray, values: dict) -> ForwardModel:
        """The forward model told the marker gains and the physics ``values``: the gains inside it (a marker's
        crosstalk into its neighbours' channels and its coupling scale with its own gain, as in the simulator's
        DeviceProfile.signals; a factor on the marker's own channel would put them on the neighbour's)."""
        model = self.model.with_device(replace(self.model.device, marker_gains=np.exp(log_marker_gains)))
        if "inverse_quality" in values:
            model = told_quality(model, quality_of(values["inverse_quality"]))
        if "log_hand_scale" in values:
            model = scaled_model(model, model.hand.side, float(np.exp(values["log_hand_scale"])))
        return model

    def models_at(self, unit: np.ndarray) -> tuple[ForwardModel, list]:
        """The forward model at ``unit``'s marker gains and physics parameters and, for each of those (the general
        columns: the M log marker gains, then the physics), the pair at a step below and above it with their
        distance (GAIN_STEP; PHYSICS_STEPS; 1 / Q not below 0), the last kept: the joint fit asks for one unit
        many times."""
        c, m = self.c, self.m
        log_b = np.array(unit[c : c + m], dtype=float)
        values = {name: float(unit[self.index(name)]) for name in self.physics}
        key = (*log_b, *values.values())
        if self._models is None or self._models[0] != key:
            around = []
            for i in range(m):
                low, high = log_b.copy(), log_b.copy()
                low[i] -= GAIN_STEP
                high[i] += GAIN_STEP
                around.append((self._model_for(low, values), self._model_for(high, values), 2 * GAIN_STEP))
            for name in self.physics:
                low_value = values[name] - PHYSICS_STEPS[name]
                low_value = max(low_value, 0.0) if name == "inverse_quality" else low_value
                high_value = values[name] + PHYSICS_STEPS[name]
                around.append(
                    (
                        self._model_for(log_b, {**values, name: low_value}),
                        self._model_for(log_b, {**values, name: high_value}),
                        high_value - low_value,
                    )
                )
            self._models = (key, self._model_for(log_b, values), around)
        return self._models[1], self._models[2]

    def general_columns(self) -> np.ndarray:
        """Where the general columns (linearise's ``jac_general``) sit in the unit vector: marker gains, physics."""
        base = self.c + self.m + self.m * self.c
        return np.r_[np.arange(self.c, self.c + self.m), np.arange(base, base + len(self.physics))]

    def linearise(self, poses: np.ndarray, unit: np.ndarray):
        """Residuals (noise units) and their derivatives at ``poses`` (K, 32) and unit parameters (n_unit,): the
        residual (K, M, 32), the signal (d model / d log coil gain, channel by channel), the pose Jacobian
        (K, M, 32, 31) and the general columns' (K, M, 32, M + P): d model / d log marker gain and d model / d
        physics parameter, by central differences (a marker's gain reaches its neighbours' channels through its
        crosstalk and coupling; the hand's geometry and the markers' resonance have no analytic derivative here)."""
        m, c = self.m, self.c
        coil = np.exp(unit[:c])[None, :]
        background = unit[self.background].reshape(m, c)
        model, around = self.models_at(unit)
        volts = np.empty((self.k, m, c))
        jac = np.empty((self.k, m, c, N_PARAMS))
        for n, pose in enumerate(poses):  # one compiled call per frame (the model's Jacobian is per pose)
            volts[n], jac[n] = model.jacobian(pose)
        signal = coil * volts / self.sigma  # d model / d log coil gain, (K, M, 32)
        residual = (self.measured - coil * volts - background) / self.sigma
        jac_pose = jac * (coil / self.sigma)[None, :, :, None]  # (K, M, 32, 31)
        jac_general = np.empty((self.k, m, c, len(around)))
        for g, (below, above, distance) in enumerate(around):  # the model's derivative, as jac_pose
            jac_general[..., g] = coil * (above.voltages(poses) - below.voltages(poses)) / (distance * self.sigma)
        return residual, signal, jac_pose, jac_general

    def cost(self, residual: np.ndarray, poses: np.ndarray, unit: np.ndarray, weights: np.ndarray) -> float:
        """The objective: weighted data chi-square of the frames and the priors."""
        data = np.sum(weights * np.sum(residual**2, axis=(1, 2)))
        return float(data + np.sum(self.prior_pose(poses) ** 2) + np.sum(self._prior_unit(unit) ** 2))

    @staticmethod
    def frame_weights(residual: np.ndarray) -> np.ndarray:
        """1 for the frames that fit, 0 for the outliers (reduced chi-square above OUTLIER_FACTOR x the median and
        OUTLIER_FLOOR)."""
        chi2 = np.mean(residual**2, axis=(1, 2))
        return (chi2 <= max(OUTLIER_FACTOR * np.median(chi2), OUTLIER_FLOOR)).astype(float)

    def prior_pose(self, poses: np.ndarray) -> np.ndarray:
        """The finger prior's residuals (frames, 25): each angle's offset from its start, in PRIOR_FINGER_DEG."""
        return (poses[:, FINGER_SLICE] - self.starts[:, FINGER_SLICE]) / PRIOR_FINGER_DEG

    def _prior_unit(self, unit: np.ndarray) -> np.ndarray:
        """The unit's prior residuals: log gains over their width, background over its width, the gauge row, the
        physics parameters over theirs."""
        c, m = self.c, self.m
        return np.r_[
            unit[: c + m] / PRIOR_LOG_GAIN,
            unit[self.background] / (PRIOR_BACKGROUND_SIGMAS * self.sigma),
            np.sqrt(GAUGE_WEIGHT) * np.sum(unit[:c]),
            [unit[self.index(name)] / PRIOR_PHYSICS[name] for name in self.physics],
        ]

    def normal_equations(
        self,
        residual: np.ndarray,
        signal: np.ndarray,
        jac_pose: np.ndarray,
        poses: np.ndarray,
        unit: np.ndarray,
        weights: np.ndarray,
        jac_general: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The blocks of J^T J and J^T r: per-frame pose blocks (K, 31, 31), (K, 31), the pose-unit coupling
        (K, 31, U) and the unit block (U, U), (U,) (gradients of the cost / 2, descent direction positive); each
        frame's rows scaled by the square root of its weight (K,). The coil gains' and the backgrounds' columns
        have their channel structure (a coil gain scales its coil's channels, a background is its channel's own);
        the general columns (``jac_general``, linearise's: marker gains, physics) are dense."""
        k, m, c = self.k, self.m, self.c
        root = np.sqrt(weights)
        residual, signal = residual * root[:, None, None], signal * root[:, None, None]
        jac_pose = jac_pose * root[:, None, None, None]
        jg = jac_general * root[:, None, None, None]  # (K, M, 32, G)
        general = self.general_columns()
        coils, background = np.arange(c), np.arange(self.background.start, self.background.stop)
        n_unit = self.n_unit()
        jp = jac_pose.reshape(k, m * c, N_PARAMS)
        r = residual.reshape(k, m * c)
        # batched matrix products (BLAS) where a contraction is large: numpy's einsum, unoptimised, loops in C
        # without BLAS and took 1.8 of a calibration's 8 s
        jp_t = jp.transpose(0, 2, 1)
        h_pp = jp_t @ jp
        b_p = (jp_t @ r[:, :, None])[:, :, 0]
        prior = self.prior_pose(poses)
        finger = np.arange(PARAM_FINGER_START, N_PARAMS)
        h_pp[:, finger, finger] += 1.0 / PRIOR_FINGER_DEG**2
        b_p[:, PARAM_FINGER_SLICE] -= prior / PRIOR_FINGER_DEG
        # the unit's columns per frame: d model / d log a_j = signal on coil j's channels; d model / d o_ij =
        # 1 / sigma on channel ij's; the general columns as they are
        h_pu = np.zeros((k, N_PARAMS, n_unit))
        h_pu[:, :, coils] = np.einsum("kmci,kmc->kic", jac_pose, signal)
        # a background's column is 1 / sigma on its channel, its frame's rows scaled like every other column
        h_pu[:, :, background] = jp_t * (root[:, None, None] / self.sigma)
        jg_rows = jg.reshape(k, m * c, -1)  # (K, M x 32, G)
        h_pu[:, :, general] = jp_t @ jg_rows
        h_uu = np.zeros((n_unit, n_unit))
        h_uu[coils, coils] = np.sum(signal**2, axis=(0, 1))
        coil_of_channel = np.tile(coils, m)
        s1 = np.einsum("k,kmc->mc", root, signal).ravel() / self.sigma  # (M x 32): log coil gains x background
        h_uu[background, coil_of_channel] = h_uu[coil_of_channel, background] = s1
        h_uu[background, background] = weights.sum() / self.sigma**2
        cross = np.concatenate(
            [
                np.einsum("kmc,kmcg->cg", signal, jg),
                np.einsum("k,kmcg->mcg", root, jg).reshape(m * c, -1) / self.sigma,
            ]
        )  # (32 + M x 32, G): the general columns against the coil gains and the backgrounds
        structured = np.r_[coils, background]
        h_uu[np.ix_(structured, general)] = cross
        h_uu[np.ix_(general, structured)] = cross.T
        jg_all = jg_rows.reshape(k * m * c, -1)
        h_uu[np.ix_(general, general)] = jg_all.T @ jg_all
        b_u = np.zeros(n_unit)
        b_u[coils] = np.einsum("kmc,kmc->c", signal, residual)
        b_u[background] = np.einsum("k,kmc->mc", root, residual).ravel() / self.sigma
        b_u[general] = jg_all.T @ residual.ravel()
        # priors on the unit: gains toward 1, background toward 0, the physics' widths, and the gauge
        idx = np.arange(c + m)
        h_uu[idx, idx] += 1.0 / PRIOR_LOG_GAIN**2
        b_u[idx] -= unit[idx] / PRIOR_LOG_GAIN**2
        w_bg = 1.0 / (PRIOR_BACKGROUND_SIGMAS * self.sigma) ** 2
        h_uu[background, background] += w_bg
        b_u[background] -= unit[background] * w_bg
        for name in self.physics:
            e = self.index(name)
            h_uu[e, e] += 1.0 / PRIOR_PHYSICS[name] ** 2
            b_u[e] -= unit[e] / PRIOR_PHYSICS[name] ** 2
        h_uu[:c, :c] += GAUGE_WEIGHT
        b_u[:c] -= GAUGE_WEIGHT * np.sum(unit[:c])
        return h_pp, b_p, h_pu, h_uu, b_u

    def solve(
        self,
        h_pp: np.ndarray,
        b_p: np.ndarray,
        h_pu: np.ndarray,
        h_uu: np.ndarray,
        b_u: np.ndarray,
        damping: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The damped Gauss-Newton step (poses (K, 31), unit (U,)) by the Schur complement of the pose blocks, and
        the reduced (undamped) unit Hessian for the uncertainties. Each pose block is solved in Jacobi-scaled
        parameters (metres, radians and degrees differ by orders of magnitude) with Marquardt damping; a
        frame left out (weight 0) keeps its pose."""
        diag = np.einsum("kii->ki", h_pp)
        scale = 1.0 / np.sqrt(np.maximum(diag, 1e-30))  # (K, 31)
        scaled = h_pp * scale[:, :, None] * scale[:, None, :]
        eye = np.eye(N_PARAMS)
        inv_scaled = np.linalg.inv(scaled + (damping + 1e-9) * eye)
        inv_pp = inv_scaled * scale[:, :, None] * scale[:, None, :]  # (K, 31, 31): small blocks
        # as matrix products (BLAS): the einsum forms of these contractions over (K, 31, U) took seconds a fit
        coupling = inv_pp @ h_pu  # H_pp^-1 H_pu, (K, 31, U)
        rows_pu, rows_coupling = h_pu.reshape(-1, h_pu.shape[2]), coupling.reshape(-1, h_pu.shape[2])
        reduced = h_uu - rows_pu.T @ rows_coupling
        reduced_rhs = b_u - rows_coupling.T @ b_p.ravel()
        reduced_d = reduced + damping * np.diag(np.diag(reduced))
        step_u = np.linalg.solve(reduced_d, reduced_rhs)
        step_p = (inv_pp @ (b_p - h_pu @ step_u)[:, :, None])[:, :, 0]
        return step_p, step_u, reduced

    def refit(self, poses: np.ndarray, unit: np.ndarray, frames: np.ndarray, free_gains: bool) -> np.ndarray:
        """The poses with the ``frames`` refitted one by one (the refined estimator's compiled fit) to their voltages
        corrected by the unit so far (marker gains fixed unless ``free_gains``), each to REFIT_TOLERANCE."""
        m, c = self.m, self.c
        # the coil gains and backgrounds taken off; the marker gains are the model's (models_at)
        corrected = (self.measured - unit[self.background].reshape(m, c)) / np.exp(unit[:c])[None, :]
        fitter = RefinedEstimator(
            self.models_at(unit)[0],
            free_gains=free_gains,
            motion="frame",
            prior_deg=PRIOR_FINGER_DEG,
            tolerance=REFIT_TOLERANCE,
            max_iterations=REFIT_ITERATIONS,
        )  # one frame at a time
        poses = poses.copy()
        for n in frames:  # the finger prior around the 25 angles of self.starts (the previous iteration's poses)
            poses[n], _ = fitter.fit_frame(poses[n], corrected[n], self.starts[n, FINGER_SLICE])
        return poses

    def moved(self, poses: np.ndarray, step_p: np.ndarray) -> np.ndarray:
        """The poses moved by their steps, each step first shortened to the refined estimator's caps (a bad
        linearisation far from the optimum must not throw a frame into another basin)."""
        position = np.linalg.norm(step_p[:, PALM_POSITION_SLICE], axis=1) / MAX_STEP_M
        rotation = np.linalg.norm(step_p[:, PARAM_ROTATION_SLICE], axis=1) / MAX_STEP_RAD
        angles = np.max(np.abs(step_p[:, PARAM_FINGER_SLICE]), axis=1) / MAX_STEP_DEG
        shrink = 1.0 / np.maximum(1.0, np.maximum(position, np.maximum(rotation, angles)))
        return np.array([apply_step(p, s * f, self.lower, self.upper) for p, s, f in zip(poses, step_p, shrink)])


def self_calibrate(
    volts: np.ndarray,
    start_poses: np.ndarray,
    model: ForwardModel,
    frames: int = DEFAULT_FRAMES,
    iterations: int = 30,
    source: str = "<recording>",
    background_at_frame: int = 0,
    fit_quality: bool = True,
    hand_scale: float | None = None,
) -> SelfCalibration:
    """Fit a device profile to frames (N, M, 32) V with no ground truth, from start poses (N, 32) (NaN where a frame
    has none: the refined estimator's with free gains, ``maghand calibrate --no-truth`` makes them).

    The background drifts during a session (a ramp per channel, maghand.forward.device); a constant fitted to the
    frames takes the drift's mean over them (1 noise sigma RMS from 2 minutes at 1 sigma a minute). Each channel's
    ramp is fitted to the joint fit's residuals against the frame index, and the profile's background is its value
    at ``background_at_frame``: the recording's first frame (0) for a profile applied to later sessions, whose
    drift starts anew; the newest for a profile applied to the frames that follow in the same session.

    The markers' quality factor (their resonance crosstalk and mutual coupling, which the gains cannot absorb) is
    fitted with the unit as 1 / Q where ``fit_quality`` (from the model's; 0 is none: the voltages change in
    proportion to 1 / Q near none and are continuous there), else held at the model's. A grid of candidates scored
    after a fit at none chose 86-93 for a unit of Q 70 (its gains had taken up part of the crosstalk), held-out
    palm 2.94 mm against 1.98 told the truth. The profile carries the fitted one (``quality_factor``,
    ``mutual_coupling``), the report it and its standard error.

    The hand's size (relative to the default hand of the model's side) is fitted with the unit where
    ``hand_scale`` is None: a marker's gain trades against where it sits on the finger, and a unit calibrated with
    a hand 7 % larger than the model's at the default size took that into its marker gains (held-out palm 3.4x the
    nominal unit's). A number holds the hand at that size (a measured hand). The report states the size, its
    standard error and whether it was fitted; the profile is the unit's alone (another user's hand is chosen by
    the live estimator as before).

    Raises CalibrationError where the recording cannot determine the unit (too few frames with a start, a hand that
    did not move or stayed at one height, no signal) or the fit is not a plausible unit.
    """
    volts = np.asarray(volts, dtype=float)
    start_poses = np.asarray(start_poses, dtype=float)
    if volts.shape[1] != model.n_markers:
        raise CalibrationError(f"{source}: {volts.shape[1]} markers, the nominal tracker has {model.n_markers}")
    usable = np.all(np.isfinite(start_poses), axis=1) & np.all(np.isfinite(volts), axis=(1, 2))
    if int(usable.sum()) < MIN_FRAMES:
        raise CalibrationError(
            f"{source}: {int(usable.sum())} frames with a start pose; calibration without truth "
            f"needs at least {MIN_FRAMES} (10 s at 30 frames/s; 60 s of varied motion is "
            "recommended)"
        )
    check_signal(volts[usable], float(model.noise_v), source)
    spans = check_motion(start_poses[usable], source)
    chosen = select_frames(usable, frames)
    # the hand at the size told, or at the fitted size's origin (the default hand)
    model = scaled_model(model, model.hand.side, 1.0 if hand_scale is None else float(hand_scale))
    problem = _Problem(model, volts[chosen], start_poses[chosen], fit_scale=hand_scale is None, fit_quality=fit_quality)
    unit = problem.start()
    poses = problem.refit(start_poses[chosen], unit, np.arange(problem.k), free_gains=False)
    linear = problem.linearise(poses, unit)
    first_chi2 = float(np.mean(linear[0] ** 2))
    poses, unit, (residual, signal, jac_pose, jac_general), accepted = _iterate(
        problem, poses, unit, linear, iterations
    )
    problem.starts = poses.copy()
    weights = problem.frame_weights(residual)
    blocks = problem.normal_equations(residual, signal, jac_pose, poses, unit, weights, jac_general)
    _, remaining, reduced = problem.solve(*blocks, 0.0)  # the Gauss-Newton step still to go, and the information
    unit, drift, background_frames = background_pass(
        problem, unit, volts, start_poses, usable, background_at_frame, (chosen, poses)
    )
    fit = _result(
        problem,
        chosen,
        poses,
        unit,
        residual,
        signal,
        reduced,
        spans,
        first_chi2,
        accepted,
        source,
        weights,
        drift,
        remaining,
    )
    if hand_scale is not None:
        fit.report["hand_scale"] = float(hand_scale)
    fit.report["background_frames"] = background_frames
    return fit


def background_pass(
    problem: _Problem,
    unit: np.ndarray,
    volts: np.ndarray,
    start_poses: np.ndarray,
    usable: np.ndarray,
    at_frame: int,
    fitted: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, Drift, int]:
    """Every channel's background and drift from up to BACKGROUND_FRAMES of the recording's usable frames
    (``usable`` (N,) of ``volts`` (N, M, 32) V and ``start_poses`` (N, 32)), their poses refitted with the
    fitted unit held: the unit with its backgrounds moved by the residuals' mean, the drift (maghand.classical.
    calibrate.fitted_drift, at ``at_frame``) and the frames used. The joint fit's few hundred frames determine the
    gains; an offset and a ramp per channel are linear and need only residuals, and the ramp's shift to the
    recording's first frame from 240 frames was off by 0.15 sigma RMS, which cost a held-out palm 1.26 -> 1.69 mm
    (1.45 mm with this pass; two more passes changed nothing: what is left is not the poses' share). ``fitted``:
    the joint fit's frames and poses (K,), (K, 32), which start their own refits (already converged there)."""
    frames = select_frames(usable, BACKGROUND_FRAMES)
    starts = start_poses[frames].copy()
    if fitted is not None:
        chosen, chosen_poses = fitted
        known = np.isin(frames, chosen)
        starts[known] = chosen_poses[np.searchsorted(chosen, frames[known])]
    more = _Problem(problem.model, volts[frames], starts, problem.fit_scale, problem.fit_quality)
    poses = more.refit(starts, unit, np.arange(more.k), free_gains=False)
    model = more.models_at(unit)[0]
    c, m = problem.c, problem.m
    modelled = np.exp(unit[:c])[None, None, :] * model.voltages(poses) + unit[problem.background].reshape(m, c)
    residual = (volts[frames] - modelled) / problem.sigma
    weights = more.frame_weights(residual)
    kept = weights > 0
    offset = residual[kept].mean(axis=0)  # (M, 32) noise units, at the kept frames' mean index
    unit = unit.copy()
    unit[problem.background] += offset.ravel() * problem.sigma
    drift = fitted_drift((residual - offset) * problem.sigma, frames, weights, at_frame)
    return unit, drift, int(kept.sum())


def quality_of(inverse: float) -> float:
    """The quality factor of a fitted 1 / Q (0 at or below 0: no resonance modelled)."""
    return 1.0 / inverse if inverse > 0 else 0.0


def told_quality(model: ForwardModel, quality_factor: float) -> ForwardModel:
    """``model`` told its markers' quality factor (with first-order mutual coupling; 0: neither modelled)."""
    return model.with_device(
        replace(model.device, quality_factor=float(quality_factor), mutual_coupling=quality_factor > 0)
    )


def _iterate(problem: _Problem, poses: np.ndarray, unit: np.ndarray, linear: tuple, iterations: int):
    """The joint fit's Levenberg-Marquardt iterations from ``poses`` (K, 32) and ``unit``, ``linear`` their
    linearisation (``problem.linearise``: residual, signal, pose Jacobian, general columns): the poses, the unit,
    the linearisation at them and the steps accepted."""
    from maghand.logs import progress

    residual, signal, jac_pose, jac_general = linear
    damping, accepted = 1e-3, 0
    for _ in progress(range(iterations), "joint fit", unit="iteration"):
        # The finger prior re-centred on the poses as they are (a proximal term): it steadies the weakly seen
        # fingers, but pulls nowhere at the solution; centred on the start poses it pulled the palm gains toward
        # the starts' trade of palm height against gain (measured: 2-3 % low, 3-5 standard errors).
        problem.starts = poses.copy()
        weights = problem.frame_weights(residual)  # held for the iteration: trial and current compared alike
        cost = problem.cost(residual, poses, unit, weights)
        blocks = problem.normal_equations(residual, signal, jac_pose, poses, unit, weights, jac_general)
        step_p, step_u, reduced = problem.solve(*blocks, damping)
        # the unit's Gauss-Newton step, then every frame fitted to convergence with the unit fixed (variable
        # projection): the poses follow the unit exactly, where a step of both at once stalled in the curved valley
        trial_unit = problem.bounded(unit + step_u)
        step_u = trial_unit - unit  # the step taken: a 1 / Q held at its bound of 0 is not a step still to go
        trial_poses = problem.refit(problem.moved(poses, step_p), trial_unit, np.arange(problem.k), free_gains=False)
        trial = problem.linearise(trial_poses, trial_unit)
        trial_cost = problem.cost(trial[0], trial_poses, trial_unit, weights)
        if trial_cost < cost:
            converged = cost - trial_cost < CONVERGED_CHI2 and float(step_u @ reduced @ step_u) < CONVERGED_CHI2
            poses, unit, (residual, signal, jac_pose, jac_general) = trial_poses, trial_unit, trial
            damping = max(damping / 3, 1e-6)
            accepted += 1
            if converged:
                break
        else:
            damping *= 4
            if damping > 1e4:
                break
    return poses, unit, (residual, signal, jac_pose, jac_general), accepted


def _result(
    problem,
    chosen,
    poses,
    unit,
    residual,
    signal,
    reduced,
    spans,
    first_chi2,
    accepted,
    source,
    weights,
    drift,
    remaining=None,
):
    """The profile and the report of a finished fit (its background moved along the fitted drift); ``remaining``:
    the unit's Gauss-Newton step still to go from where the fit stopped (None: none, a converged fit)."""
    m, c = problem.m, problem.c
    kept = weights > 0
    dof = residual[kept].size - int(kept.sum()) * N_PARAMS - (problem.n_unit() - 1)
    chi2 = float(np.sum(residual[kept] ** 2) / max(dof, 1))
    covariance = np.linalg.inv(reduced) * max(chi2, 1.0)
    variance = np.diag(covariance)
    # a variance at or below zero (a reduced Hessian not positive definite there: rounding in a direction the
    # frames barely see) states that parameter undetermined, not known exactly
    se = np.sqrt(np.where(variance > 0, variance, np.inf))
    # A fit stopped short of its optimum (its iterations spent, as a slow valley like the hand's size can leave
    # it): the step still to go is an error of the estimate reported, added in quadrature, so that the error stated
    # holds for that estimate and not for the optimum it has not reached. The backgrounds are refitted after (the
    # background pass): their step is not.
    step = np.zeros(len(se)) if remaining is None else np.abs(np.asarray(remaining, dtype=float))
    step[problem.background] = 0.0
    still_to_go = float(np.max(step / se, initial=0.0, where=np.isfinite(se)))
    se = np.sqrt(se**2 + step**2)
    if still_to_go > 1.0:
        log.warning(
            f"{source}: the joint fit stopped {still_to_go:.1f} standard errors short of its optimum (after "
            f"{accepted} steps); the errors stated include the step still to go (more --iterations, or more "
            "frames, bring it closer)"
        )
    coil, marker = np.exp(unit[:c]), np.exp(unit[c : c + m])
    excited = np.max(np.abs(signal[kept]), axis=0) > EXCITED_SIGMAS  # (M, 32): gain x signal over sigma
    coil_seen, marker_seen = excited.any(axis=0), excited.any(axis=1)
    coil = np.where(coil_seen, coil, 1.0)
    marker = np.where(marker_seen, marker, 1.0)
    coil_se = np.where(coil_seen, coil * se[:c], np.inf)
    marker_se = np.where(marker_seen, marker * se[c : c + m], np.inf)
    # every channel's background as fitted, excited or not: an offset needs no signal to be seen (zeroed on the
    # weak channels, a palm marker's far coils, it left 2-3.6 sigma on four channels of each of two drawn units)
    background = unit[problem.background].reshape(m, c) + drift.shift_v
    background_se = np.sqrt(se[problem.background].reshape(m, c) ** 2 + drift.shift_se_v**2).ravel()
    standard_errors = (coil_se, marker_se, background_se)
    profile = fitted_profile(coil, marker, background, standard_errors, problem.model.tracker, source)
    told = problem.models_at(unit)[0].device  # the quality factor fitted (or the model's)
    profile = replace(profile, quality_factor=float(told.quality_factor), mutual_coupling=bool(told.mutual_coupling))
    over_recording = drift.rate_v_per_frame * (chosen[-1] - chosen[0]) / problem.sigma
    report = {
        "source": source,
        "method": "joint fit of poses and unit parameters, no ground truth",
        "frames_fitted": int(problem.k),
        "frames_left_out": int((~kept).sum()),
        "frame_indices_first_last": [int(chosen[0]), int(chosen[-1])],
        **spans,
        "reduced_chi2_start": first_chi2,
        "reduced_chi2": chi2,
        "iterations_accepted": int(accepted),
        # the largest step the unit still had to go, in its standard errors (0.16-0.23 on converged fits measured)
        "remaining_step_se_max": still_to_go,
        "nominal_noise_sigma_v": problem.sigma,
        "marker_gain_range": [float(marker.min()), float(marker.max())],
        "hand_scale": problem.hand_scale(unit),  # self_calibrate's told size where not fitted
        "hand_scale_se": float(problem.hand_scale(unit) * se[problem.index("log_hand_scale")])
        if problem.fit_scale
        else None,
        "hand_scale_fitted": problem.fit_scale,
        "quality_factor": float(told.quality_factor),
        "inverse_quality_factor": float(unit[problem.index("inverse_quality")]) if problem.fit_quality else None,
        "inverse_quality_factor_se": float(se[problem.index("inverse_quality")]) if problem.fit_quality else None,
        "quality_factor_fitted": problem.fit_quality,
        "coil_gain_range": [float(coil.min()), float(coil.max())],
        "coil_gain_se_median": float(np.median(coil_se[coil_seen])) if coil_seen.any() else None,
        "marker_gain_se_median": float(np.median(marker_se[marker_seen])) if marker_seen.any() else None,
        "unexcited_coils": [int(j) for j in np.flatnonzero(~coil_seen)],
        "unexcited_markers": [int(i) for i in np.flatnonzero(~marker_seen)],
        "unexcited_channels": int(np.sum(~excited)),
        "background_drift_sigmas_rms": float(np.sqrt(np.mean(over_recording[excited] ** 2))) if excited.any() else 0.0,
        "note": "gains are determined up to the gauge (geometric mean of the coil gains 1); unexcited coils and "
        "markers keep gain 1 and are named here, with the count of unexcited channels (their backgrounds are fitted)",
    }
    return SelfCalibration(profile, chosen, poses, report)
