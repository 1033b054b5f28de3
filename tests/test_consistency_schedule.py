"""The field-consistency check's schedule (maghand.live.consistency.FieldConsistency), with its fits told what they
find: the constant-velocity prediction, the Gauss-Newton loop's active markers, and which fallbacks a frame runs
(more steps from the track, a refit from the network's pose, the coarse search) during and after a streak of
distorted frames. The fits' physics is tested in tests/test_edges_consistency.py; here the fits are stand-ins
whose chi-squares are set, so each decision is seen on its own, at its boundaries."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from maghand.forward import ForwardModel
from maghand.forward.hand import HandModel
from maghand.live import consistency
from maghand.live.consistency import (
    FALLBACK_INTERVAL,
    GLOBAL_ITERATIONS,
    MAX_ITERATIONS,
    MAX_STEP_M,
    FieldConsistency,
)

M = 7
THRESHOLD = 5.0


@pytest.fixture(scope="module")
def forward():
    return ForwardModel()


def test_the_check_uses_the_model_it_is_given(forward):
    """Its hand, its unit's marker gains and its noise, not the nominal tracker's."""
    device = replace(forward.device, marker_gains=np.linspace(0.8, 1.2, M))
    left = forward.with_hand(HandModel(side="left")).with_device(device)
    check = FieldConsistency(left, noise_v=2e-6)
    assert check.forward is left and check.hand.side == "left" and check.sigma == 2e-6
    np.testing.assert_allclose(check._omega_gain, left.omega_gain)
    assert not np.allclose(check._omega_gain, forward.omega_gain)


class Scripted:
    """Stand-ins for a check's fits: each fit call is recorded (which kind, which markers, how many iterations)
    and answers the chi-squares its kind is told. A fit's positions come back with their height (z) set to its
    kind's label, so the tracked state shows which fit each marker's pose came from; the network pose's markers
    start at height POSE_START."""

    LABEL = {"track": 1.0, "more": 2.0, "pose": 3.0, "global": 4.0}
    POSE_START = -7.0

    def __init__(self, check: FieldConsistency):
        self.check = check
        self.calls: list[tuple[str, list[int], int | None]] = []
        self.answers: dict[str, np.ndarray] = {}
        self._new_frame = True
        check._fit = self.fit
        check._from_pose = self.from_pose
        check._global_start = self.global_start

    def from_pose(self, pose):
        return np.tile([0.05, -0.02, self.POSE_START], (M, 1)), np.tile([0.0, 0.0, 1.0], (M, 1))

    def global_start(self, volts, markers):
        return np.tile([0.0, 0.0, -9.0], (len(markers), 1)), np.tile([0.0, 1.0, 0.0], (len(markers), 1))

    def fit(self, volts, positions, axes, markers, iterations=None):
        if self._new_frame:  # the tracked fit is each frame's first
            kind = "track"
        elif iterations == GLOBAL_ITERATIONS:
            kind = "global"
        elif np.all(positions[:, 2] == self.POSE_START):
            kind = "pose"
        else:
            kind = "more"
        self._new_frame = False
        self.calls.append((kind, [int(m) for m in markers], iterations))
        chi2 = np.asarray(self.answers[kind], dtype=float)[markers]
        moved = positions.copy()
        moved[:, 2] = self.LABEL[kind]
        return chi2.copy(), moved, axes.copy()

    def frame(self, chi2_by_kind: dict, pose=None):
        """Check one frame whose fits answer ``chi2_by_kind`` (kind -> (M,) chi-squares; missing kinds answer the
        track's): the result and the kinds of fit it ran, in order."""
        track = np.asarray(chi2_by_kind["track"], dtype=float)
        self.answers = {k: np.asarray(chi2_by_kind.get(k, track), dtype=float) for k in self.LABEL}
        self.calls = []
        self._new_frame = True
        result = self.check.check(np.zeros((M, 32)), pose)
        return result, [c[0] for c in self.calls]

    def came_from(self) -> list[str]:
        """Which kind of fit each marker's tracked pose came from."""
        names = {v: k for k, v in self.LABEL.items()}
        return [names[z] for z in self.check._state[0][:, 2]]


@pytest.fixture
def scripted(forward):
    check = FieldConsistency(forward, threshold=THRESHOLD)
    return Scripted(check)


POSE = np.zeros(32)
CLEAN = np.ones(M)


def distorted(*markers, value=50.0):
    chi2 = np.ones(M)
    chi2[list(markers)] = value
    return chi2


def test_a_clean_frame_runs_the_track_alone_and_keeps_its_poses(scripted):
    result, kinds = scripted.frame({"track": CLEAN}, POSE)
    assert kinds == ["track"]
    np.testing.assert_array_equal(result.per_marker, CLEAN)
    assert result.score == pytest.approx(1.0)
    assert scripted.came_from() == ["track"] * M


def test_the_first_frame_after_a_reset_starts_from_the_pose_and_does_not_refit_from_it_again(scripted):
    """The start after a reset is the pose's markers already: a marker left above the threshold goes on to more
    steps and the search, not to a second fit from the same pose."""
    result, kinds = scripted.frame({"track": distorted(2), "more": distorted(2), "global": CLEAN}, POSE)
    assert kinds == ["track", "more", "global"]
    assert scripted.calls[1][1] == [2] and scripted.calls[2][1] == [2]
    assert result.per_marker[2] == 1.0


def test_a_tracked_frame_with_a_bad_marker_runs_more_steps_then_the_pose_then_the_search_on_it_alone(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    result, kinds = scripted.frame({"track": distorted(3), "more": distorted(3), "pose": distorted(3)}, POSE)
    assert kinds == ["track", "more", "pose", "global"]
    more, pose, search = scripted.calls[1:]
    assert more[1] == pose[1] == search[1] == [3]
    assert more[2] is None and pose[2] is None and search[2] == GLOBAL_ITERATIONS
    # the more steps start where the track ended, the pose's fit from the pose's markers
    assert result.per_marker[3] == 50.0  # nothing better was found


def test_without_a_pose_the_pose_fallback_is_skipped(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    _, kinds = scripted.frame({"track": distorted(3), "more": distorted(3)}, None)
    assert kinds == ["track", "more", "global"]
    nan_pose = POSE.copy()
    nan_pose[5] = np.nan
    scripted.frame({"track": CLEAN}, POSE)  # the streak ended: the next distorted frame runs its fallbacks
    _, kinds = scripted.frame({"track": distorted(3), "more": distorted(3)}, nan_pose)
    assert kinds == ["track", "more", "global"]


def test_a_marker_the_more_steps_rescue_goes_no_further_and_the_others_do(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    more = distorted(1, 4)
    more[1] = 1.5
    result, kinds = scripted.frame({"track": distorted(1, 4), "more": more, "pose": distorted(4)}, POSE)
    assert kinds == ["track", "more", "pose", "global"]
    assert scripted.calls[1][1] == [1, 4] and scripted.calls[2][1] == [4] and scripted.calls[3][1] == [4]
    assert result.per_marker[1] == 1.5
    assert scripted.came_from() == ["track", "more", "track", "track", "track", "track", "track"]


@pytest.mark.parametrize("stage", ["more", "pose", "global"])
def test_each_fallback_keeps_a_fit_only_where_it_is_strictly_better(stage, scripted):
    scripted.frame({"track": CLEAN}, POSE)
    answers = {"track": distorted(2, 5), "more": distorted(2, 5), "pose": distorted(2, 5), "global": distorted(2, 5)}
    better = distorted(2, 5)
    better[2] = 49.0  # marker 2: better by a little; marker 5: equal (50), kept from the track
    answers[stage] = better
    result, _ = scripted.frame(answers, POSE)
    assert result.per_marker[2] == 49.0 and result.per_marker[5] == 50.0
    came = scripted.came_from()
    assert came[2] == stage
    assert came[5] == "track"  # an equal chi-square changes nothing


def test_a_marker_exactly_at_the_threshold_is_not_refitted(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    _, kinds = scripted.frame({"track": distorted(3, value=THRESHOLD)}, POSE)
    assert kinds == ["track"]
    # and one just above is
    _, kinds = scripted.frame({"track": distorted(3, value=THRESHOLD + 1e-9)}, POSE)
    assert kinds[0] == "track" and len(kinds) > 1


def test_a_marker_the_more_steps_bring_to_the_threshold_goes_no_further(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    _, kinds = scripted.frame({"track": distorted(3), "more": distorted(3, value=THRESHOLD)}, POSE)
    assert kinds == ["track", "more"]


def test_a_marker_the_pose_rescues_skips_the_search(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    _, kinds = scripted.frame({"track": distorted(3), "more": distorted(3), "pose": CLEAN}, POSE)
    assert kinds == ["track", "more", "pose"]


def test_during_a_streak_of_distorted_frames_the_fallbacks_run_on_its_first_frame_and_every_interval(scripted):
    """A frame whose markers stay above the threshold whatever is tried: the fallbacks run on the streak's first
    frame and on every FALLBACK_INTERVAL-th; the frames between run the track alone; a clean frame ends the
    streak, and the next distorted frame starts a new one with its fallbacks."""
    scripted.frame({"track": CLEAN}, POSE)
    bad = {"track": distorted(0, 1, 2, 3, 4, 5, 6)}
    ran = []
    for _ in range(2 * FALLBACK_INTERVAL + 1):
        _, kinds = scripted.frame(bad, POSE)
        ran.append(len(kinds) > 1)
    expected = [n == 1 or n % FALLBACK_INTERVAL == 0 for n in range(1, 2 * FALLBACK_INTERVAL + 2)]
    assert ran == expected
    assert scripted.check._streak == 2 * FALLBACK_INTERVAL + 1
    scripted.frame({"track": CLEAN}, POSE)
    assert scripted.check._streak == 0
    _, kinds = scripted.frame(bad, POSE)
    assert len(kinds) > 1 and scripted.check._streak == 1


def test_a_fresh_check_runs_the_fallbacks_on_its_first_distorted_frame(forward):
    scripted = Scripted(FieldConsistency(forward, threshold=THRESHOLD))
    _, kinds = scripted.frame({"track": distorted(0, 1, 2, 3, 4, 5, 6)}, POSE)
    assert kinds == ["track", "more", "global"]
    assert scripted.check._streak == 1


def test_a_frame_the_fallbacks_rescue_ends_the_streak_and_one_at_the_threshold_does_too(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    # the track's mean is above the threshold, but the search brings every marker back
    scripted.frame({"track": distorted(0, 1, 2, 3, 4, 5, 6), "global": CLEAN}, POSE)
    assert scripted.check._streak == 0
    at = np.full(M, THRESHOLD)
    scripted.frame({"track": distorted(0, 1, 2, 3, 4, 5, 6), "global": at}, POSE)
    assert scripted.check._streak == 0  # a score at the threshold is not distorted
    # a mean above the threshold with the track alone starts a streak; a mean at it does not
    scripted.frame({"track": at}, POSE)
    assert scripted.check._streak == 0
    scripted.frame({"track": np.full(M, THRESHOLD + 0.5), "global": np.full(M, THRESHOLD + 0.5)}, POSE)
    assert scripted.check._streak == 1


def test_one_marker_far_above_the_threshold_makes_a_distorted_frame_and_a_streak(scripted):
    """The frame's score is its markers' mean: one marker far enough above the threshold (the rest clean) starts a
    streak and continues it."""
    scripted.frame({"track": CLEAN}, POSE)
    one = distorted(3, value=7 * THRESHOLD + 1)  # mean (7 * T + 1 + 6) / 7 > T
    scripted.frame({"track": one}, POSE)
    assert scripted.check._streak == 1
    scripted.frame({"track": one}, POSE)
    assert scripted.check._streak == 2


def test_the_state_carries_the_last_two_fits(scripted):
    scripted.frame({"track": CLEAN}, POSE)
    first, axes = scripted.check._state
    assert scripted.check._previous is None
    assert not np.allclose(first, axes)  # positions and axes told apart
    scripted.frame({"track": CLEAN}, POSE)
    np.testing.assert_array_equal(scripted.check._previous, first)


def test_the_prediction_carries_the_track_at_constant_velocity_each_step_capped(forward):
    check = FieldConsistency(forward)
    assert check._predicted() is None
    positions = np.arange(M * 3, dtype=float).reshape(M, 3) * 1e-3
    axes = np.tile([0.0, 0.0, 1.0], (M, 1))
    check._state = (positions, axes)
    p, n = check._predicted()
    np.testing.assert_array_equal(p, positions)  # one fit only: no velocity yet
    p[0, 0] = 9.0
    n[0, 0] = 9.0
    assert positions[0, 0] == 0.0 and axes[0, 0] == 0.0  # copies: the track is not moved by its user
    velocity = np.zeros((M, 3))
    velocity[0] = [0.005, -0.005, 0.0]  # within the cap
    velocity[1] = [0.05, -0.05, 0.03]  # beyond it both ways
    check._previous = positions - velocity
    p, _ = check._predicted()
    expected = positions + np.clip(velocity, -MAX_STEP_M, MAX_STEP_M)
    np.testing.assert_allclose(p, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(p[1] - positions[1], [MAX_STEP_M, -MAX_STEP_M, MAX_STEP_M], atol=1e-15)
    np.testing.assert_allclose(p[0] - positions[0], [0.005, -0.005, 0.0], atol=1e-15)


class Steps:
    """A stand-in for the compiled step: each marker's chi-square falls by one a step and its gain is told."""

    def __init__(self, gains: dict[int, list[float]]):
        self.gains = gains  # marker -> the gain of each of its steps
        self.seen: list[list[int]] = []
        self.count = dict.fromkeys(gains, 0)

    def __call__(self, volts, positions, axes, markers):
        markers = [int(m) for m in markers]
        self.seen.append(markers)
        gain = np.array([self.gains[m][self.count[m]] for m in markers])
        for m in markers:
            self.count[m] += 1
        chi2 = np.array([10.0 - self.count[m] for m in markers])
        return chi2, positions + 1.0, axes, gain


def test_the_fit_steps_each_marker_until_its_step_would_remove_no_more_than_the_criterion(forward):
    check = FieldConsistency(forward)
    crit = consistency.CONVERGED_CHI2
    steps = Steps({0: [5.0, crit, 9.0], 1: [5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0], 2: [crit * 0.5, 9.0]})
    check._step = steps
    markers = np.array([0, 1, 2])
    chi2, positions, _ = check._fit(np.zeros((M, 32)), np.zeros((3, 3)), np.tile([0.0, 0, 1], (3, 1)), markers)
    # marker 2 converged after one step, marker 0 after two (a gain at the criterion is converged), 1 ran the cap
    assert steps.seen == [[0, 1, 2], [0, 1], [1]][:MAX_ITERATIONS]
    assert steps.count == {0: 2, 1: MAX_ITERATIONS, 2: 1}
    np.testing.assert_array_equal(chi2, [8.0, 10.0 - MAX_ITERATIONS, 9.0])
    np.testing.assert_array_equal(positions[:, 0], [2.0, MAX_ITERATIONS, 1.0])


def test_the_fit_takes_the_iterations_it_is_told_and_stops_when_every_marker_converged(forward):
    check = FieldConsistency(forward)
    steps = Steps({0: [5.0] * 20, 1: [5.0] * 20})
    check._step = steps
    check._fit(np.zeros((M, 32)), np.zeros((2, 3)), np.tile([0.0, 0, 1], (2, 1)), np.array([0, 1]), GLOBAL_ITERATIONS)
    assert steps.count == {0: GLOBAL_ITERATIONS, 1: GLOBAL_ITERATIONS}
    done = Steps({0: [0.0, 9.0], 1: [0.0, 9.0]})
    check._step = done
    chi2, _, _ = check._fit(np.zeros((M, 32)), np.zeros((2, 3)), np.tile([0.0, 0, 1], (2, 1)), np.array([0, 1]), 8)
    assert done.seen == [[0, 1]]
    np.testing.assert_array_equal(chi2, [9.0, 9.0])
