"""The refined fit's bounded work per frame (maghand.classical.refined, ``frame_calls``): every forward-model call
counted from outside the estimator (the compiled fit's own count of its calls, and each pose the model evaluates),
never timed; a lost track's settling spread over frames and flagged, the same fits as at once when the calls are
there, and the flag in the live record."""

import numpy as np
import pytest

import maghand.classical.refined as refined
from maghand.classical.refined import RESERVE_CALLS, RefinedEstimator, RefinedFrame, finish, refined_estimator
from maghand.forward import ForwardModel, HandModel
from maghand.sim.simulator import Simulator, SimulatorConfig

BUDGET = 24


class CountedCalls:
    """Forward-model calls of each frame, counted where they are made: the compiled fit's calls as it reports
    them, one per ForwardModel.jacobian call and one per pose of a ForwardModel.voltages call."""

    def __init__(self, monkeypatch):
        self.calls = 0
        fit, jacobian, voltages = refined.fit_pose, ForwardModel.jacobian, ForwardModel.voltages

        def counted_fit(start, damping, problem):
            out = fit(start, damping, problem)
            self.calls += out[5]
            return out

        def counted_jacobian(model, pose):
            self.calls += 1
            return jacobian(model, pose)

        def counted_voltages(model, pose):
            self.calls += len(pose) if np.ndim(pose) == 2 else 1
            return voltages(model, pose)

        monkeypatch.setattr(refined, "fit_pose", counted_fit)
        monkeypatch.setattr(ForwardModel, "jacobian", counted_jacobian)
        monkeypatch.setattr(ForwardModel, "voltages", counted_voltages)

    def run(self, est, volts, starts, rate_hz=120.0):
        """Each frame stepped with the device clock; the frames and each one's counted calls."""
        frames, calls = [], []
        for k, (v, p) in enumerate(zip(volts, starts)):
            before = self.calls
            frames.append(est.step(v, p, k / rate_hz))
            calls.append(self.calls - before)
        return frames, np.array(calls)


def rough(truth, seed, position_m=0.008, angles_deg=12.0):
    """Network-like starts: the true poses with a coarse estimator's errors."""
    rng = np.random.default_rng(seed)
    out = truth.copy()
    out[:, :3] += rng.normal(0, position_m, (len(out), 3))
    out[:, 7:] += rng.normal(0, angles_deg, (len(out), 25))
    return out


def jumping_session(jump_m=0.05, frames=70):
    """The palm moving 3 mm a frame, stopped at frame 15 and thrown ``jump_m`` at frame 25: the track is lost."""
    sim = Simulator(SimulatorConfig())
    truth = np.repeat(sim.session("paper", 1, seed=6).pose_true[0][None], frames, axis=0)
    truth[:, 1] += 0.003 * np.minimum(np.arange(frames), 14)
    truth[25:, 0] += jump_m
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    return model, truth, sim.voltages(truth, rng=np.random.default_rng(7))


def test_a_lost_tracks_settling_is_spread_over_frames_within_the_budget_and_flagged(monkeypatch):
    """After the jump the unbounded step spends more than the budget on a frame (a manoeuvre's two fits); with
    the budget no frame takes more than it, the lost frames say so from the jump on, for a few frames, and the
    track is at the noise floor after, where no frame is flagged."""
    model, truth, volts = jumping_session()
    starts = rough(truth, 1)
    counter = CountedCalls(monkeypatch)
    _, unbounded = counter.run(RefinedEstimator(model), volts, starts)
    assert unbounded.max() > BUDGET
    frames, calls = counter.run(RefinedEstimator(model, frame_calls=BUDGET), volts, starts)
    assert calls[1:].max() <= BUDGET  # the track's first frame settles at once: there is no pose before it
    np.testing.assert_array_equal(calls, [f.iterations for f in frames])  # the estimator's own count agrees
    settling = np.flatnonzero([f.settling for f in frames])
    assert settling.min() == 25 and settling.max() < 40  # from the jump, a few frames
    assert not any(f.settling for f in frames[:25]) and not any(f.settling for f in frames[40:])
    error = np.linalg.norm(np.array([f.pose[:3] for f in frames]) - truth[:, :3], axis=1)
    std = np.array([f.position_std_m for f in frames])
    assert np.all(error[50:] < 3 * std[50:]) and max(f.residual for f in frames[50:]) < 1.5


