"""The tracking filter's frame with a budget of forward-model calls (maghand.classical.refined.RefinedEstimator,
``frame_calls``), its fits told what they find: how many calls each fit may take (the track's fit, the manoeuvre's
second fit, a lost track's short fit beside a restart), when the network's restart and a lost track's settling are
started, how their work is carried over frames and when it restarts the track. The fits' physics is tested in
tests/test_refined*.py; here the fits are stand-ins whose chi-squares and calls are set, so that each decision of
the schedule is seen on its own, at its boundaries."""

from __future__ import annotations

import numpy as np
import pytest

import maghand.classical.refined as refined
from maghand.classical.refined import LOST_FIT_CALLS, MANOEUVRE_ABOVE, RESERVE_CALLS, RESTART_MARGIN, RefinedEstimator
from maghand.forward import ForwardModel
from maghand.pose import N_PARAMS

MAX_ITERATIONS = 20
POSE = np.r_[[0.01, -0.02, 0.12], [0.0, 0.0, 0.0, 1.0], np.full(25, 10.0)]
DATA = np.zeros((7, 32))
#: A reduced chi-square off the noise floor (above converged_below, 1.3) that is not lost (below settle_above, 1.5).
OFF_THE_FLOOR = 1.4


class StandIns:
    """A filter-motion estimator whose fits are stand-ins: every fit (``lm_fit``) is recorded with the calls it may
    take and whether it had the prediction as its prior, spends ``spend`` of them (at most what it may) and ends at
    reduced chi-square ``chi2``; restarts' and settlings' work (``_restart_work``) runs in pieces of ``pieces[kind]``
    calls and ends at ``restart_chi2[kind]``; the prediction's prior cost ratio is ``ratio`` (above
    MANOEUVRE_ABOVE: a manoeuvre)."""

    def __init__(self, monkeypatch, **options):
        self.est = RefinedEstimator(ForwardModel(), **{"max_iterations": MAX_ITERATIONS, **options})
        self.dof = self.est.dof
        self.fits: list[tuple[int, bool]] = []
        self.works: list[str] = []
        self.fadings: list[float] = []
        self.spend, self.chi2, self.ratio = 5, 1.0, 1.0
        self.pieces = {"network": [4, 4], "settle": [6, 6, 6]}
        self.restart_chi2 = {"network": 1.0, "settle": 1.0}
        self.est.lm_fit = self.lm_fit
        self.est._restart_work = self.restart_work
        monkeypatch.setattr(refined.track, "prior_cost_ratio", lambda *args: self.ratio)
        predict = refined.track.predict

        def recorded_predict(state, noise, fading=1.0):
            self.fadings.append(fading)
            return predict(state, noise, fading)

        monkeypatch.setattr(refined.track, "predict", recorded_predict)

    def fit_result(self, start, chi2, calls):
        hessian = 1e6 * np.eye(N_PARAMS)
        return start.copy(), chi2 * self.dof, chi2 * self.dof, hessian, np.zeros(N_PARAMS, dtype=bool), calls

    def lm_fit(self, start, data, centre, damping=None, prior=None, max_calls=None):
        self.fits.append((max_calls, prior is not None))
        return self.fit_result(start, self.chi2, min(self.spend, max_calls))

    def restart_work(self, start, centre, settle_on):
        kind = "network" if settle_on is None else "settle"
        self.works.append(kind)
        pieces = self.pieces[kind]
        yield 0, pieces[0]
        for done, need in zip(pieces, pieces[1:]):
            yield done, need
        return self.fit_result(start, self.restart_chi2[kind], pieces[-1]), pieces[-1]

    def frame(self, budget=None, network=POSE, time_s=None):
        """One frame: the start's name, the calls spent; the fits it ran and the work it started."""
        self.fits, self.works, self.fadings = [], [], []
        name, _, _, _, calls = self.est._filter_step(DATA, network, time_s, budget)
        return name, calls


@pytest.fixture
def filt(monkeypatch):
    return StandIns(monkeypatch)


