"""The classical route's second step and the direct fit (maghand.classical.ik: HandIK, DirectFit, the baselines
of reproduce/compare.py) in their parts: the start and the search box, the warm start and the finger prior's
centre, the marker weights from their covariances, the direct fit's chi-square in closed form and its schedule
(the two-step restart on the first frame and after a poor fit, the better of the two kept) with stand-in fits."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from maghand.classical import ik as ik_module
from maghand.classical.ik import DirectFit, HandIK, default_start
from maghand.classical.inverse import MarkerFit
from maghand.classical.posefit import pose_to_params
from maghand.forward import ForwardModel, HandModel
from maghand.pose import FINGER_SLICE, PARAM_FINGER_SLICE
from maghand.sim.motion import OPEN_HAND_DEG


@pytest.mark.parametrize("hand", [HandModel("right"), HandModel("left").scaled(0.9)])
def test_the_default_start_is_the_open_hand_flat_above_the_array(hand):
    start = default_start(hand)
    assert start.shape == (32,)
    np.testing.assert_array_equal(start[:3], [0.0, -0.03, 0.12])  # 12 cm up, 3 cm toward -y of the centre
    np.testing.assert_array_equal(start[3:7], [0.0, 0.0, 0.0, 1.0])  # no rotation (x, y, z, w)
    np.testing.assert_array_equal(start[FINGER_SLICE], hand.clip_to_limits(OPEN_HAND_DEG))
    lo, hi = hand.joint_limits_deg.T
    assert np.all(lo <= start[FINGER_SLICE]) and np.all(start[FINGER_SLICE] <= hi)


def test_a_fit_starts_where_told_and_searches_the_working_box():
    hand = HandModel("left")
    given = default_start(hand)
    given[0] = 0.05
    fit = HandIK(hand, start=given)
    given[0] = 9.0
    assert fit.hand is hand and fit.start[0] == 0.05 and fit.previous[0] == 0.05
    assert HandIK(hand).start[0] == 0.0 and HandIK().hand.side == "right"
    lo, hi = hand.joint_limits_deg.T
    np.testing.assert_array_equal(fit.lower, np.r_[-0.5, -0.5, 0.0, -np.pi, -np.pi, -np.pi, lo])
    np.testing.assert_array_equal(fit.upper, np.r_[0.5, 0.5, 0.5, np.pi, np.pi, np.pi, hi])


def test_reset_returns_to_the_start_or_to_a_given_pose_copied():
    fit = HandIK()
    fit.previous = np.zeros(32)
    fit.reset()
    np.testing.assert_array_equal(fit.previous, fit.start)
    assert fit.previous is not fit.start
    other = default_start(fit.hand)
    other[1] = 0.02
    fit.reset(other)
    other[1] = 5.0
    assert fit.previous[1] == 0.02


def test_the_finger_prior_holds_what_the_data_do_not_see_at_the_previous_frames_angles():
    """Data that see the palm only (its position pulled to (0.01, 0, 0.1)): the fingers stay at the previous
    frame's angles (the prior's centre), the palm goes where the data say, and the next fit starts from it."""
    fit = HandIK()
    previous = default_start(fit.hand)
    previous[FINGER_SLICE] = fit.hand.clip_to_limits(previous[FINGER_SLICE] + 7.0)
    fit.reset(previous)

    def palm_only(poses):
        return (poses[:, :3] - [0.01, 0.0, 0.1]) / 1e-3

    pose = fit._solve(palm_only)
    np.testing.assert_allclose(pose[FINGER_SLICE], previous[FINGER_SLICE], atol=1e-6)
    np.testing.assert_allclose(pose[:3], [0.01, 0.0, 0.1], atol=1e-7)
    assert fit.previous is pose


@pytest.mark.parametrize("x", [0.7, -0.7])
def test_a_previous_pose_outside_the_box_is_clipped_into_it_before_the_fit(x):
    fit = HandIK()
    previous = default_start(fit.hand)
    previous[0] = x
    fit.reset(previous)
    pose = fit._solve(lambda poses: (poses[:, :3] - [0.0, 0.0, 0.1]) / 1e-3)
    np.testing.assert_allclose(pose[:3], [0.0, 0.0, 0.1], atol=1e-6)


def marker_fit_at(hand: HandModel, pose: np.ndarray, offsets: np.ndarray, converged: np.ndarray) -> MarkerFit:
    kin = hand.forward(pose[None])
    covariance = np.zeros((7, 5, 5))
    covariance[:, [0, 1, 2], [0, 1, 2]] = [1e-8, 4e-8, 9e-8]  # position std sqrt(14e-8 / 3) = 2.16e-4 m
    covariance[:, 3, 3], covariance[:, 4, 4] = 4e-6, 16e-6  # axis std sqrt(10e-6) = 3.16e-3 rad
    return MarkerFit(kin["marker_positions"][0] + offsets, kin["marker_axes"][0], np.ones(7), converged, covariance)


def test_the_ik_weighs_each_marker_by_its_fits_uncertainty_and_ignores_unconverged_ones():
    """The residual the IK minimises, at the pose the markers were placed from: each converged marker's position
    offset over the RMS of its three position standard deviations, its axis residual over the RMS of the two
    tangent angles' (zero here), and nothing at all from an unconverged marker however far off."""
    hand = HandModel()
    pose = default_start(hand)
    offsets = np.zeros((7, 3))
    offsets[1] = [3e-4, 0.0, 0.0]
    offsets[4] = [0.05, 0.05, 0.05]
    converged = np.ones(7, bool)
    converged[4] = False
    fit = HandIK(hand)
    captured = {}
    fit._solve = lambda residuals: captured.update(residuals=residuals)
    fit.fit(marker_fit_at(hand, pose, offsets, converged))
    rows = captured["residuals"](pose[None])[0]
    position, axis = rows[:21].reshape(7, 3), rows[21:].reshape(7, 3)
    np.testing.assert_allclose(position[1], [-3e-4 / np.sqrt(14e-8 / 3), 0.0, 0.0], rtol=1e-6)  # model - measured
    assert not np.any(position[4]) and np.abs(np.delete(position, 1, axis=0)).max() < 1e-9
    assert np.abs(axis).max() < 1e-9
    axes_off = marker_fit_at(hand, pose, np.zeros((7, 3)), np.ones(7, bool))
    axes_off.axes[2] = np.roll(axes_off.axes[2], 1)  # marker 2's axis measured elsewhere
    fit.fit(axes_off)
    rows = captured["residuals"](pose[None])[0]
    kin_axis = hand.forward(pose[None])["marker_axes"][0][2]
    np.testing.assert_allclose(rows[21 + 6 : 21 + 9], np.cross(kin_axis, axes_off.axes[2]) / np.sqrt(10e-6), rtol=1e-6)


