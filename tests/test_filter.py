"""The refined estimator's tracking filter (maghand.classical.filter, ``motion="filter"``) against independent
computations: the closed-form Kalman filter on a linear-Gaussian problem, the Cramer-Rao window bound on a static
hand, and a constant-velocity motion tracked without lag."""

import numpy as np
import pytest

from maghand.classical import filter as track
from maghand.classical.crlb import hand_fishers, window_covariances
from maghand.classical.lm import fit_problem, move_pose, normal_equations, pose_difference
from maghand.classical.filter import UNBOUNDED
from maghand.classical.refined import RefinedEstimator
from maghand.forward import ForwardModel
from maghand.pose import N_PARAMS
from maghand.sim.simulator import Simulator, SimulatorConfig

N = N_PARAMS


def random_spd(rng, n, scale=1.0):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T / n + np.eye(n))


ORIGIN = np.r_[np.zeros(6), 1, np.zeros(25)]  # the pose whose parameters are all zero


def linear_gaussian_track(frames: int = 4):
    """A linear-Gaussian problem: the pose measured directly (z = pose + noise of information R^-1), filtered by
    maghand.classical.filter (the fit's optimum and Hessian written in closed form) and by the textbook Kalman
    filter x = x_p + K (z - H x_p), P = (I - K H) P_p, H = [I 0]. The rotation block is kept apart (at zero) so
    that the manifold's composition is exactly linear. Returns the filter's posteriors and predictions, and the
    textbook's filtered and predicted (mean, covariance) per frame."""
    rng = np.random.default_rng(0)
    keep = np.r_[0:3, 6:N]  # the parameters that move; the rotation's 3 stay at zero, uncorrelated
    state_keep = np.r_[keep, N + keep]
    cov = np.zeros((2 * N, 2 * N))
    cov[np.ix_(state_keep, state_keep)] = random_spd(rng, len(state_keep), 0.1)
    cov[np.r_[3:6, N + 3 : N + 6], np.r_[3:6, N + 3 : N + 6]] = 0.1
    velocity = np.zeros(N)
    velocity[keep] = rng.normal(0, 0.1, len(keep))
    pose = np.r_[rng.normal(0, 1, 3), 0, 0, 0, 1, rng.normal(0, 1, 25)]
    state = track.TrackState(pose, velocity, cov)
    noise = track.process_noise(np.full(N, 0.01))
    x, p = np.r_[pose_difference(pose, ORIGIN), velocity], cov.copy()
    f = track.transition()
    h = np.hstack([np.eye(N), np.zeros((N, N))])
    posteriors, predictions, filtered, predicted = [state], [None], [(x, p)], [None]
    for _ in range(frames - 1):
        measurement_info = np.zeros((N, N))
        measurement_info[np.ix_(keep, keep)] = random_spd(rng, len(keep), 5.0)
        measurement_info[3:6, 3:6] = 5 * np.eye(3)
        z = np.zeros(N)
        z[keep] = rng.normal(0, 1, len(keep))
        prediction = track.predict(state, noise)
        information = track.symmetric_inverse(prediction.covariance[:N, :N])
        hessian = information + measurement_info
        fitted = np.linalg.solve(hessian, information @ pose_difference(prediction.pose, ORIGIN) + measurement_info @ z)
        state = track.update(prediction, information, move_pose(ORIGIN, fitted, -UNBOUNDED, UNBOUNDED), hessian)
        posteriors.append(state)
        predictions.append(prediction)
        x, p = f @ x, f @ p @ f.T + noise
        predicted.append((x, p))
        gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + np.linalg.inv(measurement_info))
        x, p = x + gain @ (z - h @ x), (np.eye(2 * N) - gain @ h) @ p
        filtered.append((x, p))
    return posteriors, predictions, filtered, predicted


