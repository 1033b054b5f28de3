"""Angle conventions: the pose vector's (-180, 180] degrees and Leap-style 0..360 degrees."""

from __future__ import annotations

import numpy as np


def wrap_degrees(angles: np.ndarray) -> np.ndarray:
    """Wrap angles (degrees) into (-180, 180], float64 whatever the input's type."""
    wrapped = np.mod(np.asarray(angles, dtype=float) + 180.0, 360.0) - 180.0
    return np.where(wrapped == -180.0, 180.0, wrapped)


def to_leap_degrees(angles: np.ndarray) -> np.ndarray:
    """Angles (degrees) as a Leap Motion / Unity ``eulerAngles`` pipeline reports them: [0, 360), float64."""
    return np.mod(np.asarray(angles, dtype=float), 360.0)


def angle_difference_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Absolute wrapped difference |a - b| in degrees, in [0, 180] (179 vs -179 is 2), float64 whatever the inputs'
    types (the difference is taken in float64: float32 angles differ by less than their own rounding)."""
    return np.abs(wrap_degrees(np.asarray(a, dtype=float) - b))