def test_the_ik_floors_a_markers_tiny_uncertainty():
    hand = HandModel()
    pose = default_start(hand)
    offsets = np.zeros((7, 3))
    offsets[0] = [1e-5, 0.0, 0.0]
    fitted = marker_fit_at(hand, pose, offsets, np.ones(7, bool))
    fitted.covariance[:] = 1e-20
    fit = HandIK(hand, floor_position_std_m=2e-4, floor_axis_std_rad=1e-3)
    captured = {}
    fit._solve = lambda residuals: captured.setdefault("residuals", residuals)
    fit.fit(fitted)
    assert captured["residuals"](pose[None])[0][0] == pytest.approx(-1e-5 / 2e-4, rel=1e-6)


def test_a_session_of_marker_fits_is_fitted_in_order_from_the_start():
    fit = HandIK()
    fit.previous = np.zeros(32)
    seen = []
    fit.fit = lambda markers: seen.append((markers, fit.previous.copy())) or np.full(32, markers)
    out = fit.fit_session([1, 2, 3])
    assert [m for m, _ in seen] == [1, 2, 3] and out.shape == (3, 32)
    np.testing.assert_array_equal(seen[0][1], fit.start)


def test_the_direct_fits_residuals_and_chi_square_in_closed_form():
    """Voltages the model's at a pose plus 2 noise sigmas on every channel: residuals of -2 everywhere, and a
    reduced chi-square of 4 x 224 / (224 - 31)."""
    model = ForwardModel()
    fit = DirectFit(model)
    assert fit.forward is model and fit.hand is model.hand and fit.sigma.shape == (224,)
    assert np.all(fit.sigma == model.noise_v) and fit.chi2_limit == 4.0 and fit.restarts == 0
    pose = default_start(model.hand)
    volts = model.voltages(pose[None])[0] + 2.0 * model.noise_v
    residuals = fit._residuals(volts)
    np.testing.assert_allclose(residuals(pose[None]), -2.0, rtol=1e-6)
    assert fit._chi2(pose, residuals) == pytest.approx(4.0 * 224 / 193, rel=1e-6)