def test_predict_and_update_are_the_closed_form_kalman_filter_on_a_linear_gaussian_problem():
    posteriors, _, filtered, _ = linear_gaussian_track()
    for state, (x, p) in zip(posteriors, filtered):
        np.testing.assert_allclose(pose_difference(state.pose, ORIGIN), x[:N], atol=1e-9)
        np.testing.assert_allclose(state.velocity, x[N:], atol=1e-9)
        np.testing.assert_allclose(state.covariance, p, atol=1e-9, rtol=1e-7)


def textbook_rts(filtered, predicted, end: int, k: int) -> np.ndarray:
    """The Rauch-Tung-Striebel smoothed mean at frame k from the frames up to ``end``."""
    f = track.transition()
    x = filtered[end][0]
    for j in range(end - 1, k - 1, -1):
        xf, pf = filtered[j]
        xp, pp = predicted[j + 1]
        x = xf + pf @ f.T @ np.linalg.inv(pp) @ (x - xp)
    return x


def test_the_fixed_lag_smoother_is_the_textbook_rts_over_the_frames_within_the_lag():
    posteriors, predictions, filtered, predicted = linear_gaussian_track(6)
    for lag in (1, 3, 5):
        smoothed = track.smooth(posteriors, predictions, lag)
        for k in range(6):
            expected = textbook_rts(filtered, predicted, min(k + lag, 5), k)
            np.testing.assert_allclose(pose_difference(smoothed[k], ORIGIN), expected[:N], atol=1e-9)
    np.testing.assert_array_equal(track.smooth(posteriors, predictions, 0), [s.pose for s in posteriors])
    # a link broken (a restart at frame 3, or a prediction from another track): frames before it stop there
    broken = list(predictions)
    broken[3] = None
    other = list(predictions)
    other[3] = track.predict(posteriors[1], track.process_noise(np.full(N, 0.01)))
    for links in (broken, other):
        smoothed = track.smooth(posteriors, links, 3)
        np.testing.assert_allclose(
            pose_difference(smoothed[1], ORIGIN), textbook_rts(filtered, predicted, 2, 1)[:N], atol=1e-9
        )
        np.testing.assert_allclose(smoothed[2], posteriors[2].pose, atol=1e-12)


def test_pose_difference_inverts_the_step_and_the_full_prior_pulls_by_its_information():
    rng = np.random.default_rng(1)
    sim = Simulator(SimulatorConfig())
    pose = sim.session("free", 1, seed=3).pose_true[0]
    for _ in range(5):
        step = rng.normal(0, [0.01] * 3 + [0.5] * 3 + [5.0] * 25)
        moved = move_pose(pose, step, -UNBOUNDED, UNBOUNDED)
        np.testing.assert_allclose(pose_difference(moved, pose), step, atol=1e-9)
    # on noise-free voltages of the pose the data add nothing: the gradient is the priors', L d for the full one
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    data = model.voltages(pose)[0]
    information = random_spd(rng, N)
    mean = move_pose(pose, -step, -UNBOUNDED, UNBOUNDED)
    lo, hi = -np.full(N, np.inf), np.full(N, np.inf)
    with_prior = fit_problem(model, data, pose[7:], lo, hi, 30.0, False, 0.1, 1, 0, 1, 1, mean, information)
    cost, chi2, hessian, gradient = normal_equations(pose, with_prior)
    d = pose_difference(pose, mean)
    assert chi2 == pytest.approx(0, abs=1e-9) and cost == pytest.approx(d @ information @ d, rel=1e-9)
    np.testing.assert_allclose(gradient, information @ d, rtol=1e-7, atol=1e-9)
    _, _, plain, _ = normal_equations(pose, fit_problem(model, data, pose[7:], lo, hi, 30.0, False, 0.1, 1, 0, 1, 1))
    np.testing.assert_allclose(hessian - plain, information, rtol=1e-9, atol=1e-9 * np.abs(plain).max())