def test_a_tracks_first_frame_is_the_networks_fit_with_its_full_calls_whatever_the_budget(filt):
    name, calls = filt.frame(budget=3)
    assert name == "network" and calls == 5
    assert filt.fits == [(MAX_ITERATIONS, False)]  # from the network's pose, no prediction to be its prior
    assert filt.est._prediction is None and filt.est._track is not None


def test_a_first_frame_with_a_nan_network_pose_is_refused(monkeypatch):
    fresh = StandIns(monkeypatch)
    bad = POSE.copy()
    bad[9] = np.nan
    with pytest.raises(ValueError, match="first frame of a session needs the network's pose"):
        fresh.frame(network=bad)


@pytest.mark.parametrize(("budget", "cap"), [(None, MAX_ITERATIONS), (40, MAX_ITERATIONS), (12, 12), (2, 2), (1, 2)])
def test_a_tracked_frame_fits_once_from_the_prediction_within_the_budget_and_never_below_two_calls(filt, budget, cap):
    filt.frame()
    name, calls = filt.frame(budget=budget)
    assert name == "previous" and filt.fits == [(cap, True)]
    assert calls == min(5, cap) and filt.fadings == [1.0]


def test_a_manoeuvre_fits_again_from_the_first_fit_with_the_prediction_trusted_less(filt):
    filt.frame()
    filt.ratio = 3 * MANOEUVRE_ABOVE
    _, calls = filt.frame(budget=30)
    assert filt.fits == [(MAX_ITERATIONS, True), (MAX_ITERATIONS, True)]  # 30 - 5 left: the full second fit
    assert filt.fadings == [1.0, pytest.approx(3.0)] and calls == 10
    _, calls = filt.frame(budget=16)
    assert [cap for cap, _ in filt.fits] == [16, 11]  # the second within what the first left
    # at the threshold itself no second fit
    filt.ratio = MANOEUVRE_ABOVE
    filt.frame(budget=30)
    assert len(filt.fits) == 1


def test_a_manoeuvre_with_too_few_calls_left_keeps_the_first_fit(filt):
    filt.frame()
    filt.ratio = 3 * MANOEUVRE_ABOVE
    filt.spend = 5
    filt.frame(budget=7)  # 2 left: a second fit of 2 calls
    assert [cap for cap, _ in filt.fits] == [7, 2]
    filt.frame(budget=6)  # 1 left: none
    assert [cap for cap, _ in filt.fits] == [6]


def test_a_lost_track_keeps_its_fit_short_while_a_restart_is_under_way(filt):
    """The frame before was lost (its fit above settle_above): a settling and a restart are under way, and with a
    budget below two full fits each of the frame's own fits takes LOST_FIT_CALLS at most; with two full fits'
    calls, full fits."""
    filt.frame()
    filt.chi2 = 10.0  # lost
    filt.pieces["settle"] = [100]  # a settling and a restart that cannot finish on any budget here
    filt.pieces["network"] = [100]
    filt.frame(budget=30)
    assert filt.works == ["network", "settle"] and filt.est.settling
    filt.ratio = 3 * MANOEUVRE_ABOVE
    filt.spend = 3
    filt.frame(budget=2 * MAX_ITERATIONS - 1)
    assert [cap for cap, _ in filt.fits] == [LOST_FIT_CALLS, LOST_FIT_CALLS]
    filt.frame(budget=2 * MAX_ITERATIONS + 3)
    assert [cap for cap, _ in filt.fits] == [MAX_ITERATIONS, MAX_ITERATIONS]


