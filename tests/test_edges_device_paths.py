"""A unit's paths that its defaults do not take (maghand.forward.device, maghand.forward.model): a drawn unit is
the seed's (the draws in their documented order), every imperfection of a reading against its formula written
out (feed-through through the coil gains, the frame's jitter, each channel's own drift), the profile file's
every message and key, a unit of another coil count, and the forward model's ways of being told a hand and a
unit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from maghand.forward.device import DeviceProfile, DeviceProfileError, DeviceSpread, spread_from_dict
from maghand.forward.hand import HandModel
from maghand.forward.model import ForwardModel
from maghand.forward.physics import Tracker

SPREAD = DeviceSpread(
    coil_gain_std=0.03,
    marker_gain_std=0.1,
    background_v=1e-5,
    background_quadrature_v=2e-5,
    drift_std_v_per_s=1e-6,
    excitation_jitter=0.01,
    quality_factor=40.0,
    mutual_coupling=True,
    feedthrough=1e-3,
    phase_error_rad=0.02,
)


def test_a_drawn_unit_is_its_seeds_draws_in_their_documented_order():
    """coil gains, marker gains, in-phase and quadrature backgrounds, each 1 + sigma N or sigma N, drawn in that
    order from the generator (a seed names one unit); the scalars are the spread's."""
    unit = DeviceProfile.draw(SPREAD, np.random.default_rng(7), n_markers=7)
    rng = np.random.default_rng(7)
    np.testing.assert_array_equal(unit.coil_gains, 1.0 + 0.03 * rng.standard_normal(32))
    np.testing.assert_array_equal(unit.marker_gains, 1.0 + 0.1 * rng.standard_normal(7))
    np.testing.assert_array_equal(unit.background_v, 1e-5 * rng.standard_normal((7, 32)))
    np.testing.assert_array_equal(unit.background_quadrature_v, 2e-5 * rng.standard_normal((7, 32)))
    scalars = ("drift_std_v_per_s", "excitation_jitter", "quality_factor", "mutual_coupling", "feedthrough")
    assert {k: getattr(unit, k) for k in scalars} == {k: getattr(SPREAD, k) for k in scalars}
    assert unit.phase_error_rad == 0.02 and type(unit.phase_error_rad) is float
    assert unit.coil_gains.shape == (32,)  # the default coil count is the array's


def _markers_above(n=2, m=7, height=0.09):
    rng = np.random.default_rng(5)
    positions = np.empty((n, m, 3))
    positions[..., :2] = rng.uniform(-0.04, 0.04, (n, m, 2))
    positions[..., 2] = height + rng.uniform(0, 0.02, (n, m))
    axes = rng.normal(size=(n, m, 3))
    axes[..., 2] += 3.0
    return positions, axes / np.linalg.norm(axes, axis=-1, keepdims=True)


def _unit(**change) -> DeviceProfile:
    rng = np.random.default_rng(11)
    base = dict(
        coil_gains=rng.uniform(0.9, 1.1, 32),
        marker_gains=rng.uniform(0.8, 1.2, 7),
        background_v=np.zeros((7, 32)),
        background_quadrature_v=np.zeros((7, 32)),
    )
    base.update(change)
    return DeviceProfile(**base)


def test_the_signals_are_complex_and_use_the_trackers_kernel(monkeypatch):
    """An ideal-resonance unit's signals are complex as documented; the excitation's field is asked with the
    tracker's kernel (magpylib's for a magpylib tracker), not the default one."""
    from maghand.forward import physics

    positions, axes = _markers_above()
    unit = _unit()
    signals = unit.signals(Tracker(), positions, axes)
    assert signals.dtype == np.complex128 and signals.shape == (2, 7, 32)
    kernels = []
    original = physics.ExcitationCoil.field

    def field(self, points, kernel="closed_form"):
        kernels.append(kernel)
        return original(self, points, kernel)

    monkeypatch.setattr(physics.ExcitationCoil, "field", field)
    unit.signals(Tracker(kernel="magpylib"), positions, axes)
    assert kernels == ["magpylib"]


def test_feedthrough_enters_through_the_coil_gains_and_the_phase_error():
    """Re((S + j f F g_coil) exp(-j phi)) with F the tracker's feed-through EMF per coil: written out."""
    tracker = Tracker()
    positions, axes = _markers_above()
    unit = _unit(feedthrough=2e-3, phase_error_rad=0.05)
    got = unit.measure(tracker, positions, axes, None, np.random.default_rng(0))
    signal = unit.signals(tracker, positions, axes)
    expected = np.real((signal + 1j * 2e-3 * tracker.feedthrough_voltages() * unit.coil_gains) * np.exp(-1j * 0.05))
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)
    no_feed = _unit(phase_error_rad=0.05).measure(tracker, positions, axes, None, np.random.default_rng(0))
    assert np.abs(got - no_feed).max() > 1e-4 * np.abs(no_feed).max()  # the term is there and visible


