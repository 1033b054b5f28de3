"""The self-calibration's stated uncertainties (issue 37 item 2): the joint fit's normal equations are the
Gauss-Newton J^T J of its residuals (J by central differences, independent of the assembled blocks), and the
reduced unit Hessian whose inverse the profile states is the Schur complement of the pose blocks: its inverse is
the unit block of the full inverse (the poses' uncertainty counted), computed here by dense inversion."""

import numpy as np
import pytest

from maghand.classical import selfcal
from maghand.classical.refined import apply_step
from maghand.forward.model import ForwardModel
from maghand.pose import N_PARAMS
from maghand.sim.simulator import Simulator

FRAMES = (5, 30)


@pytest.fixture(scope="module", params=[False, True], ids=["physics held", "hand size and Q fitted"])
def problem(request):
    rng = np.random.default_rng(0)
    rec = Simulator().session("free", 40, seed=3)
    poses = rec.pose_true[list(FRAMES)]
    fit = request.param
    problem = selfcal._Problem(ForwardModel(), rec.voltages[list(FRAMES)], poses + 0.0, fit_scale=fit, fit_quality=fit)
    # with the physics: a hand 4 % larger (log size 0.04) and markers of Q 80 (1 / Q 0.0125)
    unit = np.r_[0.02 * rng.standard_normal(39), 1e-4 * rng.standard_normal(7 * 32), [0.04, 0.0125] * fit]
    return problem, poses, unit


def finite_difference_jacobian(problem, poses, unit):
    """d residual / d (poses' parameters, unit) by central differences, the pose moved as the fit moves it."""
    k, n_unit = len(poses), problem.n_unit()
    unbounded = np.full(N_PARAMS, np.inf)

    def residual(p, u):
        return problem.linearise(p, u)[0].ravel()

    columns = []
    for f in range(k):
        for i in range(N_PARAMS):
            step = np.zeros(N_PARAMS)
            step[i] = 1e-8 if i < 6 else 1e-6  # m / rad, degrees
            up, down = poses.copy(), poses.copy()
            up[f] = apply_step(poses[f], step, -unbounded, unbounded)
            down[f] = apply_step(poses[f], -step, -unbounded, unbounded)
            columns.append((residual(up, unit) - residual(down, unit)) / (2 * step[i]))
    for j in range(n_unit):
        du = np.zeros(n_unit)
        du[j] = 1e-6
        columns.append((residual(poses, unit + du) - residual(poses, unit - du)) / 2e-6)
    return np.array(columns).T


def priors_removed(problem, h_pp, h_uu):
    """The blocks less the priors' and the gauge's information (diagonal constants stated in selfcal)."""
    h_pp, h_uu = h_pp.copy(), h_uu.copy()
    fingers = np.arange(6, N_PARAMS)
    h_pp[:, fingers, fingers] -= 1 / selfcal.PRIOR_FINGER_DEG**2
    gains = np.arange(problem.c + problem.m)
    h_uu[gains, gains] -= 1 / selfcal.PRIOR_LOG_GAIN**2
    background = problem.c + problem.m + np.arange(problem.m * problem.c)
    h_uu[background, background] -= 1 / (selfcal.PRIOR_BACKGROUND_SIGMAS * problem.sigma) ** 2
    h_uu[: problem.c, : problem.c] -= selfcal.GAUGE_WEIGHT
    for name in problem.physics:
        h_uu[problem.index(name), problem.index(name)] -= 1 / selfcal.PRIOR_PHYSICS[name] ** 2
    return h_pp, h_uu


