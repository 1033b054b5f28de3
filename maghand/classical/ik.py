"""The classical IM3D route, step 2 (hand inverse kinematics), and the direct model fit.

- :class:`HandIK` fits the kinematic hand (palm pose + 25 angles, within
  joint limits) to the 7 fitted marker poses, weighted by their uncertainties.
- :class:`DirectFit` fits the same 31 parameters straight to the 7 x 32 raw
  voltages through kinematics and physics: the model-based counterpart of
  the CNN, with no per-marker step in between.

Both use scipy.optimize.least_squares (trust-region reflective, bounds at the
joint limits), batched central-difference Jacobians (maghand.classical.posefit), a
warm start from the previous frame, and a weak Gaussian prior on the finger
angles toward the previous frame's estimate (``prior_deg``, default 30
degrees). The prior keeps joint directions the markers cannot see (a
finger's abduction and twist near 90 degrees of flexion, where the two
rotate about the same axis) from wandering; it is weak enough that
observable angles follow the data.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from maghand.classical.inverse import MarkerFit, MarkerInverse
from maghand.classical.posefit import central_jacobian, params_to_pose, pose_to_params
from maghand.forward.hand import HandModel
from maghand.forward.model import forward_of
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PARAM_FINGER_SLICE


#: Starting pose when nothing better is known: the paper's open hand, 120 mm above the array.
def default_start(hand: HandModel) -> np.ndarray:
    from maghand.sim.motion import OPEN_HAND_DEG

    pose = np.zeros(32)
    pose[PALM_POSITION_SLICE] = (0.0, -0.03, 0.12)
    pose[6] = 1.0
    pose[FINGER_SLICE] = hand.clip_to_limits(OPEN_HAND_DEG)
    return pose


class _WarmStartedFit:
    def __init__(self, hand: HandModel, prior_deg: float, start: np.ndarray | None):
        self.hand = hand
        self.prior_deg = prior_deg
        self.start = default_start(hand) if start is None else np.array(start, dtype=float)  # a copy: not the caller's
        self.previous = self.start.copy()
        lo, hi = hand.joint_limits_deg.T
        self.lower = np.r_[-0.5, -0.5, 0.0, -np.pi, -np.pi, -np.pi, lo]
        self.upper = np.r_[0.5, 0.5, 0.5, np.pi, np.pi, np.pi, hi]

    def reset(self, start: np.ndarray | None = None) -> None:
        self.previous = (self.start if start is None else np.asarray(start, dtype=float)).copy()

    def _solve(self, data_residuals, max_nfev: int = 50) -> np.ndarray:
        params0, reference = pose_to_params(self.previous)
        prior_center = params0[PARAM_FINGER_SLICE].copy()

        def rows(params):
            return np.concatenate(
                [
                    data_residuals(params_to_pose(params, reference)),
                    (params[:, PARAM_FINGER_SLICE] - prior_center) / self.prior_deg,
                ],
                axis=1,
            )

        result = least_squares(
            lambda x: rows(x[None])[0],
            np.clip(params0, self.lower, self.upper),
            jac=lambda x: central_jacobian(rows, x),
            bounds=(self.lower, self.upper),
            method="trf",
            x_scale="jac",
            max_nfev=max_nfev,
        )
        pose = params_to_pose(result.x, reference)[0]
        self.previous = pose
        return pose


class HandIK(_WarmStartedFit):
    """Fit hand poses to fitted marker poses (maghand.classical.inverse.MarkerFit)."""

    def __init__(
        self,
        hand: HandModel | None = None,
        prior_deg: float = 30.0,
        start: np.ndarray | None = None,
        floor_position_std_m: float = 1e-4,
        floor_axis_std_rad: float = 1e-3,
    ):
        super().__init__(hand or HandModel(), prior_deg, start)
        self.floor_position_std_m = floor_position_std_m
        self.floor_axis_std_rad = floor_axis_std_rad

    def fit(self, markers: MarkerFit) -> np.ndarray:
        """Pose vector (32,) from one frame's marker fit; unconverged markers are ignored."""
        cov = markers.covariance
        pos_std = np.sqrt(np.trace(cov[:, :3, :3], axis1=1, axis2=2) / 3).clip(self.floor_position_std_m)
        axis_std = np.sqrt((cov[:, 3, 3] + cov[:, 4, 4]) / 2).clip(self.floor_axis_std_rad)
        weight = markers.converged.astype(float)

        def residuals(poses):
            kin = self.hand.forward(poses)
            dp = (kin["marker_positions"] - markers.positions) / pos_std[:, None]
            dn = np.cross(kin["marker_axes"], markers.axes) / axis_std[:, None]  # blind to the n/-n sign
            return np.concatenate(
                [(dp * weight[:, None]).reshape(len(poses), -1), (dn * weight[:, None]).reshape(len(poses), -1)], axis=1
            )

        return self._solve(residuals)

    def fit_session(self, marker_fits: list[MarkerFit]) -> np.ndarray:
        self.reset()
        return np.array([self.fit(m) for m in marker_fits])


class DirectFit(_WarmStartedFit):
    """Fit hand poses straight to the raw voltages (N, M, 32) through kinematics and physics.

    A local fit needs a start in the right basin: the first frame, and any
    frame whose fit is poor (reduced chi-square above ``chi2_limit``), is
    started from the two-step route (whose marker inverse searches globally).
    """

    def __init__(self, model=None, prior_deg: float = 30.0, start: np.ndarray | None = None, chi2_limit: float = 4.0):
        """``model``: a ForwardModel, or a Simulator whose forward model is used (default: the nominal one)."""
        self.forward = forward_of(model)
        super().__init__(self.forward.hand, prior_deg, start)
        self.sigma = np.full(self.forward.n_markers * self.forward.n_coils, self.forward.noise_v)
        self.chi2_limit = chi2_limit
        self.restarts = 0
        self._two_step: tuple[MarkerInverse, HandIK] | None = None

    def _residuals(self, voltages):
        target = np.asarray(voltages, dtype=float).ravel()

        def residuals(poses):
            model = self.forward.voltages(poses).reshape(len(poses), -1)
            return (model - target) / self.sigma

        return residuals

    def _chi2(self, pose, residuals) -> float:
        return float(np.sum(residuals(pose[None]) ** 2) / (len(self.sigma) - 31))

    def fit(self, voltages: np.ndarray, restart: bool = False) -> np.ndarray:
        """Pose vector (32,) from one frame of voltages (M, 32) V."""
        residuals = self._residuals(voltages)
        if restart:
            self._restart_from_two_step(voltages)
        pose = self._solve(residuals)
        if not restart and self._chi2(pose, residuals) > self.chi2_limit:
            self._restart_from_two_step(voltages)
            retry = self._solve(residuals)
            pose = retry if self._chi2(retry, residuals) < self._chi2(pose, residuals) else pose
            self.previous = pose
        return pose

    def _restart_from_two_step(self, voltages) -> None:
        if self._two_step is None:
            self._two_step = (MarkerInverse(self.forward), HandIK(self.hand, self.prior_deg))
        inverse, ik = self._two_step
        inverse.reset()
        ik.reset(self.previous)
        self.previous = ik.fit(inverse.fit(voltages))
        self.restarts += 1

    def fit_session(self, voltages: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """Fit every frame in order; without ``start`` the first frame starts from the two-step route."""
        self.reset(start)
        self.restarts = 0
        return np.array([self.fit(v, restart=(k == 0 and start is None)) for k, v in enumerate(voltages)])