def test_a_manoeuvres_second_fit_leaves_the_reserve_to_the_work_under_way(monkeypatch):
    """Fits of 4 calls at most: a restart under way (the track off the floor), a manoeuvre with 9 calls left after
    the first fit gets 3 (RESERVE_CALLS kept); with nothing under way it gets its 4."""
    small = StandIns(monkeypatch, max_iterations=4)
    small.frame()
    small.ratio, small.spend = 3 * MANOEUVRE_ABOVE, 1
    small.frame(budget=10)
    assert [cap for cap, _ in small.fits] == [4, 4]  # nothing under way yet
    small.chi2 = OFF_THE_FLOOR
    small.pieces["network"] = [100]
    small.frame(budget=10)  # starts the restart's work
    assert "network" in small.est._pending
    small.frame(budget=10)
    assert [cap for cap, _ in small.fits] == [4, 10 - 1 - RESERVE_CALLS]


def test_the_network_restart_starts_when_the_track_is_off_the_floor_and_not_again_while_under_way(filt):
    filt.frame()  # frame 1: the network's fit
    filt.chi2 = filt.est.converged_below  # at the floor's bound: off it
    filt.frame(budget=3)  # too few calls for a piece: nothing carried on
    assert filt.works == ["network"] and "network" in filt.est._pending
    filt.frame(budget=3)
    assert filt.works == [] and "network" in filt.est._pending
    filt.frame(budget=3, network=None)  # no network pose: the work goes on, none started
    assert filt.works == []


def test_just_below_the_floor_no_restart_is_started(filt):
    filt.frame()
    filt.chi2 = filt.est.converged_below - 1e-9
    filt.frame()
    assert filt.works == []


def test_on_the_floor_a_restart_is_started_on_every_network_every_th_frame(filt):
    started = []
    for frame in range(1, 3 * filt.est.network_every + 1):
        filt.frame()
        started.append(bool(filt.works))
    every = filt.est.network_every
    assert started == [frame % every == 0 for frame in range(1, 3 * every + 1)]


def test_a_restart_that_explains_the_frame_better_by_the_margin_restarts_the_track(filt):
    filt.frame()
    filt.chi2 = OFF_THE_FLOOR
    filt.restart_chi2["network"] = OFF_THE_FLOOR - RESTART_MARGIN - 0.01
    name, calls = filt.frame(budget=40)  # the fit (5), then the restart's two pieces (8)
    assert filt.works == ["network"] and name == "network" and calls == 13
    assert filt.est._prediction is None  # the track started anew from the restart's pose
    assert not filt.est._pending


def test_a_restart_within_the_margin_leaves_the_track(filt):
    filt.frame()
    filt.chi2 = OFF_THE_FLOOR
    filt.restart_chi2["network"] = OFF_THE_FLOOR - RESTART_MARGIN + 0.01
    name, calls = filt.frame(budget=40)
    assert name == "previous" and calls == 13 and filt.est._prediction is not None


def test_a_restarts_work_is_carried_over_frames_a_piece_where_the_calls_allow(filt):
    filt.frame()
    filt.chi2 = OFF_THE_FLOOR
    filt.pieces["network"] = [4, 4, 4]
    filt.restart_chi2["network"] = 1.0
    _, calls = filt.frame(budget=5 + 4)  # one piece fits beside the frame's own fit
    assert calls == 9 and "network" in filt.est._pending
    _, calls = filt.frame(budget=5 + 3)  # the next piece needs 4: not this frame
    assert calls == 5 and "network" in filt.est._pending
    name, calls = filt.frame(budget=5 + 8)  # the last two: done, and better: the track restarts
    assert calls == 13 and name == "network" and not filt.est._pending


def test_a_lost_frame_starts_a_settling_and_a_frame_that_holds_drops_it(filt):
    filt.frame()
    filt.chi2 = filt.est.settle_above  # at the bound: not lost
    filt.pieces["network"] = [100]  # (the restart it starts stays under way: the frame's fit is the best)
    filt.frame(budget=30)
    assert "settle" not in filt.works
    filt.chi2 = filt.est.settle_above + 0.01
    filt.pieces["settle"] = [100]
    filt.pieces["network"] = [100]
    filt.frame(budget=30)
    assert "settle" in filt.works and filt.est.settling
    filt.chi2 = 1.0
    filt.frame(budget=30)
    assert not filt.est.settling