def test_on_a_static_hand_the_posterior_std_shrinks_to_the_window_bound():
    """Noise-free frames of one pose, process noise negligible: after n frames the palm position std is the
    constant-velocity window bound over n frames (the finger prior counted in each frame's information), about
    2 / sqrt(n) of one frame's."""
    sim = Simulator(SimulatorConfig())
    pose = sim.session("paper", 1, seed=2).pose_true[0]
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    est = RefinedEstimator(model, acceleration_scale=1e-6)
    volts = model.voltages(pose)[0]
    stds = [est.step(volts, pose).position_std_m for _ in range(12)]
    fisher = hand_fishers(pose[None], model)[0] + np.diag(np.r_[np.zeros(6), np.full(25, 1 / 30.0**2)])
    for n in (1, 6, 12):
        bound = window_covariances(np.repeat(fisher[None], n, axis=0), window=n)[-1]
        assert stds[n - 1] == pytest.approx(np.sqrt(np.trace(bound[:3, :3])), rel=0.03)
    assert stds[11] < 0.7 * stds[0]
    # a large process noise forgets the frames before: the std stays near one frame's
    forgetful = RefinedEstimator(model, acceleration_scale=1e3)
    assert [forgetful.step(volts, pose).position_std_m for _ in range(12)][-1] > 0.9 * stds[0]


@pytest.mark.parametrize("motion", ["filter", "frame"])
def test_a_constant_velocity_motion_is_tracked_without_lag_and_its_std_is_the_error_scale(motion):
    """The palm sweeping at 2 mm a frame: the filter's errors have no bias along the motion (a lagging track
    would trail it by a fraction of the speed), the residual is the noise floor and the error over the reported
    std is of order one, on both motion models."""
    sim = Simulator(SimulatorConfig())
    base = sim.session("paper", 1, seed=4).pose_true[0]
    frames = 40
    truth = np.repeat(base[None], frames, axis=0)
    truth[:, 0] += 0.002 * np.arange(frames) - 0.04
    volts = sim.voltages(truth, rng=np.random.default_rng(5))
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    est = RefinedEstimator(model, motion=motion)
    out = [est.step(v, truth[0] if k == 0 else None) for k, v in enumerate(volts)]
    error = np.array([f.pose[:3] for f in out])[10:] - truth[10:, :3]
    std = np.array([f.position_std_m for f in out])[10:]
    # the errors of a filter are correlated frame to frame: the mean's standard error from the effective sample
    # size of a lag-1 autoregression, n (1 - rho) / (1 + rho)
    rho = max(float(np.corrcoef(error[:-1, 0], error[1:, 0])[0, 1]), 0.0)
    effective = len(error) * (1 - rho) / (1 + rho)
    assert abs(np.mean(error[:, 0])) < 3 * np.std(error[:, 0]) / np.sqrt(effective) + 1e-5
    assert 0.8 < np.median([f.residual for f in out]) < 1.3
    assert 0.4 < np.median(np.linalg.norm(error, axis=1) / std) < 1.6


def jumping_session(jump_m: float):
    """30 frames: the palm moving 3 mm a frame, stopping dead at frame 15, jumping ``jump_m`` at frame 25."""
    sim = Simulator(SimulatorConfig())
    truth = np.repeat(sim.session("paper", 1, seed=6).pose_true[0][None], 30, axis=0)
    truth[:, 1] += 0.003 * np.minimum(np.arange(30), 14)
    truth[25:, 0] += jump_m
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    return model, truth, sim.voltages(truth, rng=np.random.default_rng(7))


def test_a_manoeuvre_is_followed_by_the_inflated_prediction():
    """A hand that stops dead, then jumps 3 cm: the prediction's prior cost flags the manoeuvre, the frame is
    fitted again with the covariance inflated and the track follows at the noise floor (from its own prediction;
    the frame after, whose prediction carries the jump's velocity on, may restart from the network's fit)."""
    model, truth, volts = jumping_session(0.03)
    est = RefinedEstimator(model)
    out = [est.step(v, p) for v, p in zip(volts, truth)]
    error = np.linalg.norm(np.array([f.pose[:3] for f in out]) - truth[:, :3], axis=1)
    std = np.array([f.position_std_m for f in out])
    assert all(f.start == "previous" for f in out[1:26]) and out[25].iterations > est.max_iterations  # fitted twice
    assert np.all(error[16:] < 3 * std[16:]) and max(f.residual for f in out) < 1.5


