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
- :func:`window_covariances` and :func:`paper_metric_bounds`: the bound over
  the CNN's 6-frame window under a stated motion model, and as the medians
  the paper reports (Euclidean palm error, quaternion distance, finger
  angles) rather than as a per-frame sqrt-trace.
"""

from __future__ import annotations

import numpy as np

from maghand.classical.inverse import MarkerModel
from maghand.forward.model import forward_of
from maghand.pose import PALM_POSITION_SLICE, PARAM_FINGER_SLICE, PARAM_ROTATION_SLICE


def marker_fisher(positions: np.ndarray, axes: np.ndarray, marker: int = 0, model=None) -> np.ndarray:
    """Fisher information (K, 5, 5) of (x, y, z in m, alpha, beta in rad) for one marker at K poses.

    ``model``: a ForwardModel or a Simulator (its forward model; default the nominal tracker at 40 dB)."""
    model = forward_of(model)
    positions = np.atleast_2d(np.asarray(positions, dtype=float))
    axes = np.atleast_2d(np.asarray(axes, dtype=float))
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    markers = np.full(len(positions), marker)
    jac = MarkerModel(model).jacobian(markers, positions, axes) / model.noise_v
    return np.einsum("kja,kjb->kab", jac, jac)


def _bounds_from_fisher(fisher: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cov = np.linalg.inv(fisher)
    pos = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2))
    axis = np.degrees(np.sqrt(cov[:, 3, 3] + cov[:, 4, 4]))
    return pos, axis


def marker_bound(position, axis, marker: int = 0, model=None) -> tuple[float, float]:
    """CRLB of one marker alone: (position bound in m, axis bound in degrees).

    Position: sqrt of the trace of the position block of the inverse Fisher
    information; axis: sqrt of the summed variances of two tangent-plane
    angles. Uses the nominal noise level unless ``model`` is given.
    """
    pos, ax = _bounds_from_fisher(marker_fisher(position, axis, marker, model))
    return float(pos[0]), float(ax[0])


def marker_bound_map(
    x: np.ndarray, z: np.ndarray, marker: int = 0, axis=(0.0, 0.0, 1.0), y: float = 0.0, model=None
) -> np.ndarray:
    """Position bound (len(z), len(x)) in m over a vertical plane at ``y`` (m), for a fixed axis."""
    gx, gz = np.meshgrid(x, z)
    points = np.stack([gx.ravel(), np.full(gx.size, y), gz.ravel()], axis=1)
    fisher = marker_fisher(points, np.broadcast_to(axis, points.shape), marker, model)
    with np.errstate(invalid="ignore"):
        pos, _ = _bounds_from_fisher(fisher)
    return pos.reshape(gz.shape)


def hand_fisher(pose: np.ndarray, model=None) -> np.ndarray:
    """Fisher information (31, 31) of the hand's parameters (maghand.classical.posefit) at one pose (32,), from
    the forward model's analytic Jacobian in noise units (``model``: a ForwardModel or a Simulator)."""
    model = forward_of(model)
    jac = model.jacobian(np.asarray(pose, dtype=float))[1].reshape(-1, 31) / model.noise_v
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


def hand_bound(pose: np.ndarray, model=None) -> dict:
    """CRLB at one hand pose: palm position (m), palm rotation (degrees, geodesic), finger angles (25,) degrees."""
    bounds = trace_bounds(bounded_covariance(hand_fisher(pose, model))[None])
    return {
        "palm_position_m": float(bounds["palm_position_m"][0]),
        "palm_rotation_deg": float(bounds["palm_rotation_deg"][0]),
        "finger_angle_deg": bounds["finger_angle_deg"][0],
    }


def trace_bounds(covariances: np.ndarray) -> dict:
    """Per-frame sqrt-trace bounds from covariances (K, 31, 31): palm position (K,) m, palm rotation (K,)
    degrees, finger angles (K, 25) degrees."""
    variances = np.diagonal(covariances, axis1=1, axis2=2)
    return {
        "palm_position_m": np.sqrt(variances[:, PALM_POSITION_SLICE].sum(axis=1)),
        "palm_rotation_deg": np.degrees(np.sqrt(variances[:, PARAM_ROTATION_SLICE].sum(axis=1))),
        "finger_angle_deg": np.sqrt(variances[:, PARAM_FINGER_SLICE]),
    }


# -- bounds in the paper's metric: medians of the error distribution, per frame and over the CNN's window ---------

