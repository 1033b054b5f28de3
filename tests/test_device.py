"""The device imperfections (maghand.forward.device) against independent computations and their own contracts."""

import json

import numpy as np
import pytest
from magpylib.func import circle_field

from maghand.config import load_config
from maghand.forward.device import DeviceProfile, DeviceProfileError, DeviceSpread, moment_response
from maghand.forward.physics import MarkerSet, Tracker
from maghand.sim.sessions import simulator_from_config
from maghand.sim.simulator import Simulator, SimulatorConfig

MU0 = 4e-7 * np.pi


def _flat_hand_pose(n=3, height=0.12):
    pose = np.zeros((n, 32))
    pose[:, 6], pose[:, 2] = 1.0, height
    return pose


def test_resonance_curve_is_a_series_rlc():
    """Marker current I = EMF / Z with Z = R + j w L + 1 / (j w C) from explicit L, C, R(f), EMF = -j w N A B."""
    freqs = np.array([100e3, 115e3, 130e3])
    q = 35.0
    response = moment_response(freqs, q)
    for i, f_i in enumerate(freqs):
        w_i = 2 * np.pi * f_i
        r_i = 10.0 * np.sqrt(f_i / 100e3)
        inductance = q * r_i / w_i
        capacitance = 1.0 / (w_i**2 * inductance)

        def current(f):
            w = 2 * np.pi * f
            z = 10.0 * np.sqrt(f / 100e3) + 1j * w * inductance + 1.0 / (1j * w * capacitance)
            return -1j * w / z

        for k, f_k in enumerate(freqs):
            assert response[k, i] == pytest.approx(current(f_k) / current(f_i), rel=1e-12)
    assert np.allclose(np.diag(response), 1.0)
    # 15 % detuning at Q 35: the response is mostly in quadrature (the in-phase reading hardly sees it)
    assert abs(response[1, 0].imag) > 5 * abs(response[1, 0].real)


def test_feedthrough_is_quadrature_and_matches_the_flux_of_the_excitation_loop():
    sim = Simulator()
    tracker = sim.tracker
    # Independent EMF: B_z of the excitation loop integrated over each pickup coil's area (polar quadrature).
    radii, turns = tracker.coils.loop_radii()
    r_nodes, r_weights = np.polynomial.legendre.leggauss(12)
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    emf = np.zeros(tracker.coils.n_coils)
    for radius, n_turns in zip(radii, turns):
        rr = 0.5 * radius * (r_nodes + 1)
        pts = np.stack(np.broadcast_arrays(rr[:, None] * np.cos(phi), rr[:, None] * np.sin(phi), 0.0), -1)
        for j, centre in enumerate(tracker.coils.centers):
            bz = circle_field("B", pts.reshape(-1, 3) + centre, 2 * 0.160, 10.0)[:, 2].reshape(pts.shape[:2])
            flux = np.sum((bz * rr[:, None]).mean(axis=1) * 2 * np.pi * 0.5 * radius * r_weights)
            emf[j] += n_turns * flux
    emf = emf[None, :] * tracker.markers.omega[:, None]
    np.testing.assert_allclose(tracker.feedthrough_voltages(), emf, rtol=2e-3)

    pose = _flat_hand_pose()
    clean = sim.voltages(pose, noise=False)
    leak = Simulator(SimulatorConfig(device=DeviceSpread(feedthrough=1e-3))).voltages(pose, noise=False)
    np.testing.assert_allclose(leak, clean, rtol=1e-9, atol=1e-12)  # in quadrature: not in the in-phase reading
    tilted = Simulator(SimulatorConfig(device=DeviceSpread(feedthrough=1e-3, phase_error_rad=np.deg2rad(2.0))))
    expected = clean * np.cos(np.deg2rad(2.0)) + np.sin(np.deg2rad(2.0)) * 1e-3 * emf
    np.testing.assert_allclose(tilted.voltages(pose, noise=False), expected, rtol=2e-3, atol=1e-9)


def test_mutual_coupling_of_two_coaxial_markers_matches_the_on_axis_dipole():
    markers = MarkerSet(frequencies_hz=(100e3, 115e3))
    tracker = Tracker(markers=markers)
    d = 0.025
    positions = np.array([[[0.0, 0.0, 0.10], [0.0, 0.0, 0.10 + d]]])
    axes = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])
    q = 40.0
    plain = DeviceProfile.nominal(2)
    base = DeviceProfile(
        plain.coil_gains, plain.marker_gains, plain.background_v, plain.background_quadrature_v, quality_factor=q
    )
    coupled = DeviceProfile(
        plain.coil_gains,
        plain.marker_gains,
        plain.background_v,
        plain.background_quadrature_v,
        quality_factor=q,
        mutual_coupling=True,
    )
    extra = coupled.signals(tracker, positions, axes) - base.signals(tracker, positions, axes)
    # By hand: moment of marker k (own frequency), its on-axis field mu0 m / (2 pi d^3) at the other marker,
    # that marker's secondary moment -j g_i response_i(f_k) B, picked up at f_k.
    b_ex = tracker.excitation.field(positions[0])[:, 2]
    m = markers.gain * b_ex
    response = moment_response(markers.frequencies_hz, q)
    b_coils = tracker.coil_field_per_ampere(positions[0])[:, :, 2]  # (2 markers, 32) T/A along z
    for k, i in ((0, 1), (1, 0)):
        b_field = MU0 * m[k] / (2 * np.pi * d**3)
        secondary = -1j * markers.gain[i] * response[k, i] * b_field
        np.testing.assert_allclose(extra[0, k], markers.omega[k] * secondary * b_coils[i], rtol=1e-9)