def test_the_excitation_jitter_scales_each_frame_by_one_plus_its_draw():
    tracker = Tracker()
    positions, axes = _markers_above(n=4)
    unit = _unit(excitation_jitter=0.05)
    got = unit.measure(tracker, positions, axes, None, np.random.default_rng(3))
    factor = 1.0 + 0.05 * np.random.default_rng(3).standard_normal((4, 1, 1))
    np.testing.assert_allclose(got, np.real(unit.signals(tracker, positions, axes)) * factor, rtol=1e-12)


def test_the_drift_is_each_channels_own_ramp_drawn_from_the_drift_generator():
    """t * sigma * N per (marker, coil) channel from ``drift_rng``; ``rng`` is not used for it."""
    tracker = Tracker()
    positions, axes = _markers_above(n=3)
    unit = _unit(drift_std_v_per_s=1e-4)
    times = np.array([0.0, 1.0, 2.5])
    rng = np.random.default_rng(1)
    got = unit.measure(tracker, positions, axes, times, rng, drift_rng=np.random.default_rng(9))
    rate = 1e-4 * np.random.default_rng(9).standard_normal((7, 32))
    ideal = np.real(unit.signals(tracker, positions, axes))
    np.testing.assert_allclose(got - ideal, times[:, None, None] * rate, rtol=1e-9, atol=1e-18)
    assert rng.standard_normal() == np.random.default_rng(1).standard_normal()  # rng untouched
    assert np.unique(np.round(rate / 1e-4, 12)).size == 7 * 32  # every channel its own rate


def test_without_times_a_drifting_unit_adds_no_drift_and_without_drift_times_change_nothing():
    tracker = Tracker()
    positions, axes = _markers_above()
    ideal = np.real(_unit().signals(tracker, positions, axes))
    drifting = _unit(drift_std_v_per_s=1e-4)
    np.testing.assert_array_equal(drifting.measure(tracker, positions, axes, None, np.random.default_rng(0)), ideal)
    steady = _unit()
    np.testing.assert_array_equal(
        steady.measure(tracker, positions, axes, np.array([0.0, 9.0]), np.random.default_rng(0)), ideal
    )


def test_save_makes_the_folders_keeps_a_fit_report_only_when_given_and_writes_readable_json(tmp_path):
    unit = DeviceProfile.nominal(2, 32)
    path = unit.save(tmp_path / "a" / "b" / "device.json")
    text = path.read_text()
    assert "fit_report" not in json.loads(text)
    assert text.count("\n") > 10  # indented, a key per line: a file a person reads and diffs
    with_report = unit.save(tmp_path / "c" / "device.json", report={"frames": 90})
    assert json.loads(with_report.read_text())["fit_report"] == {"frames": 90}
    assert DeviceProfile.load(with_report).to_dict() == unit.to_dict()


def _as_dict(**change):
    data = DeviceProfile.nominal(2, 32).to_dict()
    data.update(change)
    return data


@pytest.mark.parametrize(
    ("data", "words"),
    [
        ([1, 2], r"^unit\.json: a device profile is a JSON object, got list$"),
        ({"format": 2}, r"^unit\.json: device profile has no 'coil_gains'$"),
        (
            _as_dict(marker_gains=[1.0, 3.5]),
            r"^unit\.json: 'marker_gains'\[1\] is 3\.5; a unit's gains lie within \[0\.333, 3\] of nominal \(1 "
            r"outside\): a profile of another tracker or a failed calibration$",
        ),
        (_as_dict(feedthrough=-1.0), r"^unit\.json: 'feedthrough' must be a finite number >= 0, got -1\.0$"),
        (_as_dict(phase_error_rad="x"), r"^unit\.json: 'phase_error_rad' must be a finite number, got 'x'$"),
        (_as_dict(mutual_coupling=1), r"^unit\.json: 'mutual_coupling' must be true or false, got 1$"),
        (_as_dict(uncertainty=[1]), r"^unit\.json: 'uncertainty' must be a mapping, got \[1\]$"),
    ],
)
def test_each_refusal_of_a_profile_names_the_file_the_key_and_the_value(data, words):
    with pytest.raises(DeviceProfileError, match=words):
        DeviceProfile.from_dict(data, "unit.json")


def test_a_profile_without_its_scalars_takes_their_defaults():
    nominal = DeviceProfile.nominal(2, 32).to_dict()
    arrays = ("coil_gains", "marker_gains", "background_v", "background_quadrature_v")
    unit = DeviceProfile.from_dict({"format": 2, **{k: nominal[k] for k in arrays}})
    assert unit.ideal and not unit.mutual_coupling and unit.uncertainty == {}


def test_a_unit_of_another_coil_count_is_read_and_checked_at_its_own_size(tmp_path):
    unit = DeviceProfile.nominal(3, 16)
    unit.check_plausible(8e-3)  # its own sizes: plausible
    path = unit.save(tmp_path / "device.json")
    assert DeviceProfile.load(path, n_coils=16).coil_gains.shape == (16,)
    with pytest.raises(DeviceProfileError, match=r"'coil_gains' has shape \(16,\), expected \(32,\)"):
        DeviceProfile.load(path)


