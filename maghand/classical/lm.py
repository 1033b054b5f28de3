"""The refined fit's Levenberg-Marquardt loop, compiled: one frame's pose fitted to its voltages.

Written by hand and compiled with numba because the live adapter runs it every frame at 120-240 frames/s
within a few milliseconds: scipy.optimize.least_squares and a numpy loop spend more time in Python than the
forward model (maghand.forward.kernels) spends in arithmetic. The algorithm (maghand.classical.refined):

- residuals in noise units: the 224 data rows, 25 rows pulling the finger angles toward ``prior_centre``
  (sigma ``prior_deg``) and, with free marker gains, 7 rows pulling the gains toward 1 (``gain_prior``); the
  gains are eliminated by variable projection (g = (U . y + w) / (U . U + w), w = (sigma / gain_prior)^2,
  dg/dq = (y . dU - 2 g U . dU) / (U . U + w));
- Marquardt's diagonal scaling, each trial step one call of the forward model (which also gives the accepted
  candidate's Jacobian), damping / 3 on success and x 4 on failure;
- projected Newton at the bounds: a parameter at its bound (palm position, joint limits) whose descent
  direction points out of it is held for the step;
- a step capped at ``max_step_m`` of palm displacement and ``max_step_deg`` on any finger angle;
- stop when the linear model or the accepted step promises less than ``tolerance`` of chi-square.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from maghand.forward.kernels import N_PARAMS, frame_voltages

GAIN_LIMITS = (0.2, 5.0)


@njit(cache=True)
def _apply_step(pose, step, lower, upper):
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
def _linearise(pose, data, prior_centre, sigma, prior_deg, free_gains, gain_prior, hand, loops, omega_gain,
               coil_gains):
    """Residuals (R,) and Jacobian (R, 31) in noise units, and the data chi-square, at one pose."""
    rest, bases, bones, mirror, finger, segment, offset, axis = hand
    centres, radii, currents, channel = loops
    unit, jac = frame_voltages(pose, rest, bases, bones, mirror, finger, segment, offset, axis, centres, radii,
                               currents, channel, omega_gain, coil_gains, True)
    n_markers, n_coils = unit.shape
    n_data = n_markers * n_coils
    n_rows = n_data + 25 + (n_markers if free_gains else 0)
    resid = np.zeros(n_rows)
    rows = np.zeros((n_rows, N_PARAMS))
    w = (sigma / gain_prior) ** 2
    chi2 = 0.0
    for i in range(n_markers):
        g = 1.0
        d_gain = np.zeros(N_PARAMS)
        if free_gains:
            uy, uu = 0.0, 0.0
            for j in range(n_coils):
                uy += unit[i, j] * data[i, j]
                uu += unit[i, j] * unit[i, j]
            g = (uy + w) / (uu + w)
            if GAIN_LIMITS[0] < g < GAIN_LIMITS[1]:  # the clipped gain does not move with the pose
                for q in range(N_PARAMS):
                    acc = 0.0
                    for j in range(n_coils):
                        acc += (data[i, j] - 2.0 * g * unit[i, j]) * jac[i, j, q]
                    d_gain[q] = acc / (uu + w)
            g = min(max(g, GAIN_LIMITS[0]), GAIN_LIMITS[1])
            resid[n_data + 25 + i] = (g - 1.0) / gain_prior
            for q in range(N_PARAMS):
                rows[n_data + 25 + i, q] = d_gain[q] / gain_prior
        for j in range(n_coils):
            r = (g * unit[i, j] - data[i, j]) / sigma
            resid[i * n_coils + j] = r
            chi2 += r * r
            for q in range(N_PARAMS):
                rows[i * n_coils + j, q] = (g * jac[i, j, q] + unit[i, j] * d_gain[q]) / sigma
    for k in range(25):
        resid[n_data + k] = (pose[7 + k] - prior_centre[k]) / prior_deg
        rows[n_data + k, 6 + k] = 1.0 / prior_deg
    return resid, rows, chi2


@njit(cache=True)
def _frozen(pose, gradient, lower, upper):
    """(31,) parameters at a bound whose descent direction (-gradient) points out of it."""
    out = np.zeros(N_PARAMS, dtype=np.bool_)
    for q in range(N_PARAMS):
        value = 0.0 if 3 <= q < 6 else (pose[q] if q < 3 else pose[q + 1])
        out[q] = (value <= lower[q] + 1e-9 and gradient[q] > 0) or (value >= upper[q] - 1e-9 and gradient[q] < 0)
    return out


@njit(cache=True)
def fit_pose(start, data, prior_centre, lower, upper, sigma, prior_deg, free_gains, gain_prior, damping, max_calls,
             tolerance, max_step_m, max_step_deg, hand, loops, omega_gain, coil_gains):
    """Levenberg-Marquardt from one start (32,) to one frame's voltages (M, 32) V.

    Returns the pose (32,), the total cost, the data chi-square, the Gauss-Newton Hessian (31, 31) at the pose
    (parameters held at a bound given a huge curvature, so that they count as fixed in the covariance) and the
    number of forward-model calls.
    """
    pose = start.copy()
    for i in range(3):
        pose[i] = min(max(pose[i], lower[i]), upper[i])
    for i in range(25):
        pose[7 + i] = min(max(pose[7 + i], lower[6 + i]), upper[6 + i])
    resid, jac, chi2 = _linearise(pose, data, prior_centre, sigma, prior_deg, free_gains, gain_prior, hand, loops,
                                  omega_gain, coil_gains)
    cost = np.dot(resid, resid)
    calls = 1
    while calls < max_calls:
        hessian = jac.T @ jac
        gradient = jac.T @ resid
        frozen = _frozen(pose, gradient, lower, upper)
        for q in range(N_PARAMS):
            if frozen[q]:  # projected Newton: held for this step
                hessian[q, :] = 0.0
                hessian[:, q] = 0.0
                hessian[q, q] = 1.0
                gradient[q] = 0.0
        damped = hessian.copy()
        for q in range(N_PARAMS):
            damped[q, q] += damping * (hessian[q, q] if hessian[q, q] > 0 else 1.0)
        step = -np.linalg.solve(damped, gradient)
        if -np.dot(gradient, step) - 0.5 * np.dot(step, hessian @ step) < tolerance:
            break  # even the linear model promises no decrease worth a call: converged
        palm = math.sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2])
        largest = 0.0
        for q in range(6, N_PARAMS):
            largest = max(largest, abs(step[q]))
        scale = min(1.0, max_step_m / max(palm, 1e-12), max_step_deg / max(largest, 1e-12))
        candidate = _apply_step(pose, step * scale, lower, upper)
        new_resid, new_jac, new_chi2 = _linearise(candidate, data, prior_centre, sigma, prior_deg, free_gains,
                                                  gain_prior, hand, loops, omega_gain, coil_gains)
        calls += 1
        new_cost = np.dot(new_resid, new_resid)
        if new_cost < cost:
            decrease = cost - new_cost
            pose, resid, jac, cost, chi2 = candidate, new_resid, new_jac, new_cost, new_chi2
            damping = max(damping / 3.0, 1e-7)
            if decrease < tolerance:
                break
        else:
            damping *= 4.0
            if damping > 1e8:
                break
    hessian = jac.T @ jac
    frozen = _frozen(pose, jac.T @ resid, lower, upper)
    for q in range(N_PARAMS):
        if frozen[q]:  # held at its limit: it does not vary, the covariance is the free parameters'
            hessian[q, :] = 0.0
            hessian[:, q] = 0.0
            hessian[q, q] = 1e30
    return pose, cost, chi2, hessian, calls