def test_a_settling_that_restarts_the_track_clears_the_other_work(filt):
    filt.frame()
    filt.chi2 = 10.0
    filt.pieces["settle"] = [5]
    filt.pieces["network"] = [100]  # the network's restart is started and stays under way
    filt.restart_chi2["settle"] = 1.0
    name, _ = filt.frame(budget=40)
    assert filt.works == ["network", "settle"]
    assert name == "network" and filt.est._prediction is None  # restarted from the settled network pose
    assert not filt.est._pending  # the network's work was for the lost track: dropped


def test_a_restart_under_way_keeps_a_tracked_fit_short_even_when_the_track_is_not_lost(filt):
    filt.frame()
    filt.chi2 = OFF_THE_FLOOR  # off the floor, not lost: the network's restart is started
    filt.pieces["network"] = [100]
    filt.frame(budget=30)
    assert "network" in filt.est._pending and not filt.est._was_lost
    filt.frame(budget=2 * MAX_ITERATIONS - 1)
    assert [cap for cap, _ in filt.fits] == [LOST_FIT_CALLS]


def test_a_lost_frame_alone_keeps_the_next_frames_fit_short(filt):
    """A lost frame whose settling ended at once without restarting (nothing under way after it), no network pose
    to restart from: the next frame's fit is still a lost track's, LOST_FIT_CALLS; at the bound, not lost."""
    filt.frame()
    filt.pieces["settle"] = [2]
    filt.restart_chi2["settle"] = 10.0
    filt.chi2 = 10.0
    filt.frame(budget=30, network=None)
    assert filt.works == ["settle"] and not filt.est._pending and filt.est._was_lost
    filt.frame(budget=30, network=None)
    assert [cap for cap, _ in filt.fits] == [LOST_FIT_CALLS]
    filt.chi2 = filt.est.settle_above  # at the bound: holds
    filt.frame(budget=30, network=None)
    assert not filt.est._was_lost
    filt.frame(budget=30, network=None)
    assert [cap for cap, _ in filt.fits] == [MAX_ITERATIONS]


class Centres(StandIns):
    """StandIns that record each fit's finger-prior centre too."""

    def __init__(self, monkeypatch, **options):
        super().__init__(monkeypatch, **options)
        self.centres: list[np.ndarray] = []

    def lm_fit(self, start, data, centre, damping=None, prior=None, max_calls=None):
        self.centres.append(np.array(centre))
        return super().lm_fit(start, data, centre, damping, prior, max_calls)


def test_each_fits_finger_prior_is_centred_on_the_networks_angles_else_the_prediction(monkeypatch):
    c = Centres(monkeypatch)
    network = POSE.copy()
    network[7:] = np.arange(25.0)
    c.frame(network=network)
    np.testing.assert_array_equal(c.centres[-1], network[7:])  # the first frame: from the network's pose
    later = network.copy()
    later[7:] += 5.0
    c.frame(network=later)
    np.testing.assert_array_equal(c.centres[-1], later[7:])  # tracked, the network's angles of this frame
    c.frame(network=None)
    track = c.est._prediction.pose  # without a network pose: the prediction's
    np.testing.assert_allclose(c.centres[-1], track[7:])


def test_a_lost_streak_is_not_settled_again_while_its_settling_is_under_way(filt):
    filt.frame()
    filt.chi2 = 10.0
    filt.pieces["settle"] = [100]
    filt.pieces["network"] = [100]
    started = []
    for _ in range(9):
        filt.frame(budget=30)
        started.append("settle" in filt.works)
    assert started == [True] + [False] * 8


def test_a_settling_without_a_network_pose_restarts_the_track_as_the_previous_start(filt):
    filt.frame()
    filt.chi2 = 10.0
    filt.pieces["settle"] = [3]
    filt.restart_chi2["settle"] = 1.0
    name, _ = filt.frame(budget=30, network=None)
    assert filt.works == ["settle"] and name == "previous" and filt.est._prediction is None


