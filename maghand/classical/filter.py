"""The refined estimator's tracking filter: the pose and its rate of change, frame to frame (an iterated EKF).

State: the 31 fit parameters' pose (maghand.classical.posefit: palm position m, rotation vector rad on the left,
finger angles degrees) and their velocity (the same units per frame), with a 62 x 62 covariance. The motion
model is the Cramer-Rao window bound's own (maghand.classical.crlb.window_covariances: every parameter at its
own constant rate), with white-noise acceleration as process noise, so that the filter's memory is a few frames
of a moving hand and longer for a still one:

- :func:`predict`: pose + velocity; covariance F P F^T + Q, F = [[I, I], [0, I]], Q per parameter
  ``q [[1/3, 1/2], [1/2, 1]]`` (the integral of a white acceleration over one frame);
- the measurement update is the per-frame Levenberg-Marquardt fit (maghand.classical.lm.fit_pose) with the
  prediction's pose marginal as a full Gaussian prior (information P_pp^-1): iterated to convergence on the
  nonlinear model, its Gauss-Newton Hessian (data, finger prior and the prediction's information) is the
  posterior pose information (an iterated EKF's update, as an information filter on the pose);
- :func:`update`: the velocity follows from the joint Gaussian, linearly in the pose's innovation (the
  measurement sees the pose only): v = v_pred + P_vp P_pp^-1 (pose - pose_pred).

Why a filter rather than a batch fit of the last W frames: the window's information is carried in the state's
covariance at the cost of one fit a frame (a batch fit of W frames costs W forward calls per iteration), and the
process noise sets the memory smoothly instead of a window's hard edge. Accelerations beyond the process noise
and lost tracks are handled by the estimator (maghand.classical.refined): a fading factor inflating the
predicted covariance when the prediction's prior cost is far above its expectation, and a reset to the one-frame
fit when the network's start explains the frame much better.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from maghand.classical.lm import move_pose, pose_difference
from maghand.pose import N_PARAMS

#: No bound on a prediction (31,): it is not clipped.
UNBOUNDED = np.full(N_PARAMS, np.inf)


class TrackState(NamedTuple):
    """The filter's posterior at a frame: pose (32,), velocity (31,) per frame, covariance (62, 62) of (pose
    parameters, velocity)."""

    pose: np.ndarray
    velocity: np.ndarray
    covariance: np.ndarray


def transition(n: int = N_PARAMS) -> np.ndarray:
    """F (2n, 2n): pose + velocity, velocity kept."""
    eye = np.eye(n)
    return np.block([[eye, eye], [np.zeros((n, n)), eye]])


def process_noise(acceleration: np.ndarray) -> np.ndarray:
    """Q (2n, 2n) of one frame for white acceleration of spectral densities ``acceleration`` (n,) (parameter units
    squared per frame cubed): q [[1/3, 1/2], [1/2, 1]] per parameter."""
    q = np.asarray(acceleration, dtype=float)
    n = len(q)
    out = np.zeros((2 * n, 2 * n))
    # the four diagonals written in place: np.block of four diagonal matrices cost 0.15 ms a frame
    pose, rate = np.arange(n), np.arange(n, 2 * n)
    out[pose, pose], out[pose, rate], out[rate, pose], out[rate, rate] = q / 3, q / 2, q / 2, q
    return out


def initial_state(pose: np.ndarray, information: np.ndarray, velocity_std: np.ndarray) -> TrackState:
    """A track started from one frame's fit: its pose (32,) with covariance the inverse of its Hessian (31, 31),
    velocity zero with standard deviations ``velocity_std`` (31,) per frame, uncorrelated."""
    covariance = np.zeros((2 * N_PARAMS, 2 * N_PARAMS))
    covariance[:N_PARAMS, :N_PARAMS] = symmetric_inverse(information)
    covariance[N_PARAMS:, N_PARAMS:] = np.diag(np.asarray(velocity_std, dtype=float) ** 2)
    return TrackState(np.asarray(pose, dtype=float).copy(), np.zeros(N_PARAMS), covariance)


def symmetric_inverse(matrix: np.ndarray) -> np.ndarray:
    """The inverse of a symmetric positive definite matrix, symmetrised (the pseudo-inverse where singular)."""
    try:
        out = np.linalg.inv(matrix)
    except np.linalg.LinAlgError:
        out = np.linalg.pinv(matrix)
    return 0.5 * (out + out.T)


def predict(state: TrackState, noise: np.ndarray, fading: float = 1.0) -> TrackState:
    """The next frame's prediction: pose moved by the velocity (unbounded), covariance fading * F P F^T + Q
    (``noise``: Q (62, 62); ``fading`` >= 1 forgets the past faster, for a manoeuvre)."""
    n = N_PARAMS
    pose = move_pose(state.pose, state.velocity, -UNBOUNDED, UNBOUNDED)
    p = state.covariance
    pp, pv, vv = p[:n, :n], p[:n, n:], p[n:, n:]
    covariance = np.empty_like(p)
    covariance[:n, :n] = pp + pv + pv.T + vv
    covariance[:n, n:] = pv + vv
    covariance[n:, :n] = covariance[:n, n:].T
    covariance[n:, n:] = vv
    return TrackState(pose, state.velocity.copy(), fading * covariance + noise)


def update(
    prediction: TrackState,
    prior_information: np.ndarray,
    pose: np.ndarray,
    hessian: np.ndarray,
    posterior: np.ndarray | None = None,
) -> TrackState:
    """The posterior after the frame's fit: ``pose`` (32,) and its Gauss-Newton Hessian (31, 31) fitted with the
    prediction's pose marginal as prior (information ``prior_information`` = P_pp^-1, included in ``hessian``);
    ``posterior``: S = hessian^-1 where the caller has it already (the estimator's manoeuvre test inverts it).

    Pose covariance S = hessian^-1; gain K = P_vp P_pp^-1; velocity v_pred + K (pose - pose_pred); P_vp = K S;
    P_vv = P_vv,pred - K P_pv,pred + K S K^T (exact for a linear measurement of the pose)."""
    n = N_PARAMS
    posterior = symmetric_inverse(hessian) if posterior is None else posterior
    predicted = prediction.covariance
    gain = predicted[n:, :n] @ prior_information
    innovation = pose_difference(np.asarray(pose, dtype=float), prediction.pose)
    covariance = np.empty_like(predicted)
    covariance[:n, :n] = posterior
    covariance[n:, :n] = gain @ posterior
    covariance[:n, n:] = covariance[n:, :n].T
    vv = predicted[n:, n:] - gain @ predicted[:n, n:] + gain @ posterior @ gain.T
    covariance[n:, n:] = 0.5 * (vv + vv.T)
    return TrackState(np.asarray(pose, dtype=float).copy(), prediction.velocity + gain @ innovation, covariance)


def prior_cost_ratio(prior_information: np.ndarray, posterior: np.ndarray, cost: float, n: int = N_PARAMS) -> float:
    """The fitted pose's prior cost (d . P_pp^-1 d) over its expectation for a consistent filter,
    tr(P_pp^-1 (P_pp - S)) = n - tr(P_pp^-1 S) (the directions the frame determines better than the prediction):
    about 1 while the motion model holds, far above at a manoeuvre (``n``: the parameters, of a marginal)."""
    expected = n - float(np.sum(prior_information * posterior))
    return float(cost) / max(expected, 1.0)


def smooth(posteriors: list[TrackState], predictions: list[TrackState | None], lag: int) -> np.ndarray:
    """Fixed-lag Rauch-Tung-Striebel smoothing of a filtered track: poses (N, 32), each from the frames up to
    ``lag`` after it (fewer where the track restarts or at the end: where ``predictions[k]`` is None or was not
    predicted from ``posteriors[k - 1]``, as when a hand-selecting estimator reports another hypothesis).

    Backward from frame j = min(k + lag, the link's end) to k: G = P_k F^T Pp_{k+1}^-1, x_k^s = x_k + G (x_{k+1}^s -
    xp_{k+1}) (pose differences on the manifold as the fit's steps); the predictions' covariances are the ones
    the filter used (inflated at a manoeuvre)."""
    n_frames, n = len(posteriors), N_PARAMS
    out = np.array([s.pose for s in posteriors]).reshape(n_frames, -1)
    if lag <= 0:
        return out
    f = transition()
    gains: list[np.ndarray | None] = [None] * n_frames  # G_k, where frame k + 1 was predicted from frame k
    for k in range(n_frames - 1):
        prediction = predictions[k + 1]
        if prediction is not None and predicted_from(posteriors[k], prediction):
            gains[k] = np.linalg.solve(prediction.covariance, f @ posteriors[k].covariance).T
    for k in range(n_frames):
        end = k
        while end < min(k + lag, n_frames - 1) and gains[end] is not None:
            end += 1
        pose, velocity = posteriors[end].pose, posteriors[end].velocity
        for j in range(end - 1, k - 1, -1):
            prediction = predictions[j + 1]
            assert prediction is not None and gains[j] is not None
            innovation = np.r_[pose_difference(pose, prediction.pose), velocity - prediction.velocity]
            correction = gains[j] @ innovation
            pose = move_pose(posteriors[j].pose, correction[:n], -UNBOUNDED, UNBOUNDED)
            velocity = posteriors[j].velocity + correction[n:]
        out[k] = pose
    return out


def predicted_from(posterior: TrackState, prediction: TrackState) -> bool:
    """Whether ``prediction`` is :func:`predict` of ``posterior`` (its mean exactly; the covariance is the one
    the filter used, inflated or not)."""
    if not np.array_equal(prediction.velocity, posterior.velocity):
        return False
    return bool(np.array_equal(move_pose(posterior.pose, posterior.velocity, -UNBOUNDED, UNBOUNDED), prediction.pose))
