"""Preprocessing of the paper: coil grid, standardization (Eq. 1), output scaling (Eq. 2), angle unwrap.

These are the NumPy reference transforms; maghand.net.model carries the same
statistics into the Keras graph so that exported models take raw volts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from maghand.angles import wrap_degrees
from maghand.layout import from_grid, to_grid

__all__ = ["Standardizer", "OutputScaler", "unwrap_leap_angles", "to_grid", "from_grid"]

#: Smallest standard deviation (V) a channel is divided by; a channel that never
#: varies (a dead coil) is then centred but not blown up.
MIN_STD_V = 1e-9


@dataclass
class Standardizer:
    """Eq. 1 per marker-and-coil channel: I' = (I - E(I)) / sigma(I).

    The paper standardizes per pickup coil; amplitudes differ between
    markers (resonant frequency), so this project keeps one mean and sigma per
    (marker, coil) channel. Fitted on training frames only.

    Attributes:
        mean, std: (M, 32) in V.
    """

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, voltages: np.ndarray) -> "Standardizer":
        """Fit on training voltages (N, M, 32) V (float64 accumulation)."""
        v = np.asarray(voltages, dtype=np.float64)
        return cls(v.mean(axis=0), np.maximum(v.std(axis=0), MIN_STD_V))

    def transform(self, voltages: np.ndarray) -> np.ndarray:
        """Standardized values (..., M, 32), dimensionless, float32 (the network's input); computed in float64, which
        the fitted mean and std (float64) make of any input."""
        return ((voltages - self.mean) / self.std).astype(np.float32)

    def inverse(self, standardized: np.ndarray) -> np.ndarray:
        """Voltages (..., M, 32) V, float64, of standardized values."""
        return self.std * standardized + self.mean


@dataclass
class OutputScaler:
    """Eq. 2 with the paper's typo corrected: O' = 2 (O - min) / (max - min) - 1, in [-1, 1] on training data.

    The min and max come from the training targets. :meth:`inverse` does not
    clamp: a pose outside the training range maps outside [-1, 1] and back
    to itself, and a network output beyond +-1 de-normalizes to a pose beyond
    anything seen in training (an extrapolation, to be trusted less).

    Attributes:
        low, high: (K,) per-output minimum and maximum, in the outputs' units.
    """

    low: np.ndarray
    high: np.ndarray

    @classmethod
    def fit(cls, targets: np.ndarray) -> "OutputScaler":
        """The range of training targets (N, K), in float64 whatever their type."""
        t = np.asarray(targets, dtype=np.float64)
        low, high = t.min(axis=0), t.max(axis=0)
        flat = high - low < 1e-12  # a constant output: give it a unit range
        return cls(low, np.where(flat, low + 1.0, high))

    @property
    def span(self) -> np.ndarray:
        return self.high - self.low

    def transform(self, targets: np.ndarray) -> np.ndarray:
        """Targets (..., K) in [-1, 1] over the training range, float32; computed in float64 (the range is)."""
        return (2.0 * (targets - self.low) / self.span - 1.0).astype(np.float32)

    def inverse(self, scaled: np.ndarray) -> np.ndarray:
        """Outputs (..., K) in their units, float64, of scaled values (a network's float32 output): the float64 range
        multiplies first, so that no step is taken in float32."""
        return 0.5 * self.span * scaled + (0.5 * self.span + self.low)


def unwrap_leap_angles(angles_deg: np.ndarray) -> np.ndarray:
    """Leap/Unity angles in [0, 360) degrees -> (-180, 180], the paper's fix for the jump at zero."""
    return wrap_degrees(angles_deg)
