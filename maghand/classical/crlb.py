"""The physical limit: Cramer-Rao lower bounds from the forward model's Jacobian and the noise level.

For white Gaussian noise of standard deviation sigma (V) on every channel,
the Fisher information of parameters theta is F = J^T J / sigma^2 with
J = dV/dtheta; any unbiased estimator has covariance >= F^-1.

- :func:`marker_bound`: one marker alone, 5 DOF (position; axis as two
  tangent-plane angles), with the analytic-in-axis Jacobian of maghand.classical.inverse.
- :func:`hand_bound`: the hand's 31 DOF seen through kinematics and physics
  (all 7 markers' 224 voltages), giving bounds on palm position, palm
  rotation and each finger angle. Where the kinematics leave a direction
  unobservable, the bound is infinite.
"""

from __future__ import annotations

import numpy as np

from maghand.classical.inverse import MarkerModel
from maghand.classical.posefit import central_jacobian, params_to_pose, pose_to_params
from maghand.sim.simulator import Simulator

_DEFAULT: dict = {}


def _simulator(sim: Simulator | None) -> Simulator:
    if sim is not None:
        return sim
    if "sim" not in _DEFAULT:
        _DEFAULT["sim"] = Simulator()
    return _DEFAULT["sim"]


def marker_fisher(positions: np.ndarray, axes: np.ndarray, marker: int = 0, sim: Simulator | None = None) -> np.ndarray:
    """Fisher information (K, 5, 5) of (x, y, z in m, alpha, beta in rad) for one marker at K poses."""
    sim = _simulator(sim)
    positions = np.atleast_2d(np.asarray(positions, dtype=float))
    axes = np.atleast_2d(np.asarray(axes, dtype=float))
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    markers = np.full(len(positions), marker)
    jac = MarkerModel(sim).jacobian(markers, positions, axes) / sim.noise_std[marker][None, :, None]
    return np.einsum("kja,kjb->kab", jac, jac)


def _bounds_from_fisher(fisher: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cov = np.linalg.inv(fisher)
    pos = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2))
    axis = np.degrees(np.sqrt(cov[:, 3, 3] + cov[:, 4, 4]))
    return pos, axis


def marker_bound(position, axis, marker: int = 0, sim: Simulator | None = None) -> tuple[float, float]:
    """CRLB of one marker alone: (position bound in m, axis bound in degrees).

    Position: sqrt of the trace of the position block of the inverse Fisher
    information; axis: sqrt of the summed variances of two tangent-plane
    angles. Uses the simulator's default noise level unless ``sim`` is given.
    """
    pos, ax = _bounds_from_fisher(marker_fisher(position, axis, marker, sim))
    return float(pos[0]), float(ax[0])


def marker_bound_map(x: np.ndarray, z: np.ndarray, marker: int = 0, axis=(0.0, 0.0, 1.0),
                     y: float = 0.0, sim: Simulator | None = None) -> np.ndarray:
    """Position bound (len(z), len(x)) in m over a vertical plane at ``y`` (m), for a fixed axis."""
    gx, gz = np.meshgrid(x, z)
    points = np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel()], axis=1)
    fisher = marker_fisher(points, np.broadcast_to(axis, points.shape), marker, sim)
    with np.errstate(invalid="ignore"):
        pos, _ = _bounds_from_fisher(fisher)
    return pos.reshape(gz.shape)


def hand_fisher(pose: np.ndarray, sim: Simulator | None = None) -> np.ndarray:
    """Fisher information (31, 31) of the hand's parameters (maghand.classical.posefit) at one pose (32,)."""
    sim = _simulator(sim)
    params, reference = pose_to_params(np.asarray(pose, dtype=float))
    sigma = sim.noise_std.ravel()

    def voltages(rows):
        return (sim.voltages(params_to_pose(rows, reference), noise=False).reshape(len(rows), -1) / sigma)

    jac = central_jacobian(voltages, params)
    return jac.T @ jac


def bounded_covariance(fisher: np.ndarray, rtol: float = 1e-10) -> np.ndarray:
    """Inverse Fisher information, with infinite variance for parameters touched by an unobservable direction.

    Where F is singular (e.g. abduction and twist of a finger at 90 degrees of
    MCP flexion, the gimbal lock of the Z-X-Y joint angles), parameters with a
    component along a null direction cannot be estimated at all; the others'
    bounds are those of the pseudo-inverse, which is the CRLB for identifiable
    parameters.
    """
    scale = 1.0 / np.sqrt(np.clip(np.diag(fisher), 1e-300, None))  # unit diagonal: mixed units compare fairly
    w, v = np.linalg.eigh(fisher * np.outer(scale, scale))
    null = w <= rtol * w.max()
    cov = (v[:, ~null] / w[~null]) @ v[:, ~null].T * np.outer(scale, scale)
    unobservable = np.any(np.abs(v[:, null]) > 1e-6, axis=1) if null.any() else np.zeros(len(w), bool)
    cov[unobservable, unobservable] = np.inf
    return cov


def hand_bound(pose: np.ndarray, sim: Simulator | None = None) -> dict:
    """CRLB at one hand pose: palm position (m), palm rotation (degrees, geodesic), finger angles (25,) degrees."""
    cov = bounded_covariance(hand_fisher(pose, sim))
    variances = np.diag(cov)
    return {
        "palm_position_m": float(np.sqrt(variances[:3].sum())),
        "palm_rotation_deg": float(np.degrees(np.sqrt(variances[3:6].sum()))),
        "finger_angle_deg": np.sqrt(variances[6:]),
    }
