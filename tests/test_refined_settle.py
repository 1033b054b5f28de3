"""Settling a lost track (maghand.classical.refined.RefinedEstimator.settle): the palm to the palm markers, then
each finger to its own marker with the palm held, on a frame's noise-free voltages whose pose is known; the
start brought within the bounds; and the same pose however the work is spread over frames."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.classical.refined import SETTLE_CALLS, RefinedEstimator, finish
from maghand.forward import ForwardModel
from maghand.sim.simulator import Simulator


@pytest.fixture(scope="module")
def frames():
    """Three poses of the free motion, the estimator and each pose's noise-free voltages (M, 32) V."""
    sim = Simulator()
    truth = sim.session("free", 3, seed=3).pose_true
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    return RefinedEstimator(model), truth, model.voltages(truth)


def _palm_off(truth):
    start = truth.copy()
    start[:3] += [0.004, -0.003, 0.003]  # 5.8 mm
    start[3:7] = (Rotation.from_rotvec(np.radians([3.0, -2.0, 2.0])) * Rotation.from_quat(truth[3:7])).as_quat()
    return start


def _rotation_deg(a, b):
    return np.degrees((Rotation.from_quat(a[3:7]).inv() * Rotation.from_quat(b[3:7])).magnitude())


def _marker_costs(estimator, pose, data):
    """Each marker's chi-square (noise units), its gain fitted (as the settling sees it)."""
    residuals, _ = estimator._marker_residuals(pose, data)
    return np.sum(residuals**2, axis=1)


@pytest.mark.parametrize("k", range(3))
def test_a_palm_off_by_6_mm_and_4_degrees_is_brought_to_the_pose_the_fingers_kept(frames, k):
    estimator, truth, volts = frames
    start = _palm_off(truth[k])
    out = estimator.settle(start, volts[k], start[7:], SETTLE_CALLS)
    assert np.linalg.norm(out[:3] - truth[k, :3]) < 1e-5  # 10 um from 5.8 mm
    assert _rotation_deg(out, truth[k]) < 1e-3
    assert np.abs(out[7:] - truth[k, 7:]).max() < 1e-3  # the fingers were right: they stay
    np.testing.assert_allclose(np.linalg.norm(out[3:7]), 1.0, atol=1e-12)


@pytest.mark.parametrize("k", range(3))
def test_fingers_far_off_each_explain_their_marker_again_with_the_palm_held(frames, k):
    """Every angle at 2 % of its range (tens of degrees off): each finger's marker cost falls from hundreds or
    hundreds of thousands to at most 5 % of it or 100 (the grid search, then each finger's own damped steps), and
    the palm, right from the start, is not moved."""
    estimator, truth, volts = frames
    lo, hi = estimator.lower[6:], estimator.upper[6:]
    start = truth[k].copy()
    start[7:] = lo + 0.02 * (hi - lo)
    before = _marker_costs(estimator, start, volts[k])
    out = estimator.settle(start, volts[k], start[7:], SETTLE_CALLS)
    after = _marker_costs(estimator, out, volts[k])
    fingers = estimator.model.hand_arrays.site_finger >= 0
    assert np.all(before[fingers] > 500)
    assert np.all(after[fingers] <= np.maximum(100.0, 0.05 * before[fingers])), (before, after)
    assert np.linalg.norm(out[:3] - truth[k, :3]) < 1e-9 and _rotation_deg(out, truth[k]) < 1e-6


def test_the_exact_pose_is_kept(frames):
    """At the optimum no grid point explains a marker better and no step lowers a cost: nothing moves."""
    estimator, truth, volts = frames
    out = estimator.settle(truth[0], volts[0], truth[0, 7:], SETTLE_CALLS)
    np.testing.assert_allclose(out, truth[0], atol=1e-9)


def test_a_start_beyond_the_bounds_is_brought_within_them(frames):
    estimator, truth, volts = frames
    start = truth[1].copy()
    start[7:] = estimator.upper[6:] + 30.0  # every angle 30 degrees past its upper limit
    start[2] = -0.01  # the palm below the array
    out = estimator.settle(start, volts[1], truth[1, 7:], SETTLE_CALLS)
    assert np.all(out[7:] <= estimator.upper[6:] + 1e-9) and np.all(out[7:] >= estimator.lower[6:] - 1e-9)
    assert out[2] >= 0.0
    assert start[2] == -0.01  # the caller's start is not changed


