"""The refined estimator (maghand.classical.refined): rough starts finished by the physics, on simulated frames
whose exact pose is known, and its small helpers against scipy."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.classical.refined import (
    SCALE_FRAMES,
    SCALE_STEPS,
    SIDE_FRAMES,
    HandSelectingEstimator,
    RefinedEstimator,
    UNBOUNDED,
    apply_step,
    extrapolate,
    quaternion_multiply,
    refined_estimator,
    relative_rotvec,
    smooth_poses,
    trimmed_mean,
)
from maghand.forward import ForwardModel, HandModel
from maghand.forward.device import DeviceProfile
from maghand.metrics import per_frame_errors
from maghand.forward.device import DeviceSpread
from maghand.sim.simulator import Simulator, SimulatorConfig


def rough(truth, rng, position_m=0.008, rotation_deg=5.0, angles_deg=10.0):
    """A network-like start: the exact poses with errors of a coarse estimator."""
    out = truth.copy()
    out[:, :3] += rng.normal(0, position_m, (len(out), 3))
    turn = Rotation.from_rotvec(np.radians(rotation_deg) * rng.normal(size=(len(out), 3)))
    out[:, 3:7] = (turn * Rotation.from_quat(truth[:, 3:7])).as_quat()
    out[:, 7:] += rng.normal(0, angles_deg, (len(out), 25))
    return out


def session(hand=None, frames=40, seed=11, protocol="free", **config):
    sim = Simulator(SimulatorConfig(**config), hand=hand)
    return sim, sim.session(protocol, frames, seed=seed)


def palm_mm(pose, truth):
    return per_frame_errors(pose, truth)["palm_position_m"] * 1e3


def test_rough_starts_reach_the_noise_floor():
    sim, rec = session()
    start = rough(rec.pose_true, np.random.default_rng(0))
    est = RefinedEstimator(ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])))
    out = est.fit_session(rec.voltages, start)
    assert 0.8 < np.median(out["residual"]) < 1.3  # chi-square per degree of freedom of a converged fit
    assert np.median(palm_mm(out["pose"], rec.pose_true)) < 0.5 * np.median(palm_mm(start, rec.pose_true))
    fingers = per_frame_errors(out["pose"], rec.pose_true)["finger_angle_deg"]
    assert np.median(fingers) < np.median(per_frame_errors(start, rec.pose_true)["finger_angle_deg"])
    lo, hi = sim.hand.joint_limits_deg.T
    assert np.all(out["pose"][:, 7:] >= lo - 1e-9) and np.all(out["pose"][:, 7:] <= hi + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(out["pose"][:, 3:7], axis=1), 1, atol=1e-12)
    assert np.all(out["pose"][:, 6] >= 0)  # w >= 0, the pose contract


def test_distorted_frames_have_a_high_residual():
    """The residual is the distortion score: frames with a steel mug in the hand are not explained."""
    from maghand.sim.objects import Sphere

    mug = Sphere(0.025, "steel", (0.0, 0.05, -0.04), "palm")
    sim, rec = session(objects=(mug,), frames=20, protocol="paper")
    est = RefinedEstimator(ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])))
    out = est.fit_session(rec.voltages, rough(rec.pose_true, np.random.default_rng(1), 0.002, 1.0, 3.0))
    assert np.median(out["residual"]) > 3.0


def test_position_std_is_the_linear_theorys_spread_and_bounds_the_fits():
    """The palm's standard deviation from the fit's Hessian against the spread of the linearised least-squares
    estimate over noise draws, with a Jacobian by central differences of the numpy route (independent of the
    compiled one); the estimator's own fits from the exact pose spread no more than that."""
    from maghand.classical.posefit import params_to_pose, pose_to_params

    sim, rec = session(frames=1, protocol="paper", seed=3)
    truth = rec.pose_true[0]
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    clean = model.voltages(truth)[0]
    params, reference = pose_to_params(truth)
    steps = np.r_[np.full(6, 1e-6), np.full(25, 1e-4)]
    jac = np.empty((224, 31))
    for q in range(31):
        shift = np.zeros(31)
        shift[q] = steps[q]
        jac[:, q] = (
            model.reference_voltages(params_to_pose(params + shift, reference))
            - model.reference_voltages(params_to_pose(params - shift, reference))
        ).ravel() / (2 * steps[q])
    jac /= model.noise_v
    prior = np.zeros((25, 31))
    prior[:, 6:] = np.eye(25) / 30.0  # the estimator's default finger prior, 30 degrees
    design = np.vstack([jac, prior])
    rng = np.random.default_rng(5)
    noise = rng.standard_normal((400, 224))
    linear = np.linalg.lstsq(design, np.hstack([noise, np.zeros((400, 25))]).T, rcond=None)[0][:3].T
    theory = np.sqrt(np.trace(np.cov(linear.T)))
    positions, stds, residuals = [], [], []
    for k in range(30):
        frame = RefinedEstimator(model).step(clean + model.noise_v * noise[k].reshape(7, 32), truth)
        positions.append(frame.pose[:3])
        stds.append(frame.position_std_m)
        residuals.append(frame.residual)
    assert np.median(stds) == pytest.approx(theory, rel=0.1)
    assert np.sqrt(np.trace(np.cov(np.array(positions).T))) < 1.1 * theory
    # The residual is chi-square per degree of freedom (224 - 31): about 1 at the optimum of a noisy frame.
    assert 0.95 < np.mean(residuals) < 1.08