def test_excitation_jitter_is_common_to_a_frame():
    sim = Simulator(SimulatorConfig(device=DeviceSpread(excitation_jitter=0.01)))
    pose = _flat_hand_pose(400)
    ratio = sim.voltages(pose, rng=np.random.default_rng(1), noise=False) / Simulator().voltages(pose, noise=False)
    per_frame = ratio.reshape(len(pose), -1)
    np.testing.assert_allclose(per_frame, np.broadcast_to(per_frame[:, :1], per_frame.shape), rtol=1e-9)
    assert per_frame[:, 0].std() == pytest.approx(0.01, rel=0.15)


def test_correct_inverts_gains_and_background():
    spread = DeviceSpread(
        coil_gain_std=0.03,
        marker_gain_std=0.1,
        background_v=2e-4,
        background_quadrature_v=1e-3,
        phase_error_rad=np.deg2rad(1.5),
    )
    sim = Simulator(SimulatorConfig(device=spread, device_seed=7))
    assert not sim.device.ideal and 0.05 < sim.device.marker_gains.std() < 0.2
    pose = _flat_hand_pose(5)
    measured = sim.voltages(pose, noise=False)
    positions, axes = sim.marker_poses(pose)
    physics = sim.tracker.voltages(positions, axes) * np.cos(np.deg2rad(1.5))  # the phase error also scales the signal
    np.testing.assert_allclose(sim.device.correct(measured), physics, rtol=1e-9, atol=1e-12)


def test_drift_is_linear_in_time_and_the_same_through_a_chunked_session():
    config = SimulatorConfig(device=DeviceSpread(drift_std_v_per_s=1e-5))
    sim = Simulator(config)
    whole = sim.session("paper", 120, seed=3)
    chunked = sim.session("paper", 120, seed=3, chunk_frames=50)
    np.testing.assert_array_equal(whole.voltages, chunked.voltages)
    clean = Simulator().session("paper", 120, seed=3)
    ramp = (whole.voltages - clean.voltages).astype(float)
    slope = ramp[-1] / whole.time[-1]
    np.testing.assert_allclose(ramp[60], slope * whole.time[60], rtol=1e-3, atol=5e-8)  # float32 voltages
    assert 0.5e-5 < slope.std() < 2e-5


def test_the_ideal_device_leaves_the_paper_sessions_unchanged():
    config = load_config()
    a = simulator_from_config(config).session("paper", 50, seed=2)
    b = Simulator(SimulatorConfig(device=DeviceSpread())).session("paper", 50, seed=2)
    np.testing.assert_array_equal(a.voltages, b.voltages)


def test_noise_in_volts_and_snr_agree():
    by_snr = Simulator(SimulatorConfig(snr_db=46.0))
    by_volts = Simulator(SimulatorConfig(noise_v=float(by_snr.noise_std[0, 0])))
    assert by_volts.reference_snr_db == pytest.approx(46.0, abs=1e-9)
    with pytest.raises(ValueError, match="noise sigma"):
        Simulator(SimulatorConfig(noise_v=float("nan")))


def test_profile_file_round_trip_and_bad_files(tmp_path):
    sim = Simulator(SimulatorConfig(device=DeviceSpread(coil_gain_std=0.03, marker_gain_std=0.1), device_seed=2))
    path = sim.device.save(tmp_path / "device.json")
    loaded = DeviceProfile.load(path, n_markers=7)
    np.testing.assert_array_equal(loaded.coil_gains, sim.device.coil_gains)
    from_file = Simulator(SimulatorConfig(device_profile=str(path)))
    np.testing.assert_array_equal(from_file.device.marker_gains, sim.device.marker_gains)
    data = json.loads(path.read_text())
    for key, value, message in (
        ("coil_gains", [1.0] * 16, "shape"),
        ("marker_gains", [float("nan")] * 7, "non-finite"),
        ("background_v", "x", "not an array"),
        ("format", 99, "format"),
    ):
        bad = dict(data, **{key: value})
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(DeviceProfileError, match=message):
            DeviceProfile.load(tmp_path / "bad.json", n_markers=7)
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="junk.json: not valid JSON"):
        DeviceProfile.load(tmp_path / "junk.json")
    with pytest.raises(ValueError, match="shape"):
        DeviceProfile.load(path, n_markers=5)


def test_a_simulator_config_round_trips_its_device_spread():
    config = SimulatorConfig.from_dict({"snr_db": 40.0, "device": {"coil_gain_std": 0.02, "feedthrough": 1e-3}})
    assert config.device == DeviceSpread(coil_gain_std=0.02, feedthrough=1e-3)
    assert SimulatorConfig.from_dict(config.to_dict()).device == config.device
    with pytest.raises(TypeError, match="gain_error_std"):
        SimulatorConfig.from_dict({"gain_error_std": 0.02})


def test_a_format_1_profile_reads_its_drift_under_the_new_name(tmp_path):
    data = DeviceProfile.nominal(7).to_dict()
    del data["drift_std_v_per_s"]
    data.update(format=1, drift_v_per_s=2e-6)
    (tmp_path / "old.json").write_text(json.dumps(data))
    assert DeviceProfile.load(tmp_path / "old.json", n_markers=7).drift_std_v_per_s == 2e-6
    data["format"] = 3
    (tmp_path / "future.json").write_text(json.dumps(data))
    with pytest.raises(DeviceProfileError, match="format 3, expected 1 or 2"):
        DeviceProfile.load(tmp_path / "future.json", n_markers=7)
