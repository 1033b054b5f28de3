"""The refined estimator's other motion model, ``motion="frame"`` (each frame fitted alone, warm-started from the
previous two poses at constant velocity): which starts it fits and when, the finger prior's centre, a lost frame
settled, and its track on simulated frames whose exact pose is known."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.classical.refined import INITIAL_DAMPING, SETTLE_CALLS, WARM_DAMPING, RefinedEstimator, extrapolate
from maghand.forward import ForwardModel
from maghand.metrics import per_frame_errors
from maghand.sim.simulator import Simulator


@pytest.fixture(scope="module")
def session():
    """30 frames of the free motion (noisy voltages, exact poses) and the model that simulated them."""
    sim = Simulator()
    rec = sim.session("free", 30, seed=21)
    return ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0])), rec


def _rough(truth, seed=0, position_m=0.004, angles_deg=6.0):
    rng = np.random.default_rng(seed)
    out = truth.copy()
    out[..., :3] += rng.normal(0, position_m, out[..., :3].shape)
    out[..., 7:] += rng.normal(0, angles_deg, out[..., 7:].shape)
    return out


class _Fits:
    """A spy on RefinedEstimator.lm_fit and settle: each fit's start kind (by its damping), start, prior centre and
    calls, and each settling's arguments."""

    def __init__(self, estimator, monkeypatch):
        self.calls: list[tuple[str, np.ndarray, np.ndarray]] = []
        self.iterations: list[int] = []
        self.settles: list[tuple] = []
        fit, settle = estimator.lm_fit, estimator.settle

        def lm_fit(start, data, prior_centre, damping=WARM_DAMPING, *rest):
            kind = {WARM_DAMPING: "previous", INITIAL_DAMPING: "network"}.get(damping, f"damping {damping}")
            self.calls.append((kind, np.array(start), np.array(prior_centre)))
            out = fit(start, data, prior_centre, damping, *rest)
            self.iterations.append(out[5])
            return out

        def counted_settle(*args):
            self.settles.append(args)
            return settle(*args)

        monkeypatch.setattr(estimator, "lm_fit", lm_fit)
        monkeypatch.setattr(estimator, "settle", counted_settle)

    @property
    def settled(self) -> int:
        return len(self.settles)


def test_the_first_frame_needs_the_networks_pose_and_says_so(session):
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame")
    with pytest.raises(ValueError, match=r"^no start: the first frame of a session needs the network's pose$"):
        estimator.step(rec.voltages[0], None)
    with pytest.raises(ValueError, match="no start"):
        estimator.step(rec.voltages[0], np.full(32, np.nan))  # a network pose that is not one
    assert estimator.step(rec.voltages[0], rec.pose_true[0]).start == "network"


def test_frames_track_the_motion_at_the_noise_floor_from_rough_network_poses(session):
    model, rec = session
    starts = _rough(rec.pose_true)
    out = RefinedEstimator(model, motion="frame").fit_session(rec.voltages, starts)
    assert 0.7 < np.median(out["residual"]) < 1.4
    palm = per_frame_errors(out["pose"], rec.pose_true)["palm_position_m"]
    assert np.median(palm) < 0.5 * np.median(per_frame_errors(starts, rec.pose_true)["palm_position_m"])


def test_while_tracking_holds_the_network_is_tried_only_every_network_every_th_frame(session, monkeypatch):
    """Frame 1 from the network alone; then the previous frames' prediction first, and the network's start only
    where the frame count is a multiple of network_every (8) or the prediction's fit is off the noise floor."""
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame")
    fits = _Fits(estimator, monkeypatch)
    tried, held = [], []
    for k in range(20):
        before = len(fits.calls)
        frame = estimator.step(rec.voltages[k], _rough(rec.pose_true[k], seed=k))
        kinds = [c[0] for c in fits.calls[before:]]
        tried.append("network" in kinds)
        held.append(frame.residual < estimator.converged_below)
        assert kinds[0] == ("network" if k == 0 else "previous")
    frames = np.arange(1, 21)
    expected = (frames == 1) | (frames % 8 == 0)
    # where the prediction's own fit was at the noise floor, the network is tried exactly on those frames
    for k in range(1, 20):
        if held[k - 1] and held[k] and not expected[k]:
            assert not tried[k], k
    assert all(tried[k] for k in np.flatnonzero(expected))
    assert sum(held) >= 15  # the frames mostly held: the rule was exercised
    assert estimator.frame_count == 20


def test_with_tracking_off_the_floor_the_network_is_tried_every_frame(session, monkeypatch):
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame", converged_below=0.0)  # never "at the noise floor"
    fits = _Fits(estimator, monkeypatch)
    for k in range(6):
        before = len(fits.calls)
        estimator.step(rec.voltages[k], _rough(rec.pose_true[k], seed=k))
        assert "network" in [c[0] for c in fits.calls[before:]]


