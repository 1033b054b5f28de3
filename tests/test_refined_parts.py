"""Small parts of the refined estimator (maghand.classical.refined), each against an independent computation or
its documented rule: the relative rotation against scipy's, the size parabola's vertex at its edges, the free
marker gains' closed form, a frame fitted without a prior centre, the frame motion's choice by cost (not by
chi-square), and the hand-choosing estimator's decided hand, unit and settings."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.classical.refined import (
    GAIN_LIMITS,
    HandSelectingEstimator,
    RefinedEstimator,
    parabola_vertex,
    refined_estimator,
    relative_rotvec,
)
from maghand.forward import ForwardModel
from maghand.forward.device import DeviceProfile
from maghand.pose import N_PARAMS
from maghand.sim.simulator import Simulator


@pytest.mark.parametrize("seed", range(4))
def test_the_relative_rotation_is_scipys_left_rotation_whatever_the_quaternions_signs(seed):
    """q_to = r * q_from: relative_rotvec gives r's rotation vector, the short way, for either sign of each
    quaternion (q and -q are one orientation)."""
    rng = np.random.default_rng(seed)
    a = Rotation.random(random_state=seed)
    r = Rotation.from_rotvec(rng.normal(0, 0.8, 3))
    b = r * a
    for qa in (a.as_quat(), -a.as_quat()):
        for qb in (b.as_quat(), -b.as_quat()):
            np.testing.assert_allclose(relative_rotvec(qa, qb), r.as_rotvec(), atol=1e-12)


def test_a_relative_rotation_near_none_is_twice_the_vector_part():
    a = Rotation.random(random_state=1)
    tiny = Rotation.from_rotvec([1e-13, -2e-13, 3e-13])
    np.testing.assert_allclose(relative_rotvec(a.as_quat(), (tiny * a).as_quat()), tiny.as_rotvec(), atol=1e-15)
    np.testing.assert_array_equal(relative_rotvec(a.as_quat(), a.as_quat()), 0.0)


def test_the_parabolas_vertex_is_kept_within_the_three_sizes_and_a_flat_or_concave_one_takes_the_best():
    x = np.array([0.9, 1.0, 1.1])
    assert parabola_vertex(x, np.array([1.5, 2.0, 3.0])) == pytest.approx(0.9)  # the minimum below 0.9: clipped
    assert parabola_vertex(x, (x - 0.97) ** 2) == pytest.approx(0.97)
    assert parabola_vertex(x, 0.3 * (x - 1.04) ** 2) == pytest.approx(1.04)  # a gentle curve (a < 1) too
    assert parabola_vertex(x, -((x - 0.95) ** 2)) == pytest.approx(1.1)  # concave: the lowest of the three


def test_free_marker_gains_are_the_prior_weighted_least_squares_scale_clipped():
    """g = (U . y + w) / (U . U + w), w = (sigma / gain_prior)^2, within GAIN_LIMITS; ones unless free."""
    model = ForwardModel()
    free = RefinedEstimator(model, free_gains=True, gain_prior=0.05)
    rng = np.random.default_rng(3)
    unit = rng.normal(0, 1e-3, (7, 32))
    data = unit * np.array([1.1, 0.9, 1.0, 1.3, 0.5, 2.5, 1.0])[:, None] + rng.normal(0, 1e-5, (7, 32))
    w = (free.sigma / 0.05) ** 2
    expected = np.clip((np.sum(unit * data, axis=1) + w) / (np.sum(unit * unit, axis=1) + w), *GAIN_LIMITS)
    np.testing.assert_allclose(free._gains(unit, data), expected, rtol=1e-12)
    weak = unit * 1e-3  # a marker barely seen: the prior holds its gain near 1
    assert np.all(np.abs(free._gains(weak, weak * 1.5) - 1) < 0.01)
    np.testing.assert_array_equal(RefinedEstimator(model)._gains(unit, data), 1.0)


def test_a_frame_fitted_without_a_prior_centre_is_pulled_toward_its_start():
    sim = Simulator()
    truth = sim.session("free", 1, seed=4).pose_true[0]
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    est = RefinedEstimator(model, motion="frame", prior_deg=2.0)
    volts = model.voltages(truth)[0]
    start = truth.copy()
    start[7:] += 4.0
    pose, chi2 = est.fit_frame(start, volts)
    same, same_chi2 = est.fit_frame(start, volts, start[7:])
    np.testing.assert_array_equal(pose, same)
    assert isinstance(chi2, float) and chi2 == same_chi2
    elsewhere, _ = est.fit_frame(start, volts, truth[7:])  # the truth's angles as centre: nearer the truth
    assert np.abs(elsewhere[7:] - truth[7:]).mean() < np.abs(pose[7:] - truth[7:]).mean()


def test_the_frame_motion_keeps_the_start_of_lower_cost_not_of_lower_chi_square(monkeypatch):
    """Two starts whose costs (chi-square plus priors) and data chi-squares disagree on the better: the frame
    motion keeps the lower cost, for its fit and for a settled frame's second fit."""
    est = RefinedEstimator(ForwardModel(), motion="frame", network_every=1)
    pose = np.r_[[0.0, 0.0, 0.12], [0.0, 0.0, 0.0, 1.0], np.full(25, 10.0)]
    answers = {}

    def lm_fit(start, data, centre, damping=None, prior=None, max_calls=None):
        cost, chi2 = answers[float(start[0])]
        out = start.copy()
        return out, cost, chi2, np.eye(N_PARAMS), np.zeros(N_PARAMS, bool), 3

    est.lm_fit = lm_fit
    dof = est.dof
    answers[0.0] = (1.0 * dof, 1.0 * dof)
    est.step(np.zeros((7, 32)), pose)
    network = pose.copy()
    network[0] = 0.01
    answers[0.0] = (1.2 * dof, 1.0 * dof)  # the track's start: lower chi-square, higher cost
    answers[0.01] = (1.1 * dof, 1.1 * dof)  # the network's: higher chi-square, lower cost
    frame = est.step(np.zeros((7, 32)), network)
    assert frame.start == "network"


