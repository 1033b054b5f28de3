"""The refined estimator: the network's pose finished by the physics, frame by frame.

Per frame, a damped Gauss-Newton (Levenberg-Marquardt) fit of the 31 pose parameters to the frame's 7 x 32
voltages in noise units, on the forward model (maghand.forward.ForwardModel: analytic Jacobian, compiled),
within the joint limits. The network puts the pose in the right basin; the fit takes it to the noise floor
(learned initialisation + model fitting, as Sharp et al. CHI 2015 and Taylor et al. SIGGRAPH 2016).

- ``motion="filter"`` (the default): the pose and its velocity are tracked by an iterated extended Kalman filter
  under the window bound's constant-velocity model (maghand.classical.filter): the fit starts from the
  prediction and is pulled by its full Gaussian (31 x 31 information), so that the information of the frames
  before counts, along the nearly unobservable finger directions too; a manoeuvre inflates the prediction, and
  the network's one-frame fit (every ``network_every`` frames, every frame off the noise floor) restarts the
  track where it explains the frame much better.
- ``motion="frame"``: each frame fitted alone from two starts, the network's pose for the frame and the
  previous refined poses carried on at constant velocity; the fit with the lower cost is kept.
- Finger prior: the finger angles are pulled weakly (``prior_deg``) toward the network's angles for the frame
  (or the constant-velocity prediction when there are none): it holds finger directions that no marker sees (a
  twist near full flexion) and is weak enough that observable angles follow the voltages.
- ``free_gains``: the 7 marker gains eliminated by variable projection (the voltages are linear in them; the
  exact derivative of the projected gains is used), each regularised toward 1 by ``gain_prior`` (relative
  sigma), and the 32 coil gains learned over the session: an uncalibrated unit's gain spread is then absorbed
  instead of bending the pose.
- ``lag`` (offline, :func:`refine_session`): with the filter, its fixed-lag Rauch-Tung-Striebel smoother
  (maghand.classical.filter.smooth); with ``motion="frame"``, each parameter's trajectory smoothed by a local
  quadratic (Savitzky-Golay) over the 2 lag + 1 frames centred on the frame (fewer at the session's edges;
  maghand.classical.smoothing, what the adapter's and ``maghand estimate``'s lag apply to the poses of either).
- Every frame carries its reduced chi-square (``residual``: about 1 when the physics explains the frame, far
  above when metal bends the field or the fit is lost) and the palm position's standard deviation (m, the
  square root of the trace of its 3 x 3 covariance from the fit's Gauss-Newton Hessian: with the filter, the
  posterior's, the prediction's information included).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from maghand.classical import filter as track
from maghand.classical.filter import UNBOUNDED, TrackState
from maghand.classical.handsize import SizeRefiner, selection_std
from maghand.classical.lm import GAIN_LIMITS, fit_pose, fit_problem, held_at_bounds, move_pose, pose_difference
from maghand.forward.hand import HandModel
from maghand.forward.model import ForwardModel
from maghand.pose import (
    FINGER_SLICE,
    FINGER_START,
    JOINTS_PER_FINGER,
    N_PARAMS,
    PALM_POSITION_SLICE,
    PALM_QUATERNION_SLICE,
    PARAM_FINGER_SLICE,
    PARAM_FINGER_START,
    PARAM_PALM_SLICE,
    PARAM_ROTATION_SLICE,
    POSE_SIZE,
)

#: Bounds of the palm position, m (above the array, within the tracker's reach).
PALM_LOWER_M = np.array([-0.5, -0.5, 0.0])
PALM_UPPER_M = np.array([0.5, 0.5, 0.5])
#: Largest palm displacement (m) and finger-angle change (degrees) of one step: a bad linearisation far from the
#: optimum must not throw the hand into another basin.
MAX_STEP_M = 0.005
MAX_STEP_DEG = 10.0
#: Starting Marquardt damping of a fit from a rough start (relative to the Hessian's diagonal): the finger chains'
#: curved valleys send undamped Gauss-Newton steps into other basins; a warm start begins at WARM_DAMPING.
INITIAL_DAMPING = 1.0
WARM_DAMPING = 1e-2
#: Free gains: frames below this reduced chi-square teach the coil gains, each with this weight.
COIL_LEARNING_BELOW = 5.0
COIL_LEARNING_RATE = 0.02
#: Coarse search grid of one finger's 5 angles (flexion, abduction, twist, intermediate and distal flexion), as
#: fractions of each joint's range: 4 x 3 x 1 x 3 x 3 = 108 configurations, all fingers evaluated together.
FINGER_GRID = np.array(
    [
        (a, b, 0.5, c, d)
        for a in (0.1, 0.35, 0.6, 0.85)
        for b in (0.25, 0.5, 0.75)
        for c in (0.1, 0.45, 0.8)
        for d in (0.1, 0.45, 0.8)
    ]
)
#: Forward-model calls of each stage of a settling (palm, then fingers).
SETTLE_CALLS = 8
#: With the device clock known (live), a lost track is settled at most this often, s.
SETTLE_INTERVAL_S = 0.1
#: With a work budget (``frame_calls``): the forward-model calls of a frame that a manoeuvre's second fit leaves to
#: the work carried over frames (a restart's fit, a settling) where there is some, so that it always moves on.
RESERVE_CALLS = 6
#: ... and the most calls the frame's own fit takes while the track is lost (the frame before was, or a restart's
#: work is under way) where the budget cannot hold two full fits: a fit the data disagree with runs to
#: max_iterations, and the restart needs the calls more.
LOST_FIT_CALLS = 8
#: The tracking filter (``motion="filter"``, maghand.classical.filter): white-acceleration process noise of the
#: palm position (m / frame^2), the palm rotation (rad / frame^2) and the finger angles (degrees / frame^2), as
#: standard deviations of one frame's change of velocity (times ``acceleration_scale``)...
ACCELERATION_STD = np.r_[np.full(3, 1e-3), np.full(3, 1e-2), np.full(25, 0.7)]
#: ... the velocity's standard deviation when a track starts (m, rad, degrees per frame) ...
START_VELOCITY_STD = np.r_[np.full(3, 0.02), np.full(3, 0.2), np.full(25, 20.0)]
#: ... the prior cost ratio (maghand.classical.filter.prior_cost_ratio) above which the predicted covariance is
#: inflated by the ratio over it and the frame fitted again (a manoeuvre) ...
MANOEUVRE_ABOVE = 4.0
#: ... and the reduced chi-square by which the network's one-frame fit must beat the filter's for the track to
#: restart from it (the filter's fit, constrained by the prediction, leaves a few chi-square units more).
RESTART_MARGIN = 0.3
#: The process noise of each NOISE_GROUPS group adapts to the motion (``min_noise_scale`` < 1, the default
#: MIN_NOISE_SCALE). Each tracked frame multiplies its fraction by the group's prior cost ratio (clipped to
#: 1/4..4) to the power NOISE_ADAPT_UP where above 1 (a manoeuvre: at once), NOISE_ADAPT_RATE where below (a
#: geometric mean over about 1/rate frames), within ``min_noise_scale``..1: a slow hand is tracked over a longer
#: memory, where a noise sized for the fastest motion keeps the error above the window bound at high SNR. With the
#: hand size refined (maghand.classical.handsize), on whole 498-frame suite sessions it lowers the live palm
#: median by 8-18 % on the paper motion at 40-52 dB and 15-18 % on the free motion and a hand x1.12 (it cost the
#: free motion's first 100 frames 7 %, while the fractions fall).
NOISE_ADAPT_RATE = 0.1
NOISE_ADAPT_UP = 1.0
MIN_NOISE_SCALE = 0.1
#: The parameter groups whose process noise adapts separately: palm position, palm rotation, each finger's angles.
NOISE_GROUPS = (
    PALM_POSITION_SLICE,
    PARAM_ROTATION_SLICE,
    *(
        slice(PARAM_FINGER_START + JOINTS_PER_FINGER * f, PARAM_FINGER_START + JOINTS_PER_FINGER * (f + 1))
        for f in range(5)
    ),
)
MOTIONS = ("filter", "frame")
#: The default ``tolerance`` of each motion model (chi-square).
TOLERANCE = {"filter": 0.1, "frame": 0.5}


def group_cost_ratios(predicted: np.ndarray, posterior: np.ndarray, difference: np.ndarray) -> np.ndarray:
    """Each NOISE_GROUPS group's prior cost ratio (maghand.classical.filter.prior_cost_ratio on its marginal):
    the fitted pose's difference (31,) from the prediction in the predicted marginal covariance's metric, over
    its expectation n_g - tr(P_gg^-1 S_gg) (``predicted``: P (31, 31); ``posterior``: S (31, 31), the inverse of
    the fit's Hessian)."""
    out = np.empty(len(NOISE_GROUPS))
    for k, group in enumerate(NOISE_GROUPS):
        information = track.symmetric_inverse(predicted[group, group])
        d = difference[group]
        out[k] = track.prior_cost_ratio(information, posterior[group, group], float(d @ information @ d), len(d))
    return out


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions (4,) x, y, z, w (written out: scipy's Rotation costs 20 us a call,
    and the fit composes a rotation every step)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def apply_step(pose: np.ndarray, step: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The pose (32,) moved by a parameter step (31,): position + step, rotation vector on the left of the
    orientation, angles + step; clipped to the bounds (31,) (palm position, joint limits). The fit's own
    compiled step (maghand.classical.lm)."""
    return move_pose(np.asarray(pose, dtype=float), np.asarray(step, dtype=float), lower, upper)


def relative_rotvec(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) rad of the left rotation that takes orientation q_from to q_to."""
    inv = np.array([-q_from[0], -q_from[1], -q_from[2], q_from[3]])
    d = quaternion_multiply(q_to, inv)
    if d[3] < 0:
        d = -d
    s = np.sqrt(d[:3] @ d[:3])
    if s < 1e-12:
        return 2 * d[:3]
    return 2 * np.arctan2(s, d[3]) * d[:3] / s


def extrapolate(previous: np.ndarray, before: np.ndarray | None) -> np.ndarray:
    """Constant-velocity prediction (32,) of the next pose from the last two (``before`` None: the last)."""
    if before is None:
        return previous.copy()
    step = np.empty(N_PARAMS)
    step[PALM_POSITION_SLICE] = previous[PALM_POSITION_SLICE] - before[PALM_POSITION_SLICE]
    step[PARAM_ROTATION_SLICE] = relative_rotvec(before[PALM_QUATERNION_SLICE], previous[PALM_QUATERNION_SLICE])
    step[PARAM_FINGER_SLICE] = previous[FINGER_SLICE] - before[FINGER_SLICE]
    return apply_step(previous, step, -UNBOUNDED, UNBOUNDED)


@dataclass
class RefinedFrame:
    """One frame's refined estimate.

    Attributes:
        pose: (32,) pose vector (m, quaternion, degrees).
        residual: reduced chi-square of the fit in noise units (about 1 where the physics explains the frame).
        position_std_m: palm position standard deviation, m (sqrt of the trace of its covariance).
        marker_gains: (M,) fitted relative marker gains (ones unless ``free_gains``).
        start: which start won: "network" or "previous".
        iterations: Levenberg-Marquardt iterations spent (both starts).
        track: the tracking filter's posterior (``motion="filter"``; None otherwise).
        prediction: the filter's prediction this frame was fitted with (None where the track (re)started).
        settling: with a work budget, the track is lost and its settling still under way over the next frames
            (the pose is the track's own, not yet what the settling may restart it from).
    """

    pose: np.ndarray
    residual: float
    position_std_m: float
    marker_gains: np.ndarray
    start: str
    iterations: int
    track: TrackState | None = None
    prediction: TrackState | None = None
    settling: bool = False


def finish(work) -> Any:
    """Work (:class:`_Work`'s protocol) run to its end at once; its result."""
    next(work)
    try:
        while True:
            work.send((sys.maxsize, None))
    except StopIteration as stop:
        return stop.value[0]


class _Work:
    """Work carried over frames (``frame_calls``): a generator that, sent the calls it may spend and the newest
    frame's data, yields the calls it spent and the fewest its next piece needs, and returns its result; and the
    start's name a restart from it takes."""

    def __init__(self, work, name: str) -> None:
        self.work, self.name = work, name
        _, self.need = next(work)


class RefinedEstimator:
    """Per-frame Levenberg-Marquardt refinement of network poses on the forward model.

    Args:
        model: the forward model (tracker, hand side and size, unit's gains, noise sigma).
        free_gains: eliminate the 7 marker gains by variable projection and learn the coil gains.
        prior_deg: sigma of the finger angles' pull toward the network's angles, degrees.
        gain_prior: relative sigma of the free marker gains around 1 (a unit's documented spread, 10 %).
        max_iterations: most calls of the forward model per start (one per trial step, accepted or not).
        tolerance: decrease of the cost (chi-square, noise units) below which a start has converged (default
            TOLERANCE of the motion model: the filter's prior makes the finger valleys worth following further).
        settle_above: reduced chi-square of the best joint fit above which the network's start (the
            prediction without one) is settled through the problem's structure (:meth:`settle`) and fitted
            again; during a streak of such frames, on the first and then every ``settle_every``-th (every
            SETTLE_INTERVAL_S of device time when the step is given the clock).
        converged_below, network_every: while the fit from the previous frames ends below ``converged_below``
            (reduced chi-square: at the noise floor), the network's start is fitted only on every
            ``network_every``-th frame; whenever tracking is worse, on every frame.
        motion: "filter" (the pose and its velocity tracked by an iterated EKF, maghand.classical.filter: each
            frame's fit starts from and is pulled by the prediction's full Gaussian) or "frame" (each frame fitted
            alone, warm-started from the previous two at constant velocity).
        acceleration_scale: the filter's process noise, times ACCELERATION_STD.
        min_noise_scale: the smallest fraction of that process noise the adaptation (NOISE_ADAPT_RATE) may reach
            (default MIN_NOISE_SCALE; 1: a fixed process noise).
        frame_calls: with the filter, the most forward-model calls (one pose evaluated, with or without its
            Jacobian) of one frame's step (None: as many as the fits take). The frame's own fit comes first (at
            most ``max_iterations``, a manoeuvre's second fit leaving RESERVE_CALLS); the network's one-frame fit
            and a lost track's settling then go on over as many frames as the rest of each frame's calls take, on
            each new frame's data, the track's pose emitted meanwhile (``settling`` while a lost track settles).
            A track's first frame (a session's, or after a reset) is not bounded: there is no pose to emit but
            the network's rough one, so its settling is done at once.
            Counted, not timed: the poses are the same on any machine and at any load (``maghand estimate``
            gives the live adapter's).
    """

    def __init__(
        self,
        model: ForwardModel,
        free_gains: bool = False,
        prior_deg: float = 30.0,
        gain_prior: float = 0.1,
        max_iterations: int = 20,
        tolerance: float | None = None,
        settle_above: float = 1.5,
        converged_below: float = 1.3,
        network_every: int = 8,
        settle_every: int = 4,
        motion: str = "filter",
        acceleration_scale: float = 1.0,
        min_noise_scale: float = MIN_NOISE_SCALE,
        frame_calls: int | None = None,
    ) -> None:
        if frame_calls is not None and not (int(frame_calls) == frame_calls and frame_calls >= RESERVE_CALLS):
            raise ValueError(f"frame_calls must be None or a whole number >= {RESERVE_CALLS}, got {frame_calls!r}")
        if motion not in MOTIONS:
            raise ValueError(f"unknown motion {motion!r}; expected one of {MOTIONS}")
        if not acceleration_scale > 0:
            raise ValueError(f"acceleration_scale must be > 0, got {acceleration_scale}")
        if not 0 < min_noise_scale <= 1:
            raise ValueError(f"min_noise_scale must be in (0, 1], got {min_noise_scale}")
        self.model = model
        self.free_gains = free_gains
        self.prior_deg = float(prior_deg)
        self.gain_prior = float(gain_prior)
        self.max_iterations = int(max_iterations)
        self.tolerance = float(TOLERANCE[motion] if tolerance is None else tolerance)
        self.settle_above = float(settle_above)
        self.converged_below = float(converged_below)
        self.network_every = max(int(network_every), 1)
        self.settle_every = max(int(settle_every), 1)
        self.motion = motion
        self.acceleration_var = (float(acceleration_scale) * ACCELERATION_STD) ** 2
        self.process_noise = track.process_noise(self.acceleration_var)
        self.min_noise_scale = float(min_noise_scale)
        self.frame_calls = None if frame_calls is None else int(frame_calls)
        lo, hi = model.hand.joint_limits_deg.T
        self.lower = np.r_[PALM_LOWER_M, np.full(3, -np.inf), lo]
        self.upper = np.r_[PALM_UPPER_M, np.full(3, np.inf), hi]
        self.sigma = float(model.noise_v)
        self.dof = model.n_markers * model.n_coils - N_PARAMS - (model.n_markers if free_gains else 0)
        self.coil_gains = np.ones(model.n_coils)  # learned with free gains; a property of the unit: kept by reset
        self.reset()

    def current_side(self) -> str:
        """The hand side this estimator fits (fixed: its model's)."""
        return self.model.side

    def use_device(self, device) -> None:
        """Track on with the forward model told the unit ``device`` (a DeviceProfile of these markers; None: the
        nominal unit): a profile refitted while tracking (maghand.live.autocal). The track is kept."""
        self.model = self.model.with_device(device)

    def reset(self) -> None:
        """Forget the previous frames (a new session, or a gap in the stream)."""
        self._history: list[np.ndarray] = []
        self._frames = 0
        self._lost_streak = 0
        self._last_settle: float | None = None
        self._track: track.TrackState | None = None
        self._prediction: track.TrackState | None = None
        self.noise_scale = np.ones(len(NOISE_GROUPS))  # the process noise's adapted fractions (min_noise_scale..1)
        self._pending: dict[str, _Work] = {}  # work carried over frames (frame_calls), by kind: network, settle
        self._was_lost = False  # the last frame's pose was off the noise floor (above settle_above)

    @property
    def frame_count(self) -> int:
        """Frames stepped since the last reset: the phase of the network's start, tried on every
        ``network_every``-th frame (a chunk of a recording estimated on its own sets the sequential pass's)."""
        return self._frames

    @frame_count.setter
    def frame_count(self, value: int) -> None:
        self._frames = int(value)

    def continue_track(self, other: RefinedEstimator) -> None:
        """Go on from another estimator's track: its last poses, frame counter, filter state and learned coil gains (each
        hypothesis of a HandSelectingEstimator's next phase starts from the best one's)."""
        self._history = list(other._history)
        self._frames = other._frames
        self._track = other._track
        self.noise_scale = other.noise_scale.copy()
        self.coil_gains = other.coil_gains.copy()

    def coast(self, frames: int) -> None:
        """Carry the track over ``frames`` frames it was not fitted to (the filter's prediction alone, its
        covariance grown by each frame's process noise): a hypothesis of a HandSelectingEstimator fitted only
        every few frames then predicts the frame it is fitted to, not the one it last saw."""
        if self._track is None or self.motion != "filter":
            return
        for _ in range(int(frames)):
            self._track = track.predict(self._track, self._process_noise())

    # -- one start --------------------------------------------------------------------------------------------

    def _gains(self, unit: np.ndarray, data: np.ndarray) -> np.ndarray:
        """Marker gains (..., M) that best scale the unit-gain model voltages (..., M, 32) to the data (M, 32),
        with the prior (g - 1) / gain_prior: g = (U . y + w) / (U . U + w), w = (sigma / gain_prior)^2, clipped
        as in maghand.classical.lm; ones unless free."""
        if not self.free_gains:
            return np.ones(unit.shape[:-1])
        w = (self.sigma / self.gain_prior) ** 2
        return np.clip((np.sum(unit * data, axis=-1) + w) / (np.sum(unit * unit, axis=-1) + w), *GAIN_LIMITS)

    def lm_fit(
        self,
        start: np.ndarray,
        data: np.ndarray,
        prior_centre: np.ndarray,
        damping: float = WARM_DAMPING,
        prior: tuple[np.ndarray, np.ndarray] | None = None,
        max_calls: int | None = None,
    ) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray, int]:
        """Levenberg-Marquardt from one start (maghand.classical.lm.fit_pose, compiled), with the finger prior
        around ``prior_centre`` and, if given, the full Gaussian ``prior`` (mean pose (32,), information (31, 31)):
        the pose, its cost, data chi-square, Gauss-Newton Hessian, the parameters held at a bound and the
        forward-model calls spent (at most ``max_calls``, default ``max_iterations``)."""
        return self._fit_on(start, data, prior_centre, damping, prior, max_calls)[:6]

    def _fit_on(
        self,
        start: np.ndarray,
        data: np.ndarray,
        prior_centre: np.ndarray,
        damping: float = WARM_DAMPING,
        prior: tuple[np.ndarray, np.ndarray] | None = None,
        max_calls: int | None = None,
    ) -> tuple[np.ndarray, float, float, np.ndarray, np.ndarray, int, float]:
        """:meth:`lm_fit`, and the damping it ended with (a fit cut at ``max_calls`` goes on from there)."""
        mean, information = (None, None) if prior is None else prior
        problem = fit_problem(
            self.model,
            data,
            prior_centre,
            self.lower,
            self.upper,
            self.prior_deg,
            self.free_gains,
            self.gain_prior,
            self.max_iterations if max_calls is None else max_calls,
            self.tolerance,
            MAX_STEP_M,
            MAX_STEP_DEG,
            mean,
            information,
        )
        return fit_pose(np.ascontiguousarray(start, dtype=float), float(damping), problem)

    def fit_frame(
        self,
        start: np.ndarray,
        data: np.ndarray,
        prior_centre: np.ndarray | None = None,
        damping: float = INITIAL_DAMPING,
    ) -> tuple[np.ndarray, float]:
        """One frame's pose (32,) fitted from ``start`` to its voltages (M, 32) V, with the finger prior around
        ``prior_centre`` (default the start), and its data chi-square: the fit of :meth:`step` without the
        tracking (maghand.classical.selfcal fits a recording's frames one by one with it)."""
        centre = start[FINGER_SLICE] if prior_centre is None else prior_centre  # the 25 angles
        pose, _, chi2, _, _, _ = self.lm_fit(start, np.ascontiguousarray(data, dtype=float), centre, damping)
        return pose, float(chi2)

    # -- a start far from the optimum: the structure first ----------------------------------------------------

    def _marker_residuals(self, pose, data):
        """Per-marker noise-unit residuals (M, 32) and Jacobians (M, 32, 31) (gains as in maghand.classical.lm)."""
        unit, jac = self.model.jacobian(pose)
        g = self._gains(unit, data)
        return (g[:, None] * unit - data) / self.sigma, jac * (g[:, None, None] / self.sigma)

    def settle(self, start: np.ndarray, data: np.ndarray, prior_centre: np.ndarray, calls: int = 6) -> np.ndarray:
        """Bring a rough start near the optimum through the problem's structure: the palm's 6 parameters to the
        palm markers alone, then each finger's 5 angles to its own marker with the palm held (given the palm, the
        fingers are independent: one forward call serves all five, and each finger accepts or rejects its own
        step with its own damping). A joint fit from a start whose fingers are off by 10-20 degrees otherwise
        lets the worst finger drag the palm into another basin. (:meth:`settle_work` at once.)"""
        return finish(self.settle_work(start, data, prior_centre, calls))

    def settle_work(self, start: np.ndarray, data: np.ndarray, prior_centre: np.ndarray, calls: int = 6):
        """:meth:`settle` as work that can pause between forward-model calls (the protocol of :class:`_Work`;
        every piece on ``data``, the frame it started on, so that however it is spread the pose is the same);
        returns the settled pose and the calls of its last piece."""
        fingers = self.model.hand_arrays.site_finger
        palm_markers = np.flatnonzero(fingers < 0)
        finger_markers = np.flatnonzero(fingers >= 0)
        pose = start.copy()
        pose[FINGER_SLICE] = np.clip(pose[FINGER_SLICE], self.lower[PARAM_FINGER_SLICE], self.upper[PARAM_FINGER_SLICE])
        pose[PALM_POSITION_SLICE] = np.clip(
            pose[PALM_POSITION_SLICE], self.lower[PALM_POSITION_SLICE], self.upper[PALM_POSITION_SLICE]
        )
        # The palm, on the palm markers.
        yield 0, 1
        resid, jac = self._marker_residuals(pose, data)
        r, j = resid[palm_markers].ravel(), jac[palm_markers][..., PARAM_PALM_SLICE].reshape(-1, PARAM_FINGER_START)
        cost, damping = float(r @ r), INITIAL_DAMPING
        for _ in range(calls):
            h = j.T @ j
            step = np.zeros(N_PARAMS)
            step[PARAM_PALM_SLICE] = -np.linalg.solve(h + damping * np.diag(np.diag(h) + 1e-30), j.T @ r)
            step[PALM_POSITION_SLICE] *= min(
                1.0, MAX_STEP_M / max(float(np.sqrt(step[PALM_POSITION_SLICE] @ step[PALM_POSITION_SLICE])), 1e-12)
            )
            candidate = apply_step(pose, step, self.lower, self.upper)
            yield 1, 1
            new_resid, new_jac = self._marker_residuals(candidate, data)
            nr = new_resid[palm_markers].ravel()
            nj = new_jac[palm_markers][..., PARAM_PALM_SLICE].reshape(-1, PARAM_FINGER_START)
            if float(nr @ nr) < cost:
                pose, resid, jac, r, j, cost = candidate, new_resid, new_jac, nr, nj, float(nr @ nr)
                damping = max(damping / 3, 1e-7)
            else:
                damping *= 4
        # The fingers, each on its own marker, with the palm held: first a coarse search over each finger's range
        # (all fingers at once: one pose per grid point), where the start's angles do not explain the marker.
        angle_index = JOINTS_PER_FINGER * fingers[finger_markers][:, None] + np.arange(JOINTS_PER_FINGER)  # (F, 5)
        columns = PARAM_FINGER_START + angle_index  # (F, 5) parameter indices
        pose, used = yield from self._search_fingers_work(pose, resid, data, finger_markers, angle_index, 1)
        yield used, 1
        resid, jac = self._marker_residuals(pose, data)
        eye = np.eye(5) / self.prior_deg**2
        finger_damping = np.full(len(finger_markers), INITIAL_DAMPING)

        def finger_costs(res, p):
            prior = (p[FINGER_SLICE][angle_index] - prior_centre[angle_index]) / self.prior_deg
            return np.sum(res[finger_markers] ** 2, axis=1) + np.sum(prior**2, axis=1)

        costs = finger_costs(resid, pose)
        for _ in range(calls):
            jf = np.take_along_axis(jac[finger_markers], columns[:, None, :], axis=2)  # (F, 32, 5)
            h = np.einsum("fjq,fjr->fqr", jf, jf) + eye
            grad = (
                np.einsum("fjq,fj->fq", jf, resid[finger_markers])
                + (pose[FINGER_SLICE][angle_index] - prior_centre[angle_index]) / self.prior_deg**2
            )
            angles = pose[FINGER_SLICE][angle_index]
            frozen = ((angles <= self.lower[PARAM_FINGER_SLICE][angle_index] + 1e-9) & (grad > 0)) | (
                (angles >= self.upper[PARAM_FINGER_SLICE][angle_index] - 1e-9) & (grad < 0)
            )
            if frozen.any():  # projected Newton, as in lm_fit
                keep = ~frozen
                h = h * keep[:, :, None] * keep[:, None, :] + frozen[:, :, None] * np.eye(5)
                grad = np.where(frozen, 0.0, grad)
            diag = np.einsum("fqq->fq", h)
            steps = -np.linalg.solve(
                h + finger_damping[:, None, None] * (diag[:, :, None] * np.eye(5)), grad[..., None]
            )[..., 0]
            steps *= np.minimum(1.0, MAX_STEP_DEG / np.maximum(np.abs(steps).max(axis=1), 1e-12))[:, None]
            step = np.zeros(N_PARAMS)
            step[columns.ravel()] = steps.ravel()
            candidate = apply_step(pose, step, self.lower, self.upper)
            yield 1, 1
            new_resid, new_jac = self._marker_residuals(candidate, data)
            new_costs = finger_costs(new_resid, candidate)
            better = new_costs < costs
            keep = FINGER_START + angle_index[better].ravel()
            pose[keep] = candidate[keep]
            resid[finger_markers[better]] = new_resid[finger_markers[better]]
            jac[finger_markers[better]] = new_jac[finger_markers[better]]
            costs = np.where(better, new_costs, costs)
            finger_damping = np.where(better, np.maximum(finger_damping / 3, 1e-7), finger_damping * 4)
        return pose, 1

    def _search_fingers_work(self, pose, resid, data, finger_markers, angle_index, used: int = 0):
        """Each finger's angles replaced by the best of FINGER_GRID (fractions of its joint ranges) where that
        explains the finger's marker better than the current angles (the palm held), as work (:class:`_Work`'s
        protocol): the grid's poses evaluated as many at a time as the calls allowed (each pose one call; the same
        choice however they are split). ``used``: the calls of the piece before it, reported at its first pause."""
        lo, hi = self.lower[PARAM_FINGER_SLICE][angle_index], self.upper[PARAM_FINGER_SLICE][angle_index]  # (F, 5)
        grid = lo[None] + FINGER_GRID[:, None, :] * (hi - lo)[None]  # (G, F, 5)
        poses = np.repeat(pose[None], len(FINGER_GRID), axis=0)
        poses[:, FINGER_SLICE][:, angle_index.ravel()] = grid.reshape(len(FINGER_GRID), -1)
        chi2 = np.empty((len(FINGER_GRID), len(finger_markers)))  # (G, F)
        done = 0
        while done < len(FINGER_GRID):
            allowed, _ = yield used, 1
            used = min(int(allowed), len(FINGER_GRID) - done)
            unit = self.model.voltages(poses[done : done + used])[:, finger_markers]  # (n, F, 32)
            unit = unit * self._gains(unit, data[finger_markers])[..., None]
            chi2[done : done + used] = np.sum((unit - data[finger_markers]) ** 2, axis=-1) / self.sigma**2
            done += used
        best = np.argmin(chi2, axis=0)
        current = np.sum(resid[finger_markers] ** 2, axis=1)
        out = pose.copy()
        for f in np.flatnonzero(chi2[best, np.arange(len(best))] < current):
            out[FINGER_SLICE][angle_index[f]] = grid[best[f], f]
        return out, used

    # -- frames -----------------------------------------------------------------------------------------------

    def step(
        self, volts: np.ndarray, network_pose: np.ndarray | None, time_s: float | None = None, budget: int | None = None
    ) -> RefinedFrame:
        """Refine one frame: voltages (M, 32) V (corrected for the unit where a profile is known) and the
        network's pose (32,) for the frame (None: only the previous frames' prediction); ``time_s`` (the
        device clock, s) rations the lost-track settling by time instead of by frames; ``budget``: the most
        forward-model calls of this frame's step (default ``frame_calls``; the filter only)."""
        measured = np.ascontiguousarray(volts, dtype=float).reshape(self.model.n_markers, self.model.n_coils)
        # With free gains, the frame is divided by the coil gains learned so far (a unit's coil spread).
        data = np.ascontiguousarray(measured / self.coil_gains) if self.free_gains else measured
        if self.motion == "filter":
            budget = self.frame_calls if budget is None else budget
            name, pose, chi2, hessian, iterations = self._filter_step(data, network_pose, time_s, budget)
        else:
            name, pose, chi2, hessian, iterations = self._frame_step(data, network_pose, time_s)
        self._history = (self._history + [pose])[-2:]
        gains = np.ones(self.model.n_markers)
        if self.free_gains:
            unit = self.model.voltages(pose)[0]
            gains = self._gains(unit, data)
            if chi2 / self.dof < COIL_LEARNING_BELOW:
                self._learn_coil_gains(gains[:, None] * unit, measured)
        return RefinedFrame(
            pose=pose,
            residual=chi2 / self.dof,
            position_std_m=self._position_std(hessian),
            marker_gains=gains,
            start=name,
            iterations=iterations,
            track=self._track if self.motion == "filter" else None,
            prediction=self._prediction if self.motion == "filter" else None,
            settling=self.settling,
        )

    def _process_noise(self) -> np.ndarray:
        """Q (62, 62) of one frame: the process noise times its adapted fraction of each NOISE_GROUPS group."""
        if self.min_noise_scale == 1:
            return self.process_noise
        scale = np.ones(N_PARAMS)
        for group, fraction in zip(NOISE_GROUPS, self.noise_scale):
            scale[group] = fraction
        return track.process_noise(scale * self.acceleration_var)

    def _settle_due(self, lost: bool, time_s: float | None) -> bool:
        """Whether a lost frame is settled (:meth:`settle`): on the first lost frame and every settle_every-th of
        a streak, or on the device clock at most every SETTLE_INTERVAL_S, whatever the frame rate."""
        self._lost_streak = self._lost_streak + 1 if lost else 0
        if time_s is None:
            return lost and (self._lost_streak - 1) % self.settle_every == 0
        if lost and (self._last_settle is None or not 0 <= time_s - self._last_settle < SETTLE_INTERVAL_S):
            self._last_settle = time_s
            return True
        return False

    def _filter_step(
        self, data: np.ndarray, network_pose: np.ndarray | None, time_s: float | None, budget: int | None = None
    ) -> tuple[str, np.ndarray, float, np.ndarray, int]:
        """One frame of the tracking filter (maghand.classical.filter): the fit from the prediction with its full
        Gaussian as prior (again with the covariance inflated at a manoeuvre), the network's one-frame fit where
        tracking is not at the noise floor or every network_every frames (the track restarts from it where it
        explains the frame by RESTART_MARGIN better), and a lost frame settled as in :meth:`_frame_step`.
        With ``budget`` (forward-model calls; ``frame_calls``), the network's fit and the settling are work
        carried over frames (:meth:`_carry_on`), each frame's share what its own fit leaves. Returns the winning
        start's name, the pose, its data chi-square, its Hessian held at the bounds and the calls spent."""
        network = network_pose is not None and bool(np.all(np.isfinite(network_pose)))
        if self._track is None and not network:
            raise ValueError("no start: the first frame of a session needs the network's pose")
        # a track's first frame has no pose of its own to emit while it settles: its work is done at once (once
        # a session, and after a reset)
        limit = sys.maxsize if budget is None or self._track is None else int(budget)
        self._frames += 1
        calls = 0
        fitted, first_ratio = None, None
        if self._track is not None:
            fading = 1.0
            for attempt in range(2):  # a manoeuvre: the prediction trusted less, the frame fitted again
                cap = min(self.max_iterations, limit - calls - (RESERVE_CALLS if attempt and self._pending else 0))
                if (self._pending or self._was_lost) and limit - calls < 2 * self.max_iterations:
                    cap = min(cap, LOST_FIT_CALLS)  # lost, and the budget cannot hold this fit and a restart's
                if attempt and cap < 2:
                    break  # the budget leaves no second fit: the first one stands
                cap = max(cap, 2)
                prediction = track.predict(self._track, self._process_noise(), fading)
                information = track.symmetric_inverse(prediction.covariance[:N_PARAMS, :N_PARAMS])
                start = prediction.pose if fitted is None else fitted[0]
                centre = np.asarray(network_pose, dtype=float)[7:] if network else prediction.pose[7:]
                fitted = self.lm_fit(start, data, centre, WARM_DAMPING, (prediction.pose, information), cap)
                calls += fitted[5]
                d = pose_difference(fitted[0], prediction.pose)
                posterior = track.symmetric_inverse(fitted[3])  # once a fit: the ratios' and the update's
                ratio = track.prior_cost_ratio(information, posterior, d @ information @ d)
                if first_ratio is None and self.min_noise_scale < 1:
                    first_ratio = group_cost_ratios(prediction.covariance[:N_PARAMS, :N_PARAMS], posterior, d)
                if ratio <= MANOEUVRE_ABOVE:
                    break
                fading *= ratio / MANOEUVRE_ABOVE
        name, best = "previous", fitted
        restart = fitted is None
        if fitted is None:  # no track: the network's one-frame fit is the pose, now
            start = np.asarray(network_pose, dtype=float)
            best = self.lm_fit(start, data, start[7:], INITIAL_DAMPING, None, max(min(self.max_iterations, limit), 2))
            calls += best[5]
            name = "network"
        elif (
            network
            and "network" not in self._pending
            and (fitted[2] / self.dof >= self.converged_below or self._frames % self.network_every == 0)
        ):
            start = np.asarray(network_pose, dtype=float)
            self._pending["network"] = _Work(self._restart_work(start, start[7:], None), "network")
        assert best is not None  # a track's fit or the network's
        spent, name, best, restart = self._carry_on("network", data, limit - calls, name, best, restart)
        calls += spent
        lost = best[2] / self.dof > self.settle_above
        if not lost:
            self._pending.pop("settle", None)  # the track holds again (its own fit or a restart): no settling
        if self._settle_due(lost, time_s) and "settle" not in self._pending:
            start = np.asarray(network_pose, dtype=float) if network else best[0]
            work = self._restart_work(start, start[7:], data)
            self._pending["settle"] = _Work(work, "network" if network else "previous")
        spent, name, best, restart = self._carry_on("settle", data, limit - calls, name, best, restart)
        calls += spent
        pose, _, chi2, hessian, frozen, _ = best
        self._was_lost = chi2 / self.dof > self.settle_above
        self._prediction = None if restart else prediction
        if restart:
            self._track = track.initial_state(pose, hessian, START_VELOCITY_STD)
        else:
            self._track = track.update(prediction, information, pose, hessian, posterior)
            if first_ratio is not None:
                clipped = np.clip(first_ratio, 0.25, 4.0)
                adapted = self.noise_scale * clipped ** np.where(clipped > 1, NOISE_ADAPT_UP, NOISE_ADAPT_RATE)
                self.noise_scale = np.clip(adapted, self.min_noise_scale, 1.0)
        return name, pose, chi2, held_at_bounds(hessian, frozen), calls

    @property
    def settling(self) -> bool:
        """Whether a lost track's settling is under way (carried over frames: ``frame_calls``)."""
        return "settle" in self._pending

    def _carry_on(self, kind: str, data: np.ndarray, allowed: int, name: str, best: tuple, restart: bool) -> tuple:
        """The pending work of ``kind`` (:class:`_Work`) moved on by at most ``allowed`` forward-model calls on this frame's
        ``data``; where it ends, its fit restarts the track if it explains the frame by RESTART_MARGIN better than
        ``best`` (the frame's fit so far). Returns the calls spent and the (name, best, restart) that hold now."""
        work, spent = self._pending.get(kind), 0
        if work is None:
            return 0, name, best, restart
        try:
            while work.need <= allowed - spent:
                used, work.need = work.work.send((allowed - spent, data))
                spent += used
        except StopIteration as stop:
            fit, used = stop.value
            spent += used
            del self._pending[kind]
            if fit[2] < best[2] - RESTART_MARGIN * self.dof:
                name, best, restart = work.name, fit, True
                self._pending.clear()  # the track restarts: what was under way for the lost one is moot
        return spent, name, best, restart

    def _restart_work(self, start: np.ndarray, prior_centre: np.ndarray, settle_on: np.ndarray | None):
        """A restart's fit as work carried over frames (:class:`_Work`'s protocol): where ``settle_on`` (that
        frame's data) is given, the start settled first (:meth:`settle_work`, on it), then the joint fit, each
        piece on the newest frame's data, from where the last one stopped (pose and damping), within
        ``max_iterations`` calls; returns the fit (as :meth:`lm_fit`) and the calls of its last piece."""
        used, damping, pose = 0, INITIAL_DAMPING, start
        if settle_on is not None:
            pose, used = yield from self.settle_work(start, settle_on, prior_centre, SETTLE_CALLS)
            damping = WARM_DAMPING
        left = self.max_iterations
        while True:
            allowed, data = yield used, 2
            cap = min(left, int(allowed))
            fit = self._fit_on(pose, data, prior_centre, damping, None, cap)
            used, pose, damping = fit[5], fit[0], fit[6]
            left -= used
            if used < cap or left < 2:
                return fit[:6], used

    def _frame_step(
        self, data: np.ndarray, network_pose: np.ndarray | None, time_s: float | None
    ) -> tuple[str, np.ndarray, float, np.ndarray, int]:
        """One frame fitted alone (``motion="frame"``): from the previous two poses at constant velocity and from
        the network's pose, the lower cost kept; a lost frame settled (:meth:`settle`) and fitted again. Returns
        as :meth:`_filter_step`."""
        starts = []
        if self._history:
            starts.append(
                ("previous", extrapolate(self._history[-1], self._history[-2] if len(self._history) > 1 else None))
            )
        if network_pose is not None and np.all(np.isfinite(network_pose)):
            starts.append(("network", np.asarray(network_pose, dtype=float)))
        if not starts:
            raise ValueError("no start: the first frame of a session needs the network's pose")
        # The finger prior's centre: the network's angles where there are any (unbiased frame by frame, where a
        # chain of previous fits can drift along a finger's near-null directions), else the prediction.
        prior_centre = starts[-1][1][7:].copy()
        best = None
        total_iterations = 0
        self._frames += 1
        for name, start in starts:  # the prediction is close: nearly Gauss-Newton; the network's pose is rough
            if (
                name == "network"
                and best is not None
                and best[3] / self.dof < self.converged_below
                and self._frames % self.network_every
            ):
                continue  # tracking holds at the noise floor: the network's start is tried every network_every frames
            damping = WARM_DAMPING if name == "previous" else INITIAL_DAMPING
            pose, cost, chi2, hessian, frozen, iterations = self.lm_fit(start, data, prior_centre, damping)
            total_iterations += iterations
            if best is None or cost < best[2]:
                best = (name, pose, cost, chi2, held_at_bounds(hessian, frozen))
        assert best is not None  # the first start is never skipped
        # No start reached the noise floor: the structure first; during a long streak of such frames (metal near
        # the hand, a hand the model cannot explain) only on every settle_every-th, so that a frame's cost stays
        # bounded.
        if self._settle_due(best[3] / self.dof > self.settle_above, time_s):
            for name, start in starts[-1:]:  # from the network's pose where there is one: the track is lost
                settled = self.settle(start, data, prior_centre, SETTLE_CALLS)
                pose, cost, chi2, hessian, frozen, iterations = self.lm_fit(settled, data, prior_centre)
                total_iterations += iterations + 2 * SETTLE_CALLS
                if cost < best[2]:
                    best = (name, pose, cost, chi2, held_at_bounds(hessian, frozen))
        name, pose, _, chi2, hessian = best
        return name, pose, chi2, hessian, total_iterations

    def _learn_coil_gains(self, model_volts: np.ndarray, measured: np.ndarray) -> None:
        """Move the coil gains toward this frame's least-squares ratio of measured to modelled voltages per coil,
        in the log domain with weight COIL_LEARNING_RATE (a time constant of 1/rate frames) and in proportion to
        how well the frame determines each ratio; the gauge fixed by a geometric mean of 1 (the marker gains take
        the overall scale)."""
        power = np.sum(model_volts**2, axis=0)  # (32,) V^2
        ratio = np.sum(measured * model_volts, axis=0) / np.maximum(power, 1e-300)
        determined = power / (power + 100 * self.sigma**2)  # ratio's precision against 10 noise sigmas
        ok = ratio > 0
        step = np.zeros_like(ratio)
        step[ok] = COIL_LEARNING_RATE * determined[ok] * (np.log(ratio[ok]) - np.log(self.coil_gains[ok]))
        log_gains = np.log(self.coil_gains) + step
        self.coil_gains = np.exp(log_gains - log_gains.mean())

    @staticmethod
    def _position_std(hessian: np.ndarray | None) -> float:
        if hessian is None:
            return float("nan")
        try:
            cov = np.linalg.inv(hessian)
        except np.linalg.LinAlgError:
            return float("inf")
        return float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0)))

    def fit_session(self, volts: np.ndarray, network_poses: np.ndarray, lag: int = 0) -> dict[str, np.ndarray]:
        """Refine every frame of a session in order (:func:`refine_session`)."""
        return refine_session(self, volts, network_poses, lag)