def test_free_gains_absorb_a_units_marker_gain_spread():
    sim, rec = session(device=DeviceSpread(marker_gain_std=0.10), device_seed=4, frames=30)
    truth_gains = sim.device.marker_gains
    start = rough(rec.pose_true, np.random.default_rng(2), 0.003, 2.0, 5.0)
    nominal = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    fixed = RefinedEstimator(nominal).fit_session(rec.voltages, start)
    free = RefinedEstimator(nominal, free_gains=True, gain_prior=0.3).fit_session(rec.voltages, start)  # a loose prior
    assert np.median(fixed["residual"]) > 3 * np.median(free["residual"])
    assert np.median(free["residual"]) < 1.5
    fitted = np.median(free["marker_gains"][10:], axis=0)
    np.testing.assert_allclose(fitted[:5], truth_gains[:5], rtol=0.04)  # fingertips: each its own marker's scale
    np.testing.assert_allclose(fitted[5:], truth_gains[5:], rtol=0.08)  # the palm's two trade with its pose
    assert np.median(palm_mm(free["pose"], rec.pose_true)) < np.median(palm_mm(fixed["pose"], rec.pose_true))


def test_free_gains_learn_a_units_coil_gain_spread_against_the_truth():
    """A unit whose 32 coils have a 10 % gain spread: over 150 frames the learned coil gains (geometric mean 1,
    the gauge) approach the unit's own, and without free gains they stay at one (the option does what it says)."""
    sim, rec = session(device=DeviceSpread(coil_gain_std=0.10), device_seed=4, frames=150)
    truth = sim.device.coil_gains / np.exp(np.mean(np.log(sim.device.coil_gains)))
    nominal = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    free = RefinedEstimator(nominal, free_gains=True)
    out = free.fit_session(rec.voltages, rec.pose_true)
    before = np.std(np.log(truth))
    assert before > 0.07
    assert np.std(np.log(free.coil_gains / truth)) < 0.5 * before
    assert np.corrcoef(np.log(free.coil_gains), np.log(truth))[0, 1] > 0.9
    assert np.median(out["residual"][-30:]) < np.median(out["residual"][:30])  # the learned gains explain more
    fixed = RefinedEstimator(nominal)
    fixed.fit_session(rec.voltages[:5], rec.pose_true[:5])
    np.testing.assert_array_equal(fixed.coil_gains, 1.0)


def test_an_unknown_side_and_size_are_chosen_from_the_voltages():
    hand = HandModel("left").scaled(1.10)
    sim, rec = session(hand=hand, frames=SIDE_FRAMES + len(SCALE_STEPS) * SCALE_FRAMES + 5, seed=12)
    est = refined_estimator(ForwardModel(noise_v=float(sim.noise_std[0, 0])), side=None)
    assert isinstance(est, HandSelectingEstimator)
    out = est.fit_session(rec.voltages, rough(rec.pose_true, np.random.default_rng(3)))
    assert est.side == "left"
    assert est.scale == pytest.approx(1.10, abs=0.02)
    assert np.median(palm_mm(out["pose"][-5:], rec.pose_true[-5:])) < 4.0


def test_a_known_side_and_size_make_a_plain_estimator():
    est = refined_estimator(ForwardModel(), side="left", hand_scale=0.9)
    assert isinstance(est, RefinedEstimator) and est.model.side == "left"
    assert est.model.hand.bone_lengths[1, 0] == pytest.approx(0.9 * HandModel().bone_lengths[1, 0])