@pytest.mark.parametrize("allowance", [1, 5, 40])
def test_the_settled_pose_is_the_same_however_its_calls_are_spread(frames, allowance):
    """Driven as work with ``allowance`` forward-model calls a piece (a frame's budget), it yields what it spent
    (never more than allowed) and ends on the pose settle gives at once."""
    estimator, truth, volts = frames
    start = _palm_off(truth[2])
    lo, hi = estimator.lower[6:], estimator.upper[6:]
    start[7:] = lo + 0.3 * (hi - lo)
    at_once = estimator.settle(start, volts[2], start[7:], SETTLE_CALLS)
    work = estimator.settle_work(start, volts[2], start[7:], SETTLE_CALLS)
    assert next(work) == (0, 1)
    spent, pieces = [], 0
    try:
        while True:
            used, need = work.send((allowance, None))
            spent.append(used)
            pieces += 1
            assert used <= allowance and need >= 1
    except StopIteration as stop:
        pose = stop.value[0]
    np.testing.assert_array_equal(pose, at_once)
    assert pieces > 2 * SETTLE_CALLS  # a call a step, each stage, and the search's pieces
    np.testing.assert_array_equal(finish(estimator.settle_work(start, volts[2], start[7:], SETTLE_CALLS)), at_once)


def _finger_cost_gradient(estimator, pose, data, centre, step_deg=1e-4):
    """Central differences (per degree) of the fingers' markers' chi-square plus the finger prior
    sum(((angle - centre) / prior_deg)^2), each marker's gain fitted at every pose: the cost the finger stage
    minimises, computed apart from it."""
    fingers = estimator.model.hand_arrays.site_finger >= 0

    def cost(p):
        return float(np.sum(_marker_costs(estimator, p, data)[fingers]) + np.sum(((p[7:] - centre) / 5.0) ** 2))

    grad = np.empty(25)
    for i in range(25):
        up, down = pose.copy(), pose.copy()
        up[7 + i] += step_deg
        down[7 + i] -= step_deg
        grad[i] = (cost(up) - cost(down)) / (2 * step_deg)
    return grad


def test_the_finger_stage_ends_where_its_cost_with_the_prior_is_stationary(frames):
    """With a prior of 5 degrees pulling 8 degrees away from the frame's angles, the finger stage (given calls
    enough to converge) stops where the gradient of each finger's chi-square plus its prior, by central
    differences, is zero to 1e-3 (noise units squared per degree) where the angles are off their bounds: the prior's centre, sign and weight as the docstring
    states them, not only the data's."""
    sim = Simulator()
    estimator = RefinedEstimator(ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])), prior_deg=5.0)
    _, truth, volts = frames
    pose = truth[0].copy()
    pose[7:] += 3.0
    centre = truth[0, 7:] + 8.0 * np.where(np.arange(25) % 2, 1.0, -1.0)
    free = (pose[7:] > estimator.lower[6:] + 1.0) & (pose[7:] < estimator.upper[6:] - 1.0)
    before = _finger_cost_gradient(estimator, pose, volts[0], centre)[free]
    out = estimator.settle(pose, volts[0], centre, calls=40)
    after = _finger_cost_gradient(estimator, out, volts[0], centre)
    inside = free & (out[7:] > estimator.lower[6:] + 0.5) & (out[7:] < estimator.upper[6:] - 0.5)
    assert inside.sum() >= 15
    # the prior's own pull is 2 * 8 / 5^2 = 0.64 per degree: a stage that ignored it, or pulled the other way,
    # stops with a gradient of that order; converged, it is a thousandth of it or less
    assert np.abs(before).max() > 100.0
    assert np.abs(after[inside]).max() < 1e-3, after[inside]
    assert np.abs(out[7:] - pose[7:]).max() > 1.0  # the prior moved the angles: the test sees it