#: Draws per frame of the Monte-Carlo medians below (fixed seed: the numbers are reproducible).
MEDIAN_DRAWS = 2000


def hand_fishers(poses: np.ndarray, model=None) -> np.ndarray:
    """Fisher information (K, 31, 31) at each of K poses (K, 32)."""
    model = forward_of(model)
    return np.stack([hand_fisher(p, model) for p in np.asarray(poses, dtype=float)])


def window_covariances(fishers: np.ndarray, window: int = 6, motion: str = "constant_velocity") -> np.ndarray:
    """Covariance bound (K, 31, 31) of the pose at the last frame of each window of ``window`` frames.

    ``fishers`` (K, 31, 31) are the single-frame Fisher informations of
    consecutive frames. Motion models over the window (frames before the
    session start are simply absent):

    - ``static``: the pose is the same in every frame of the window; the
      informations add.
    - ``constant_velocity``: every parameter moves at its own constant rate
      over the window, theta_t = theta_end + (t - t_end) v; the rates are
      nuisance parameters estimated with the pose (a 62-parameter Fisher
      matrix), so a moving hand gains less from the window than a still one.
    """
    if motion not in ("static", "constant_velocity"):
        raise ValueError(f"unknown motion model {motion!r}; expected 'static' or 'constant_velocity'")
    k, p, _ = fishers.shape
    out = np.empty_like(fishers)
    for end in range(k):
        frames = range(max(0, end - window + 1), end + 1)
        if motion == "static" or len(frames) == 1:
            out[end] = bounded_covariance(sum(fishers[t] for t in frames))[:p, :p]
            continue
        joint = np.zeros((2 * p, 2 * p))
        for t in frames:
            lag = float(t - end)  # frames before the window's end: theta_t = theta_end + lag * v
            a = np.hstack([np.eye(p), lag * np.eye(p)])
            joint += a.T @ fishers[t] @ a
        out[end] = bounded_covariance(joint)[:p, :p]
    return out


def _norm_draws(covariances: np.ndarray, rows: slice, seed: int) -> np.ndarray:
    """|x| of MEDIAN_DRAWS draws x ~ N(0, C) per frame, C = covariances[:, rows, rows] (K, MEDIAN_DRAWS)."""
    block = covariances[:, rows, rows]
    z = np.random.default_rng(seed).standard_normal((MEDIAN_DRAWS, block.shape[-1]))
    out = np.full((len(block), MEDIAN_DRAWS), np.inf)
    finite = np.all(np.isfinite(block), axis=(1, 2))
    if finite.any():
        w, v = np.linalg.eigh(block[finite])
        # |x| depends only on C's eigenvalues: |x|^2 = sum_d w_d z_d^2 for standard normal z
        out[finite] = np.sqrt(z[None] ** 2 @ np.clip(w, 0, None)[:, :, None])[..., 0]
    return out


def paper_metric_bounds(covariances: np.ndarray, seed: int = 0) -> dict:
    """The bound as the errors the paper reports: expected medians over frames (and angles) at the bound.

    For an efficient estimator the error at each frame is Gaussian with the
    bound's covariance; the median over the session of the palm's Euclidean
    error (m), of the quaternion distance (|q - q'| ~ |rotation vector| / 2
    for small rotations) and of the absolute finger-angle errors (degrees)
    are computed from the pooled error distribution of the frames (a
    generalized chi distribution per frame has no closed-form median; a
    fixed-seed Monte Carlo of MEDIAN_DRAWS draws per frame gives it to
    about 1 %). Also the median over frames of the sqrt-trace bound.
    """
    cov = np.asarray(covariances, dtype=float)
    position = _norm_draws(cov, PALM_POSITION_SLICE, seed)
    rotation = _norm_draws(cov, PARAM_ROTATION_SLICE, seed + 1)
    # (K, 25) degrees (the parameters' unit)
    finger_sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2)[:, PARAM_FINGER_SLICE])
    half_normal = np.abs(np.random.default_rng(seed + 2).standard_normal(MEDIAN_DRAWS))
    fingers = finger_sd[:, :, None] * half_normal[None, None, :]
    return {
        "palm_position_m": float(np.median(position)),
        "palm_rotation_quat": float(np.median(rotation) / 2),
        "finger_angle_deg": float(np.median(fingers)),
        "palm_position_sqrt_trace_m": float(np.median(trace_bounds(cov)["palm_position_m"])),
    }
