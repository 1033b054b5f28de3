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