def test_quaternion_helpers_agree_with_scipy():
    rng = np.random.default_rng(6)
    for _ in range(20):
        a, b = Rotation.random(2, random_state=rng.integers(1 << 30)).as_quat()
        expected = (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat()
        got = quaternion_multiply(a, b)
        assert np.allclose(got, expected) or np.allclose(got, -expected)
        v = rng.normal(size=3)  # a step's rotation vector turns the orientation on the left
        q = apply_step(np.r_[np.zeros(3), a, np.zeros(25)], np.r_[np.zeros(3), v, np.zeros(25)], -UNBOUNDED, UNBOUNDED)[
            3:7
        ]
        assert np.allclose(
            Rotation.from_quat(q).as_matrix(), (Rotation.from_rotvec(v) * Rotation.from_quat(a)).as_matrix()
        )
        turn = relative_rotvec(a, b)  # the left rotation taking a to b
        assert np.allclose(
            (Rotation.from_rotvec(turn) * Rotation.from_quat(a)).as_matrix(), Rotation.from_quat(b).as_matrix()
        )
    identity = np.r_[np.zeros(3), 0.0, 0.0, 0.0, 1.0, np.zeros(25)]
    assert np.allclose(apply_step(identity, np.zeros(31), -UNBOUNDED, UNBOUNDED)[3:7], [0, 0, 0, 1])


def test_a_step_is_clipped_at_the_joint_limits_and_extrapolation_is_linear():
    hand = HandModel()
    lo, hi = hand.joint_limits_deg.T
    lower = np.r_[-0.5, -0.5, 0.0, -np.inf, -np.inf, -np.inf, lo]
    upper = np.r_[0.5, 0.5, 0.5, np.inf, np.inf, np.inf, hi]
    pose = np.r_[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, (lo + hi) / 2]
    step = np.r_[0.01, 0.0, -0.2, 0.0, 0.0, 0.1, np.full(25, 500.0)]
    moved = apply_step(pose, step, lower, upper)
    assert moved[2] == 0.0 and moved[0] == pytest.approx(0.01)
    np.testing.assert_array_equal(moved[7:], hi)
    assert np.allclose(Rotation.from_quat(moved[3:7]).as_rotvec(), [0, 0, 0.1])
    before, after = pose.copy(), apply_step(pose, np.r_[0.002, 0.001, 0.0, 0.0, 0.05, 0.0, np.ones(25)], lower, upper)
    ahead = extrapolate(after, before)
    np.testing.assert_allclose(ahead[:3], 2 * after[:3] - before[:3])
    np.testing.assert_allclose(ahead[7:], 2 * after[7:] - before[7:])
    assert np.allclose(Rotation.from_quat(ahead[3:7]).as_rotvec(), [0, 0.1, 0])


def test_smoothing_keeps_a_quadratic_and_reduces_noise():
    n = 60
    t = np.arange(n)
    poses = np.zeros((n, 32))
    poses[:, 0] = 1e-3 * (t - 20) ** 2 * 0.01 + 0.002 * t
    poses[:, 6] = 1.0
    poses[:, 7:] = (0.5 * t)[:, None] + np.arange(25)[None, :]
    np.testing.assert_allclose(smooth_poses(poses, 3), poses, atol=1e-12)
    noisy = poses.copy()
    noisy[:, :3] += np.random.default_rng(7).normal(0, 1e-3, (n, 3))
    before = np.std(noisy[5:-5, :3] - poses[5:-5, :3])
    after = np.std(smooth_poses(noisy, 3)[5:-5, :3] - poses[5:-5, :3])
    assert after < 0.7 * before


def test_trimmed_mean_drops_the_worst_values():
    assert trimmed_mean([1.0, 2.0, 3.0, 4.0, 1000.0]) == pytest.approx(2.5)
    assert trimmed_mean([5.0]) == 5.0


def test_a_calibrated_profile_corrects_frames_for_the_nominal_model():
    """The adapter's route for a known unit: DeviceProfile.correct, then the nominal forward model."""
    sim, rec = session(device=DeviceSpread(coil_gain_std=0.03, marker_gain_std=0.1), device_seed=9, frames=15)
    profile = sim.device
    corrected = profile.correct(rec.voltages)
    est = RefinedEstimator(ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])))
    out = est.fit_session(corrected, rough(rec.pose_true, np.random.default_rng(8), 0.003, 2.0, 5.0))
    assert np.median(out["residual"]) < 1.6
    assert isinstance(profile, DeviceProfile)