def test_the_normal_equations_are_the_residuals_gauss_newton_hessian(problem):
    problem, poses, unit = problem
    residual, signal, jac_pose, jac_general = problem.linearise(poses, unit)
    h_pp, b_p, h_pu, h_uu, b_u = problem.normal_equations(
        residual, signal, jac_pose, poses, unit, np.ones(2), jac_general
    )
    jac = -finite_difference_jacobian(problem, poses, unit)  # the residual is measured - model
    full = jac.T @ jac
    h_pp, h_uu = priors_removed(problem, h_pp, h_uu)
    n = N_PARAMS
    for f in range(len(poses)):
        block = full[f * n : (f + 1) * n, f * n : (f + 1) * n]
        np.testing.assert_allclose(h_pp[f], block, rtol=0, atol=1e-6 * np.abs(block).max())
        cross = full[f * n : (f + 1) * n, len(poses) * n :]
        np.testing.assert_allclose(h_pu[f], cross, rtol=0, atol=1e-6 * np.abs(cross).max())
    unit_block = full[len(poses) * n :, len(poses) * n :]
    general = problem.general_columns()  # marker gains and physics: central differences in the model too
    for g in general:
        np.testing.assert_allclose(h_uu[g], unit_block[g], rtol=0, atol=1e-6 * np.abs(unit_block[g]).max())
    rest = np.setdiff1d(np.arange(problem.n_unit()), general)  # coil gains and backgrounds: analytic
    np.testing.assert_allclose(
        h_uu[np.ix_(rest, rest)], unit_block[np.ix_(rest, rest)], rtol=0, atol=1e-8 * np.abs(unit_block).max()
    )
    # the right-hand side: J^T r with J = d model / d parameter (the descent direction; the prior's part apart)
    gradient = jac.T @ residual.ravel()
    prior = problem.prior_pose(poses) / selfcal.PRIOR_FINGER_DEG
    expected = gradient[: 2 * n]
    np.testing.assert_allclose(
        (b_p + np.c_[np.zeros((2, 6)), prior]).ravel(), expected, rtol=1e-3, atol=1e-7 * np.abs(expected).max()
    )
    # the unit's: its priors' and the gauge's pulls added back (each the unit's own value over its width squared)
    c, m = problem.c, problem.m
    pulls = np.r_[
        unit[: c + m] / selfcal.PRIOR_LOG_GAIN**2,
        unit[problem.background] / (selfcal.PRIOR_BACKGROUND_SIGMAS * problem.sigma) ** 2,
        [unit[problem.index(name)] / selfcal.PRIOR_PHYSICS[name] ** 2 for name in problem.physics],
    ]
    pulls[:c] += selfcal.GAUGE_WEIGHT * np.sum(unit[:c])
    expected = gradient[2 * n :]
    np.testing.assert_allclose(b_u + pulls, expected, rtol=1e-3, atol=1e-6 * np.abs(expected).max())


def test_the_stated_covariance_is_the_unit_block_of_the_full_inverse(problem):
    """inv(Schur complement) = [inv(H)]_uu: the unit's errors with every pose free (not the poses held)."""
    problem, poses, unit = problem
    residual, signal, jac_pose, jac_general = problem.linearise(poses, unit)
    blocks = problem.normal_equations(residual, signal, jac_pose, poses, unit, np.ones(2), jac_general)
    h_pp, _, h_pu, h_uu, _ = blocks
    *_, reduced = problem.solve(*blocks, 0.0)
    k, n, n_unit = len(poses), N_PARAMS, problem.n_unit()
    full = np.zeros((k * n + n_unit, k * n + n_unit))
    for f in range(k):
        full[f * n : (f + 1) * n, f * n : (f + 1) * n] = h_pp[f]
        full[f * n : (f + 1) * n, k * n :] = h_pu[f]
        full[k * n :, f * n : (f + 1) * n] = h_pu[f].T
    full[k * n :, k * n :] = h_uu
    stated = np.linalg.inv(reduced)
    dense = np.linalg.inv(full)[k * n :, k * n :]
    gains = slice(0, problem.c + problem.m)
    np.testing.assert_allclose(np.diag(stated)[gains], np.diag(dense)[gains], rtol=1e-3)  # solve: 1e-9 of the
    # scaled pose blocks added
    held = np.linalg.inv(h_uu)  # the poses held fixed: smaller errors, what the Schur complement must not state
    assert np.all(np.diag(stated)[gains] >= np.diag(held)[gains] * (1 - 1e-9))
    assert (
        np.max(np.diag(stated)[problem.c : problem.c + problem.m] / np.diag(held)[problem.c : problem.c + problem.m])
        > 1.5
    )


def test_the_refits_pull_each_finger_angle_toward_its_own_start(problem, monkeypatch):
    """The per-frame refits hand the compiled fit the start's 25 finger angles as the prior's centre (the whole
    32-value pose once went in, and angle k was pulled toward pose value k)."""
    from maghand.classical.refined import RefinedEstimator

    problem, poses, unit = problem
    seen = []
    real = RefinedEstimator.lm_fit

    def spy(self, start, data, prior_centre, *args, **kwargs):
        seen.append(np.array(prior_centre))
        return real(self, start, data, prior_centre, *args, **kwargs)

    monkeypatch.setattr(RefinedEstimator, "lm_fit", spy)
    problem.refit(poses, unit, np.arange(2), free_gains=False)
    assert [c.shape for c in seen] == [(25,), (25,)]
    np.testing.assert_array_equal(seen[0], problem.starts[0, 7:])
    np.testing.assert_array_equal(seen[1], problem.starts[1, 7:])
    seen.clear()
    RefinedEstimator(problem.model, motion="frame").fit_frame(poses[0], problem.measured[0])  # default: the start
    np.testing.assert_array_equal(seen[0], poses[0, 7:])