@pytest.mark.parametrize("clock", [False, True])
def test_a_lost_streak_is_settled_by_the_device_clock_through_step_or_every_settle_every_th_frame(monkeypatch, clock):
    """Frames at 120 Hz, each lost, each settling ending at once without a restart: with the device clock given to
    step, a settling every SETTLE_INTERVAL_S (12 frames); without it, every settle_every-th frame (4)."""
    from maghand.classical.refined import SETTLE_INTERVAL_S

    filt = StandIns(monkeypatch, frame_calls=30)
    filt.pieces["settle"] = [2]
    filt.restart_chi2["settle"] = 10.0
    filt.est.step(DATA, POSE, 0.0 if clock else None)
    filt.chi2 = 10.0
    settled = []
    for k in range(1, 26):
        filt.works = []
        filt.est.step(DATA, None, k / 120.0 if clock else None)
        settled.append("settle" in filt.works)
    if clock:
        period = round(SETTLE_INTERVAL_S * 120)
        assert [k for k, s in enumerate(settled, 1) if s] == list(range(1, 26, period))
    else:
        every = filt.est.settle_every
        assert [k for k, s in enumerate(settled, 1) if s] == list(range(1, 26, every))


def test_two_lost_frames_at_one_device_time_are_settled_once(filt):
    filt.frame(time_s=0.0)
    filt.chi2 = 10.0
    filt.pieces["settle"] = [2]
    filt.restart_chi2["settle"] = 10.0
    filt.frame(time_s=1.0, network=None)
    assert filt.works == ["settle"]
    filt.frame(time_s=1.0, network=None)
    assert filt.works == []


@pytest.mark.parametrize("every", [1, 3])
def test_settle_every_and_network_every_of_one_mean_every_frame(monkeypatch, every):
    filt = StandIns(monkeypatch, settle_every=every, network_every=every)
    filt.frame()
    filt.pieces["network"] = [2]
    filt.restart_chi2["network"] = 10.0
    restarts = []
    for _ in range(6):  # on the floor: a restart every network_every-th frame
        filt.frame(budget=30)
        restarts.append(filt.works == ["network"])
    assert sum(restarts) == (6 if every == 1 else 2)
    filt.chi2, filt.pieces["settle"], filt.restart_chi2["settle"] = 10.0, [2], 10.0
    settled = []
    for _ in range(6):  # lost, no network pose: a settling every settle_every-th frame of the streak
        filt.frame(budget=30, network=None)
        settled.append(filt.works == ["settle"])
    assert sum(settled) == (6 if every == 1 else 2)


def noise_adapting(monkeypatch, ratios):
    """StandIns whose group cost ratios each frame are the next of ``ratios`` ((G,) arrays)."""
    filt = StandIns(monkeypatch)
    queue = list(ratios)
    calls = []

    def scripted(predicted, posterior, difference):
        calls.append(1)
        return np.asarray(queue.pop(0), dtype=float)

    monkeypatch.setattr(refined, "group_cost_ratios", scripted)
    return filt, calls


def test_the_process_noise_adapts_down_slowly_and_up_at_once_within_its_bounds(monkeypatch):
    """Each group's fraction of the process noise times its clipped cost ratio (0.25 to 4) to the power
    NOISE_ADAPT_RATE (down) or NOISE_ADAPT_UP (up), kept within [min_noise_scale, 1]."""
    from maghand.classical.refined import NOISE_ADAPT_RATE, NOISE_ADAPT_UP, NOISE_GROUPS

    g = len(NOISE_GROUPS)
    down = [np.full(g, 0.01)] * 40  # far below: clipped at 0.25, each frame x 0.25^0.1
    filt, _ = noise_adapting(monkeypatch, down + [np.full(g, 1.5), np.full(g, 100.0)])
    filt.frame()
    scale = np.ones(g)
    for _ in range(40):
        filt.frame()
        scale = np.clip(scale * 0.25**NOISE_ADAPT_RATE, filt.est.min_noise_scale, 1.0)
        np.testing.assert_allclose(filt.est.noise_scale, scale, rtol=1e-12)
    assert np.all(filt.est.noise_scale == filt.est.min_noise_scale)  # reached its floor, not below
    filt.frame()  # 1.5: up at once
    np.testing.assert_allclose(filt.est.noise_scale, scale * 1.5**NOISE_ADAPT_UP, rtol=1e-12)
    scale = filt.est.noise_scale.copy()
    filt.frame()  # 100: clipped at 4, then at 1
    np.testing.assert_allclose(filt.est.noise_scale, np.minimum(scale * 4.0**NOISE_ADAPT_UP, 1.0), rtol=1e-12)


