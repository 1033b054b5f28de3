"""The hand size refined after its selection, from every tracked frame (maghand.classical.refined).

A HandSelectingEstimator chooses the size among a few hypotheses (the parabola vertex over their chi-square
scores). That choice is coarse: the scores are trimmed means over 25 frames of filters that each absorb part of
a wrong size into the pose, and their curve over ±12 % is not a parabola. The size is one parameter of the whole
session, so every frame after the choice carries information on it; this module collects it.

Per frame, at the filter's prediction p of the pose (independent of the frame's noise) and the current size s (relative to the default hand), the one-frame joint
least-squares problem over (p, s) is linearised: residuals r (224,) in noise units, the pose's Jacobian J_p
(224, 31) (the forward model's analytic one), the size's J_s (224,) (a forward difference of the forward model
over the size, SIZE_STEP), with the finger prior (``prior_deg``) and, with free marker gains, the 7 gains as
further nuisance parameters (their prior ``gain_prior``). The pose and gains are eliminated (a Schur
complement): the frame's information on the size is I = J_s.J_s - c.H^-1 c (c = J_n.J_s, H = J_n.J_n + prior)
and its Gauss-Newton estimate s - (J_s.r - c.H^-1 J_n.r) / I, the one-frame fit of the pose and size together
(what the frame says about the size whatever the filter's prediction of the pose). The estimate is the
information-weighted mean over the frames so far, so its variance falls as 1 / (frames x SNR^2); it starts from
the selection's choice with the weight of its own information (:func:`selection_std`). Frames above ``residual_below`` (a lost track, a
distorted field) are left out. The estimator is rebuilt at the new size (its track carried on) whenever the
estimate has moved by more than MOVE_FRACTION of its standard deviation (and at least MIN_MOVE).

The refinement ends REFINE_FRAMES frames after the choice (counted, not timed), with a last move to the
estimate: from then on the size is a constant of the session. That bounds its cost (a Jacobian and a forward
call a frame while it runs) and makes the size a function of the session's first frames only, so that
``maghand estimate``'s later chunks (maghand.live.chunked), given the settled size, give the single pass's poses.
"""

from __future__ import annotations

import numpy as np

from maghand.forward.hand import HandModel
from maghand.forward.model import ForwardModel
from maghand.pose import N_PARAMS, PARAM_FINGER_SLICE

#: Forward-difference step of the size (relative): the voltages' curvature in the size makes its error ~1e-5 of
#: the derivative, far below the noise.
SIZE_STEP = 1e-4
#: Standard deviation given to the selection's choice (relative size): one fine stage's step.
START_STD = 0.03
#: The least standard deviation given to the selection's choice (relative): the vertex's errors on the suite's
#: nominal sessions at 34-52 dB were 0.05-0.6 % (RMS 0.27 %), many times its curvature's standard deviation at high
#: SNR, where the hypotheses 3 % apart are fitted far from their optimum pose and the score curve is not a parabola.
SELECTION_STD_FLOOR = 0.003
#: A frame's size estimate is kept within this of the current size (a bad linearisation cannot throw it).
MAX_FRAME_STEP = 0.05
#: The estimator is rebuilt at the estimate when it has moved by this fraction of its standard deviation from the
#: size fitted, and by at least MIN_MOVE (relative).
MOVE_FRACTION = 0.5
MIN_MOVE = 2e-4
#: Frames offered after the choice over which the size is refined, then settled (2.5 s at 120 Hz, 10 s at 30 Hz;
#: on the suite's sessions the estimate moves by under 0.1 % after that many).
REFINE_FRAMES = 300


def scaled_model(base: ForwardModel, side: str, scale: float) -> ForwardModel:
    """``base`` with the ``side`` hand ``scale`` times the default size (its fingertip mounting kept)."""
    return base.with_hand(HandModel(side, fingertip_mounting=base.hand.fingertip_mounting).scaled(scale))