@pytest.mark.parametrize("free_gains", [False, True])
def test_the_compiled_normal_equations_are_the_costs_derivatives(free_gains):
    """cost, chi-square, gradient and Gauss-Newton Hessian of maghand.classical.lm against a numpy computation of
    the cost (variable-projection gains included) and its central differences in the fit parameters."""
    from maghand.classical.lm import fit_problem, normal_equations
    from maghand.classical.posefit import params_to_pose, pose_to_params

    sim, rec = session(device=DeviceSpread(marker_gain_std=0.1), device_seed=2, frames=2)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    pose = rec.pose_true[1].copy()
    pose[0] += 0.0005  # near the optimum: every marker's best gain within the compiled code's clip (0.2-5)
    pose[7:] += np.linspace(-1, 1, 25)
    data = np.ascontiguousarray(rec.voltages[1], dtype=float)
    centre = pose[7:] + np.linspace(3, -3, 25)
    sigma, prior_deg, gain_prior = model.noise_v, 30.0, 0.3

    def numpy_cost(p):
        unit = model.reference_voltages(p)[0]
        if free_gains:
            w = (sigma / gain_prior) ** 2
            g = (np.sum(unit * data, 1) + w) / (np.sum(unit * unit, 1) + w)
        else:
            g = np.ones(7)
        chi2 = np.sum((g[:, None] * unit - data) ** 2) / sigma**2
        prior = np.sum(((p[7:] - centre) / prior_deg) ** 2) + (np.sum(((g - 1) / gain_prior) ** 2) if free_gains else 0)
        return chi2 + prior, chi2

    problem = fit_problem(model, data, centre, -np.ones(31), np.ones(31), prior_deg, free_gains, gain_prior, 1, 0, 1, 1)
    cost, chi2, hessian, gradient = normal_equations(pose, problem)
    expected_cost, expected_chi2 = numpy_cost(pose)
    assert cost == pytest.approx(expected_cost, rel=1e-9) and chi2 == pytest.approx(expected_chi2, rel=1e-9)
    params, reference = pose_to_params(pose)
    steps = np.r_[np.full(6, 1e-7), np.full(25, 1e-4)]
    numeric = np.empty(31)
    for q in range(31):
        shift = np.zeros(31)
        shift[q] = steps[q]
        numeric[q] = (
            numpy_cost(params_to_pose(params + shift, reference)[0])[0]
            - numpy_cost(params_to_pose(params - shift, reference)[0])[0]
        ) / (4 * steps[q])
    np.testing.assert_allclose(gradient, numeric, rtol=1e-4, atol=1e-6 * np.abs(numeric).max())
    assert np.allclose(hessian, hessian.T) and np.all(np.linalg.eigvalsh(hessian) > 0)


def test_the_finger_prior_alone_pulls_each_angle_by_its_offset_over_sigma_squared():
    """On noise-free voltages of the pose itself the data add nothing to the gradient: what is left is the
    prior's, (angle - centre) / sigma^2 per finger angle, and its curvature 1 / sigma^2 on the diagonal."""
    from maghand.classical.lm import fit_problem, normal_equations

    sim, rec = session(frames=1, seed=4)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    pose = rec.pose_true[0]
    data = np.ascontiguousarray(model.voltages(pose)[0])
    centre = pose[7:] + np.linspace(-6, 6, 25)
    prior_deg = 12.0
    problem = fit_problem(model, data, centre, -np.ones(31), np.ones(31), prior_deg, False, 0.1, 1, 0, 1, 1)
    cost, chi2, hessian, gradient = normal_equations(pose, problem)
    assert chi2 == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(gradient[6:], (pose[7:] - centre) / prior_deg**2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gradient[:6], 0.0, atol=1e-9)
    assert cost == pytest.approx(np.sum(((pose[7:] - centre) / prior_deg) ** 2))


def test_a_continued_track_steps_as_the_one_it_continues():
    """continue_track: another estimator's last poses, frame counter and coil gains, so that the next frame is
    fitted as the original would fit it (without the network's pose: from the previous poses alone);
    frame_count counts the frames stepped since a reset and can be set (a chunk of a recording starts mid-way)."""
    sim, rec = session(frames=4, seed=5)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    first, second = RefinedEstimator(model, free_gains=True), RefinedEstimator(model, free_gains=True)
    for k in range(3):
        first.step(rec.voltages[k], rec.pose_true[k])
    assert first.frame_count == 3 and second.frame_count == 0
    second.continue_track(first)
    assert second.frame_count == 3
    np.testing.assert_array_equal(second.coil_gains, first.coil_gains)
    assert second.coil_gains is not first.coil_gains
    expected = first.step(rec.voltages[3], None)
    np.testing.assert_array_equal(second.step(rec.voltages[3], None).pose, expected.pose)
    second.frame_count = 100
    assert second.frame_count == 100
    second.reset()
    assert second.frame_count == 0
    with pytest.raises(ValueError, match="needs the network's pose"):
        second.step(rec.voltages[0], None)  # the continued track is gone with the reset


