"""The classical route and the bound: marker inverse, hand IK, CRLB, Jacobians."""

import numpy as np
import pytest

from maghand.classical.crlb import bounded_covariance, hand_bound, marker_bound, marker_fisher
from maghand.classical.ik import HandIK
from maghand.classical.inverse import MarkerFit, MarkerInverse, MarkerModel, tangent_basis
from maghand.sim.simulator import Simulator, SimulatorConfig


@pytest.fixture(scope="module")
def sim():
    return Simulator()


@pytest.fixture(scope="module")
def session(sim):
    return sim.session("paper", 30, seed=8)


def test_marker_inverse_recovers_noise_free_poses_from_a_global_start(sim, session):
    positions, axes = sim.marker_poses(session.pose_true)
    clean = sim.voltages(session.pose_true, noise=False)
    inverse = MarkerInverse(sim)
    for frame in (0, 17):
        inverse.reset()  # no warm start: the coarse global search must find every marker
        fit = inverse.fit(clean[frame])
        assert np.linalg.norm(fit.positions - positions[frame], axis=1).max() < 1e-5  # 0.01 mm
        cosine = np.abs(np.sum(fit.axes * axes[frame], axis=1)).clip(0, 1)
        assert np.degrees(np.arccos(cosine)).max() < 0.01
        assert np.all(fit.axes[:, 2] >= 0) and fit.converged.all()


def test_jacobian_agrees_with_finite_differences(sim):
    model = MarkerModel(sim)
    rng = np.random.default_rng(0)
    p = np.array([[0.02, -0.03, 0.08], [-0.05, 0.04, 0.12]])
    n = rng.normal(size=(2, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    markers = np.array([1, 5])
    jac = model.jacobian(markers, p, n)
    u, w = tangent_basis(n)
    h = 1e-7
    for col in range(5):
        dp, dn = np.zeros_like(p), np.zeros_like(n)
        if col < 3:
            dp[:, col] = 1e-5
        else:
            dn = (u if col == 3 else w) * h
        plus = model.voltages(markers, p + dp, (n + dn) / np.linalg.norm(n + dn, axis=1, keepdims=True))
        minus = model.voltages(markers, p - dp, (n - dn) / np.linalg.norm(n - dn, axis=1, keepdims=True))
        numeric = (plus - minus) / (2 * (1e-5 if col < 3 else h))
        np.testing.assert_allclose(jac[..., col], numeric, rtol=1e-4, atol=1e-6 * np.abs(numeric).max())


def test_crlb_matches_an_efficient_estimator(sim):
    marker = 3
    truth_p = np.array([0.01, -0.02, 0.07])
    truth_n = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    clean = MarkerModel(sim).voltages(np.array([marker]), truth_p[None], truth_n[None])[0]
    rng = np.random.default_rng(1)
    inverse = MarkerInverse(sim)
    estimates = []
    for _ in range(300):
        noisy = np.zeros((7, 32))
        noisy[marker] = clean + sim.noise_std[marker] * rng.standard_normal(32)
        p, _, _ = inverse.fit_from(noisy, truth_p[None], truth_n[None], np.array([marker]))
        estimates.append(p[0])
    empirical = np.sqrt(np.trace(np.cov(np.array(estimates).T)))
    bound, _ = marker_bound(truth_p, truth_n, marker)
    assert abs(empirical / bound - 1) < 0.2


def test_bound_scales_with_noise_and_grows_with_height(sim):
    near, _ = marker_bound((0, 0, 0.05), (0, 0, 1))
    far, _ = marker_bound((0, 0, 0.15), (0, 0, 1))
    assert far > 10 * near
    noisier = Simulator(SimulatorConfig(snr_db=34.0))  # noise x 2
    doubled, axis_doubled = marker_bound((0, 0, 0.1), (0, 0, 1), model=noisier)
    base, axis_base = marker_bound((0, 0, 0.1), (0, 0, 1))
    assert doubled / base == pytest.approx(10 ** (6 / 20), rel=1e-6)
    assert axis_doubled / axis_base == pytest.approx(10 ** (6 / 20), rel=1e-6)


def test_bounded_covariance_marks_unobservable_parameters():
    fisher = np.diag([4.0, 1.0, 0.0])
    fisher[1, 2] = fisher[2, 1] = 0.0
    cov = bounded_covariance(fisher)
    assert cov[0, 0] == pytest.approx(0.25) and cov[1, 1] == pytest.approx(1.0) and np.isinf(cov[2, 2])
    F = marker_fisher((0, 0, 0.1), (0, 0, 1))[0]
    inverse = np.linalg.inv(F)
    np.testing.assert_allclose(bounded_covariance(F), inverse, rtol=1e-6, atol=1e-9 * np.abs(inverse).max())


def test_hand_bound_is_finite_for_the_palm(sim, session):
    b = hand_bound(session.pose_true[5], sim)
    assert 0 < b["palm_position_m"] < 0.02 and 0 < b["palm_rotation_deg"] < 30
    assert b["finger_angle_deg"].shape == (25,)


def test_ik_recovers_a_known_pose_from_exact_marker_poses(sim, session):
    truth = session.pose_true[3]
    positions, axes = sim.marker_poses(truth[None])
    exact = MarkerFit(positions[0], axes[0], np.zeros(7), np.ones(7, bool), np.tile(np.eye(5) * 1e-12, (7, 1, 1)))
    start = truth.copy()
    start[:3] += (0.004, -0.003, 0.005)
    start[7:] = sim.hand.clip_to_limits(start[7:] + 4.0)
    ik = HandIK(sim.hand, start=start)
    estimate = ik.fit(exact)
    kin = sim.hand.forward(estimate[None])
    assert np.linalg.norm(kin["marker_positions"][0] - positions[0], axis=1).max() < 2e-5
    assert np.linalg.norm(estimate[:3] - truth[:3]) < 2e-5
    flexions = [k for k in range(25) if k % 5 in (0, 3, 4)]
    assert np.abs(estimate[7:][flexions] - truth[7:][flexions]).max() < 0.1


def test_central_jacobian_alone_is_exact_for_a_linear_map_and_a_quadratic():
    """The helper by itself, on maps whose derivative is known in closed form (central differences are exact for
    polynomials up to degree 2), with steps that differ per parameter and outputs that all differ."""
    from maghand.classical.posefit import central_jacobian

    rng = np.random.default_rng(4)
    a = rng.normal(size=(5, 3))
    b = rng.normal(size=5)
    x = np.array([0.3, -1.2, 2.0])
    steps = np.array([1e-3, 5e-2, 0.3])
    np.testing.assert_allclose(central_jacobian(lambda p: p @ a.T + b, x, steps), a, rtol=1e-10)
    q = rng.normal(size=(3, 3))
    quadratic = lambda p: np.stack([np.einsum("ki,ij,kj->k", p, q, p), p[:, 0] * p[:, 2]], axis=1)  # noqa: E731
    expected = np.stack([(q + q.T) @ x, [x[2], 0.0, x[0]]])
    np.testing.assert_allclose(central_jacobian(quadratic, x, steps), expected, rtol=1e-9, atol=1e-12)
