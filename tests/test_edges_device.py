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


def test_a_background_up_to_the_signal_is_plausible_in_phase_and_in_quadrature_and_above_it_is_not():
    """check_plausible: a background at most MAX_BACKGROUND_FRACTION of the reference peak passes, in either
    component; just above it is refused, in the quadrature component too (a failed fit can put it there)."""
    from dataclasses import replace

    from maghand.forward.device import MAX_BACKGROUND_FRACTION

    peak = 8e-3
    nominal = DeviceProfile.nominal(2, 32)
    for key in ("background_v", "background_quadrature_v"):
        at = np.zeros((2, 32))
        at[1, 7] = -MAX_BACKGROUND_FRACTION * peak
        replace(nominal, **{key: at}).check_plausible(peak, "unit.json")
        at[1, 7] *= 1 + 1e-9
        with pytest.raises(DeviceProfileError, match="unit.json: a background of 8 mV is not far below"):
            replace(nominal, **{key: at}).check_plausible(peak, "unit.json")


@pytest.mark.parametrize("key", ["coil_gains", "marker_gains"])
def test_gains_at_the_edges_of_the_range_are_accepted_and_just_outside_are_refused(key):
    """GAIN_RANGE is inclusive: a gain of exactly 1/3 or 3 of nominal is read; one a hair outside either edge is
    refused naming the key and the index."""
    from maghand.forward.device import GAIN_RANGE

    n = 32 if key == "coil_gains" else 2
    low, high = GAIN_RANGE
    edges = np.ones(n)
    edges[0], edges[-1] = low, high
    np.testing.assert_array_equal(getattr(DeviceProfile.from_dict(profile_dict(**{key: edges.tolist()})), key), edges)
    for k, value in ((0, low * (1 - 1e-9)), (n - 1, high * (1 + 1e-9))):
        bad = np.ones(n)
        bad[k] = value
        with pytest.raises(DeviceProfileError, match=rf"'{key}'\[{k}\] is .* within \[0.333, 3\]"):
            DeviceProfile.from_dict(profile_dict(**{key: bad.tolist()}))


def test_the_reading_is_the_in_phase_part_after_the_reference_phase_error():
    """measure: a unit's background enters the reading as Re((B + jQ) exp(-j phi)) = B cos phi + Q sin phi (the
    demodulator's reference lags by phi), what correct() removes: two units alike but for their backgrounds read
    the same markers differently by exactly that."""
    from dataclasses import replace

    from maghand.forward.hand import HandModel
    from maghand.forward.physics import Tracker

    rng = np.random.default_rng(1)
    tracker = Tracker()
    pose = np.r_[0.01, -0.02, 0.12, 0.0, 0.0, 0.0, 1.0, np.full(25, 10.0)]
    positions, axes = HandModel().marker_poses(pose[None])
    b, q, phase = rng.normal(0, 1e-4, (7, 32)), rng.normal(0, 1e-4, (7, 32)), 0.4
    bare = replace(DeviceProfile.nominal(7), phase_error_rad=phase)
    unit = replace(bare, background_v=b, background_quadrature_v=q)
    read = [p.measure(tracker, positions, axes, None, np.random.default_rng(0)) for p in (bare, unit)]
    np.testing.assert_allclose(read[1] - read[0], (b * np.cos(phase) + q * np.sin(phase))[None], atol=1e-15)
    ideal = DeviceProfile.nominal(7).measure(tracker, positions, axes, None, np.random.default_rng(0))
    np.testing.assert_allclose(read[0], ideal * np.cos(phase), rtol=1e-12)  # the real signal, foreshortened
    np.testing.assert_allclose(unit.correct(read[1]), read[0], atol=1e-15)


def test_one_hands_profile_holds_its_own_markers_channels_and_every_coil():
    """of_markers: the chosen markers' gains and both backgrounds, every coil's gain, the scalars; no
    uncertainties (they were the whole unit's)."""
    from dataclasses import replace

    rng = np.random.default_rng(5)
    unit = replace(
        DeviceProfile.nominal(14),
        coil_gains=rng.uniform(0.9, 1.1, 32),
        marker_gains=rng.uniform(0.9, 1.1, 14),
        background_v=rng.normal(0, 1e-4, (14, 32)),
        background_quadrature_v=rng.normal(0, 1e-4, (14, 32)),
        quality_factor=30.0,
        uncertainty={"coil_gains": [0.01] * 32},
    )
    left = unit.of_markers(slice(7, 14))
    np.testing.assert_array_equal(left.marker_gains, unit.marker_gains[7:])
    np.testing.assert_array_equal(left.background_v, unit.background_v[7:])
    np.testing.assert_array_equal(left.background_quadrature_v, unit.background_quadrature_v[7:])
    np.testing.assert_array_equal(left.coil_gains, unit.coil_gains)
    assert left.quality_factor == 30.0 and left.uncertainty == {}