@pytest.mark.parametrize("fit", [False, True], ids=["physics held", "hand size and Q fitted"])
def test_with_no_data_the_normal_equations_are_the_priors_alone(fit):
    """Residuals, signals and Jacobians all zero: what is left is each prior's information and pull, in closed form
    from the widths selfcal states: the finger angles' around their starts (1 / 30 deg^2, pulling by the offset
    over its width squared), the log gains' around 0, the backgrounds', the physics', and the gauge row's."""
    k, rng = 3, np.random.default_rng(4)
    starts = np.zeros((k, 32))
    problem = selfcal._Problem(ForwardModel(), np.zeros((k, 7, 32)), starts, fit_scale=fit, fit_quality=fit)
    poses = starts.copy()
    poses[:, 7:] = rng.normal(0, 5.0, (k, 25))  # degrees from the starts
    unit = rng.normal(0, 0.01, problem.n_unit())
    c, m, g = problem.c, problem.m, len(problem.general_columns())
    zeros = np.zeros((k, m, c))
    h_pp, b_p, h_pu, h_uu, b_u = problem.normal_equations(
        zeros, zeros, np.zeros((k, m, c, N_PARAMS)), poses, unit, np.zeros(k), np.zeros((k, m, c, g))
    )
    width = selfcal.PRIOR_FINGER_DEG
    expected_pp = np.zeros((N_PARAMS, N_PARAMS))
    expected_pp[np.arange(6, N_PARAMS), np.arange(6, N_PARAMS)] = 1 / width**2
    np.testing.assert_allclose(h_pp, np.broadcast_to(expected_pp, h_pp.shape), rtol=1e-12, atol=0)
    np.testing.assert_allclose(b_p[:, :6], 0.0, atol=0)
    np.testing.assert_allclose(b_p[:, 6:], -(poses[:, 7:] - starts[:, 7:]) / width**2, rtol=1e-12)
    np.testing.assert_array_equal(h_pu, 0.0)
    sigma = problem.sigma
    diagonal = np.r_[
        np.full(c + m, 1 / selfcal.PRIOR_LOG_GAIN**2),
        np.full(m * c, 1 / (selfcal.PRIOR_BACKGROUND_SIGMAS * sigma) ** 2),
        [1 / selfcal.PRIOR_PHYSICS[name] ** 2 for name in problem.physics],
    ]
    expected_uu = np.diag(diagonal)
    expected_uu[:c, :c] += selfcal.GAUGE_WEIGHT
    np.testing.assert_allclose(h_uu, expected_uu, rtol=1e-12, atol=0)
    pull = -diagonal * unit
    pull[:c] -= selfcal.GAUGE_WEIGHT * np.sum(unit[:c])
    np.testing.assert_allclose(b_u, pull, rtol=1e-12)