def test_a_decided_hand_is_a_fresh_estimator_of_that_side_size_unit_and_settings():
    device = DeviceProfile.nominal(7, 32)
    device = DeviceProfile(**{**device.__dict__, "marker_gains": np.linspace(0.9, 1.1, 7)})
    choosing = refined_estimator(ForwardModel(device=device), None, prior_deg=12.0, max_iterations=9)
    assert isinstance(choosing, HandSelectingEstimator) and choosing.refine_size
    decided = choosing.decided("left", 1.04)
    assert isinstance(decided, RefinedEstimator)
    assert decided.model.hand.side == "left"
    default = ForwardModel().hand.bone_lengths
    np.testing.assert_allclose(decided.model.hand.bone_lengths, default * 1.04)
    np.testing.assert_allclose(decided.model.device.marker_gains, device.marker_gains)
    assert decided.prior_deg == 12.0 and decided.max_iterations == 9


def test_a_unit_told_to_the_choosing_estimator_reaches_every_hypothesis_and_later_ones():
    choosing = refined_estimator(ForwardModel(), None)
    device = DeviceProfile(**{**DeviceProfile.nominal(7, 32).__dict__, "coil_gains": np.linspace(0.95, 1.05, 32)})
    choosing.use_device(device)
    for estimator in choosing.hypotheses.values():
        np.testing.assert_allclose(estimator.model.device.coil_gains, device.coil_gains)
    np.testing.assert_allclose(choosing.base.device.coil_gains, device.coil_gains)
    later = choosing.decided("right", 1.0)
    np.testing.assert_allclose(later.model.device.coil_gains, device.coil_gains)
    single = RefinedEstimator(ForwardModel())
    single.use_device(device)
    np.testing.assert_allclose(single.model.device.coil_gains, device.coil_gains)


def test_the_size_is_refined_by_default_and_not_when_told():
    assert refined_estimator(ForwardModel(), "right").refine_size is True
    assert refined_estimator(ForwardModel(), "right", refine_size=False).refine_size is False


def test_the_filters_process_noise_defaults_to_the_stated_acceleration():
    from maghand.classical.refined import ACCELERATION_STD

    np.testing.assert_array_equal(RefinedEstimator(ForwardModel()).acceleration_var, ACCELERATION_STD**2)
    np.testing.assert_allclose(
        RefinedEstimator(ForwardModel(), acceleration_scale=2.0).acceleration_var, (2 * ACCELERATION_STD) ** 2
    )


def test_a_coil_the_frame_cannot_scale_keeps_its_learned_gain_and_the_rest_move_toward_their_ratios():
    """Free gains: each coil's log gain moves toward the frame's least-squares ratio by COIL_LEARNING_RATE times
    how well the frame determines it (power over power + 100 sigma^2); a coil whose ratio is not positive (no
    signal measured on it, or the opposite sign) does not move; the geometric mean is held at 1."""
    from maghand.classical.refined import COIL_LEARNING_RATE

    est = RefinedEstimator(ForwardModel(), free_gains=True)
    rng = np.random.default_rng(6)
    model = rng.uniform(1e-3, 2e-3, (7, 32))
    true = np.exp(rng.normal(0, 0.05, 32))
    measured = model * true
    measured[:, 3] = 0.0  # nothing on coil 3: ratio 0
    measured[:, 9] = -model[:, 9]  # the opposite sign on coil 9
    est._learn_coil_gains(model, measured)
    power = np.sum(model**2, axis=0)
    ratio = np.sum(measured * model, axis=0) / power
    step = np.zeros(32)
    ok = ratio > 0
    step[ok] = COIL_LEARNING_RATE * (power / (power + 100 * est.sigma**2))[ok] * np.log(ratio[ok])
    expected = np.exp(step - step.mean())
    np.testing.assert_allclose(est.coil_gains, expected, rtol=1e-12)
    assert np.all(np.isfinite(est.coil_gains))