def test_the_prediction_is_the_constant_velocity_extrapolation_and_the_prior_the_networks_angles(session, monkeypatch):
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame", network_every=1000)
    fits = _Fits(estimator, monkeypatch)
    poses = [estimator.step(rec.voltages[k], rec.pose_true[k]).pose for k in range(2)]
    network = _rough(rec.pose_true[2], seed=5)
    before = len(fits.calls)
    estimator.step(rec.voltages[2], network)
    kind, start, centre = fits.calls[before]
    assert kind == "previous"
    np.testing.assert_allclose(start, extrapolate(poses[1], poses[0]), atol=1e-12)
    np.testing.assert_array_equal(centre, network[7:])  # the network's angles, where there are any
    before = len(fits.calls)
    estimator.step(rec.voltages[3], None)  # no network pose: the prediction's angles
    kind, start, centre = fits.calls[before]
    assert kind == "previous" and len(fits.calls) == before + 1
    np.testing.assert_array_equal(centre, start[7:])


def test_a_frame_no_start_explains_is_settled_from_the_networks_pose_and_fitted_again(session, monkeypatch):
    """A first frame whose network pose is 29 mm and 40 degrees off: the joint fit stays above settle_above,
    so the start is settled and fitted again, and the better fit kept: at the noise floor, near the truth."""
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame")
    fits = _Fits(estimator, monkeypatch)
    start = _rough(rec.pose_true[4], seed=1, position_m=0.03, angles_deg=40.0)
    assert per_frame_errors(start[None], rec.pose_true[4][None])["palm_position_m"][0] > 0.025
    frame = estimator.step(rec.voltages[4], start)
    assert fits.settled == 1 and len(fits.calls) == 2
    assert fits.settles[0][3] == SETTLE_CALLS
    assert frame.iterations == sum(fits.iterations) + 2 * SETTLE_CALLS  # every call counted, the settling's too
    assert frame.residual < estimator.settle_above
    assert per_frame_errors(frame.pose[None], rec.pose_true[4][None])["palm_position_m"][0] < 5e-3
    assert frame.iterations >= 2 * SETTLE_CALLS  # the settling's calls counted


def test_a_frame_at_the_noise_floor_is_not_settled(session, monkeypatch):
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame")
    fits = _Fits(estimator, monkeypatch)
    frame = estimator.step(rec.voltages[4], rec.pose_true[4])
    assert fits.settled == 0 and frame.residual < estimator.settle_above
    assert frame.iterations < 2 * SETTLE_CALLS


@pytest.mark.parametrize("frames", [0, 1, 3])
def test_coasting_a_track_moves_it_at_its_velocity_and_grows_it_as_integrated_white_acceleration(frames):
    """``coast(k)`` from a track known exactly (covariance 0): the pose moved by k times its velocity, the velocity
    kept, and each parameter's covariance that of white acceleration of density q integrated over k frames:
    position q k^3 / 3, position-velocity q k^2 / 2, velocity q k (a closed form, not the filter's recursion)."""
    from maghand.classical.filter import TrackState
    from maghand.classical.refined import ACCELERATION_STD

    estimator = RefinedEstimator(ForwardModel(), min_noise_scale=1.0, acceleration_scale=2.0)
    pose = np.zeros(32)
    pose[2], pose[6], pose[7:] = 0.1, 1.0, 20.0
    velocity = np.zeros(31)
    velocity[:3], velocity[6:] = (1e-3, 0.0, -5e-4), 0.5
    estimator._track = TrackState(pose, velocity, np.zeros((62, 62)))
    estimator.coast(frames)
    coasted = estimator._track
    np.testing.assert_allclose(coasted.pose[:3], pose[:3] + frames * velocity[:3], atol=1e-15)
    np.testing.assert_allclose(coasted.pose[7:], pose[7:] + frames * 0.5, atol=1e-12)
    np.testing.assert_array_equal(coasted.velocity, velocity)
    q = (2.0 * ACCELERATION_STD) ** 2
    n = 31
    cov = coasted.covariance
    np.testing.assert_allclose(np.diag(cov)[:n], q * frames**3 / 3, rtol=1e-12)
    np.testing.assert_allclose(np.diag(cov[:n, n:]), q * frames**2 / 2, rtol=1e-12)
    np.testing.assert_allclose(np.diag(cov)[n:], q * frames, rtol=1e-12)


