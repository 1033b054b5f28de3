"""The compiled Levenberg-Marquardt core's parts (maghand.classical.lm) against independent computations.

The pose's composition against scipy's rotations, the bounds' clipping and the parameters held at them worked out
by hand, and the loop on noise-free voltages: from a start a few millimetres and degrees off it returns the pose
the voltages came from. Fast compiled and as plain Python (benchmarks/mutation_score.py runs them so).
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.classical.filter import UNBOUNDED
from maghand.classical.lm import _frozen, fit_pose, fit_problem, held_at_bounds, move_pose, pose_difference
from maghand.forward import ForwardModel
from maghand.forward.kernels import pose_voltages
from maghand.pose import N_PARAMS

RNG = np.random.default_rng(11)
ORIGIN = np.r_[np.zeros(6), 1.0, np.zeros(25)]  # the pose whose parameters are all zero


def random_pose(rng) -> np.ndarray:
    """A pose (32,): position m, quaternion x, y, z, w (w >= 0), 25 finger angles in degrees."""
    q = Rotation.random(random_state=rng).as_quat()
    q = q if q[3] >= 0 else -q
    return np.r_[rng.normal(0, 0.05, 3), q, rng.uniform(-10, 60, 25)]


@pytest.mark.parametrize("seed", range(4))
def test_a_step_moves_the_position_turns_the_orientation_on_the_left_and_moves_the_fingers(seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(rng)
    step = np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.6, 3), rng.normal(0, 5.0, 25)]
    moved = move_pose(pose, step, -UNBOUNDED, UNBOUNDED)
    np.testing.assert_allclose(moved[:3], pose[:3] + step[:3], atol=1e-15)
    want = (Rotation.from_rotvec(step[3:6]) * Rotation.from_quat(pose[3:7])).as_quat()
    want = want if want[3] >= 0 else -want
    np.testing.assert_allclose(moved[3:7], want, atol=1e-12)
    assert moved[6] >= 0 and np.linalg.norm(moved[3:7]) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(moved[7:], pose[7:] + step[6:], atol=1e-12)


def test_a_turn_past_half_a_revolution_keeps_the_quaternions_w_positive():
    pose = np.r_[np.zeros(3), 0, 0, 0, 1.0, np.zeros(25)]
    moved = move_pose(pose, np.r_[np.zeros(3), 0, 0, 0.9 * 2 * np.pi, np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    want = Rotation.from_rotvec([0, 0, 0.9 * 2 * np.pi]).as_quat()
    np.testing.assert_allclose(moved[3:7], -want, atol=1e-12)  # scipy's own is w < 0 here
    assert moved[6] > 0


@pytest.mark.parametrize("length", [1.0 + 1e-9, 3.0])
def test_an_orientation_off_unit_length_comes_out_of_a_step_of_unit_length(length):
    """A hair off (rounding) or a start given as any multiple of a quaternion: renormalised, nothing else."""
    pose = random_pose(RNG)
    unit = pose[3:7].copy()
    pose[3:7] *= length
    moved = move_pose(pose, np.r_[0.001, 0, 0, 0, 0, 0, np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    np.testing.assert_allclose(moved[3:7], unit, rtol=0, atol=1e-15)
    turned = move_pose(pose, np.r_[0, 0, 0, 0.3, -0.2, 0.1, np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    want = (Rotation.from_rotvec([0.3, -0.2, 0.1]) * Rotation.from_quat(unit)).as_quat()
    np.testing.assert_allclose(turned[3:7], want if want[3] >= 0 else -want, rtol=0, atol=1e-14)


def test_a_step_is_clipped_to_the_bounds_on_both_sides():
    pose = np.r_[0.0, 0.01, 0.05, 0, 0, 0, 1.0, np.full(25, 10.0)]
    lower = np.r_[-0.02, -0.02, 0.02, np.full(3, -9.0), np.full(25, 0.0)]
    upper = np.r_[0.02, 0.02, 0.2, np.full(3, 9.0), np.full(25, 20.0)]
    step = np.r_[0.05, -0.05, 0.01, np.zeros(3), np.r_[15.0, -15.0, 5.0], np.zeros(22)]
    moved = move_pose(pose, step, lower, upper)
    np.testing.assert_allclose(moved[:3], [0.02, -0.02, 0.06], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(moved[7:10], [20.0, 0.0, 15.0])
    np.testing.assert_array_equal(moved[10:], 10.0)


@pytest.mark.parametrize("seed", range(4))
def test_the_difference_of_two_poses_is_the_left_rotation_between_them(seed):
    rng = np.random.default_rng(10 + seed)
    pose, mean = random_pose(rng), random_pose(rng)
    diff = pose_difference(pose, mean)
    turn = Rotation.from_quat(pose[3:7]) * Rotation.from_quat(mean[3:7]).inv()
    np.testing.assert_allclose(diff[:3], pose[:3] - mean[:3], atol=1e-15)
    np.testing.assert_allclose(diff[3:6], turn.as_rotvec(), atol=1e-9)  # scipy: the angle in [0, pi]
    np.testing.assert_allclose(diff[6:], pose[7:] - mean[7:], atol=1e-12)
    flipped = pose.copy()
    flipped[3:7] *= -1  # the same orientation
    np.testing.assert_allclose(pose_difference(flipped, mean), diff, atol=1e-12)


def test_the_difference_of_a_pose_from_itself_is_zero():
    pose = random_pose(RNG)
    np.testing.assert_allclose(pose_difference(pose, pose), np.zeros(N_PARAMS), atol=1e-12)
    tiny = move_pose(pose, np.r_[np.zeros(3), 1e-13, 0, 0, np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    np.testing.assert_allclose(pose_difference(tiny, pose)[3:6], [1e-13, 0, 0], atol=1e-15)


def bounds():
    lower = np.r_[-0.1, -0.1, 0.02, np.full(3, -np.inf), np.full(25, -20.0)]
    upper = np.r_[0.1, 0.1, 0.2, np.full(3, np.inf), np.full(25, 90.0)]
    return lower, upper


def test_a_parameter_is_held_at_a_bound_only_where_descent_points_out_of_it():
    lower, upper = bounds()
    pose = np.r_[0.1, -0.1, 0.05, 0, 0, 0, 1.0, np.full(25, 30.0)]
    pose[7], pose[8], pose[31] = -20.0, 90.0, 90.0
    gradient = np.zeros(N_PARAMS)
    gradient[0], gradient[1], gradient[2] = -1.0, 1.0, 1.0  # x at its upper bound, descent up; y at its lower, down
    gradient[6], gradient[7], gradient[30] = 1.0, -1.0, 1.0  # finger 0 at its lower, 1 and 24 at their upper
    gradient[3:6] = 5.0  # the rotation has no bounds
    frozen = _frozen(pose, gradient, lower, upper)
    assert frozen.dtype == bool and np.flatnonzero(frozen).tolist() == [0, 1, 6, 7]
    gradient[[0, 1, 6, 7]] *= -1  # descent into the box: free
    assert not _frozen(pose, gradient, lower, upper).any()
    pose[0] = 0.1 - 2e-9  # within 1e-9 of the bound counts as at it; 2e-9 does not
    assert not _frozen(pose, -np.eye(N_PARAMS)[0], lower, upper)[0]
    pose[0] = 0.1 - 0.5e-9
    assert _frozen(pose, -np.eye(N_PARAMS)[0], lower, upper)[0]
    pose[0], pose[1] = upper[0] - 1e-9, lower[1] + 1e-9  # exactly 1e-9 inside: still at the bound
    assert _frozen(pose, np.r_[-1.0, 1.0, np.zeros(N_PARAMS - 2)], lower, upper)[:2].tolist() == [True, True]
    assert not _frozen(pose, np.zeros(N_PARAMS), lower, upper).any(), "no descent at all: nothing is held"


def test_held_parameters_count_as_fixed_in_the_covariance():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(N_PARAMS, N_PARAMS))
    hessian = a @ a.T + N_PARAMS * np.eye(N_PARAMS)
    frozen = np.zeros(N_PARAMS, bool)
    frozen[[2, 9]] = True
    covariance = np.linalg.inv(held_at_bounds(hessian, frozen))
    free = ~frozen
    np.testing.assert_allclose(covariance[np.ix_(free, free)], np.linalg.inv(hessian[np.ix_(free, free)]), rtol=1e-9)
    held = held_at_bounds(hessian, frozen)
    assert (
        np.all(np.abs(covariance[frozen]) < 1e-29)
        and not held[free][:, frozen].any()
        and not held[frozen][:, free].any()
    )
    assert held_at_bounds(hessian, frozen) is not hessian and hessian[2, 2] != 1e30


@pytest.fixture(scope="module")
def frame():
    """A forward model, a pose and its noise-free voltages."""
    model = ForwardModel(noise_v=1e-7)
    pose = np.r_[0.01, -0.02, 0.08, Rotation.from_euler("xyz", [10, -5, 20], degrees=True).as_quat(), np.full(25, 20.0)]
    return model, pose, model.voltages(pose)[0]


def problem(model, data, max_calls=60, **options):
    lower, upper = bounds()
    settings = dict(
        prior_deg=1e6, free_gains=False, gain_prior=0.1, tolerance=1e-12, max_step_m=0.01, max_step_deg=10.0
    )
    settings.update(options)
    return fit_problem(
        model,
        data,
        np.zeros(25),
        lower,
        upper,
        settings["prior_deg"],
        settings["free_gains"],
        settings["gain_prior"],
        max_calls,
        settings["tolerance"],
        settings["max_step_m"],
        settings["max_step_deg"],
    )


def test_the_loop_returns_the_pose_that_made_noise_free_voltages(frame):
    model, pose, data = frame
    fingers = np.random.default_rng(5).normal(0.0, 1.0, 25)  # degrees
    start = move_pose(pose, np.r_[0.002, -0.002, 0.002, 0.03, -0.02, 0.03, fingers], -UNBOUNDED, UNBOUNDED)
    fitted, cost, chi2, hessian, frozen, calls, damping = fit_pose(start, 1e-3, problem(model, data))
    np.testing.assert_allclose(fitted[:3], pose[:3], atol=1e-9)
    np.testing.assert_allclose(pose_difference(fitted, pose)[3:6], 0.0, atol=1e-8)
    np.testing.assert_allclose(fitted[7:], pose[7:], atol=1e-6)
    assert chi2 < 1e-6
    assert cost == pytest.approx(chi2 + 25 * (20.0 / 1e6) ** 2, rel=1e-9), "the fingers' prior: 20 degrees off 0"
    assert 1 < calls < 60 and not frozen.any() and hessian.shape == (N_PARAMS, N_PARAMS)
    assert 1e-7 <= damping < 1e-3, "accepted steps relax the damping"


def test_the_loop_stops_at_its_calls_and_takes_no_step_longer_than_its_limits(frame):
    model, pose, data = frame
    start = move_pose(pose, np.r_[0.02, 0, 0, np.zeros(3), np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    fitted, *_, calls, _ = fit_pose(start, 1e-3, problem(model, data, max_calls=2, max_step_m=0.001))
    assert calls == 2
    assert np.linalg.norm(fitted[:3] - start[:3]) == pytest.approx(0.001, rel=1e-9), "one step, cut to 1 mm"
    fitted, *_, calls, _ = fit_pose(start, 1e-3, problem(model, data, max_calls=1))
    assert calls == 1 and np.array_equal(fitted, start), "one call: the start's own equations, no step"


def test_a_start_outside_the_bounds_is_clipped_into_them_first(frame):
    model, pose, data = frame
    start = pose.copy()
    start[2], start[7], start[8] = 0.5, 120.0, -50.0  # above the box's 0.2 m and 90 degrees, below its -20
    fitted, *_, calls, _ = fit_pose(start, 1e-3, problem(model, data, max_calls=1))
    assert fitted[2] == 0.2 and fitted[7] == 90.0 and fitted[8] == -20.0 and calls == 1
    assert start[2] == 0.5, "the caller's start is left as it was"


def test_a_finger_pulled_past_its_bound_is_held_there_and_reported(frame):
    model, pose, data = frame
    lower, upper = pose_difference(pose, ORIGIN), pose_difference(pose, ORIGIN)  # every parameter fixed at the truth
    lower[3:6], upper[3:6] = -np.inf, np.inf
    lower[10], upper[10] = -20.0, 15.0  # but finger angle 4 (pose[11], truly 20 degrees), free up to 15
    fitting = problem(model, data)._replace(lower=lower, upper=upper)
    start = pose.copy()
    start[11] = 10.0
    fitted, cost, chi2, hessian, frozen, calls, _ = fit_pose(start, 1e-3, fitting)
    assert fitted[11] == 15.0 and frozen[10], "the data want 20 degrees: held at 15"
    np.testing.assert_allclose(fitted[:3], pose[:3], atol=1e-12)
    assert chi2 > 1.0 and calls > 2


def test_a_step_of_the_fingers_is_cut_to_the_largest_finger_move_allowed(frame):
    model, pose, data = frame
    start = pose.copy()
    start[7] += 1.0  # finger angle 0 (the first finger parameter) one degree off, the rest on the truth
    # next to no damping: the step is Gauss-Newton's, which moves that angle most (by about its degree)
    fitted, *_, calls, _ = fit_pose(start, 1e-9, problem(model, data, max_calls=2, max_step_deg=0.01))
    assert calls == 2
    moved = np.abs(fitted[7:] - start[7:])
    assert moved.max() == pytest.approx(0.01, rel=1e-6), "the largest finger move cut to 0.01 degrees"
    assert np.argmax(moved) == 0, "the first finger parameter is among those the limit reads"


def test_the_finger_limit_in_degrees_does_not_read_the_palms_turn(frame):
    """The palm turned 2 degrees off and the fingers pinned to the truth by their prior: one step takes the turn
    back most of the way although it is larger than the fingers' 0.01-degree limit (radians are not degrees)."""
    model, pose, data = frame
    pinned = problem(model, data, max_calls=2, max_step_deg=0.01, max_step_m=1.0, prior_deg=1e-6)
    pinned = pinned._replace(prior_centre=pose[7:].copy())
    start = move_pose(pose, np.r_[0, 0, 0, 0.03, -0.02, 0.01, np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    fitted, *_, calls, _ = fit_pose(start, 1e-9, pinned)
    before, after = (np.linalg.norm(pose_difference(p, pose)[3:6]) for p in (start, fitted))
    assert calls == 2 and after < 0.2 * before
    assert np.abs(fitted[7:] - start[7:]).max() <= 0.01 * (1 + 1e-9)


def test_an_accepted_step_that_gains_less_than_the_tolerance_ends_the_fit(frame):
    """2 cm off, each step cut to 0.1 um: the linear model promises far more than the tolerance (the whole way
    back), the step taken gains far less, and the fit ends there, after one step, the damping relaxed."""
    from maghand.classical.lm import normal_equations

    model, pose, data = frame
    start = move_pose(pose, np.r_[0.02, 0, 0, np.zeros(3), np.zeros(25)], -UNBOUNDED, UNBOUNDED)
    fitting = problem(model, data, max_calls=10, max_step_m=1e-7, tolerance=1e9)
    before = normal_equations(start, fitting)[0]
    fitted, cost, *_, calls, damping = fit_pose(start, 1e-3, fitting)
    assert calls == 2 and damping == pytest.approx(1e-3 / 3.0, rel=1e-12)
    assert 0.0 < before - cost < 1e9 < before, "a gain under the tolerance, from a cost far over it"
    assert np.linalg.norm(fitted[:3] - start[:3]) == pytest.approx(1e-7, rel=1e-6)


def test_the_fingers_prior_pulls_each_angle_by_its_offset_and_adds_its_curvature(frame):
    from maghand.classical.lm import normal_equations

    _, pose, _ = frame
    model = ForwardModel(noise_v=1.0)  # a noise so large that the data's curvature is next to nothing
    exact = problem(model, np.zeros((7, 32)))
    data = np.ascontiguousarray(pose_voltages(pose, exact.hand, exact.loops, exact.gains, False)[0])
    centre = pose[7:] + np.linspace(-6, 6, 25)
    _, _, hessian, gradient = normal_equations(pose, problem(model, data, prior_deg=12.0)._replace(prior_centre=centre))
    _, _, flat, _ = normal_equations(pose, problem(model, data, prior_deg=1e12)._replace(prior_centre=centre))
    np.testing.assert_allclose(gradient[6:], (pose[7:] - centre) / 12.0**2, rtol=1e-12)
    np.testing.assert_allclose(gradient[:6], 0.0, atol=1e-12)
    np.testing.assert_allclose(hessian - flat, np.diag(np.r_[np.zeros(6), np.full(25, 1 / 144)]), atol=1e-12)


def test_at_the_exact_optimum_every_step_fails_and_the_damping_grows_fourfold_until_it_gives_up(frame):
    model, pose, _ = frame
    exact = problem(model, np.zeros((7, 32)), tolerance=-1.0)  # a tolerance no step can fall under
    data = pose_voltages(pose, exact.hand, exact.loops, exact.gains, False)[0]  # exactly the model's own voltages
    exact = exact._replace(data=np.ascontiguousarray(data), prior_centre=pose[7:].copy())
    fitted, cost, chi2, _, _, calls, damping = fit_pose(pose, 1e-3, exact)
    assert cost == 0.0 and chi2 == 0.0 and np.array_equal(fitted, pose)
    assert calls == 20 and damping == pytest.approx(1e-3 * 4.0**19, rel=1e-12), "1e-3 x 4^19 is the first past 1e8"


def residuals(model, pose, data, centre, prior_deg, gain_prior):
    """The fit's residual vector by the numpy route: each marker's voltages with its best gain (the variable
    projection's closed form, clipped to 0.2-5), in noise units; the gains' and fingers' prior rows."""
    sigma = model.noise_v
    unit = model.reference_voltages(pose)[0]
    w = (sigma / gain_prior) ** 2
    g = np.clip((np.sum(unit * data, 1) + w) / (np.sum(unit * unit, 1) + w), 0.2, 5.0)
    return np.r_[((g[:, None] * unit - data) / sigma).ravel(), (g - 1) / gain_prior, (pose[7:] - centre) / prior_deg]


@pytest.mark.parametrize("noise_v, gain_prior", [(2e-6, 0.3), (1e-3, 0.05)])
def test_the_gauss_newton_hessian_with_free_gains_is_that_of_the_residuals_central_differences(noise_v, gain_prior):
    """J^T J of the residuals (the gains eliminated: each moves with the pose) against the compiled Hessian, and
    J^T r against its gradient; marker 0's data six times its model's, so its gain sits clipped at 5 and does not
    move with the pose. Second case: a noise and a gain prior for which the prior's weight (sigma / prior)^2 is
    1-20 % of a marker's squared voltages and its rows weigh as much as the data's."""
    from maghand.classical.lm import normal_equations

    model = ForwardModel(noise_v=noise_v)
    pose = np.r_[0.01, 0.02, 0.07, Rotation.from_euler("xyz", [5, 10, -30], degrees=True).as_quat(), np.full(25, 25.0)]
    data = model.voltages(pose)[0] * np.r_[6.0, 1.1, 0.95, 1.05, 1.0, 0.9, 1.2][:, None]
    near = move_pose(
        pose, np.r_[0.0003, -0.0002, 0.0001, 0.002, 0, -0.002, np.linspace(-0.5, 0.5, 25)], -UNBOUNDED, UNBOUNDED
    )
    centre, prior_deg = pose[7:] + 2.0, 15.0
    fitting = problem(model, data, prior_deg=prior_deg, free_gains=True, gain_prior=gain_prior)._replace(
        prior_centre=np.ascontiguousarray(centre)
    )
    cost, chi2, hessian, gradient = normal_equations(near, fitting)
    r = residuals(model, near, data, centre, prior_deg, gain_prior)
    assert cost == pytest.approx(r @ r, rel=1e-9) and chi2 == pytest.approx(r[: 7 * 32] @ r[: 7 * 32], rel=1e-9)
    steps = np.r_[np.full(3, 1e-7), np.full(3, 1e-6), np.full(25, 1e-4)]
    jacobian = np.empty((r.size, N_PARAMS))
    for q in range(N_PARAMS):
        up = move_pose(near, np.eye(N_PARAMS)[q] * steps[q], -UNBOUNDED, UNBOUNDED)
        down = move_pose(near, -np.eye(N_PARAMS)[q] * steps[q], -UNBOUNDED, UNBOUNDED)
        jacobian[:, q] = (
            residuals(model, up, data, centre, prior_deg, gain_prior)
            - residuals(model, down, data, centre, prior_deg, gain_prior)
        ) / (2 * steps[q])
    expected = jacobian.T @ jacobian
    np.testing.assert_allclose(hessian, expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())
    np.testing.assert_allclose(gradient, jacobian.T @ r, rtol=1e-4, atol=1e-6 * np.abs(jacobian.T @ r).max())