def refine_session(estimator, volts: np.ndarray, network_poses: np.ndarray, lag: int = 0) -> dict[str, np.ndarray]:
    """Refine every frame in order: voltages (N, M, 32) V, network poses (N, 32).

    Returns ``pose`` (N, 32), ``live_pose`` (N, 32) (each frame's own, lag 0), ``residual`` (N,),
    ``position_std_m`` (N,) m, ``marker_gains`` (N, M) and ``network_start`` (N,) bool (the network's start won);
    with ``lag`` > 0 ``pose`` holds the fixed-lag smoothed poses (module docstring).
    """
    estimator.reset()
    frames = [estimator.step(v, p) for v, p in zip(volts, network_poses)]
    live = np.array([f.pose for f in frames]).reshape(-1, POSE_SIZE)
    out = {
        "pose": live,
        "live_pose": live.copy(),
        "residual": np.array([f.residual for f in frames]),
        "position_std_m": np.array([f.position_std_m for f in frames]),
        "marker_gains": np.array([f.marker_gains for f in frames]).reshape(len(frames), -1),
        "network_start": np.array([f.start == "network" for f in frames], dtype=bool),
    }
    if lag > 0 and frames and all(f.track is not None for f in frames):  # the filter's: its own smoother
        posteriors = [f.track for f in frames if f.track is not None]
        out["pose"] = track.smooth(posteriors, [f.prediction for f in frames], lag)
    elif lag > 0:
        out["pose"] = smooth_poses(out["pose"], lag)
    return out