def test_the_coil_gains_move_by_the_learning_rate_times_how_well_a_coil_is_determined():
    """_learn_coil_gains on one frame whose measured voltages are the model's times known coil gains k (geometric
    mean 1): a coil whose modelled signal power is 10^6 noise variances moves its log gain by COIL_LEARNING_RATE
    log k (determined ~ 1); one whose power is exactly 100 noise variances (sigma^2, V^2) by half that; a common
    scale of every coil is not learned (the gauge: the geometric mean stays 1, the marker gains take it)."""
    from maghand.classical.refined import COIL_LEARNING_RATE

    model = ForwardModel()
    est = RefinedEstimator(model, free_gains=True)
    sigma = model.noise_v
    k = np.exp(0.1 * np.sin(np.arange(32)))
    k /= np.exp(np.mean(np.log(k)))
    modelled = np.full((7, 32), 1e3 * sigma / np.sqrt(7))  # power 10^6 sigma^2 per coil
    modelled[:, 0] = 10 * sigma / np.sqrt(7)  # coil 0: power 100 sigma^2 exactly
    est._learn_coil_gains(modelled, modelled * k)
    step = COIL_LEARNING_RATE * np.log(k) * np.r_[0.5, np.full(31, 1 / (1 + 1e-4))]
    np.testing.assert_allclose(np.log(est.coil_gains), step - step.mean(), rtol=1e-9, atol=1e-15)
    common = RefinedEstimator(model, free_gains=True)
    modelled[:, 0] = modelled[:, 1]  # every coil as well determined
    common._learn_coil_gains(modelled, 1.1 * modelled)  # and every coil 10 % high: the overall scale
    np.testing.assert_allclose(common.coil_gains, 1.0, rtol=1e-12)


def test_a_marker_gain_spread_alone_teaches_no_coil_gain_and_the_residual_counts_the_free_gains():
    """A noise-free frame of a unit whose markers differ by 10 % and whose coils are nominal: with free gains the
    fit (a loose gain prior) finds each marker's gain, and the coil gains learned from it stay at 1 (the marker
    gains are in the modelled voltages the coils are compared with). On the frame with noise, the residual is the
    data chi-square (numpy, from the pose and gains the frame reports) over 224 - 31 - 7 degrees of freedom with
    free gains (the 7 gains are fitted too), over 224 - 31 with the gains fixed at 1."""
    sim, rec = session(frames=1, seed=6)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    pose = rec.pose_true[0]
    gains = np.array([0.9, 1.1, 1.05, 0.95, 1.12, 0.92, 1.03])
    measured = gains[:, None] * model.reference_voltages(pose)[0]
    est = RefinedEstimator(model, free_gains=True, gain_prior=1.0)  # a loose prior: the data decide the gains
    frame = est.step(measured, pose)
    np.testing.assert_allclose(frame.marker_gains, gains, rtol=0.02)
    np.testing.assert_allclose(np.log(est.coil_gains), 0.0, atol=2e-5)
    noisy = measured + model.noise_v * np.random.default_rng(0).standard_normal(measured.shape)
    for free, dof in ((True, 7 * 32 - 31 - 7), (False, 7 * 32 - 31)):
        frame = RefinedEstimator(model, free_gains=free, gain_prior=1.0).step(noisy, pose)
        unit = model.reference_voltages(frame.pose)[0]
        chi2 = np.sum((frame.marker_gains[:, None] * unit - noisy) ** 2) / model.noise_v**2
        assert chi2 > 100 if not free else 100 < chi2 < 400  # fixed gains cannot explain the spread
        assert frame.residual == pytest.approx(chi2 / dof, rel=1e-6)
        assert np.all(frame.marker_gains == 1.0) != free


def test_the_learned_coil_gains_are_kept_by_a_reset():
    """The coil gains are the unit's, not the session's: a reset (a new session, a gap) keeps them."""
    est = RefinedEstimator(ForwardModel(), free_gains=True)
    learned = np.exp(0.05 * np.cos(np.arange(32)))
    est.coil_gains = learned.copy()
    est.reset()
    np.testing.assert_array_equal(est.coil_gains, learned)