class StandInRefiner:
    """A size refinement that moves the size to ``fitted`` at once (``moved``: the model there), then says it has
    settled when told."""

    def __init__(self, model, fitted):
        from maghand.classical.handsize import scaled_model

        self.fitted, self.settled, self.devices = fitted, False, []
        self._model = scaled_model(model, "right", fitted)

    def observe_frame(self, estimator, volts, frame):
        return True

    def moved(self):
        return self._model

    def use_device(self, device):
        self.devices.append(device)


def test_a_refined_size_rebuilds_the_estimator_there_carrying_its_track_and_settles():
    """The chosen side's one hypothesis, its size refined to 1.03: the next frame rebuilds the estimator at that
    size with the same settings and goes on from the old one's track; once the refinement has settled it is
    dropped; a unit told meanwhile reaches the refinement too."""
    sim = Simulator()
    rec = sim.session("free", 3, seed=3)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    choosing = refined_estimator(model, "right", None, prior_deg=12.0)
    old = RefinedEstimator(model, prior_deg=12.0)
    refiner = StandInRefiner(model, 1.03)
    choosing.side, choosing.scale = "right", 1.0
    choosing.hypotheses, choosing._refiner = {("right", 1.0): old}, refiner
    device = DeviceProfile.nominal(7, 32)
    choosing.use_device(device)
    assert refiner.devices == [device]
    choosing.step(rec.voltages[0], rec.pose_true[0])
    ((key, rebuilt),) = choosing.hypotheses.items()
    assert key == ("right", 1.03) and choosing.scale == 1.03 and rebuilt is not old
    np.testing.assert_allclose(rebuilt.model.hand.bone_lengths, refiner.moved().hand.bone_lengths)
    assert rebuilt.prior_deg == 12.0
    assert rebuilt._track is old._track and rebuilt._frames == old._frames == 1  # the old track carried on
    refiner.settled = True
    choosing.step(rec.voltages[1], rec.pose_true[1])
    assert choosing._refiner is None  # the size is final
    choosing.use_device(device)  # and nothing is told to a refinement that is gone
    assert refiner.devices == [device]


@pytest.mark.parametrize("with_track", [True, False], ids=["filter", "frame motion"])
@pytest.mark.parametrize("lag", [0, 1, 3])
def test_a_session_is_smoothed_only_with_a_lag_by_the_filters_smoother_or_the_poses(monkeypatch, lag, with_track):
    """refine_session: lag 0 gives each frame's own pose; any lag above 0 the fixed-lag smoothed poses, by the
    filter's own smoother where every frame has its track, else by smoothing the pose trajectory."""
    import maghand.classical.refined as refined
    from maghand.classical.refined import RefinedFrame, refine_session

    class StandIn:
        def reset(self):
            self.k = 0

        def step(self, volts, pose):
            self.k += 1
            return RefinedFrame(
                pose=pose + self.k,
                residual=1.0,
                position_std_m=1e-4,
                marker_gains=np.ones(7),
                start="network",
                iterations=3,
                track="track" if with_track else None,
                prediction="prediction" if with_track else None,
            )

    told = []
    monkeypatch.setattr(
        refined.track, "smooth", lambda post, pred, lag: told.append(("filter", lag)) or -np.ones((4, 32))
    )
    monkeypatch.setattr(
        refined, "smooth_poses", lambda poses, lag: told.append(("poses", lag)) or -2 * np.ones((4, 32))
    )
    out = refine_session(StandIn(), np.zeros((4, 7, 32)), np.zeros((4, 32)), lag)
    np.testing.assert_array_equal(out["live_pose"], np.arange(1, 5)[:, None] * np.ones(32))
    if lag == 0:
        assert told == [] and np.array_equal(out["pose"], out["live_pose"])
    else:
        assert told == [("filter" if with_track else "poses", lag)]
        assert np.all(out["pose"] == (-1 if with_track else -2))
    assert out["marker_gains"].shape == (4, 7) and out["network_start"].all()