@pytest.mark.parametrize("allowance", [1, 7])
def test_the_work_reports_every_forward_call_it_makes_and_needs_one_call_a_piece(frames, monkeypatch, allowance):
    """The calls yielded (and the last piece's, returned) add up to the forward model's calls (a Jacobian one,
    the search's voltages one per pose), each piece asks for one call at least, and never more than allowed."""
    estimator, truth, volts = frames
    start = _palm_off(truth[1])
    start[7:] = estimator.lower[6:] + 0.3 * (estimator.upper[6:] - estimator.lower[6:])
    calls = []
    jacobian, voltages = ForwardModel.jacobian, ForwardModel.voltages
    monkeypatch.setattr(ForwardModel, "jacobian", lambda self, p: calls.append(1) or jacobian(self, p))
    monkeypatch.setattr(
        ForwardModel, "voltages", lambda self, p: calls.append(len(np.atleast_2d(p))) or voltages(self, p)
    )
    work = estimator.settle_work(start, volts[1], start[7:], SETTLE_CALLS)
    assert next(work) == (0, 1)
    reported = []
    try:
        while True:
            used, need = work.send((allowance, None))
            reported.append(used)
            assert need == 1 and used <= allowance
    except StopIteration as stop:
        last = stop.value[1]
    assert sum(reported) + last == sum(calls)


def test_no_palm_step_moves_the_palm_more_than_its_cap(frames, monkeypatch):
    """A palm 15 mm off: every pose the palm stage tries lies within MAX_STEP_M of a pose it tried before (its
    step's base), so the distance is covered in capped steps, and it still ends near the truth."""
    from maghand.classical.refined import MAX_STEP_M

    estimator, truth, volts = frames
    start = truth[0].copy()
    start[:3] += [0.012, -0.009, 0.0]
    tried = []
    jacobian = ForwardModel.jacobian
    monkeypatch.setattr(ForwardModel, "jacobian", lambda self, p: tried.append(p[:3].copy()) or jacobian(self, p))
    out = estimator.settle(start, volts[0], start[7:], SETTLE_CALLS)
    palm = np.array(tried[: SETTLE_CALLS + 1])  # the start and the palm stage's candidates
    for k in range(1, len(palm)):
        assert np.linalg.norm(palm[:k] - palm[k], axis=1).min() <= MAX_STEP_M + 1e-12
    assert np.linalg.norm(palm[-1] - start[:3]) > 2 * MAX_STEP_M  # it went further than one step
    assert np.linalg.norm(out[:3] - truth[0, :3]) < 1e-3


def test_no_finger_step_moves_a_finger_more_than_its_cap(frames, monkeypatch):
    """Fingers 20 degrees off (alternating signs): each candidate of the finger stage changes each finger's angles
    by at most MAX_STEP_DEG from a pose tried before (its step's base), and some step is held at that cap."""
    from maghand.classical.refined import MAX_STEP_DEG

    estimator, truth, volts = frames
    start = truth[0].copy()
    start[7:] = np.clip(
        start[7:] + 20.0 * np.where(np.arange(25) % 2, 1.0, -1.0), estimator.lower[6:], estimator.upper[6:]
    )
    tried = []
    jacobian = ForwardModel.jacobian
    monkeypatch.setattr(ForwardModel, "jacobian", lambda self, p: tried.append(p[7:].copy()) or jacobian(self, p))
    estimator.settle(start, volts[0], start[7:], SETTLE_CALLS)
    fingers = np.array(tried[SETTLE_CALLS + 1 :]).reshape(-1, 5, 5)  # the stage's base, then its candidates
    assert len(fingers) == SETTLE_CALLS + 1
    largest = 0.0
    for k in range(1, len(fingers)):
        change = np.abs(fingers[:k] - fingers[k]).max(axis=2).min(axis=0)  # (5,): from the nearest tried pose
        assert np.all(change <= MAX_STEP_DEG + 1e-9), (k, change)
        largest = max(largest, float(change.max()))
    assert largest == pytest.approx(MAX_STEP_DEG, abs=1e-9)