def test_a_track_thrown_off_restarts_from_the_networks_one_frame_fit():
    """A jump the prediction cannot reach in its calls (5 cm, 4 calls of 5 mm a fit): the network's one-frame fit
    explains the frame and the track restarts from it."""
    model, truth, volts = jumping_session(0.05)
    est = RefinedEstimator(model, max_iterations=4)
    out = [est.step(v, p) for v, p in zip(volts, truth)]
    error = np.linalg.norm(np.array([f.pose[:3] for f in out]) - truth[:, :3], axis=1)
    assert out[25].start == "network" and all(f.start == "previous" for f in out[26:])
    assert np.all(error[25:] < 3 * np.array([f.position_std_m for f in out[25:]]))


def test_the_motion_settings_are_checked():
    model = ForwardModel()
    with pytest.raises(ValueError, match="unknown motion 'smooth'"):
        RefinedEstimator(model, motion="smooth")
    with pytest.raises(ValueError, match="acceleration_scale must be > 0"):
        RefinedEstimator(model, acceleration_scale=0.0)
    assert RefinedEstimator(model).motion == "filter"
    # the convergence tolerance follows the motion model unless given
    assert RefinedEstimator(model).tolerance == 0.1 and RefinedEstimator(model, motion="frame").tolerance == 0.5
    assert (
        RefinedEstimator(model, tolerance=0.3).tolerance
        == RefinedEstimator(model, motion="frame", tolerance=0.3).tolerance
    )


@pytest.mark.parametrize("motion", ["filter", "frame"])
def test_an_offline_session_with_lag_is_smoothed_by_the_motions_own_smoother(motion):
    """refine_session with a lag: the filter's poses through its RTS smoother, the per-frame fits' through the
    Savitzky-Golay window (maghand.classical.smoothing); both closer to the truth than the live poses, which
    come back as ``live_pose``."""
    from maghand.classical.refined import smooth_poses

    sim = Simulator(SimulatorConfig())
    rec = sim.session("paper", 30, seed=8)
    est = RefinedEstimator(ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])), motion=motion)
    out = est.fit_session(rec.voltages, rec.pose_true, lag=3)
    live = est.fit_session(rec.voltages, rec.pose_true)["pose"]
    np.testing.assert_allclose(out["live_pose"], live, atol=1e-12)
    if motion == "frame":
        np.testing.assert_allclose(out["pose"], smooth_poses(live, 3), atol=1e-12)
    else:
        assert not np.allclose(out["pose"], smooth_poses(live, 3), atol=1e-6)
    palm = [np.median(np.linalg.norm(p[:, :3] - rec.pose_true[:, :3], axis=1)) for p in (live, out["pose"])]
    assert palm[1] < palm[0]


def test_the_adapted_process_noise_shrinks_on_a_slow_hand_and_grows_back_at_a_manoeuvre():
    """``min_noise_scale`` < 1: on a still hand the prior cost ratios stay below 1 and each group's fraction of
    the process noise falls toward its floor (a longer memory: a smaller std than the fixed noise's); the jump
    brings the palm's back up at once. 1 keeps the fixed noise; the default adapts."""
    model, truth, volts = jumping_session(0.03)
    fixed, adaptive = RefinedEstimator(model, min_noise_scale=1.0), RefinedEstimator(model, min_noise_scale=0.1)
    fixed_out = [fixed.step(v, p) for v, p in zip(volts[:15], truth[:15])]
    scales = []
    for v, p in zip(volts, truth):
        frame = adaptive.step(v, p)
        scales.append(adaptive.noise_scale.copy())
        if len(scales) == 15:
            still = frame
    assert np.all(fixed.noise_scale == 1)
    assert RefinedEstimator(model).min_noise_scale == 0.1
    assert np.all(scales[24] >= 0.1) and scales[24][0] < 0.5  # the palm still from frame 15: its noise fell
    assert scales[25][0] > 2 * scales[24][0]  # the jump: the palm's grew back
    assert still.position_std_m < fixed_out[-1].position_std_m
    with pytest.raises(ValueError, match=r"min_noise_scale must be in \(0, 1\]"):
        RefinedEstimator(model, min_noise_scale=0.0)
    with pytest.raises(ValueError, match=r"min_noise_scale must be in \(0, 1\]"):
        RefinedEstimator(model, min_noise_scale=1.5)


