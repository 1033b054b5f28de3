"""The refined fit's Levenberg-Marquardt loop, compiled: one frame's pose fitted to its voltages.

Written by hand and compiled with numba because the live adapter runs it every frame at 120-240 frames/s
within a few milliseconds: scipy.optimize.least_squares and a numpy loop spend more time in Python than the
forward model (maghand.forward.kernels) spends in arithmetic. The algorithm (maghand.classical.refined):

- residuals in noise units: the 224 data rows, 25 rows pulling the finger angles toward ``prior_centre``
  (sigma ``prior_deg``), a full Gaussian prior on the 31 parameters around ``prior_mean`` with information
  ``prior_information`` (a tracking filter's prediction, maghand.classical.filter; zeros: none) and, with free
  marker gains, 7 rows pulling the gains toward 1 (``gain_prior``); the
  gains are eliminated by variable projection (g = (U . y + w) / (U . U + w), w = (sigma / gain_prior)^2,
  dg/dq = (y . dU - 2 g U . dU) / (U . U + w));
- Marquardt's diagonal scaling, each trial step one call of the forward model (which also gives the accepted
  candidate's Jacobian), damping / 3 on success and x 4 on failure;
- projected Newton at the bounds: a parameter at its bound (palm position, joint limits) whose descent
  direction points out of it is held for the step;
- a step capped at ``max_step_m`` of palm displacement and ``max_step_deg`` on any finger angle;
- stop when the linear model or the accepted step promises less than ``tolerance`` of chi-square.

Everything a fit needs but its start and damping travels in one :class:`FitProblem` (a NamedTuple numba compiles
as a tuple), built by :func:`fit_problem`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit

from maghand.forward.kernels import GainArrays, HandArrays, LoopArrays, pose_voltages
from maghand.pose import N_PARAMS

if TYPE_CHECKING:
    from maghand.forward.model import ForwardModel

GAIN_LIMITS = (0.2, 5.0)


class FitProblem(NamedTuple):
    """One frame's fit, all but the start and the damping (units: V, m, degrees; parameters as in
    maghand.classical.posefit: palm position, rotation vector on the left, 25 finger angles).

    data: the frame's voltages (M, 32) V; prior_centre (25,) degrees and prior_deg: the finger angles' diagonal
    prior; prior_mean (32,) pose and prior_information (31, 31): the full Gaussian prior (zeros: none); lower,
    upper (31,): the bounds; sigma: noise V; free_gains, gain_prior: the marker gains' variable projection;
    max_calls, tolerance, max_step_m, max_step_deg: the loop's limits; hand, loops, gains: the forward model's
    arrays (maghand.forward.kernels.pose_voltages).
    """

    data: np.ndarray
    prior_centre: np.ndarray
    prior_deg: float
    prior_mean: np.ndarray
    prior_information: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    sigma: float
    free_gains: bool
    gain_prior: float
    max_calls: int
    tolerance: float
    max_step_m: float
    max_step_deg: float
    hand: HandArrays
    loops: LoopArrays
    gains: GainArrays


def fit_problem(
    model: ForwardModel,
    data: np.ndarray,
    prior_centre: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    prior_deg: float,
    free_gains: bool,
    gain_prior: float,
    max_calls: int,
    tolerance: float,
    max_step_m: float,
    max_step_deg: float,
    prior_mean: np.ndarray | None = None,
    prior_information: np.ndarray | None = None,
) -> FitProblem:
    """The FitProblem of one frame on a forward model (maghand.forward.ForwardModel: its arrays and noise sigma),
    every array contiguous float64 as the compiled loop wants; no full prior unless ``prior_mean`` (32,) and
    ``prior_information`` (31, 31) are given."""
    information = np.zeros((N_PARAMS, N_PARAMS)) if prior_information is None else prior_information
    mean = np.r_[np.zeros(6), 1.0, np.zeros(25)] if prior_mean is None else prior_mean
    assert model.noise_v is not None  # ForwardModel sets it (40 dB at the reference pose by default)
    return FitProblem(
        np.ascontiguousarray(data, dtype=float),
        np.ascontiguousarray(prior_centre, dtype=float),
        float(prior_deg),
        np.ascontiguousarray(mean, dtype=float),
        np.ascontiguousarray(information, dtype=float),
        np.ascontiguousarray(lower, dtype=float),
        np.ascontiguousarray(upper, dtype=float),
        float(model.noise_v),
        bool(free_gains),
        float(gain_prior),
        int(max_calls),
        float(tolerance),
        float(max_step_m),
        float(max_step_deg),
        model.hand_arrays,
        model.loop_arrays,
        model.gain_arrays,
    )


@njit(cache=True)
def move_pose(pose: np.ndarray, step: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The pose (32,) moved by a parameter step (31,) and clipped to the bounds (31,); the rotation vector
    step[3:6] turns the orientation on the left (quaternion x, y, z, w, kept with w >= 0)."""
    out = np.empty(32)
    for i in range(3):
        out[i] = min(max(pose[i] + step[i], lower[i]), upper[i])
    vx, vy, vz = step[3], step[4], step[5]
    angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    if angle < 1e-12:
        s, c = 0.5, 1.0
    else:
        s, c = math.sin(0.5 * angle) / angle, math.cos(0.5 * angle)
    ax, ay, az, aw = s * vx, s * vy, s * vz, c
    bx, by, bz, bw = pose[3], pose[4], pose[5], pose[6]
    qx = aw * bx + ax * bw + ay * bz - az * by
    qy = aw * by - ax * bz + ay * bw + az * bx
    qz = aw * bz + ax * by - ay * bx + az * bw
    qw = aw * bw - ax * bx - ay * by - az * bz
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if qw < 0:
        norm = -norm
    out[3], out[4], out[5], out[6] = qx / norm, qy / norm, qz / norm, qw / norm
    for i in range(25):
        out[7 + i] = min(max(pose[7 + i] + step[6 + i], lower[6 + i]), upper[6 + i])
    return out


