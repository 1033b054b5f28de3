"""The hand size option (maghand.forward.hand.HandModel.scaled) against the default hand: every joint and the
palm's markers ``scale`` times as far from the palm, the marker axes unchanged, side and mounting kept, and
scale 1 the default hand itself."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.forward.hand import HandModel


def flat(n: int = 1) -> np.ndarray:
    pose = np.zeros((n, 32))
    pose[:, 6] = 1.0
    return pose


@pytest.mark.parametrize("side, mounting", [("right", "nail"), ("left", "along")])
@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_a_scaled_hand_is_the_default_hand_scale_times_larger(side, mounting, scale):
    base = HandModel(side, fingertip_mounting=mounting)
    big = base.scaled(scale)
    assert big.side == side and big.fingertip_mounting == mounting
    pose = flat()
    pose[0, 7:] = np.random.default_rng(1).uniform(0, 30, 25)  # bent fingers: lengths, not the flat layout
    ours, theirs = big.forward(pose), base.forward(pose)
    np.testing.assert_allclose(ours["joints"], scale * theirs["joints"], atol=1e-12)
    np.testing.assert_allclose(ours["marker_positions"][0, 5:], scale * theirs["marker_positions"][0, 5:], atol=1e-12)
    np.testing.assert_allclose(ours["marker_axes"], theirs["marker_axes"], atol=1e-12)
    assert not np.allclose(ours["marker_positions"][0, :5], theirs["marker_positions"][0, :5], atol=1e-4)


def test_scale_one_is_the_default_hand():
    for side in ("right", "left"):
        base = HandModel(side)
        np.testing.assert_array_equal(
            base.scaled(1.0).forward(flat())["marker_positions"], base.forward(flat())["marker_positions"]
        )


def test_the_noise_sigma_is_the_reference_peak_over_the_snr_as_an_amplitude_ratio():
    """noise_sigma_v: dB of amplitude, sigma = peak / 10^(snr / 20) (40 dB: a hundredth of it); the peak is the
    median-frequency marker's largest coil voltage 100 mm above the array centre, axis +z; a default model's
    noise is that at 40 dB."""
    from maghand.forward.model import REFERENCE_POSITION_M, ForwardModel, noise_sigma_v, reference_peak_v
    from maghand.forward.physics import Tracker

    tracker = Tracker()
    m = tracker.markers.n_markers
    volts = tracker.voltages(np.broadcast_to(REFERENCE_POSITION_M, (1, m, 3)), np.broadcast_to((0, 0, 1.0), (1, m, 3)))
    median = np.argsort(tracker.markers.frequencies_hz)[m // 2]
    peak = np.abs(volts[0, median]).max()
    assert reference_peak_v(tracker) == pytest.approx(peak, rel=1e-12)
    assert noise_sigma_v(tracker, 40.0) == pytest.approx(peak / 100, rel=1e-12)
    assert noise_sigma_v(tracker, 26.0) == pytest.approx(peak / 10**1.3, rel=1e-12)
    assert ForwardModel(tracker).noise_v == pytest.approx(peak / 100, rel=1e-12)


def test_a_model_told_another_unit_predicts_that_units_voltages():
    """with_device after the model has computed (and cached) its compiled arrays: the new unit's gains are used,
    as a model built for it from the start; None goes back to the nominal unit."""
    from maghand.forward.device import DeviceProfile
    from maghand.forward.model import ForwardModel

    pose = flat()
    pose[0, 2] = 0.12
    nominal = ForwardModel()
    before = nominal.voltages(pose)  # the compiled arrays cached
    unit = DeviceProfile.nominal(7)
    unit = type(unit)(np.linspace(0.9, 1.1, 32), np.linspace(1.1, 0.9, 7), unit.background_v, unit.background_v)
    told = nominal.with_device(unit)
    np.testing.assert_allclose(told.voltages(pose), ForwardModel(device=unit).voltages(pose), rtol=1e-12)
    np.testing.assert_allclose(told.voltages(pose), before * unit.marker_gains[:, None] * unit.coil_gains, rtol=1e-12)
    np.testing.assert_allclose(told.with_device(None).voltages(pose), before, rtol=1e-12)


def test_a_noise_sigma_must_be_a_positive_finite_voltage():
    """ForwardModel's noise sigma: any positive finite voltage is taken (1 nV); zero, negative, NaN and
    infinity are refused naming it."""
    from maghand.forward.model import ForwardModel

    assert ForwardModel(noise_v=1e-9).noise_v == 1e-9
    for bad in (0.0, -1e-5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="noise sigma must be a positive, finite voltage"):
            ForwardModel(noise_v=bad)