def test_the_plausibility_check_names_its_source_and_the_signal_in_millivolts():
    bad = DeviceProfile(np.full(32, 4.0), np.ones(2), np.zeros((2, 32)), np.zeros((2, 32)))
    with pytest.raises(DeviceProfileError, match=r"^unit 3: 'coil_gains'\[0\] is 4\.0"):
        bad.check_plausible(8e-3, "unit 3")
    loud = DeviceProfile(np.ones(32), np.ones(2), np.full((2, 32), 0.02), np.zeros((2, 32)))
    with pytest.raises(
        DeviceProfileError,
        match=r"^unit 3: a background of 20 mV .*peaks at 8\.2 mV.*: a profile of another tracker or a failed calibration$",
    ):
        loud.check_plausible(8.2e-3, "unit 3")


def test_a_profile_given_without_its_source_is_called_a_profile():
    with pytest.raises(DeviceProfileError, match=r"^<profile>: a device profile is a JSON object"):
        DeviceProfile.from_dict([1])
    bad = DeviceProfile(np.full(32, 4.0), np.ones(2), np.zeros((2, 32)), np.zeros((2, 32)))
    with pytest.raises(DeviceProfileError, match=r"^<profile>: 'coil_gains'\[0\] is 4\.0"):
        bad.check_plausible(8e-3)


def test_a_profile_file_is_named_in_each_of_its_errors(tmp_path):
    folder = tmp_path / "device.json"
    folder.mkdir()
    with pytest.raises(DeviceProfileError, match=rf"^{folder}: is a directory, not a device profile$"):
        DeviceProfile.load(folder)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_as_dict(coil_gains=[1.0] * 31)))
    with pytest.raises(DeviceProfileError, match=rf"^{path}: 'coil_gains' has shape \(31,\)"):
        DeviceProfile.load(path)


@pytest.mark.parametrize(("key", "value"), [("coil_gain_std", 0.7), ("mutual_coupling", "yes")])
def test_a_spread_refusal_quotes_the_value(key, value):
    with pytest.raises(ValueError, match=rf"device spread '{key}' must .*, got {value!r}"):
        spread_from_dict({key: value})


def test_the_forward_model_refuses_a_hand_of_another_marker_count_naming_both():
    from maghand.forward.physics import MarkerSet

    tracker = Tracker(markers=MarkerSet(frequencies_hz=tuple(float(f) for f in range(100_000, 106_000, 1000))))
    with pytest.raises(ValueError, match=r"^the hand has 7 marker sites but the tracker 6 marker frequencies$"):
        ForwardModel(tracker)


def test_for_layout_builds_a_right_hand_by_default_and_keeps_the_unit_it_is_told():
    from maghand.sim.simulator import Simulator

    markers = Simulator().tracker.markers
    model = ForwardModel.for_layout(markers.frequencies_hz, 0.04, 0.015)
    assert model.side == "right" and model.device.ideal
    unit = _unit()
    told = ForwardModel.for_layout(markers.frequencies_hz, 0.04, 0.015, side="left", device=unit)
    assert told.side == "left" and told.device is unit


def test_with_hand_and_with_device_change_only_what_they_name():
    model = ForwardModel()
    left = HandModel(side="left")
    assert model.with_hand(left).hand is left and model.with_hand(left).device is model.device
    unit = _unit()
    told = model.with_device(unit)
    assert told.device is unit and told.hand is model.hand
    arrays = (model.hand_arrays, model.loop_arrays)  # compiled once
    carried = model.with_device(unit)
    assert (
        carried.hand_arrays is arrays[0] and carried.loop_arrays is arrays[1]
    )  # a unit refitted while tracking costs only its gains
    back = told.with_device(None)
    assert back.device.ideal and back.device.coil_gains.shape == (32,)
    pose = np.zeros(32)
    pose[2], pose[6] = 0.1, 1.0
    np.testing.assert_allclose(back.voltages(pose), model.voltages(pose), rtol=1e-12)


def test_voltages_refuse_a_pose_of_another_length_naming_its_shape():
    with pytest.raises(ValueError, match=r"^pose vectors must have 32 values, got shape \(1, 31\)$"):
        ForwardModel().voltages(np.zeros(31))


def test_without_background_removes_the_phased_background_and_keeps_the_gains():
    """V - (B cos phi + Q sin phi) per channel, the gains left in (a forward model told the unit predicts them)."""
    rng = np.random.default_rng(4)
    b, q = rng.normal(0, 1e-4, (7, 32)), rng.normal(0, 1e-4, (7, 32))
    unit = _unit(background_v=b, background_quadrature_v=q, phase_error_rad=0.2)
    volts = rng.normal(0, 1e-2, (3, 7, 32))
    np.testing.assert_allclose(
        unit.without_background(volts), volts - (b * np.cos(0.2) + q * np.sin(0.2)), rtol=1e-12, atol=1e-18
    )
    assert unit.without_background(volts.tolist()).dtype == np.float64
