"""A device profile's scalar fields at their lower bounds (maghand.forward.device.DeviceProfile.from_dict), both
sides of each: the bound itself accepted, just below it refused naming the key; a bool, NaN or text never a
number; and the correction against its formula written out, (V - (B cos phi + Q sin phi)) / (g_marker g_coil)."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.forward.device import SCALAR_LOWER_BOUNDS, DeviceProfile, DeviceProfileError


def profile_dict(**change: object) -> dict:
    data = DeviceProfile.nominal(2, 32).to_dict()
    data.update(change)
    return data


@pytest.mark.parametrize("key", sorted(SCALAR_LOWER_BOUNDS))
def test_each_scalar_accepts_its_bound_and_refuses_just_below_it(key):
    lowest = SCALAR_LOWER_BOUNDS[key]
    assert getattr(DeviceProfile.from_dict(profile_dict(**{key: lowest})), key) == lowest
    below = lowest - 1e-9 if lowest else -1e-12
    with pytest.raises(DeviceProfileError, match=f"'{key}' must be a finite number"):
        DeviceProfile.from_dict(profile_dict(**{key: below}))
    for bad in (True, float("nan"), "0.1", float("inf") if lowest == 0 else float("-inf")):
        with pytest.raises(DeviceProfileError, match=f"'{key}'"):
            DeviceProfile.from_dict(profile_dict(**{key: bad}))


def test_the_correction_removes_the_phased_background_then_both_gains():
    rng = np.random.default_rng(3)
    b, q = rng.normal(0, 1e-4, (2, 32)), rng.normal(0, 1e-4, (2, 32))
    marker, coil = np.array([0.9, 1.2]), rng.uniform(0.9, 1.1, 32)
    phase = 0.3
    unit = DeviceProfile.from_dict(
        profile_dict(
            background_v=b.tolist(),
            background_quadrature_v=q.tolist(),
            marker_gains=marker.tolist(),
            coil_gains=coil.tolist(),
            phase_error_rad=phase,
        )
    )
    volts = rng.normal(0, 1e-2, (4, 2, 32))
    by_hand = (volts - (b * np.cos(phase) + q * np.sin(phase))) / (marker[:, None] * coil[None, :])
    np.testing.assert_allclose(unit.correct(volts), by_hand, rtol=1e-12, atol=1e-18)