@pytest.mark.parametrize("offset_deg", [15.0, 25.0, 40.0])
def test_the_finger_stage_keeps_for_each_finger_the_best_pose_it_tried(frames, monkeypatch, offset_deg):
    """Fingers off by 15-40 degrees (two of each three one way, the third the other): each finger's cost (its marker's chi-square, its gain fitted, plus the prior around the centre) at the
    settled pose is the least of the costs of the poses the finger stage tried: a step is kept only where it
    improves on the finger's best so far, not merely on its start."""
    estimator, truth, volts = frames
    start = truth[0].copy()
    start[7:] = np.clip(
        start[7:] + offset_deg * np.where(np.arange(25) % 3, 1.0, -1.0), estimator.lower[6:], estimator.upper[6:]
    )
    tried = []
    jacobian = ForwardModel.jacobian
    monkeypatch.setattr(ForwardModel, "jacobian", lambda self, p: tried.append(p.copy()) or jacobian(self, p))
    out = estimator.settle(start, volts[0], start[7:], SETTLE_CALLS)
    sites = np.flatnonzero(estimator.model.hand_arrays.site_finger >= 0)
    finger_of = estimator.model.hand_arrays.site_finger[sites]

    def costs(pose):
        marker = _marker_costs(estimator, pose, volts[0])[sites]
        prior = ((pose[7:] - start[7:]) / estimator.prior_deg).reshape(5, 5)[finger_of]
        return marker + np.sum(prior**2, axis=1)

    stage = np.array([costs(p) for p in tried[SETTLE_CALLS + 1 :]])  # (base + candidates, fingers)
    np.testing.assert_allclose(costs(out), stage.min(axis=0), rtol=1e-9)
    assert np.any(stage[1:].min(axis=0) < stage[0])  # the steps improved on the stage's base


def _finished(work, allowed: int = 1000):
    """Run work of the _Work protocol to its end, allowed ``allowed`` calls a piece: its result."""
    try:
        next(work)
        while True:
            work.send((allowed, None))
    except StopIteration as stop:
        return stop.value


@pytest.mark.parametrize("free_gains", [False, True])
def test_the_finger_search_takes_a_grid_point_only_where_it_explains_that_fingers_marker_better(free_gains):
    """One finger 35 degrees off a pose the search's grid holds, its marker's gain 0.8 where gains are free; the
    other fingers at the noisy frame's truth: the search puts the far finger on its grid point and leaves every
    other finger as it was (no grid point explains their markers better than the truth, compared finger by
    finger, both in noise units)."""
    from maghand.classical.ik import default_start
    from maghand.classical.refined import FINGER_GRID
    from maghand.pose import FINGER_SLICE, PARAM_FINGER_SLICE

    est = RefinedEstimator(ForwardModel(), free_gains=free_gains)
    fingers = est.model.hand_arrays.site_finger
    finger_markers = np.flatnonzero(fingers >= 0)
    angle_index = 5 * fingers[finger_markers][:, None] + np.arange(5)
    lo, hi = est.lower[PARAM_FINGER_SLICE][angle_index], est.upper[PARAM_FINGER_SLICE][angle_index]
    grid = lo[None] + FINGER_GRID[:, None, :] * (hi - lo)[None]
    far = 1
    truth = default_start(est.model.hand)
    truth[FINGER_SLICE][angle_index[far]] = grid[7, far]
    gains = np.ones(7)
    gains[finger_markers[far]] = 0.8 if free_gains else 1.0
    rng = np.random.default_rng(0)
    data = gains[:, None] * est.model.voltages(truth)[0] + est.sigma * rng.normal(size=(7, 32))
    start = truth.copy()
    start[FINGER_SLICE][angle_index[far]] = np.clip(grid[7, far] + 35.0, lo[far], hi[far])
    resid = est._marker_residuals(start, data)[0]
    out, used = _finished(est._search_fingers_work(start, resid, data, finger_markers, angle_index))
    assert used == len(FINGER_GRID)  # every grid pose in one piece
    np.testing.assert_allclose(out[FINGER_SLICE][angle_index[far]], grid[7, far], atol=1e-12)
    for f in set(range(len(finger_markers))) - {far}:
        np.testing.assert_array_equal(out[FINGER_SLICE][angle_index[f]], start[FINGER_SLICE][angle_index[f]])
    np.testing.assert_array_equal(out[:7], start[:7])  # the palm held