def test_a_marginals_prior_cost_ratio_counts_its_own_parameters():
    """prior_cost_ratio with ``n``: the expectation of a marginal is its own n - tr(P^-1 S)."""
    information, posterior = np.eye(3), 0.5 * np.eye(3)
    assert track.prior_cost_ratio(information, posterior, 3.0, 3) == pytest.approx(3.0 / 1.5)
    assert track.prior_cost_ratio(np.eye(N), 0.5 * np.eye(N), N / 2) == pytest.approx(1.0)


def test_the_process_noise_is_the_integral_of_a_white_acceleration_over_one_frame():
    """Q of each parameter against numerical integration of the continuous model: the state (pose, rate) driven
    by white acceleration of density q moves over one frame by the integral over tau of Phi(tau) G G^T Phi(tau)^T q
    (Phi = [[1, tau], [0, 1]], G = [0, 1]^T); and no parameter's noise reaches another's."""
    from scipy.integrate import quad_vec

    density = np.linspace(0.5, 3.0, N)
    got = track.process_noise(density)
    assert got.shape == (2 * N, 2 * N)
    block, _ = quad_vec(lambda tau: np.array([[tau**2, tau], [tau, 1.0]]), 0.0, 1.0)
    for k in (0, 7, N - 1):
        rows = [k, N + k]
        np.testing.assert_allclose(got[np.ix_(rows, rows)], density[k] * block, rtol=1e-12)
    mask = np.ones_like(got, dtype=bool)
    for k in range(N):
        mask[np.ix_([k, N + k], [k, N + k])] = False
    assert not np.any(got[mask])


def test_a_track_starts_at_its_frames_pose_with_its_fits_covariance_and_the_velocity_spread_given():
    """initial_state against its definition: the pose copied (the caller's array untouched), velocity zero, the
    pose block the inverse of the fit's Hessian, the velocity block diagonal with the given standard deviations
    squared, nothing between them."""
    rng = np.random.default_rng(12)
    information = random_spd(rng, N, 4.0)
    velocity_std = np.linspace(0.1, 3.0, N)
    pose = ORIGIN.copy()
    state = track.initial_state(pose, information, velocity_std)
    pose[0] = 9.0
    assert state.pose[0] == 0.0 and not np.any(state.velocity)
    np.testing.assert_allclose(state.covariance[:N, :N] @ information, np.eye(N), atol=1e-10)
    np.testing.assert_allclose(state.covariance[N:, N:], np.diag(velocity_std**2), rtol=1e-15)
    assert not np.any(state.covariance[:N, N:]) and not np.any(state.covariance[N:, :N])


def test_a_singular_matrix_is_inverted_as_its_pseudo_inverse_symmetrised():
    """A Hessian with a direction no frame sees (rank 2 of 3): the Moore-Penrose inverse, symmetric; an invertible
    one: its inverse."""
    columns = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    singular = columns @ columns.T
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(singular)
    out = track.symmetric_inverse(singular)
    np.testing.assert_allclose(out, np.linalg.pinv(singular), atol=1e-12)
    np.testing.assert_array_equal(out, out.T)
    spd = random_spd(np.random.default_rng(3), 5)
    np.testing.assert_allclose(track.symmetric_inverse(spd) @ spd, np.eye(5), atol=1e-12)
