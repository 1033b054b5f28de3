"""The field-consistency check's refusals and its reset (maghand.live.consistency.FieldConsistency): a noise
sigma that is not a positive voltage, the first frame after a reset without a usable pose (none, or one with a
NaN), and after a frame the track carried on without one."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.forward import ForwardModel
from maghand.live.consistency import FieldConsistency
from maghand.sim.simulator import Simulator


@pytest.mark.parametrize("sigma", [0.0, -1e-5, float("nan"), float("inf")])
def test_a_noise_sigma_must_be_a_positive_finite_voltage(sigma):
    with pytest.raises(ValueError, match="noise sigma must be a positive voltage"):
        FieldConsistency(ForwardModel(), noise_v=sigma)


def test_the_first_frame_after_a_reset_needs_a_finite_pose_and_later_ones_do_not():
    rec = Simulator().session("paper", 3, seed=5)
    truth = rec.pose_true
    assert truth is not None
    check = FieldConsistency()
    nan_pose = truth[0].copy()
    nan_pose[10] = np.nan
    for pose in (None, nan_pose):
        with pytest.raises(ValueError, match="first frame after a reset needs a pose"):
            check.check(rec.voltages[0], pose)
    first = check.check(rec.voltages[0], truth[0])
    assert first.per_marker.shape == (rec.n_markers,) and first.score < 3.0
    assert check.check(rec.voltages[1], None).score < 3.0  # the track carries on without a pose
    assert check.check(rec.voltages[2], nan_pose).score < 3.0  # an unusable pose is not needed either
    check.reset()
    with pytest.raises(ValueError, match="first frame after a reset"):
        check.check(rec.voltages[2], None)


def test_after_a_reset_a_poor_start_is_rescued_as_on_a_fresh_check():
    """The reset forgets the streak of distorted frames too: a frame whose start pose is 12 cm off scores above the
    threshold after the tracked fit, so the fallbacks (more steps, the global search) run at once and rescue it,
    on a check that was reset after a distorted streak exactly as on a fresh one."""
    rec = Simulator().session("paper", 2, seed=5)
    truth = rec.pose_true
    assert truth is not None
    poor = truth[1].copy()
    poor[0] += 0.12
    fresh = FieldConsistency().check(rec.voltages[1], poor)
    assert fresh.score < 3.0
    used = FieldConsistency()
    used.check(rec.voltages[0], truth[0])
    for _ in range(3):  # a streak of distorted frames: the voltages of another frame, doubled
        used.check(2 * rec.voltages[1])
    used.reset()
    again = used.check(rec.voltages[1], poor)
    np.testing.assert_array_equal(again.per_marker, fresh.per_marker)


def test_a_start_far_from_every_marker_is_found_by_the_global_search():
    """Started 12 cm off (beyond the tracked fit's and its extra steps' reach at 2 cm a step), each marker is
    found by the coarse search over the grid (the candidate of largest positive projection) and fits to the noise."""
    rec = Simulator().session("paper", 1, seed=5)
    truth = rec.pose_true
    assert truth is not None
    lost = truth[0].copy()
    lost[0] += 0.12
    result = FieldConsistency().check(rec.voltages[0], lost)
    assert np.all(result.per_marker < 3.0), result.per_marker


def test_a_frame_scores_the_mean_of_its_markers_so_one_bent_marker_shows():
    """One marker's 32 voltages shuffled over the coils (a pattern no marker pose produces) and six clean markers:
    that marker alone scores far above the threshold, the median marker as the noise, and the frame's score is the
    mean over the seven (computed here), above the threshold: one distorted marker is enough to call the frame."""
    rec = Simulator().session("paper", 1, seed=5)
    truth = rec.pose_true
    assert truth is not None
    volts = rec.voltages[0].copy()
    volts[2] = volts[2][np.random.default_rng(1).permutation(32)]
    check = FieldConsistency()
    result = check.check(volts, truth[0])
    assert result.per_marker[2] > 7 * check.threshold
    assert np.median(result.per_marker) < check.threshold
    assert result.score == pytest.approx(result.per_marker.sum() / rec.n_markers, rel=1e-12)
    assert result.score > check.threshold