def smooth_poses(poses: np.ndarray, lag: int) -> np.ndarray:
    """Fixed-lag smoothing of a pose trajectory (N, 32) of consecutive frames: the local polynomial over the frames
    within ``lag`` of each (maghand.classical.smoothing, what the adapter's and ``maghand estimate``'s lag use)."""
    from maghand.classical.smoothing import smooth_trajectory

    return smooth_trajectory(poses, lag)


#: Frames over which an unknown hand side is decided, then each stage of an unknown hand size; the first
#: SELECT_SKIP of each phase are not scored (fits from the network's start are still converging there).
SIDE_FRAMES = 12
SCALE_FRAMES = 30
SELECT_SKIP = 5
#: An unknown hand size (relative to the default hand; the documented range is 0.88-1.12) is found in stages:
#: each fits the current estimate and the sizes one step either side, and moves the estimate to the vertex of
#: the parabola through their scores; a 3 % size error costs as much as the noise, hence the fine stage.
SCALE_STEPS = (0.12, 0.03)
#: Device-clock interval (s) between fits of hypotheses other than the best (30 a second, in turn).
SELECT_INTERVAL_S = 1 / 30 - 1e-3


def trimmed_mean(values: npt.ArrayLike, keep: float = 0.8) -> float:
    """Mean of the lowest ``keep`` fraction of values: a hypothesis's score, robust to a few lost fits."""
    values = np.sort(np.asarray(values, dtype=float))
    return float(np.mean(values[: max(1, int(round(keep * len(values))))]))


