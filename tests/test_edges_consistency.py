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