def test_each_frame_counts_with_its_weight(problem):
    """The normal equations are linear in the frames' weights (each frame's rows scaled by its weight's square
    root): weights (1, 0.25) give frame one's data information plus a quarter of frame two's, the priors once."""
    problem, poses, unit = problem
    linear = problem.linearise(poses, unit)
    residual, signal, jac_pose, jac_general = linear

    def blocks(weights):
        return problem.normal_equations(residual, signal, jac_pose, poses, unit, np.array(weights), jac_general)

    none, first, second, both = blocks([0.0, 0.0]), blocks([1.0, 0.0]), blocks([0.0, 1.0]), blocks([1.0, 0.25])
    for a, n, f, s in zip(both, none, first, second):
        expected = n + (f - n) + 0.25 * (s - n)
        np.testing.assert_allclose(a, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    assert np.abs(second[3] - none[3]).max() > 0  # frame two carries information


@pytest.mark.parametrize("damping", [0.0, 0.3])
def test_the_step_solves_the_damped_dense_system(problem, damping):
    """The Schur complement's step is the solution of the whole system: every pose block damped by Marquardt's
    rule (its diagonal times damping, plus 1e-9), the unit block by the reduced matrix's diagonal times damping;
    the reduced matrix returned is the Schur complement of the damped pose blocks, computed here densely."""
    problem, poses, unit = problem
    residual, signal, jac_pose, jac_general = problem.linearise(poses, unit)
    h_pp, b_p, h_pu, h_uu, b_u = problem.normal_equations(
        residual, signal, jac_pose, poses, unit, np.ones(2), jac_general
    )
    step_p, step_u, reduced = problem.solve(h_pp, b_p, h_pu, h_uu, b_u, damping)
    k, n, n_unit = len(poses), N_PARAMS, problem.n_unit()
    damped = h_pp + (damping + 1e-9) * np.einsum("kii,ij->kij", h_pp, np.eye(n))
    schur = h_uu - sum(h_pu[f].T @ np.linalg.solve(damped[f], h_pu[f]) for f in range(k))
    np.testing.assert_allclose(reduced, schur, rtol=1e-6, atol=1e-6 * np.abs(schur).max())
    full = np.zeros((k * n + n_unit, k * n + n_unit))
    for f in range(k):
        full[f * n : (f + 1) * n, f * n : (f + 1) * n] = damped[f]
        full[f * n : (f + 1) * n, k * n :] = h_pu[f]
        full[k * n :, f * n : (f + 1) * n] = h_pu[f].T
    full[k * n :, k * n :] = h_uu + damping * np.diag(np.diag(schur))
    dense = np.linalg.solve(full, np.r_[b_p.ravel(), b_u])
    np.testing.assert_allclose(step_u, dense[k * n :], rtol=1e-5, atol=1e-5 * np.abs(dense[k * n :]).max())
    np.testing.assert_allclose(step_p.ravel(), dense[: k * n], rtol=1e-5, atol=1e-5 * np.abs(dense[: k * n]).max())


class ScriptedProblem:
    """A stand-in for the joint fit's problem in one unit parameter u: cost ``curvature`` (u - 1)^2 / 2 whatever the
    poses, a Gauss-Newton step of half the way to 1 (not damped: the damping shows only in the steps' outcomes),
    and the reduced matrix ``reduced`` (the step's own measure of how far the unit still moves); ``worse``: every
    trial costs more than where it starts (a fit that cannot improve)."""

    k = 2

    def __init__(self, curvature: float, reduced: float, worse: bool = False):
        self.curvature, self.reduced, self.worse = curvature, np.array([[reduced]]), worse
        self.dampings: list[float] = []

    def frame_weights(self, residual):
        return np.ones(self.k)

    def cost(self, residual, poses, unit, weights):
        return 0.5 * self.curvature * float((unit[0] - 1.0) ** 2) + (1e9 if self.worse and residual == "trial" else 0)

    def normal_equations(self, residual, signal, jac_pose, poses, unit, weights, jac_general):
        return (unit,)

    def solve(self, unit, damping):
        self.dampings.append(damping)
        return np.zeros((self.k, 31)), 0.5 * (1.0 - unit), self.reduced

    def bounded(self, unit):
        return unit

    def moved(self, poses, step):
        return poses

    def refit(self, poses, unit, frames, free_gains):
        return poses

    def linearise(self, poses, unit):
        return ("trial", None, None, None)


def iterate(problem: ScriptedProblem, iterations: int):
    linear = ("start", None, None, None)
    return selfcal._iterate(problem, np.zeros((2, 32)), np.array([0.0]), linear, iterations)


def test_the_joint_fit_stops_once_both_the_objective_and_the_units_step_are_below_the_threshold():
    """A shallow objective (its falls below CONVERGED_CHI2 from the first step) but a unit that still moves by many
    of its standard errors (step' R step far above it): the fit goes on; with both below it, it stops at once."""
    poses, unit, _, accepted = iterate(ScriptedProblem(curvature=0.01, reduced=1e6), 6)
    assert accepted == 6 and unit[0] == pytest.approx(1.0 - 0.5**6)
    _, unit, _, accepted = iterate(ScriptedProblem(curvature=0.01, reduced=1e-3), 6)
    assert accepted == 1 and unit[0] == pytest.approx(0.5)
    _, _, _, accepted = iterate(ScriptedProblem(curvature=1e6, reduced=1e-3), 6)  # the objective still falls
    assert accepted == 6


def test_a_joint_fit_whose_steps_all_fail_stops_once_the_damping_passes_its_limit_and_returns_the_start():
    """Every trial costs more: the damping grows fourfold a step from 1e-3 and the fit gives up once it passes 1e4
    (after 12 failed steps), returning the start unchanged, none accepted."""
    problem = ScriptedProblem(curvature=1.0, reduced=1.0, worse=True)
    poses, unit, linear, accepted = iterate(problem, 30)
    assert accepted == 0 and unit[0] == 0.0 and linear[0] == "start"
    np.testing.assert_allclose(problem.dampings, 1e-3 * 4.0 ** np.arange(12))