def parabola_vertex(x: np.ndarray, y: np.ndarray) -> float:
    """The abscissa of the minimum of the parabola through three points, kept within them; the best point when
    the three do not curve upward."""
    a, b, _ = np.polyfit(x, y, 2)
    if a <= 0:
        return float(x[int(np.argmin(y))])
    return float(np.clip(-b / (2 * a), x[0], x[-1]))


class HandSelectingEstimator:
    """A refined estimator for a hand whose side and/or size are unknown.

    Hypotheses are fitted side by side, frame by frame, and scored by the trimmed mean of their reduced
    chi-square: first the two sides at the default size (SIDE_FRAMES frames; a mirrored hand cannot explain
    the voltages, so this is quick), then, for each step of SCALE_STEPS, the size estimate and one step either
    side (SCALE_FRAMES frames each), the estimate moved to the vertex of the parabola through their scores.
    Until a choice is made each frame reports the best hypothesis so far. ``side`` and ``scale`` say what was
    chosen (None while undecided); a reset (a new session, a restarted window) decides again. With
    ``refine_size`` (the default) the chosen size goes on being refined from every tracked frame
    (maghand.classical.handsize.SizeRefiner) and ``scale`` follows it, until it settles REFINE_FRAMES frames
    later (``size_settled``).

    With ``frame_calls`` (a RefinedEstimator setting, passed on to every hypothesis) each hypothesis's step of a
    frame stays within that many forward-model calls (its settling carried over its next steps): a frame's work,
    with the device clock, within twice that (the best and at most one other), and within ``frame_calls`` once
    decided. (Sharing one frame's calls starved the other hypotheses: a wrong best hypothesis, lost on every
    frame, spends all of them, and the right one was never fitted.)
    """

    def __init__(
        self,
        model: ForwardModel,
        sides=("right", "left"),
        hand_scale: float | None = None,
        refine_size: bool = True,
        **settings,
    ):
        self.base = model
        self.sides = tuple(sides)
        self.fixed_scale = hand_scale
        self.refine_size = bool(refine_size)
        self.settings = settings
        self.frame_calls: int | None = settings.get("frame_calls")
        self.reset()

    def _estimator(self, side: str, scale: float) -> RefinedEstimator:
        hand = HandModel(side, fingertip_mounting=self.base.hand.fingertip_mounting).scaled(scale)
        return RefinedEstimator(self.base.with_hand(hand), **self.settings)

    def decided(self, side: str, scale: float) -> RefinedEstimator:
        """A fresh estimator of this one's settings and unit for a hand of ``side`` and size ``scale`` (relative to
        the default hand) known from the start: what an offline pass uses once a first pass has chosen them
        (maghand.live.chunked.choose_hand)."""
        return self._estimator(side, float(scale))

    @property
    def model(self) -> ForwardModel:
        return self._current().model

    def use_device(self, device) -> None:
        """:meth:`RefinedEstimator.use_device` for every hypothesis, the models of later phases (``base``) and the
        size's refinement, so that no later rebuild goes back to the previous unit."""
        self.base = self.base.with_device(device)
        for estimator in self.hypotheses.values():
            estimator.use_device(device)
        if self._refiner is not None:
            self._refiner.use_device(device)

    def reset(self) -> None:
        self.side = self.sides[0] if len(self.sides) == 1 else None
        self.scale = self.fixed_scale
        self._estimate = 1.0 if self.fixed_scale is None else self.fixed_scale
        self._stage = 0
        self._frame_index = 0  # frames stepped since the reset
        self._refiner: SizeRefiner | None = None
        self._start_phase()

    def _start_phase(self) -> None:
        if self.side is None:
            keys = [(side, self._estimate) for side in self.sides]
        elif self.scale is None:
            step = SCALE_STEPS[self._stage]
            keys = [(self.side, self._estimate + d) for d in (-step, 0.0, step)]
        else:
            keys = [(self.side, self.scale)]
        self.hypotheses = {key: self._estimator(*key) for key in keys}
        self._residuals: dict[tuple[str, float], list[float]] = {key: [] for key in keys}
        self._last: dict = {}  # device time of each hypothesis's last fit
        self._last_other: float | None = None  # and of the last fit of a hypothesis other than the best
        # the frame each hypothesis's track last saw (a new phase's continue the best one's, fitted to the last)
        self._seen = {key: self._frame_index - 1 for key in keys}

    def _scores(self) -> dict[tuple[str, float], float]:
        return {
            key: trimmed_mean(r[SELECT_SKIP:] if len(r) > SELECT_SKIP else r) if r else np.inf
            for key, r in self._residuals.items()
        }

    def _current(self) -> RefinedEstimator:
        if len(self.hypotheses) == 1:
            return next(iter(self.hypotheses.values()))
        scores = self._scores()
        return self.hypotheses[min(scores, key=scores.__getitem__)]

    def current_side(self) -> str:
        return self.side or self._current().model.side

    def step(
        self, volts: np.ndarray, network_pose: np.ndarray | None, time_s: float | None = None, budget: int | None = None
    ) -> RefinedFrame:
        """One frame. Without ``time_s`` every hypothesis is fitted to every frame. With it (the device's clock,
        s), the best hypothesis so far is fitted to every frame and, every SELECT_INTERVAL_S of device time, the
        other one that has waited longest: at most two fits a frame, and the comparison's cost per second the
        same at any frame rate. ``budget`` (default ``frame_calls``): the most forward-model calls of each
        hypothesis's step (the class docstring); the frame returned counts every hypothesis's in ``iterations``."""
        budget = self.frame_calls if budget is None else budget
        if len(self.hypotheses) == 1:
            estimator = self._current()
            frame = estimator.step(volts, network_pose, time_s, budget)
            if self._refiner is not None:
                if self._refiner.observe_frame(estimator, volts, frame):
                    self._rescale(estimator)
                if self._refiner.settled:
                    self._refiner = None  # the size is final (maghand.classical.handsize.REFINE_FRAMES)
            return frame
        scores = self._scores()
        # the best of those whose track holds (a hypothesis settling a lost track reports a stale pose meanwhile)
        holding = [k for k in scores if not self.hypotheses[k].settling] or list(scores)
        best = min(holding, key=scores.__getitem__)
        others = [k for k in self.hypotheses if k != best]
        if time_s is not None:
            due = self._last_other is None or not 0 <= time_s - self._last_other < SELECT_INTERVAL_S
            # the other hypothesis waiting longest
            others = [min(others, key=lambda k: -np.inf if self._last.get(k) is None else self._last[k])] if due else []
        for key in [best, *others]:  # a hypothesis fitted every few frames predicts the frames it did not see
            self.hypotheses[key].coast(self._frame_index - self._seen[key] - 1)
            self._seen[key] = self._frame_index
        frame = self.hypotheses[best].step(volts, network_pose, time_s, budget)
        calls = frame.iterations
        self._residuals[best].append(frame.residual)
        self._last[best] = time_s
        for key in others:
            other = self.hypotheses[key].step(volts, network_pose, time_s, budget)
            calls += other.iterations
            self._residuals[key].append(other.residual)
            self._last[key] = self._last_other = time_s
        self._frame_index += 1
        needed = SIDE_FRAMES if self.side is None else SCALE_FRAMES
        if min(len(r) for r in self._residuals.values()) >= needed:
            scores = self._scores()
            self._decide(min(scores, key=scores.__getitem__), scores)
        return replace(frame, iterations=calls)

    def _decide(self, best: tuple[str, float], scores: dict) -> None:
        carried = self.hypotheses[best]
        carried.coast(self._frame_index - 1 - self._seen[best])  # to the last frame, where the new phase starts
        if self.side is None:
            self.side = best[0]
        else:
            sizes = np.array(sorted(scale for _, scale in scores))
            self._estimate = parabola_vertex(sizes, np.array([scores[(self.side, v)] for v in sizes]))
            self._stage += 1
            if self._stage == len(SCALE_STEPS):
                self.scale = self._estimate
                if self.refine_size:
                    frames = min(len(r) for r in self._residuals.values()) - SELECT_SKIP
                    std = selection_std(sizes, np.array([scores[(self.side, v)] for v in sizes]), frames, carried.dof)
                    self._refiner = SizeRefiner(self.base, self.side, self.scale, std)
        self._start_phase()
        for estimator in self.hypotheses.values():  # the new phase starts from the best hypothesis's track
            estimator.continue_track(carried)

    @property
    def size_refiner(self) -> SizeRefiner | None:
        """The size's refinement while it runs (maghand.classical.handsize.SizeRefiner); None before the choice,
        without ``refine_size`` and once the size has settled."""
        return self._refiner

    @property
    def size_settled(self) -> bool:
        """Whether side and size are chosen and the size no longer refined: ``scale`` is final."""
        return self.side is not None and self.scale is not None and self._refiner is None

    def _rescale(self, estimator: RefinedEstimator) -> None:
        """The chosen size moved to the refiner's estimate: the estimator rebuilt there, its track carried on."""
        assert self._refiner is not None and self.side is not None
        rebuilt = RefinedEstimator(self._refiner.moved(), **self.settings)
        rebuilt.continue_track(estimator)
        self.scale = self._refiner.fitted
        self.hypotheses = {(self.side, self.scale): rebuilt}

    def fit_session(self, volts: np.ndarray, network_poses: np.ndarray, lag: int = 0) -> dict[str, np.ndarray]:
        return refine_session(self, volts, network_poses, lag)


def refined_estimator(
    model: ForwardModel,
    side: str | None,
    hand_scale: float | None = None,
    refine_size: bool = True,
    **settings,
):
    """The refined estimator for a hand: a plain RefinedEstimator when its side ("right"/"left") and size
    (``hand_scale``, relative to the default hand) are known, else a HandSelectingEstimator over the unknowns."""
    if side in ("right", "left") and hand_scale is not None:
        return RefinedEstimator(
            model.with_hand(HandModel(side, fingertip_mounting=model.hand.fingertip_mounting).scaled(hand_scale)),
            **settings,
        )
    sides = (side,) if side in ("right", "left") else ("right", "left")
    return HandSelectingEstimator(model, sides, hand_scale, refine_size, **settings)