@pytest.mark.parametrize(
    "change",
    [
        {"drift_std_v_per_s": 1e-7},
        {"excitation_jitter": 1e-3},
        {"quality_factor": 30.0},
        {"feedthrough": 1e-3},
        {"phase_error_rad": 0.01},
        {"phase_error_rad": -0.01},
        {"coil_gains": np.r_[1.01, np.ones(31)]},
        {"marker_gains": np.r_[np.ones(6), 0.99]},
        {"background_v": np.r_[np.zeros(223), 1e-6].reshape(7, 32)},
        {"background_quadrature_v": np.r_[1e-6, np.zeros(223)].reshape(7, 32)},
    ],
)
def test_any_one_imperfection_makes_a_unit_non_ideal(change):
    """DeviceProfile.ideal (the simulator's bit-for-bit shortcut) is true only for the nominal unit: each field
    alone, however small, makes it false."""
    from dataclasses import replace

    assert DeviceProfile.nominal(7).ideal
    assert not replace(DeviceProfile.nominal(7), **change).ideal


def test_each_spread_accepts_its_limit_and_zero_and_refuses_beyond_them():
    """spread_from_dict: every spread in [0, SPREAD_LIMITS[key]] is taken at both ends; a hair above the limit,
    a negative value or a bool is refused naming the key; mutual_coupling takes only true or false."""
    from maghand.forward.device import SPREAD_LIMITS, DeviceSpread, spread_from_dict

    for key, limit in SPREAD_LIMITS.items():
        assert getattr(spread_from_dict({key: limit}), key) == limit
        assert getattr(spread_from_dict({key: 0}), key) == 0
        for bad in (limit * (1 + 1e-9), -1e-12, True):
            with pytest.raises(ValueError, match=f"device spread '{key}' must lie in"):
                spread_from_dict({key: bad})
    assert spread_from_dict({"mutual_coupling": True}) == DeviceSpread(mutual_coupling=True)
    with pytest.raises(ValueError, match="'mutual_coupling' must be true or false"):
        spread_from_dict({"mutual_coupling": 1})
    with pytest.raises(ValueError, match=r"unknown device spread key\(s\) \['gain'\]"):
        spread_from_dict({"gain": 0.1})


@pytest.mark.parametrize(
    "key, field", [("coil_gain_std", "coil_gains"), ("marker_gain_std", "marker_gains"),
                   ("background_v", "background_v"), ("background_quadrature_v", "background_quadrature_v")],
)  # fmt: skip
def test_a_drawn_unit_varies_only_what_its_spread_names_by_that_sigma(key, field):
    """DeviceProfile.draw from a spread with one sigma set: that array scatters around its nominal value (1 for
    gains, 0 V for backgrounds) by about that sigma, every other one is exactly nominal."""
    from maghand.forward.device import DeviceSpread

    sigma = 0.05 if "gain" in key else 1e-4
    unit = DeviceProfile.draw(DeviceSpread(**{key: sigma}), np.random.default_rng(0), 40, 32)
    nominal = DeviceProfile.nominal(40, 32)
    for name in ("coil_gains", "marker_gains", "background_v", "background_quadrature_v"):
        values, reference = getattr(unit, name), getattr(nominal, name)
        if name == field:
            assert 0.7 * sigma < np.std(values - reference) < 1.3 * sigma
        else:
            np.testing.assert_array_equal(values, reference)


def test_an_objects_signal_goes_through_the_units_gains():
    """measure's ``extra`` (an object's field near the tracker, complex V) scales with the unit's marker and coil
    gains like the markers' own signal and is read in phase: it adds Re(extra) g_marker g_coil."""
    from dataclasses import replace

    from maghand.forward.hand import HandModel
    from maghand.forward.physics import Tracker

    tracker = Tracker()
    positions, axes = HandModel().marker_poses(np.r_[0.0, 0.0, 0.12, 0.0, 0.0, 0.0, 1.0, np.zeros(25)][None])
    unit = replace(
        DeviceProfile.nominal(7), coil_gains=np.linspace(0.9, 1.1, 32), marker_gains=np.linspace(1.1, 0.9, 7)
    )
    extra = (1e-3 + 2e-3j) * np.ones((1, 7, 32))
    plain, with_object = (
        unit.measure(tracker, positions, axes, None, np.random.default_rng(0), extra=e) for e in (None, extra)
    )
    gains = unit.marker_gains[:, None] * unit.coil_gains
    np.testing.assert_allclose(with_object - plain, 1e-3 * gains[None], rtol=1e-9)


def test_a_profiles_coupling_flag_and_uncertainty_must_have_their_types():
    """from_dict: mutual_coupling true or false only (1 or "yes" refused), uncertainty a mapping only."""
    assert DeviceProfile.from_dict(profile_dict(mutual_coupling=True)).mutual_coupling is True
    for bad in (1, "yes"):
        with pytest.raises(DeviceProfileError, match="'mutual_coupling' must be true or false"):
            DeviceProfile.from_dict(profile_dict(mutual_coupling=bad))
    assert DeviceProfile.from_dict(profile_dict(uncertainty={"coil_gains": [0.1] * 32})).uncertainty
    with pytest.raises(DeviceProfileError, match="'uncertainty' must be a mapping"):
        DeviceProfile.from_dict(profile_dict(uncertainty=[0.1]))
