"""The plausibility checks of the live path (maghand.live.plausibility) at their boundaries."""

import json

import numpy as np
import pytest

from maghand.live.plausibility import input_warnings, output_warnings


def test_the_no_signal_threshold_is_strict_at_its_boundary():
    """A frame whose peak equals MIN_SIGNAL_V carries a signal (the check is <, documented as the smallest peak
    that counts); one a hair below does not; the sign of the peak does not matter."""
    from maghand.live.plausibility import MIN_SIGNAL_V

    volts = np.zeros((7, 32))
    volts[3, 17] = -MIN_SIGNAL_V
    assert input_warnings(volts) == []
    volts[3, 17] = -MIN_SIGNAL_V * (1 - 1e-9)
    assert input_warnings(volts) == ["no signal"]
    assert input_warnings(volts, min_signal_v=MIN_SIGNAL_V / 2) == []


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("end", [0, 1])
def test_the_working_volume_is_inclusive_at_each_of_its_six_faces(axis, end):
    from maghand.live.plausibility import WORKING_VOLUME_M

    pose = np.r_[0.0, 0.0, 0.12, 0, 0, 0, 1, np.zeros(25)]
    bound = WORKING_VOLUME_M[axis][end]
    pose[axis] = bound
    assert output_warnings(pose) == []
    pose[axis] = bound + (1e-9 if end else -1e-9)
    assert output_warnings(pose) == ["outside working volume"]


def test_the_quaternion_norm_tolerance_at_its_boundary():
    from maghand.live.plausibility import QUATERNION_NORM_TOLERANCE

    pose = np.r_[0.0, 0.0, 0.12, 0, 0, 0, 1, np.zeros(25)]
    for factor, warned in (
        (1 + 0.99 * QUATERNION_NORM_TOLERANCE, False),
        (1 - 0.99 * QUATERNION_NORM_TOLERANCE, False),
        (1 + 1.01 * QUATERNION_NORM_TOLERANCE, True),
        (1 - 1.01 * QUATERNION_NORM_TOLERANCE, True),
    ):
        scaled = pose.copy()
        scaled[3:7] *= factor
        assert ("non-unit quaternion" in output_warnings(scaled)) is warned


def test_no_signal_and_implausible_poses_are_flagged():
    assert input_warnings(np.zeros((7, 32))) == ["no signal"]
    assert input_warnings(np.full((7, 32), 1e-2)) == []
    good = np.r_[0.0, 0.0, 0.12, 0, 0, 0, 1, np.zeros(25)]
    assert output_warnings(good) == []
    far = good.copy()
    far[0] = 1e8
    assert "outside working volume" in output_warnings(far)
    bad_q = good.copy()
    bad_q[3:7] = 0
    assert "non-unit quaternion" in output_warnings(bad_q)
    nan = good.copy()
    nan[5] = np.nan
    assert output_warnings(nan) == ["non-finite output"]


def test_strict_json_records():
    from maghand.live.plausibility import finite_list

    record = {"palm_position": finite_list(np.array([np.nan, 1.0, np.inf]), 6)}
    assert json.loads(json.dumps(record, allow_nan=False)) == {"palm_position": [None, 1.0, None]}


def test_a_records_values_are_rounded_whether_or_not_one_is_missing():
    """finite_list rounds to ``decimals`` on both of its paths: every value finite (one call), and a frame with a
    NaN (value by value, None in its place)."""
    from maghand.live.plausibility import finite_list

    assert finite_list(np.array([0.1234567, -2.0004999]), 3) == [0.123, -2.0]
    assert finite_list(np.array([0.1234567, np.nan, -2.0004999, -np.inf]), 3) == [0.123, None, -2.0, None]