def test_a_known_side_or_a_known_size_alone_fixes_only_that():
    """refined_estimator with the side known and the size not: only that side's hypotheses, the side decided at
    once; with the size known and the side not: both sides at that size, the size decided at once."""
    model = ForwardModel()
    left = refined_estimator(model, side="left", hand_scale=None)
    assert isinstance(left, HandSelectingEstimator)
    assert left.side == "left" and left.scale is None
    assert {side for side, _ in left.hypotheses} == {"left"}
    assert sorted(size for _, size in left.hypotheses) == pytest.approx([1 - SCALE_STEPS[0], 1.0, 1 + SCALE_STEPS[0]])
    sized = refined_estimator(model, side=None, hand_scale=1.1)
    assert isinstance(sized, HandSelectingEstimator)
    assert sized.side is None and sized.scale == 1.1
    assert set(sized.hypotheses) == {("right", 1.1), ("left", 1.1)}


def test_trimmed_mean_keeps_the_rounded_share():
    """keep x n rounded: 0.8 x 7 = 5.6 keeps the 6 lowest, 0.8 x 3 = 2.4 the 2 lowest, never fewer than one."""
    assert trimmed_mean([7.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) == pytest.approx(3.5)
    assert trimmed_mean([3.0, 1.0, 2.0]) == pytest.approx(1.5)
    assert trimmed_mean([4.0, 2.0], keep=0.1) == 2.0


def test_min_noise_scale_accepts_one_and_refuses_outside_zero_to_one():
    """min_noise_scale in (0, 1]: 1 (a fixed process noise, no adaptation) is taken and its process noise is the
    unadapted one; 0 and just above 1 are refused."""
    model = ForwardModel()
    fixed = RefinedEstimator(model, min_noise_scale=1.0)
    assert fixed.min_noise_scale == 1.0
    fixed.noise_scale[:] = 0.5  # no adaptation reads the fractions with a fixed noise
    np.testing.assert_array_equal(fixed._process_noise(), fixed.process_noise)
    for bad in (0.0, 1.0 + 1e-9, -0.1):
        with pytest.raises(ValueError, match="min_noise_scale must be in"):
            RefinedEstimator(model, min_noise_scale=bad)


@pytest.mark.parametrize("free_gains", [False, True])
def test_the_compiled_hessian_is_the_gauss_newton_product_of_the_residuals_jacobian(free_gains):
    """The Hessian of maghand.classical.lm.normal_equations against J^T J, J the central differences of a numpy
    residual vector: the 224 data rows (variable-projection gains included), the 25 finger prior rows and, with
    free gains, the 7 gain prior rows (g - 1) / gain_prior. Compared in the Hessian's own diagonal scaling, so
    that the weak rows (a prior, a far marker's gain) count as much as the strong ones."""
    from maghand.classical.lm import fit_problem, normal_equations
    from maghand.classical.posefit import params_to_pose, pose_to_params

    sim, rec = session(device=DeviceSpread(marker_gain_std=0.1), device_seed=2, frames=2)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    pose = rec.pose_true[1].copy()
    pose[7:] += np.linspace(-1, 1, 25)
    data = np.ascontiguousarray(rec.voltages[1], dtype=float)
    centre = pose[7:] + np.linspace(3, -3, 25)
    sigma, prior_deg, gain_prior = model.noise_v, 7.0, 0.1

    def residuals(p):
        unit = model.reference_voltages(p)[0]
        g = np.ones(7)
        if free_gains:
            w = (sigma / gain_prior) ** 2
            g = (np.sum(unit * data, 1) + w) / (np.sum(unit * unit, 1) + w)
        rows = [((g[:, None] * unit - data) / sigma).ravel(), (p[7:] - centre) / prior_deg]
        return np.concatenate(rows + ([(g - 1) / gain_prior] if free_gains else []))

    problem = fit_problem(model, data, centre, -np.ones(31), np.ones(31), prior_deg, free_gains, gain_prior, 1, 0, 1, 1)
    _, _, hessian, _ = normal_equations(pose, problem)
    params, reference = pose_to_params(pose)
    steps = np.r_[np.full(6, 1e-7), np.full(25, 1e-4)]
    jac = np.empty((len(residuals(pose)), 31))
    for q in range(31):
        shift = np.zeros(31)
        shift[q] = steps[q]
        jac[:, q] = (
            residuals(params_to_pose(params + shift, reference)[0])
            - residuals(params_to_pose(params - shift, reference)[0])
        ) / (2 * steps[q])
    expected = jac.T @ jac
    scale = 1 / np.sqrt(np.diag(expected))
    np.testing.assert_allclose(hessian * np.outer(scale, scale), expected * np.outer(scale, scale), atol=1e-5)


def test_the_finger_priors_curvature_is_one_over_sigma_squared():
    """Two problems that differ only in the finger prior's sigma: their Hessians differ by exactly
    1/s1^2 - 1/s2^2 on the 25 finger angles' diagonal and nowhere else (the data's part is the same)."""
    from maghand.classical.lm import fit_problem, normal_equations

    sim, rec = session(frames=1, seed=4)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    pose = rec.pose_true[0]
    data = np.ascontiguousarray(rec.voltages[0], dtype=float)
    hessians = [
        normal_equations(
            pose, fit_problem(model, data, pose[7:], -np.ones(31), np.ones(31), s, False, 0.1, 1, 0, 1, 1)
        )[2]
        for s in (4.0, 20.0)
    ]
    expected = np.zeros((31, 31))
    expected[np.arange(6, 31), np.arange(6, 31)] = 1 / 4.0**2 - 1 / 20.0**2
    np.testing.assert_allclose(hessians[0] - hessians[1], expected, atol=1e-9 * np.abs(hessians[0]).max())


def test_a_parameter_at_its_bound_is_held_only_while_its_descent_points_out():
    """lm's projected Newton (_frozen): a finger angle or palm coordinate at its lower bound is held where the
    gradient is positive (descent, -gradient, points below the bound) and free where it points back in; at the
    upper bound the other way round; a parameter inside its bounds and the rotation are never held."""
    from maghand.classical.lm import _frozen

    lower, upper = (
        np.r_[-0.5, -0.5, 0.0, -np.ones(3), np.zeros(25)],
        np.r_[0.5, 0.5, 0.5, np.ones(3), np.full(25, 90.0)],
    )
    pose = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, np.full(25, 45.0)]
    pose[7], pose[8] = 0.0, 90.0  # angle 0 at its lower bound, angle 1 at its upper; the palm at z = 0 (lower)
    gradient = np.zeros(31)
    gradient[[2, 6, 7, 8, 3]] = [1.0, 1.0, -1.0, 1.0, 1.0]
    held = _frozen(pose, gradient, lower, upper)
    assert set(np.flatnonzero(held)) == {2, 6, 7}  # z and angle 0 pushed down at their lower bounds, angle 1 up
    held = _frozen(pose, -gradient, lower, upper)
    assert set(np.flatnonzero(held)) == set()  # every descent now points back inside