def test_a_manoeuvre_adapts_the_noise_by_the_first_fits_ratios(monkeypatch):
    from maghand.classical.refined import NOISE_ADAPT_RATE, NOISE_GROUPS

    g = len(NOISE_GROUPS)
    filt, calls = noise_adapting(monkeypatch, [np.full(g, 0.5), np.full(g, 3.0)])
    filt.frame()
    filt.ratio = 3 * MANOEUVRE_ABOVE
    filt.frame()
    assert len(calls) == 1  # once a frame, on its first fit
    np.testing.assert_allclose(filt.est.noise_scale, 0.5**NOISE_ADAPT_RATE, rtol=1e-12)


def test_without_adaptation_no_group_ratios_are_computed(monkeypatch):
    filt = StandIns(monkeypatch, min_noise_scale=1.0)
    called = []
    monkeypatch.setattr(refined, "group_cost_ratios", lambda *a: called.append(1) or np.ones(5))
    filt.frame()
    filt.frame()
    assert called == [] and np.all(filt.est.noise_scale == 1.0)


def test_a_restarts_work_settles_with_settle_calls_then_fits_in_pieces_of_two_calls_at_least(monkeypatch):
    """The real restart work, its settling and fits stand-ins: the settling is told SETTLE_CALLS; each fit piece
    asks for 2 calls, takes what it is allowed, and the work ends when a piece used fewer than it was allowed
    or fewer than 2 of max_iterations are left."""
    from maghand.classical.refined import SETTLE_CALLS, _Work

    est = RefinedEstimator(ForwardModel(), max_iterations=7)
    told = []

    def settle_work(start, data, centre, calls=6):
        told.append(calls)
        yield 0, 1
        return start.copy(), 1

    pieces = []

    def fit_on(pose, data, centre, damping, prior, cap):
        pieces.append(cap)
        return pose, 1.0, 1.0, np.eye(N_PARAMS), np.zeros(N_PARAMS, bool), cap, damping

    est.settle_work = settle_work
    est._fit_on = fit_on
    work = _Work(est._restart_work(POSE, POSE[7:], DATA), "network")
    assert told == [SETTLE_CALLS] and work.need == 1
    used, need = work.work.send((1, DATA))  # the settling's piece
    assert (used, need) == (1, 2)
    used, need = work.work.send((2, DATA))  # a fit of 2
    assert pieces == [2] and (used, need) == (2, 2)
    used, need = work.work.send((3, DATA))  # 3 more: 5 of 7
    with pytest.raises(StopIteration) as done:
        work.work.send((5, DATA))  # 2 left: the last piece takes them
    assert pieces == [2, 3, 2] and done.value.value[1] == 2


@pytest.mark.parametrize(("max_iterations", "expected"), [(1, 2), (2, 2), (7, 7)])
def test_a_tracks_first_fit_may_take_its_calls_but_never_fewer_than_two(monkeypatch, max_iterations, expected):
    """The first frame (no track) fits the network's pose at once with max_iterations calls, at least 2 (one step
    and its check), whatever the frame's budget."""
    stand_ins = StandIns(monkeypatch, max_iterations=max_iterations)
    stand_ins.frame(budget=1)
    assert stand_ins.fits[0][0] == expected
