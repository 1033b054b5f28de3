"""A recording's field checks (maghand.io.recording.validate) at each boundary, from both sides: the value just
inside accepted, the value just outside refused, naming the field. In memory (a Recording validates itself), so
each case costs microseconds."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from maghand.io.recording import (
    MAX_FRAME_RATE_HZ,
    MAX_TIME_S,
    MIN_TIME_STEP_S,
    WORKING_VOLUME_M,
    Recording,
    RecordingError,
)

N = 6


def recording(**change: Any) -> Recording:
    """A small valid recording (N frames of one marker at 100 Hz, every pose valid at the origin) with the
    named arrays replaced."""
    pose = np.zeros((N, 32))
    pose[:, 6] = 1.0
    arrays: dict[str, Any] = {
        "time": np.arange(N) / 100.0,
        "voltages": np.zeros((N, 1, 32)),
        "pose": pose,
        "valid": np.ones(N, bool),
    }
    arrays.update(change)
    return Recording(**arrays)


def with_pose(column: int, value: float, frame: int = 2, valid: bool = True, name: str = "pose") -> dict:
    pose = np.zeros((N, 32))
    pose[:, 6] = 1.0
    pose[frame, column] = value
    flags = np.ones(N, bool)
    flags[frame] = valid
    return {name: pose} if name == "pose_true" else {"pose": pose, "valid": flags}


@pytest.mark.parametrize("column", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_palm_coordinate_of_two_metres_is_accepted_and_one_beyond_it_refused(column, sign):
    """Each of x, y and z, on either side of the array: +-2 m inside (the bound is inclusive), 1 um beyond it
    refused; in ``pose`` where the frame is flagged valid, in ``pose_true`` always."""
    edge = sign * WORKING_VOLUME_M
    assert recording(**with_pose(column, edge)).pose[2, column] == edge
    assert recording(**with_pose(column, edge, name="pose_true")).pose_true is not None
    beyond = sign * (WORKING_VOLUME_M + 1e-6)
    with pytest.raises(RecordingError, match=r"field 'pose'.*outside the \+-2.0 m volume"):
        recording(**with_pose(column, beyond))
    with pytest.raises(RecordingError, match=r"field 'pose_true'.*outside the"):
        recording(**with_pose(column, beyond, name="pose_true"))
    assert not recording(**with_pose(column, 1e300, valid=False)).valid[2]  # invalid: its value is not checked


def test_palm_orientations_and_finger_angles_at_their_bounds():
    """A quaternion norm within 1e-3 of one, finger angles in (-180, 180]: both sides of each bound."""
    for norm, ok in ((1 + 0.9e-3, True), (1 - 0.9e-3, True), (1 + 1.1e-3, False), (1 - 1.1e-3, False)):
        change = with_pose(6, norm)
        if ok:
            recording(**change)
        else:
            with pytest.raises(RecordingError, match="unit norm"):
                recording(**change)
    recording(**with_pose(7, 180.0))
    recording(**with_pose(31, -179.999))
    for angle in (-180.0, 180.001):
        with pytest.raises(RecordingError, match=r"finger angles .* \(-180, 180\]"):
            recording(**with_pose(7, angle))


def test_the_time_step_bounds_accept_their_own_value_and_refuse_just_below():
    """The shortest step (MIN_TIME_STEP_S) is allowed, a step just under it refused; a mean step of exactly one
    frame at MAX_FRAME_RATE_HZ allowed, a shorter one refused; |time| up to MAX_TIME_S allowed either sign."""
    short = np.r_[0.0, MIN_TIME_STEP_S, np.arange(2, N) / 100.0]
    assert recording(time=short).time[1] == MIN_TIME_STEP_S
    with pytest.raises(RecordingError, match=r"field 'time'.*a step of .* at frame 1, below"):
        recording(time=np.r_[0.0, MIN_TIME_STEP_S * 0.99, np.arange(2, N) / 100.0])
    period = 1.0 / MAX_FRAME_RATE_HZ
    recording(time=np.arange(N) * period * (1 + 1e-9))
    with pytest.raises(RecordingError, match="frames/s"):
        recording(time=np.arange(N) * period * 0.999)
    bursts = np.r_[0.0, 1e-6, 2e-6, 0.03, 0.03 + 1e-6, 0.03 + 2e-6]  # host arrivals read 3 at a time: the mean counts
    assert recording(time=bursts).n_frames == N
    for start in (MAX_TIME_S - 1.0, -MAX_TIME_S):  # the whole recording within the bound
        recording(time=start + np.arange(N) / 100.0)
    with pytest.raises(RecordingError, match=r"beyond 1e\+09 s"):
        recording(time=-MAX_TIME_S - 1.0 + np.arange(N) / 100.0)
    with pytest.raises(RecordingError, match=r"beyond 1e\+09 s"):
        recording(time=MAX_TIME_S + np.arange(N) / 100.0)


def test_the_first_and_the_last_step_are_checked_like_the_others():
    times = np.arange(N) / 100.0
    for k in (1, N - 1):
        repeated = times.copy()
        repeated[k] = repeated[k - 1]
        with pytest.raises(RecordingError, match=f"increase strictly \\(frame {k}\\)"):
            recording(time=repeated)


def test_an_estimate_is_checked_per_hand_and_only_where_finite():
    """extras/estimate of two hands: each hand's palm within +-2 m where its row is finite; a NaN row (no
    estimate) passes, a second hand's palm beyond the volume is refused."""
    estimate = np.full((N, 64), np.nan)
    estimate[:3, :32] = 0.0
    estimate[:3, 6] = 1.0
    estimate[3:, 32:] = 0.0
    estimate[3:, 38] = 1.0
    estimate[4, 32 + 2] = -WORKING_VOLUME_M
    assert recording(extras={"estimate": estimate}).extras["estimate"].shape == (N, 64)
    estimate[4, 32 + 2] = -WORKING_VOLUME_M - 1e-6
    with pytest.raises(RecordingError, match=r"field 'extras/estimate'.*outside the"):
        recording(extras={"estimate": estimate})