def test_one_step_of_the_fit_is_capped_at_its_largest_palm_move_and_angle_change():
    """fit_pose with two calls (one trial step) from a start off the optimum: the step, shortened so that no
    finger angle changes by more than max_step_deg and the palm moves no more than max_step_m, reaches exactly the
    cap that binds (the data pull much further). Each cap tested with the other one out of the way."""
    from maghand.classical.lm import fit_pose, fit_problem

    sim, rec = session(frames=1, seed=4)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    truth = rec.pose_true[0]
    data = np.ascontiguousarray(model.voltages(truth)[0])
    lo, hi = sim.hand.joint_limits_deg.T
    lower, upper = np.r_[-0.5, -0.5, 0.0, np.full(3, -np.inf), lo], np.r_[0.5, 0.5, 0.5, np.full(3, np.inf), hi]
    start = truth.copy()
    start[7:] = np.clip(truth[7:] + 8.0, lo + 1, hi - 1)  # the fingers 8 degrees off, inside their limits
    problem = fit_problem(model, data, start[7:], lower, upper, 30.0, False, 0.1, 2, 0.0, 1.0, 0.5)
    pose, *_, calls, _ = fit_pose(start, 1e-3, problem)
    assert calls == 2 and np.max(np.abs(pose[7:] - start[7:])) == pytest.approx(0.5, rel=1e-9)
    start = truth.copy()
    start[:3] += [0.004, -0.003, 0.005]  # the palm 7 mm off
    problem = fit_problem(model, data, start[7:], lower, upper, 30.0, False, 0.1, 2, 0.0, 2e-4, 1e3)
    pose, *_, calls, _ = fit_pose(start, 1e-3, problem)
    assert calls == 2 and np.linalg.norm(pose[:3] - start[:3]) == pytest.approx(2e-4, rel=1e-9)


def test_the_documented_defaults():
    """The estimator's settings when none are given, as its docstring and docs/ state them: a 30 degree finger
    prior, a 10 % marker gain prior (a unit's documented spread), 20 calls a start, the filter, no work budget."""
    from maghand.classical.refined import MIN_NOISE_SCALE

    est = RefinedEstimator(ForwardModel())
    assert (est.prior_deg, est.gain_prior, est.max_iterations, est.free_gains) == (30.0, 0.1, 20, False)
    assert (est.settle_above, est.converged_below, est.network_every, est.settle_every) == (1.5, 1.3, 8, 4)
    assert est.motion == "filter" and est.frame_calls is None and est.min_noise_scale == MIN_NOISE_SCALE == 0.1