def test_the_side_and_size_hypotheses_each_fit_a_frame_within_the_budget(monkeypatch):
    """An unknown side and size (a left hand 8 % large): with the device clock the best hypothesis and at most one
    other are fitted to a frame, each within the budget (two budgets a frame at most, where the unbounded choice
    spends many more; the first frame, where both tracks start, settled at once), and the side is still found."""
    sim = Simulator(SimulatorConfig(), hand=HandModel("left").scaled(1.08))
    rec = sim.session("free", 120, seed=2)
    starts = rough(rec.pose_true, 3)
    model = ForwardModel(noise_v=float(sim.noise_std[0, 0]))
    counter = CountedCalls(monkeypatch)
    _, unbounded = counter.run(refined_estimator(model, None), rec.voltages, starts)
    assert unbounded.max() > 2 * BUDGET
    est = refined_estimator(model, None, frame_calls=BUDGET)
    frames, calls = counter.run(est, rec.voltages, starts)
    assert calls[0] > 2 * BUDGET and calls[1:].max() <= 2 * BUDGET  # each hypothesis's first frame at once
    np.testing.assert_array_equal(calls, [f.iterations for f in frames])
    assert est.side == "left"


def test_with_calls_to_spare_the_spread_work_is_the_unbounded_fits():
    """A budget that never binds gives the unbounded estimator's poses bit for bit (the work carried over frames
    is the same fits when it all fits in one), and never flags a frame."""
    model, truth, volts = jumping_session(frames=40)
    starts = rough(truth, 4)
    spare = RefinedEstimator(model, frame_calls=100_000)
    ample = [spare.step(v, p, k / 120) for k, (v, p) in enumerate(zip(volts, starts))]
    est = RefinedEstimator(model)
    unbounded = [est.step(v, p, k / 120) for k, (v, p) in enumerate(zip(volts, starts))]
    np.testing.assert_array_equal([f.pose for f in ample], [f.pose for f in unbounded])
    assert not any(f.settling for f in ample)


def test_a_settling_paused_after_every_call_ends_where_the_settling_at_once_does():
    """The settling as work paused between calls (one call allowed at a time: the grid one pose at a time) ends
    on the same pose as run at once, and counts its calls: the palm's and the fingers' 1 + SETTLE_CALLS each, and
    one per grid pose."""
    model, truth, volts = jumping_session(frames=30)
    est = RefinedEstimator(model)
    start = rough(truth, 5)[26]
    at_once = est.settle(start, volts[26], start[7:], refined.SETTLE_CALLS)
    work = est.settle_work(start, volts[26], start[7:], refined.SETTLE_CALLS)
    spent, (_, need) = 0, next(work)
    try:
        while True:
            assert need == 1
            used, need = work.send((1, None))
            assert used == 1
            spent += used
    except StopIteration as stop:
        pose, used = stop.value
    np.testing.assert_array_equal(pose, at_once)
    assert spent + used == 2 * (1 + refined.SETTLE_CALLS) + len(refined.FINGER_GRID)
    np.testing.assert_array_equal(
        finish(est.settle_work(start, volts[26], start[7:], 2)), est.settle(start, volts[26], start[7:], 2)
    )


@pytest.mark.parametrize("frame_calls", [RESERVE_CALLS - 1, 12.5, 0])
def test_a_budget_below_the_reserve_or_not_whole_is_refused(frame_calls):
    with pytest.raises(ValueError, match="frame_calls must be None or a whole number"):
        RefinedEstimator(ForwardModel(), frame_calls=frame_calls)


@pytest.mark.parametrize("frame_calls", [None, RESERVE_CALLS, 24])
def test_a_budget_at_or_above_the_reserve_is_taken(frame_calls):
    assert RefinedEstimator(ForwardModel(), frame_calls=frame_calls).frame_calls == frame_calls


@pytest.mark.parametrize("settling", [True, False])
def test_a_settling_frame_reads_settling_in_its_record(derived_runs, settling):
    """The live record of a frame whose track is settling carries the warning, the same frame not settling does
    not; it is information (an uncalibrated unit is off the noise floor on most frames): both are valid."""
    from maghand.live.estimate import LiveEstimator
    from maghand.live.settings import FRAME_CALLS

    live = LiveEstimator({"right": derived_runs / "general"}, runtime="litert", hand_scale=1.0)
    hand = live.hands[0]
    assert hand.refined.frame_calls == FRAME_CALLS  # the live default is bounded
    sim = Simulator(SimulatorConfig())
    rec = sim.session("paper", 1, seed=3)

    def step(volts, pose, time_s=None, budget=None):
        return RefinedFrame(rec.pose_true[0], 1.0, 1e-3, np.ones(7), "previous", 3, settling=settling)

    hand.refined.step = step
    record = live.estimate_frame(0, 0, rec.voltages[0].astype(float), 0.0)[0][0]
    assert ("settling" in record["warnings"]) is settling
    assert record["valid"] and record["residual"] == 1.0