@njit(cache=True)
def pose_difference(pose: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """The parameter step (31,) from pose ``mean`` (32,) to ``pose`` (32,): position difference, rotation vector of
    the left rotation taking the one orientation to the other, angle differences (the inverse of move_pose)."""
    out = np.empty(N_PARAMS)
    for i in range(3):
        out[i] = pose[i] - mean[i]
    ax, ay, az, aw = pose[3], pose[4], pose[5], pose[6]
    bx, by, bz, bw = -mean[3], -mean[4], -mean[5], mean[6]  # the conjugate of the mean's orientation
    qx = aw * bx + ax * bw + ay * bz - az * by
    qy = aw * by - ax * bz + ay * bw + az * bx
    qz = aw * bz + ax * by - ay * bx + az * bw
    qw = aw * bw - ax * bx - ay * by - az * bz
    if qw < 0:
        qx, qy, qz, qw = -qx, -qy, -qz, -qw
    s = math.sqrt(qx * qx + qy * qy + qz * qz)
    scale = 2.0 if s < 1e-12 else 2.0 * math.atan2(s, qw) / s
    out[3], out[4], out[5] = scale * qx, scale * qy, scale * qz
    for i in range(25):
        out[6 + i] = pose[7 + i] - mean[7 + i]
    return out


@njit(cache=True)
def normal_equations(pose: np.ndarray, problem: FitProblem) -> tuple[float, float, np.ndarray, np.ndarray]:
    """At one pose, for a FitProblem: the cost (sum of squared noise-unit residuals and the priors' terms), the
    data chi-square, and the Gauss-Newton Hessian (31, 31) and gradient (31,) of half the cost. Built from the
    Jacobian's structure: a marker's rows depend only on the palm's 6 parameters and its own finger's 5 (11
    columns instead of 31)."""
    data, sigma, free_gains, gain_prior = problem.data, problem.sigma, problem.free_gains, problem.gain_prior
    finger = problem.hand[4]
    # bool(): one compiled specialisation (maghand.forward.kernels' docstring)
    unit, jac = pose_voltages(pose, problem.hand, problem.loops, problem.gains, bool(True))
    n_markers, n_coils = unit.shape
    hessian = np.zeros((N_PARAMS, N_PARAMS))
    gradient = np.zeros(N_PARAMS)
    w = (sigma / gain_prior) ** 2
    chi2 = 0.0
    cost = 0.0
    columns = np.empty(11, dtype=np.int64)
    row = np.empty(11)
    d_gain = np.empty(11)
    for i in range(n_markers):
        n_cols = 6
        for c in range(6):
            columns[c] = c
        if finger[i] >= 0:
            for c in range(5):
                columns[6 + c] = 6 + 5 * finger[i] + c
            n_cols = 11
        g = 1.0
        for c in range(n_cols):
            d_gain[c] = 0.0
        if free_gains:
            uy, uu = 0.0, 0.0
            for j in range(n_coils):
                uy += unit[i, j] * data[i, j]
                uu += unit[i, j] * unit[i, j]
            g = (uy + w) / (uu + w)
            if GAIN_LIMITS[0] < g < GAIN_LIMITS[1]:  # the clipped gain does not move with the pose
                for c in range(n_cols):
                    acc = 0.0
                    for j in range(n_coils):
                        acc += (data[i, j] - 2.0 * g * unit[i, j]) * jac[i, j, columns[c]]
                    d_gain[c] = acc / (uu + w)
            g = min(max(g, GAIN_LIMITS[0]), GAIN_LIMITS[1])
            r = (g - 1.0) / gain_prior  # the gain's prior row
            cost += r * r
            for a in range(n_cols):
                gradient[columns[a]] += r * d_gain[a] / gain_prior
                for b in range(n_cols):
                    hessian[columns[a], columns[b]] += d_gain[a] * d_gain[b] / (gain_prior * gain_prior)
        for j in range(n_coils):
            r = (g * unit[i, j] - data[i, j]) / sigma
            chi2 += r * r
            for c in range(n_cols):
                row[c] = (g * jac[i, j, columns[c]] + unit[i, j] * d_gain[c]) / sigma
            for a in range(n_cols):
                gradient[columns[a]] += r * row[a]
                for b in range(a, n_cols):
                    hessian[columns[a], columns[b]] += row[a] * row[b]
    for a in range(N_PARAMS):  # the data part was accumulated in the upper triangle
        for b in range(a + 1, N_PARAMS):
            hessian[b, a] = hessian[a, b]
    prior_deg = problem.prior_deg
    for k in range(25):
        r = (pose[7 + k] - problem.prior_centre[k]) / prior_deg
        cost += r * r
        gradient[6 + k] += r / prior_deg
        hessian[6 + k, 6 + k] += 1.0 / (prior_deg * prior_deg)
    # the full prior: (d . L d) with d the step from its mean (d's derivative taken as the identity near the mean)
    d = pose_difference(pose, problem.prior_mean)
    pulled = problem.prior_information @ d
    cost += np.dot(d, pulled)
    gradient += pulled
    hessian += problem.prior_information
    return cost + chi2, chi2, hessian, gradient


@njit(cache=True)
def _frozen(pose, gradient, lower, upper):
    """(31,) parameters at a bound whose descent direction (-gradient) points out of it."""
    out = np.zeros(N_PARAMS, dtype=np.bool_)
    for q in range(N_PARAMS):
        value = 0.0 if 3 <= q < 6 else (pose[q] if q < 3 else pose[q + 1])
        out[q] = (value <= lower[q] + 1e-9 and gradient[q] > 0) or (value >= upper[q] - 1e-9 and gradient[q] < 0)
    return out


@njit(cache=True)
def fit_pose(
    start: np.ndarray, damping: float, problem: FitProblem
) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray, int, float]:
    """Levenberg-Marquardt from one start (32,) with a starting damping, for a FitProblem.

    Returns the pose (32,), the total cost, the data chi-square, the Gauss-Newton Hessian (31, 31) of half the
    cost at the pose, the parameters (31,) held at a bound there (:func:`held_at_bounds`), the number of
    forward-model calls and the damping it ended with (a fit cut at ``max_calls`` goes on from there: the
    refined estimator's work spread over frames).
    """
    lower, upper = problem.lower, problem.upper
    max_step_m, max_step_deg, tolerance = problem.max_step_m, problem.max_step_deg, problem.tolerance
    pose = start.copy()
    for i in range(3):
        pose[i] = min(max(pose[i], lower[i]), upper[i])
    for i in range(25):
        pose[7 + i] = min(max(pose[7 + i], lower[6 + i]), upper[6 + i])
    cost, chi2, hessian, gradient = normal_equations(pose, problem)
    calls = 1
    while calls < problem.max_calls:
        frozen = _frozen(pose, gradient, lower, upper)
        held = hessian.copy()
        step_gradient = gradient.copy()
        for q in range(N_PARAMS):
            if frozen[q]:  # projected Newton: held for this step
                held[q, :] = 0.0
                held[:, q] = 0.0
                held[q, q] = 1.0
                step_gradient[q] = 0.0
        damped = held.copy()
        for q in range(N_PARAMS):
            damped[q, q] += damping * (held[q, q] if held[q, q] > 0 else 1.0)
        step = -np.linalg.solve(damped, step_gradient)
        # the linear model's decrease of the cost: -2 g.s - s.H.s (cost = |r|^2, g and H of half of it)
        if -2.0 * np.dot(step_gradient, step) - np.dot(step, held @ step) < tolerance:
            break  # even the linear model promises no decrease worth a call: converged
        palm = math.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
        largest = 0.0
        for q in range(6, N_PARAMS):
            largest = max(largest, abs(step[q]))
        scale = min(1.0, max_step_m / max(palm, 1e-12), max_step_deg / max(largest, 1e-12))
        candidate = move_pose(pose, step * scale, lower, upper)
        new_cost, new_chi2, new_hessian, new_gradient = normal_equations(candidate, problem)
        calls += 1
        if new_cost < cost:
            decrease = cost - new_cost
            pose, cost, chi2, hessian, gradient = candidate, new_cost, new_chi2, new_hessian, new_gradient
            damping = max(damping / 3.0, 1e-7)
            if decrease < tolerance:
                break
        else:
            damping *= 4.0
            if damping > 1e8:
                break
    return pose, cost, chi2, hessian, _frozen(pose, gradient, lower, upper), calls, damping


def held_at_bounds(hessian: np.ndarray, frozen: np.ndarray) -> np.ndarray:
    """The Hessian (31, 31) with the parameters held at a bound (frozen (31,) bool) given a huge curvature and no
    coupling: they count as fixed in the covariance, which is then the free parameters'."""
    out = hessian.copy()
    out[frozen, :] = 0.0
    out[:, frozen] = 0.0
    out[frozen, frozen] = 1e30
    return out