def test_a_lost_streak_is_settled_on_its_first_frame_and_every_settle_every_th_or_by_the_device_clock():
    """_settle_due without a clock: on the 1st, 5th, 9th ... lost frame of a streak (settle_every 4), a frame
    that holds ending the streak; with the device clock: a lost frame at least SETTLE_INTERVAL_S after the last
    settling (or with the clock gone back) is settled, one sooner is not, whatever the frame count."""
    from maghand.classical.refined import SETTLE_INTERVAL_S

    est = RefinedEstimator(ForwardModel(), settle_every=4)
    lost = [True] * 9 + [False] + [True] * 2
    assert [k for k, flag in enumerate(lost) if est._settle_due(flag, None)] == [0, 4, 8, 10]
    clock = RefinedEstimator(ForwardModel(), settle_every=4)
    times = [0.0, 0.05, SETTLE_INTERVAL_S - 1e-6, SETTLE_INTERVAL_S, SETTLE_INTERVAL_S + 0.01, 0.05]
    assert [clock._settle_due(True, t) for t in times] == [True, False, False, True, False, True]
    assert not clock._settle_due(False, 10.0)


def test_the_palm_std_is_the_root_of_its_covariance_trace_and_undefined_without_a_fit():
    """_position_std: sqrt(trace of the inverse Hessian's palm-position block) (a diagonal Hessian: sqrt of the
    sum of 1 / h_ii over the first three), NaN without a Hessian, infinite for a singular one."""
    hessian = np.diag(np.r_[1 / 4e-6, 1 / 9e-6, 1 / 1e-6, np.full(28, 1e-3)])
    assert RefinedEstimator._position_std(hessian) == pytest.approx(np.sqrt(14e-6), rel=1e-12)
    assert np.isnan(RefinedEstimator._position_std(None))
    assert RefinedEstimator._position_std(np.zeros((31, 31))) == np.inf


def test_the_size_steps_vertex_is_the_parabolas_minimum_within_the_sizes_tried():
    """parabola_vertex: through (0.9, 1.01), (1.0, 1.0), (1.1, 1.03) (y = 1 + 2 (x - 0.975)^2 + ... fitted
    exactly) the minimum of the parabola; a vertex outside the three clipped to them; three points that do not
    curve upward give the best of them."""
    from maghand.classical.refined import parabola_vertex

    x = np.array([0.9, 1.0, 1.1])
    a, b, _ = np.polyfit(x, [1.01, 1.0, 1.03], 2)
    assert parabola_vertex(x, np.array([1.01, 1.0, 1.03])) == pytest.approx(-b / (2 * a), rel=1e-12)
    assert parabola_vertex(x, np.array([3.0, 2.0, 1.5])) == pytest.approx(1.1)  # the minimum beyond 1.1: clipped
    assert parabola_vertex(x, np.array([-2.5, -1.0, -2.0])) == pytest.approx(0.9)  # concave: the lowest point


def test_every_hypothesis_keeps_the_fingertip_mounting_of_the_model_it_was_given():
    """The side and size hypotheses and a known hand are built with the given model's fingertip mounting."""
    model = ForwardModel(hand=HandModel(fingertip_mounting="along"))
    for est in (refined_estimator(model, None), refined_estimator(model, "left", 1.05)):
        estimators = est.hypotheses.values() if isinstance(est, HandSelectingEstimator) else [est]
        assert {e.model.hand.fingertip_mounting for e in estimators} == {"along"}


def test_an_offline_session_reports_each_frames_start_gains_and_spread():
    """refine_session's record of a short session fitted from the exact poses: the first frame's pose is the
    network's one-frame fit (no track yet: ``network_start``), the next ones the track's own (the network's start
    is tried only on every network_every-th frame while tracking holds); marker gains ones per frame without free
    gains; a finite positive palm std; with no lag ``pose`` is ``live_pose``."""
    from maghand.classical.refined import refine_session

    sim, rec = session(frames=4, seed=8, protocol="paper")
    est = RefinedEstimator(ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])))
    out = refine_session(est, rec.voltages, rec.pose_true)
    assert out["network_start"].dtype == bool and out["network_start"].tolist() == [True, False, False, False]
    np.testing.assert_array_equal(out["marker_gains"], np.ones((4, 7)))
    assert out["residual"].shape == (4,) and np.all((out["position_std_m"] > 0) & (out["position_std_m"] < 0.01))
    np.testing.assert_array_equal(out["pose"], out["live_pose"])
