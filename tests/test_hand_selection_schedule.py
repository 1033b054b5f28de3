"""How a HandSelectingEstimator (maghand.classical.refined) schedules its hypotheses, with stand-ins whose
residuals are told: which is fitted on each frame with and without the device clock, which one's pose a frame
reports, what each hypothesis is coasted over, and when a phase is decided and what the next one starts from."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.classical.refined import (
    SELECT_INTERVAL_S,
    SELECT_SKIP,
    SIDE_FRAMES,
    HandSelectingEstimator,
    RefinedFrame,
    trimmed_mean,
)
from maghand.forward import ForwardModel, HandModel


class Hypothesis:
    """A stand-in RefinedEstimator: its residual per frame is told; it records the frames it was stepped on and
    what it was coasted over."""

    def __init__(self, name: str, residuals, settling: bool = False, iterations: int = 3) -> None:
        self.name, self.residuals, self.settling, self.iterations = name, list(residuals), settling, iterations
        self.stepped: list[tuple[int, float | None, int | None]] = []
        self.networks: list[np.ndarray | None] = []
        self.model = ForwardModel().with_hand(HandModel("left" if name.startswith("l") else "right"))
        self.coasted: list[int] = []
        # what RefinedEstimator.continue_track reads of the track it continues
        self._history, self._frames, self._track = [np.full(32, len(name))], 7, None
        self.noise_scale, self.coil_gains = np.ones(7), np.full(32, 1.01)
        self.dof = 7 * 32 - 31

    def step(self, volts, network_pose, time_s=None, budget=None) -> RefinedFrame:
        k = len(self.stepped)
        self.stepped.append((int(volts[0, 0]), time_s, budget))
        self.networks.append(network_pose)
        pose = np.full(32, float(len(self.name)))
        return RefinedFrame(pose, self.residuals[k], 1e-3, np.ones(7), self.name, self.iterations)

    def coast(self, frames: int) -> None:
        self.coasted.append(int(frames))


def _selecting(right, left, **settings) -> HandSelectingEstimator:
    """The side still to choose (the size told): two hypotheses, replaced by the stand-ins."""
    selecting = HandSelectingEstimator(ForwardModel(), hand_scale=1.0, **settings)
    assert set(selecting.hypotheses) == {("right", 1.0), ("left", 1.0)} and selecting.side is None
    selecting.hypotheses = {("right", 1.0): right, ("left", 1.0): left}
    return selecting


def _frame(k: int) -> np.ndarray:
    return np.full((7, 32), float(k))  # the frame's index in its first value: the stand-ins record it


def test_without_the_clock_every_hypothesis_is_fitted_to_every_frame_and_the_best_reported():
    right, left = Hypothesis("right", [5.0, 1.0, 1.0, 1.0]), Hypothesis("le", [1.0, 9.0, 9.0, 9.0])
    selecting = _selecting(right, left, frame_calls=9)
    frames = [selecting.step(_frame(k), None) for k in range(4)]
    assert [s[0] for s in right.stepped] == [0, 1, 2, 3] == [s[0] for s in left.stepped]
    assert all(s[2] == 9 for s in right.stepped + left.stepped)  # each hypothesis's step within frame_calls
    # the best so far (the lowest trimmed mean of its residuals, the worst fifth left out) is the frame's: both
    # unscored at first (the first side), then left (1 against 5), then right (mean 3 against 5; 1 against 5)
    assert [f.start for f in frames] == ["right", "le", "right", "right"]
    assert all(f.iterations == 6 for f in frames)  # every hypothesis's calls counted
    assert selecting._residuals[("left", 1.0)] == [1.0, 9.0, 9.0, 9.0]


def test_a_hypothesis_settling_a_lost_track_is_not_reported_while_another_holds():
    right, left = Hypothesis("right", [5.0] * 3), Hypothesis("le", [1.0] * 3)
    selecting = _selecting(right, left)
    selecting.step(_frame(0), None)
    left.settling = True  # the better score, but its pose is stale while it settles
    assert selecting.step(_frame(1), None).start == "right"
    right.settling = True  # all settling: the best score again
    assert selecting.step(_frame(2), None).start == "le"


def test_with_the_clock_the_best_is_fitted_every_frame_and_the_other_every_select_interval():
    n = 8
    right, left = Hypothesis("right", [1.0] * n), Hypothesis("le", [4.0] * n)
    selecting = _selecting(right, left)
    times = [0.0, 0.0, 0.02, SELECT_INTERVAL_S, SELECT_INTERVAL_S + 0.01, 0.005, 0.006, 1.0]
    for k, t in enumerate(times):
        selecting.step(_frame(k), None, time_s=t)
    assert [s[0] for s in right.stepped] == list(range(n))  # right is the best from its first score on
    assert [s[1] for s in right.stepped] == times  # with the frame's time
    # the other: on the first frame (none fitted yet; not again at the same time), once SELECT_INTERVAL_S of
    # device time has passed since its last fit (exactly), when the clock went back, and after a second
    assert [s[0] for s in left.stepped] == [0, 3, 5, 7]
    assert [s[1] for s in left.stepped] == [times[k] for k in (0, 3, 5, 7)]
    # a hypothesis fitted every few frames predicts the frames it did not see: coasted over the gap first
    assert left.coasted == [0, 2, 1, 1] and right.coasted == [0] * n


def test_with_the_clock_the_other_fitted_is_the_one_that_waited_longest():
    selecting = HandSelectingEstimator(ForwardModel(), sides=("right", "left"), hand_scale=None)
    keys = list(selecting.hypotheses)
    assert len(keys) == 2
    a, b, c = Hypothesis("a", [1.0] * 9), Hypothesis("bb", [2.0] * 9), Hypothesis("ccc", [3.0] * 9)
    selecting.hypotheses = {("right", 1.0): a, ("left", 1.0): b, ("x", 1.0): c}
    selecting._residuals = {key: [] for key in selecting.hypotheses}
    selecting._seen = {key: -1 for key in selecting.hypotheses}
    for k, t in enumerate([0.0, 0.1, 0.2, 0.3]):
        selecting.step(_frame(k), None, time_s=t)
    assert [s[0] for s in a.stepped] == [0, 1, 2, 3]
    # never fitted counts as waited longest (the first of them on a tie); then the one fitted longest ago
    assert [s[0] for s in b.stepped] == [0, 2] and [s[0] for s in c.stepped] == [1, 3]


def test_the_side_is_decided_after_side_frames_by_the_trimmed_mean_and_the_next_phase_continues_its_track():
    right = Hypothesis("right", [1.0] * SELECT_SKIP + [3.0] * 20)
    left = Hypothesis("le", [9.0] * SELECT_SKIP + [2.0] * 20)  # worse at first: the first frames are skipped
    selecting = _selecting(right, left)
    for k in range(SIDE_FRAMES - 1):
        selecting.step(_frame(k), None)
        assert selecting.side is None
    # each score leaves out the first SELECT_SKIP frames (by them right would be the better)
    assert selecting._scores() == {("right", 1.0): 3.0, ("left", 1.0): 2.0}
    assert trimmed_mean(left.residuals[: SIDE_FRAMES - 1]) > trimmed_mean(right.residuals[: SIDE_FRAMES - 1])
    selecting.step(_frame(SIDE_FRAMES - 1), None)
    assert selecting.side == "left" and selecting.scale == 1.0
    (key, decided), *rest = selecting.hypotheses.items()
    assert key == ("left", 1.0) and not rest
    assert decided.model.side == "left"
    # the decided hypothesis continues the best one's track: its history, frame count and learned coil gains
    np.testing.assert_array_equal(decided._history[0], left._history[0])
    assert decided.frame_count == 7 and np.all(decided.coil_gains == 1.01)
    assert left.coasted[-1] == 0  # coasted to the last frame (it was fitted on it)


@pytest.mark.parametrize("sides", [("right",), ("left",)])
def test_a_told_side_and_size_is_one_hypothesis_stepped_as_it_is(sides):
    selecting = HandSelectingEstimator(ForwardModel(), sides=sides, hand_scale=1.0, refine_size=False)
    assert selecting.side == sides[0] and selecting.size_settled
    stand_in = Hypothesis(sides[0], [1.0])
    selecting.hypotheses = {(sides[0], 1.0): stand_in}
    network = np.full(32, 0.5)
    frame = selecting.step(_frame(0), network, time_s=0.5, budget=11)
    assert stand_in.stepped == [(0, 0.5, 11)] and frame.iterations == 3
    assert stand_in.networks[0] is network


def test_unscored_hypotheses_score_infinity_and_a_score_needs_more_than_select_skip_frames():
    right, left = Hypothesis("right", [1.0] * 9), Hypothesis("le", [2.0] * 9)
    selecting = _selecting(right, left)
    assert selecting._scores() == {("right", 1.0): np.inf, ("left", 1.0): np.inf}
    selecting._residuals = {("right", 1.0): [4.0, 1.0, 1.0, 1.0, 1.0], ("left", 1.0): [1.0] * SELECT_SKIP + [9.0]}
    # at SELECT_SKIP residuals, all of them (trimmed); past it, those after the skip
    assert selecting._scores() == {("right", 1.0): 1.0, ("left", 1.0): 9.0}


def test_while_undecided_the_model_and_side_are_the_best_hypothesis():
    right, left = Hypothesis("right", [3.0] * 4), Hypothesis("le", [1.0] * 4)
    selecting = _selecting(right, left)
    selecting.step(_frame(0), None)
    assert selecting.side is None
    assert selecting.model is left.model and selecting.current_side() == "left"
    right.residuals[1:] = [0.1] * 3
    for k in (1, 2, 3):
        selecting.step(_frame(k), None)
    assert selecting.model is right.model and selecting.current_side() == "right"


def test_the_size_phases_step_through_scale_steps_each_after_scale_frames_to_the_parabolas_vertex():
    """The side told, the size not: three sizes, the estimate and a step either side; decided after SCALE_FRAMES
    (not SIDE_FRAMES) frames at the vertex of the parabola through their scores, then the finer step; after the
    last step the size is chosen and (refine_size, the default) refined from there."""
    from maghand.classical.refined import SCALE_FRAMES, SCALE_STEPS, parabola_vertex

    selecting = HandSelectingEstimator(ForwardModel(), sides=("right",))
    assert selecting.refine_size is True and selecting.side == "right" and selecting.scale is None
    sizes = sorted(scale for _, scale in selecting.hypotheses)
    np.testing.assert_allclose(sizes, [1.0 - SCALE_STEPS[0], 1.0, 1.0 + SCALE_STEPS[0]])

    def stand_ins():
        # scores of a parabola whose minimum is at 1.05: residual 1 + 100 (size - 1.05)^2
        return {("right", v): Hypothesis(f"r{v}", [1.0 + 100 * (v - 1.05) ** 2] * 40) for _, v in selecting.hypotheses}

    selecting.hypotheses = stand_ins()
    for k in range(SCALE_FRAMES - 1):
        selecting.step(_frame(k), None)
    assert selecting.scale is None and len(selecting.hypotheses) == 3 and selecting._stage == 0
    scores = selecting._scores()
    selecting.step(_frame(SCALE_FRAMES - 1), None)
    expected = parabola_vertex(np.array(sizes), np.array([scores[("right", v)] for v in sizes]))
    assert expected == pytest.approx(1.05, abs=1e-9)
    assert selecting._stage == 1 and selecting.scale is None
    finer = sorted(scale for _, scale in selecting.hypotheses)
    np.testing.assert_allclose(finer, [expected - SCALE_STEPS[1], expected, expected + SCALE_STEPS[1]])
    selecting.hypotheses = stand_ins()
    selecting._residuals = {key: [] for key in selecting.hypotheses}
    selecting._seen = {key: selecting._frame_index - 1 for key in selecting.hypotheses}
    for k in range(SCALE_FRAMES):
        selecting.step(_frame(k), None)
    assert selecting.scale == pytest.approx(1.05, abs=1e-9) and len(selecting.hypotheses) == 1
    refiner = selecting.size_refiner
    assert refiner is not None and not selecting.size_settled
    assert refiner.fitted == pytest.approx(1.05, abs=1e-9)


def test_without_refine_size_the_chosen_size_is_final():
    from maghand.classical.refined import SCALE_FRAMES

    selecting = HandSelectingEstimator(ForwardModel(), sides=("right",), refine_size=False)
    for stage in range(2):
        selecting.hypotheses = {
            key: Hypothesis(f"r{key[1]}", [1.0 + abs(key[1] - 1.0)] * 40) for key in selecting.hypotheses
        }
        selecting._residuals = {key: [] for key in selecting.hypotheses}
        for k in range(SCALE_FRAMES):
            selecting.step(_frame(k), None)
    assert selecting.scale is not None and selecting.size_refiner is None and selecting.size_settled


def test_the_side_decided_is_the_lower_scoring_one_whichever_it_is():
    """Right explains the frames better than left: right is chosen (not the first side in any order)."""
    right, left = Hypothesis("right", [1.0] * 20), Hypothesis("le", [2.0] * 20)
    selecting = _selecting(right, left)
    for k in range(SIDE_FRAMES):
        selecting.step(_frame(k), None)
    assert selecting.side == "right" and list(selecting.hypotheses) == [("right", 1.0)]


def test_the_refined_size_starts_with_the_spread_of_the_last_stages_curvature_over_its_scored_frames():
    """After the last size stage, the refiner's standard deviation is selection_std of the last stage's sizes and
    scores over the frames scored (SCALE_FRAMES less the SELECT_SKIP not scored) at the hypotheses' degrees of
    freedom: a curvature that is neither floored nor the start spread, so that both the frames and the spread
    show."""
    from maghand.classical.handsize import SELECTION_STD_FLOOR, START_STD, selection_std
    from maghand.classical.refined import SCALE_FRAMES, SCALE_STEPS

    selecting = HandSelectingEstimator(ForwardModel(), sides=("right",))
    for _ in range(len(SCALE_STEPS)):
        sizes = np.array(sorted(scale for _, scale in selecting.hypotheses))
        scores = 1.0 + 2.0 * (sizes - 1.05) ** 2
        selecting.hypotheses = {("right", v): Hypothesis(f"r{v}", [s] * 40) for v, s in zip(sizes, scores)}
        selecting._residuals = {key: [] for key in selecting.hypotheses}
        selecting._seen = {key: selecting._frame_index - 1 for key in selecting.hypotheses}
        for k in range(SCALE_FRAMES):
            selecting.step(_frame(k), None)
    refiner = selecting.size_refiner
    assert refiner is not None
    expected = selection_std(sizes, scores, SCALE_FRAMES - SELECT_SKIP, 7 * 32 - 31)
    assert SELECTION_STD_FLOOR < expected < START_STD
    assert refiner.std == pytest.approx(expected, rel=1e-9)


def test_with_the_clock_the_best_hypothesis_counts_as_just_fitted():
    """Three hypotheses, one other due every frame: a, then b, then c the best; on the third frame the other due
    is a (fitted on frame 0), not b (fitted as the best on frame 1)."""
    selecting = HandSelectingEstimator(ForwardModel(), sides=("right", "left"), hand_scale=None)
    a, b, c = Hypothesis("a", [2.0] * 3), Hypothesis("bb", [1.0] * 3), Hypothesis("ccc", [0.5] * 3)
    selecting.hypotheses = {("right", 1.0): a, ("left", 1.0): b, ("x", 1.0): c}
    selecting._residuals = {key: [] for key in selecting.hypotheses}
    selecting._seen = {key: -1 for key in selecting.hypotheses}
    for k, t in enumerate([0.0, 0.1, 0.2]):
        selecting.step(_frame(k), None, time_s=t)
    assert [s[0] for s in a.stepped] == [0, 2]  # the best on frame 0, the other due on frame 2
    assert [s[0] for s in b.stepped] == [0, 1] and [s[0] for s in c.stepped] == [1, 2]
