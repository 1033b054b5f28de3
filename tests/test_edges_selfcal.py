"""Calibration without truth's frame count at its boundary (maghand.classical.selfcal.self_calibrate): MIN_FRAMES
usable frames pass on to the next check (here: zero voltages, refused for that), one fewer is refused naming the
count; a frame without a start pose or with a non-finite voltage is not usable; a marker count of another
tracker is refused first."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.classical.calibrate import CalibrationError
from maghand.classical.selfcal import MIN_FRAMES, self_calibrate
from maghand.forward import ForwardModel


def frames(n: int, markers: int = 7) -> tuple[np.ndarray, np.ndarray]:
    poses = np.zeros((n, 32))
    poses[:, 6], poses[:, 2] = 1.0, 0.1
    return np.zeros((n, markers, 32)), poses


def test_min_frames_usable_frames_pass_and_one_fewer_is_refused():
    model = ForwardModel(noise_v=8e-5)
    volts, poses = frames(MIN_FRAMES)
    with pytest.raises(CalibrationError, match="every voltage is zero"):  # past the count: the signal check
        self_calibrate(volts, poses, model)
    poses[7, 3] = np.nan  # one frame without a start pose
    with pytest.raises(CalibrationError, match=f"{MIN_FRAMES - 1} frames with a start pose; .* at least {MIN_FRAMES}"):
        self_calibrate(volts, poses, model)
    volts, poses = frames(MIN_FRAMES)
    volts[0, 2, 5] = np.inf  # one frame with a voltage that is not finite
    with pytest.raises(CalibrationError, match=f"{MIN_FRAMES - 1} frames with a start pose"):
        self_calibrate(volts, poses, model)
    with pytest.raises(CalibrationError, match="6 markers, the nominal tracker has 7"):
        self_calibrate(*frames(MIN_FRAMES, markers=6), model)