def schedule(chi2_of_solves, monkeypatch, chi2_limit=4.0):
    """A DirectFit whose solves return poses numbered 1, 2, ... of the given chi-squares, and whose restarts are
    recorded; returns it and the log."""
    fit = DirectFit(ForwardModel(), chi2_limit=chi2_limit)
    log: list = []
    chi2 = dict(enumerate(chi2_of_solves, start=1))

    def solve(residuals):
        assert callable(residuals)  # the frame's residuals, on every solve
        k = sum(1 for entry in log if entry == "solve") + 1
        log.append("solve")
        fit.previous = np.full(32, float(k))
        return np.full(32, float(k))

    def restart(volts):
        assert volts is FRAME  # the frame itself goes to the two-step route
        log.append("restart")

    def chi2_of(pose, residuals):
        assert callable(residuals)
        return chi2[int(pose[0])]

    monkeypatch.setattr(fit, "_solve", solve)
    monkeypatch.setattr(fit, "_restart_from_two_step", restart)
    monkeypatch.setattr(fit, "_chi2", chi2_of)
    return fit, log


FRAME = np.zeros((7, 32))


def test_a_good_warm_fit_is_kept_without_a_restart(monkeypatch):
    fit, log = schedule([4.0], monkeypatch)  # at the limit: not poor
    assert fit.fit(FRAME)[0] == 1 and log == ["solve"]


@pytest.mark.parametrize(("retry_chi2", "kept"), [(2.0, 2), (6.0, 1), (5.0, 1)])
def test_a_poor_warm_fit_restarts_from_the_two_step_route_and_keeps_the_better(monkeypatch, retry_chi2, kept):
    fit, log = schedule([5.0, retry_chi2], monkeypatch)
    pose = fit.fit(FRAME)
    assert log == ["solve", "restart", "solve"] and pose[0] == kept and fit.previous[0] == kept


def test_a_fit_told_to_restart_starts_from_the_two_step_route_and_is_kept_however_poor(monkeypatch):
    fit, log = schedule([50.0], monkeypatch)
    assert fit.fit(FRAME, restart=True)[0] == 1 and log == ["restart", "solve"]


def test_a_session_restarts_on_its_first_frame_only_without_a_start(monkeypatch):
    fit = DirectFit(ForwardModel())
    told: list = []
    monkeypatch.setattr(
        fit, "fit", lambda volts, restart=False: told.append((float(volts[0, 0]), restart)) or np.zeros(32)
    )
    fit.restarts = 5
    frames = np.arange(3.0)[:, None, None] * np.ones((3, 7, 32))
    fit.fit_session(frames)
    assert told == [(0.0, True), (1.0, False), (2.0, False)] and fit.restarts == 0
    start = default_start(fit.hand)
    start[2] = 0.1
    told.clear()
    fit.fit_session(frames, start=start)
    assert told == [(0.0, False), (1.0, False), (2.0, False)] and fit.previous[2] == 0.1


def test_the_restart_fits_the_markers_then_the_hand_from_the_previous_pose_once_built(monkeypatch):
    made = []

    class Inverse:
        def __init__(self, forward):
            self.forward, self.resets, self.fitted = forward, 0, []
            made.append(self)

        def reset(self):
            self.resets += 1

        def fit(self, volts):
            self.fitted.append(volts)
            return "markers"

    class IK:
        def __init__(self, hand, prior_deg):
            self.hand, self.prior_deg, self.starts = hand, prior_deg, []
            made.append(self)

        def reset(self, start):
            self.starts.append(start)

        def fit(self, markers):
            return SimpleNamespace(markers=markers)

    monkeypatch.setattr(ik_module, "MarkerInverse", Inverse)
    monkeypatch.setattr(ik_module, "HandIK", IK)
    model = ForwardModel()
    fit = DirectFit(model, prior_deg=12.0)
    before = fit.previous
    fit._restart_from_two_step("volts 1")
    fit._restart_from_two_step("volts 2")
    inverse, hand_ik = made
    assert len(made) == 2 and inverse.forward is model and hand_ik.hand is model.hand and hand_ik.prior_deg == 12.0
    assert inverse.resets == 2 and inverse.fitted == ["volts 1", "volts 2"]
    assert hand_ik.starts[0] is before and fit.previous.markers == "markers" and fit.restarts == 2


def test_a_direct_fit_recovers_a_noise_free_pose_from_a_nearby_start():
    model = ForwardModel()
    truth = default_start(model.hand)
    truth[:3] = [0.01, -0.02, 0.1]
    start = truth.copy()
    start[:3] += 2e-3
    start[FINGER_SLICE] = model.hand.clip_to_limits(start[FINGER_SLICE] + 3.0)
    fit = DirectFit(model, start=start)
    np.testing.assert_array_equal(fit.start, start)
    pose = fit.fit(model.voltages(truth[None])[0])
    np.testing.assert_allclose(pose[:3], truth[:3], atol=2e-5)
    assert fit.restarts == 0
    params, _ = pose_to_params(pose)
    assert np.abs(params[PARAM_FINGER_SLICE] - pose_to_params(truth)[0][PARAM_FINGER_SLICE]).max() < 2.0