def test_coasting_does_nothing_without_a_track_or_with_the_frame_motion():
    from maghand.classical.filter import TrackState

    estimator = RefinedEstimator(ForwardModel())
    estimator.coast(5)
    assert estimator._track is None
    frame = RefinedEstimator(ForwardModel(), motion="frame")
    state = TrackState(np.r_[0, 0, 0.1, 0, 0, 0, 1.0, np.zeros(25)], np.full(31, 1e-3), np.eye(62))
    frame._track = state
    frame.coast(5)
    assert frame._track is state


def test_a_frame_of_the_frame_motion_reports_no_track_and_is_not_settling(session):
    model, rec = session
    frame = RefinedEstimator(model, motion="frame").step(rec.voltages[0], rec.pose_true[0])
    assert frame.track is None and frame.prediction is None and frame.settling is False
    filtered = RefinedEstimator(model)
    filtered.step(rec.voltages[0], rec.pose_true[0])
    second = filtered.step(rec.voltages[1], rec.pose_true[1])
    assert second.track is not None and second.prediction is not None and second.settling is False


@pytest.mark.parametrize("how", ["budget", "frame_calls"])
def test_a_lost_frames_calls_stay_within_its_budget_after_the_tracks_first(session, how):
    """A tracked frame whose voltages are another pose's (the track lost): without a budget its fits, the
    network's and the settling run to their ends (tens of calls); with ``budget=8`` (or ``frame_calls=8``) the frame
    spends at most 8, the rest carried over the next frames."""
    model, rec = session

    def lost_frame(**settings):
        estimator = RefinedEstimator(model, **settings)
        estimator.step(rec.voltages[0], rec.pose_true[0])
        return estimator.step(rec.voltages[20], rec.pose_true[1], budget=8 if how == "budget" else None)

    free = RefinedEstimator(model)
    free.step(rec.voltages[0], rec.pose_true[0])
    assert free.step(rec.voltages[20], rec.pose_true[1]).iterations > 16
    bounded = lost_frame(**({"frame_calls": 8} if how == "frame_calls" else {}))
    assert bounded.iterations <= 8 and bounded.settling


def test_free_gains_divide_each_frame_by_the_coil_gains_learned_so_far(session):
    """A unit whose coils differ by 8 %: an estimator with free gains that has those coil gains (as learned)
    explains its frames at the noise floor; the same with the nominal coil gains does not."""
    from maghand.forward.device import DeviceSpread
    from maghand.sim.simulator import SimulatorConfig

    sim = Simulator(SimulatorConfig(device=DeviceSpread(coil_gain_std=0.08), device_seed=2))
    rec = sim.session("free", 4, seed=8)
    nominal = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    learned = RefinedEstimator(nominal, free_gains=True)
    learned.coil_gains = sim.device.coil_gains.copy()
    unlearned = RefinedEstimator(nominal, free_gains=True)
    with_gains = np.median(learned.fit_session(rec.voltages, rec.pose_true)["residual"])
    without = np.median(unlearned.fit_session(rec.voltages, rec.pose_true)["residual"])
    assert with_gains < 1.3 and without > 1.5 * with_gains, (with_gains, without)


def _jump():
    """10 frames of one free motion, then 20 of another 56 mm away (the track lost at frame 10), with network
    poses 6 mm and 15 degrees off."""
    sim = Simulator()
    first, second = sim.session("free", 10, seed=21), sim.session("free", 20, seed=5)
    volts = np.concatenate([first.voltages, second.voltages])
    truth = np.concatenate([first.pose_true, second.pose_true])
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    return model, volts, truth, _rough(truth, seed=3, position_m=0.006, angles_deg=15.0)


def test_with_frame_calls_a_lost_track_settles_over_frames_within_budget_and_restarts_from_the_network():
    """Unbounded, the jump is fitted on its own frame. With frame_calls=12 every frame spends at most 12 calls;
    the frames after the jump report the stale track (``settling``) while the network's fit goes on over them,
    and within 8 frames the track restarts from it, at the noise floor and near the truth."""
    model, volts, truth, network = _jump()
    unbounded = RefinedEstimator(model)
    frames = [unbounded.step(volts[k], network[k]) for k in range(11)]
    assert frames[10].residual < 1.5 and frames[10].start == "network" and frames[10].iterations > 12
    bounded = RefinedEstimator(model, frame_calls=12)
    frames = [bounded.step(volts[k], network[k]) for k in range(30)]
    assert all(f.iterations <= 12 for f in frames[1:])
    assert frames[10].settling and frames[10].residual > 10  # the stale track, flagged
    back = next(k for k in range(10, 30) if not frames[k].settling and frames[k].residual < 1.5)
    assert back <= 18 and frames[back].start == "network"
    palm = per_frame_errors(np.array([f.pose for f in frames[back:]]), truth[back:])["palm_position_m"]
    assert np.median(palm) < 3e-3
    assert not any(f.settling for f in frames[back:])