def frame_size_information(
    model: ForwardModel,
    shifted: ForwardModel,
    step: float,
    pose: np.ndarray,
    data: np.ndarray,
    sigma: float,
    marker_gains: np.ndarray,
    prior_deg: float,
    gain_prior: float | None,
    prediction: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[float, float]:
    """One frame's Gauss-Newton step of the size and its information (1 / relative size^2), the pose (and, with
    ``gain_prior`` given, the marker gains) eliminated: ``model`` at the current size, ``shifted`` the same at the
    size + ``step``; ``pose`` (32,), ``data`` (M, 32) V, noise ``sigma`` V, the frame's fitted ``marker_gains``
    (M,), the finger prior's ``prior_deg`` (degrees). Returns (delta, information)."""
    unit, jac = model.jacobian(pose)  # (M, 32), (M, 32, 31)
    moved = shifted.voltages(pose)[0]
    g = np.asarray(marker_gains, dtype=float)[:, None]
    r = ((g * unit - data) / sigma).ravel()
    j_s = (g * (moved - unit) / (step * sigma)).ravel()
    columns = [(jac * (g[..., None] / sigma)).reshape(-1, N_PARAMS)]
    prior = np.zeros(N_PARAMS)
    prior[PARAM_FINGER_SLICE] = 1.0 / prior_deg**2
    prior_gradient = np.zeros(N_PARAMS)  # the finger prior's centre taken at the pose: no pull of its own
    if gain_prior is not None:
        m = unit.shape[0]
        gain_columns = np.zeros((m, unit.shape[1], m))
        gain_columns[np.arange(m), :, np.arange(m)] = unit / sigma
        columns.append(gain_columns.reshape(-1, m))
        prior = np.r_[prior, np.full(m, 1.0 / gain_prior**2)]
        prior_gradient = np.r_[prior_gradient, (np.asarray(marker_gains, dtype=float) - 1.0) / gain_prior**2]
    j_n = np.hstack(columns)
    h = j_n.T @ j_n + np.diag(prior)
    if prediction is not None:  # the filter's prediction of the pose: its information and the pose's offset from it
        information_p, offset = prediction
        h[:N_PARAMS, :N_PARAMS] += information_p
        prior_gradient[:N_PARAMS] += information_p @ offset
    # Jacobi-scaled solve: the palm (m) and finger (degrees) columns differ by many orders of magnitude.
    d = 1.0 / np.sqrt(np.diag(h))
    c = j_n.T @ j_s
    solved = d[:, None] * np.linalg.solve(
        h * d[:, None] * d[None, :], d[:, None] * np.c_[c, j_n.T @ r + prior_gradient]
    )
    information = float(j_s @ j_s - c @ solved[:, 0])
    gradient = float(j_s @ r - c @ solved[:, 1])
    if not information > 0:
        return 0.0, 0.0
    return -gradient / information, information


def selection_std(sizes: np.ndarray, scores: np.ndarray, frames: int, dof: int) -> float:
    """The standard deviation (relative) of a size chosen at the vertex of the parabola through three hypotheses'
    scores (mean reduced chi-square over ``frames`` frames of ``dof`` degrees of freedom each): the curvature of
    the summed chi-square, a dof frames per size^2, is twice the information (at least SELECTION_STD_FLOOR).
    START_STD where the scores do not curve upward, or where the vertex is not between the smallest and the
    largest size (the choice is then the edge hypothesis, not a minimum: the size may be anywhere beyond it, and
    the curvature of scores that fall toward the edge says nothing of how far; on a 10 s free-motion session at
    30 Hz whose default-size hypotheses lost track for their first frames, the edge 0.91 was given the floor's
    0.3 % while 9 % off, and the refinement crept to 0.973 by the end). The information is understated where the
    hypotheses' fits absorb part of a wrong size."""
    sizes, scores = np.asarray(sizes, dtype=float), np.asarray(scores, dtype=float)
    a, b, _ = (float(c) for c in np.polyfit(sizes, scores, 2))
    information = a * dof * frames
    if not information > 1.0 / START_STD**2 or not sizes.min() < -b / (2 * a) < sizes.max():
        return START_STD
    return max(float(1.0 / np.sqrt(information)), SELECTION_STD_FLOOR)


class SizeRefiner:
    """The hand size as a session constant estimated from all frames since the selection (module docstring).

    Args:
        base: the forward model whose hand is replaced (tracker, unit, noise).
        side: the hand side chosen.
        scale: the selection's size (relative to the default hand).
        start_std: the selection's standard deviation (relative; START_STD where it has none).
        residual_below: frames of a higher reduced chi-square are left out.
    """

    def __init__(
        self,
        base: ForwardModel,
        side: str,
        scale: float,
        start_std: float = START_STD,
        residual_below: float = 1.5,
    ) -> None:
        if not scale > 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        if not start_std > 0:
            raise ValueError(f"start_std must be > 0, got {start_std}")
        if not residual_below > 0:
            raise ValueError(f"residual_below must be > 0, got {residual_below}")
        self.base = base
        self.side = side
        self.residual_below = float(residual_below)
        self.fitted = float(scale)  # the size the estimator tracks with
        self.information = 1.0 / float(start_std) ** 2
        self._weighted = self.information * self.fitted
        self.frames = 0
        self.offered = 0  # frames offered to observe_frame (each counts toward REFINE_FRAMES, used or not)
        self._shifted = scaled_model(base, side, self.fitted + SIZE_STEP)

    @property
    def estimate(self) -> float:
        """The size estimate so far (relative to the default hand)."""
        return self._weighted / self.information

    @property
    def settled(self) -> bool:
        """Whether REFINE_FRAMES frames have been offered: the size is final (after the last :meth:`moved`)."""
        return self.offered >= REFINE_FRAMES

    @property
    def std(self) -> float:
        """Its standard deviation (relative)."""
        return float(1.0 / np.sqrt(self.information))

    def observe(
        self,
        model: ForwardModel,
        volts: np.ndarray,
        pose: np.ndarray,
        residual: float,
        marker_gains: np.ndarray,
        coil_gains: np.ndarray | None,
        prior_deg: float,
        gain_prior: float | None,
    ) -> bool:
        """Add one tracked frame (``model`` at the fitted size, the frame's voltages (M, 32) V, a pose (32,) to
        linearise at, reduced chi-square, marker gains (M,), the coil gains the data is divided by (None: ones), the
        estimator's finger prior and, with free gains, its gain prior). Returns whether the estimator should be
        rebuilt at :attr:`estimate` (then call :meth:`moved`)."""
        if not residual < self.residual_below or not np.all(np.isfinite(pose)):
            return False
        data = np.asarray(volts, dtype=float).reshape(model.n_markers, model.n_coils)
        if coil_gains is not None:
            data = data / coil_gains
        delta, information = frame_size_information(
            model, self._shifted, SIZE_STEP, pose, data, model.noise_v, marker_gains, prior_deg, gain_prior
        )
        if information == 0.0:
            return False
        self.frames += 1
        self.information += information
        self._weighted += information * (self.fitted + float(np.clip(delta, -MAX_FRAME_STEP, MAX_FRAME_STEP)))
        return abs(self.estimate - self.fitted) > max(MOVE_FRACTION * self.std, MIN_MOVE)

    def observe_frame(self, estimator, volts: np.ndarray, frame) -> bool:
        """:meth:`observe` of one frame of a maghand.classical.refined.RefinedEstimator (its model, settings and
        learned coil gains) and the RefinedFrame its step returned, linearised at the filter's prediction of the
        frame: the fitted pose carries this frame's noise, and the size estimated from it is biased by about
        +0.1 % (the prediction's: within 0.05 % of the exact pose's on the suite's free and right +x sessions).
        On the frame that settles the size (:attr:`settled`) it returns whether a last move is due."""
        self.offered += 1
        if self.settled:
            return self.estimate != self.fitted
        if frame.prediction is None:  # a (re)started track: no pose independent of this frame's noise
            return False
        free = bool(estimator.free_gains)
        return self.observe(
            estimator.model,
            volts,
            frame.prediction.pose,
            frame.residual,
            frame.marker_gains,
            estimator.coil_gains if free else None,
            estimator.prior_deg,
            estimator.gain_prior if free else None,
        )

    def use_device(self, device) -> None:
        """Refine on with the forward model told the unit ``device`` (a DeviceProfile; None: nominal)."""
        self.base = self.base.with_device(device)
        self._shifted = scaled_model(self.base, self.side, self.fitted + SIZE_STEP)

    def moved(self) -> ForwardModel:
        """The forward model at the estimate, which the estimator now tracks with."""
        self.fitted = self.estimate
        self._shifted = scaled_model(self.base, self.side, self.fitted + SIZE_STEP)
        return scaled_model(self.base, self.side, self.fitted)