def test_a_lost_frame_after_a_track_is_settled_once_from_the_networks_pose(session, monkeypatch):
    """Two tracked frames, then one whose voltages are another pose's with a network pose near that pose: both
    starts fitted, neither at the floor, and only the network's start settled (the track is lost) and kept."""
    model, rec = session
    estimator = RefinedEstimator(model, motion="frame")
    for k in range(2):
        estimator.step(rec.voltages[k], rec.pose_true[k])
    fits = _Fits(estimator, monkeypatch)
    network = _rough(rec.pose_true[25], seed=2, position_m=0.02, angles_deg=30.0)
    frame = estimator.step(rec.voltages[25], network)
    assert [c[0] for c in fits.calls[:2]] == ["previous", "network"]
    assert fits.settled == 1
    np.testing.assert_array_equal(fits.settles[0][0], network)
    np.testing.assert_array_equal(fits.settles[0][2], network[7:])  # the prior's centre: the network's angles
    assert frame.iterations == sum(fits.iterations) + 2 * SETTLE_CALLS
    assert frame.residual < estimator.settle_above and frame.start == "network"


def test_with_the_clock_a_lost_streak_is_settled_every_settle_interval_of_device_time(session, monkeypatch):
    """Frames 10 ms apart that no pose explains (every voltage 30 % high): settled on the first and then once
    SETTLE_INTERVAL_S (0.1 s) of device time has passed, not every settle_every-th frame; without the clock, every
    settle_every-th (4)."""
    from maghand.classical.refined import SETTLE_INTERVAL_S

    model, rec = session
    for clock in (True, False):
        estimator = RefinedEstimator(model, motion="frame")
        fits = _Fits(estimator, monkeypatch)
        settled_on = []
        for k in range(14):
            before = fits.settled
            estimator.step(1.3 * rec.voltages[k], rec.pose_true[k], time_s=0.01 * k if clock else None)
            if fits.settled > before:
                settled_on.append(k)
        every = round(SETTLE_INTERVAL_S / 0.01)
        assert settled_on == ([0, every] if clock else [0, 4, 8, 12]), (clock, settled_on)


def _scripted(monkeypatch, fits):
    """A frame-motion estimator whose fits return ``fits`` in turn ((pose x, cost, chi2 per dof, frozen index)),
    each with the Hessian diag(1..31) * 1e6, and whose settling returns its start."""
    estimator = RefinedEstimator(ForwardModel(), motion="frame")
    queue = list(fits)
    hessian = np.diag(np.arange(1.0, 32.0)) * 1e6

    def lm_fit(start, data, prior_centre, damping=WARM_DAMPING, *rest):
        x, cost, chi2_per_dof, frozen_at = queue.pop(0)
        pose = np.r_[x, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, np.zeros(25)]
        frozen = np.zeros(31, bool)
        if frozen_at is not None:
            frozen[frozen_at] = True
        return pose, cost, chi2_per_dof * estimator.dof, hessian.copy(), frozen, 3

    monkeypatch.setattr(estimator, "lm_fit", lm_fit)
    monkeypatch.setattr(estimator, "settle", lambda start, data, prior, calls: np.array(start))
    return estimator, hessian


def test_a_settled_frames_refit_is_kept_by_its_cost_with_the_prior_not_by_its_chi_square(monkeypatch):
    """The first fit far off the floor (chi-square 50 per degree of freedom, cost 10); the settled refit explains
    the voltages better (chi-square 1) at a higher cost (the prior's pull): the first fit stays."""
    estimator, _ = _scripted(monkeypatch, [(0.01, 10.0, 50.0, None), (0.02, 50.0, 1.0, None)])
    frame = estimator.step(np.zeros((7, 32)), np.r_[0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0, np.zeros(25)])
    assert frame.pose[0] == 0.01 and frame.residual == pytest.approx(50.0)


def test_a_settled_frames_refit_of_lower_cost_is_kept_with_its_held_parameters_fixed(monkeypatch):
    """The settled refit of lower cost wins; its palm x held at a bound counts as fixed: the position's standard
    deviation is that of y and z alone (1 / sqrt(2e6) + 1 / sqrt(3e6) in variance), not of all three."""
    estimator, hessian = _scripted(monkeypatch, [(0.01, 10.0, 50.0, None), (0.02, 5.0, 1.0, 0)])
    frame = estimator.step(np.zeros((7, 32)), np.r_[0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 1.0, np.zeros(25)])
    assert frame.pose[0] == 0.02 and frame.residual == pytest.approx(1.0)
    assert frame.position_std_m == pytest.approx(np.sqrt(1e-30 + 1 / 2e6 + 1 / 3e6), rel=1e-9)
