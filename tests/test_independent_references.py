"""Physics and metrics against computations that share no code with maghand's: closed forms written out here."""

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import ellipe, ellipk

from maghand.metrics import palm_rotation_error_deg
from maghand.sim.simulator import Simulator

MU0 = 4e-7 * np.pi


def loop_bz(radius, current, rho, z):
    """B_z (T) of a circular loop (radius m, current A) at cylindrical (rho, z) m: the elliptic-integral closed form
    (Jackson, Classical Electrodynamics, 3rd ed., sec. 5.5; Simpson et al., NASA TM-2013)."""
    k2 = 4 * radius * rho / ((radius + rho) ** 2 + z**2)
    pre = MU0 * current / (2 * np.pi * np.sqrt((radius + rho) ** 2 + z**2))
    return pre * (ellipk(k2) + (radius**2 - rho**2 - z**2) / ((radius - rho) ** 2 + z**2) * ellipe(k2))


def test_one_marker_voltage_above_a_coil_by_hand():
    """Marker with axis +z straight above the centre of coil j: V_j = omega * g * B_ex,z * b_j,z, every factor
    from its documented formula (moment g (B.n) n, reciprocity V = omega m . b_j, on-axis coil field)."""
    sim = Simulator()
    coils, markers, excitation = sim.tracker.coils, sim.tracker.markers, sim.tracker.excitation
    j, height = 14, 0.08
    center = coils.centers[j]
    position = np.array([center[0], center[1], height])
    # excitation: loops centred on the z axis, evaluated off axis
    rho = np.hypot(position[0], position[1])
    b_ex_z = sum(
        loop_bz(r, i, rho, position[2] - h)
        for r, h, i in zip(excitation.radii, excitation.heights, excitation.ampere_turns)
    )
    # marker: g(f) = 2 pi f (N mu A)^2 / R(f), R = r_ac sqrt(f / 100 kHz)
    f = np.asarray(markers.frequencies_hz)
    g = 2 * np.pi * f * (markers.turns * markers.mu_eff * markers.area) ** 2 / (markers.r_ac * np.sqrt(f / 100e3))
    # pickup coil j per ampere on its own axis: sum over turns of mu0 R^2 / (2 (R^2 + z^2)^1.5)
    radii, turns = coils.loop_radii()
    b_j = sum(n * MU0 * r**2 / (2 * (r**2 + height**2) ** 1.5) for r, n in zip(radii, turns))
    expected = 2 * np.pi * f * g * b_ex_z * b_j
    positions = np.broadcast_to(position, (1, 7, 3))
    axes = np.broadcast_to([0.0, 0.0, 1.0], (1, 7, 3))
    got = sim.marker_voltages(positions, axes)[0, :, j]
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_marker_voltage_ratio_follows_f_to_the_three_halves():
    """Same pose, different markers: V ∝ omega * g(f) ∝ f * sqrt(f) (skin-effect resistance ∝ sqrt f)."""
    sim = Simulator()
    f = np.asarray(sim.tracker.markers.frequencies_hz)
    positions = np.broadcast_to([0.01, -0.02, 0.1], (1, 7, 3))
    axes = np.broadcast_to([0.0, 0.3, 0.954], (1, 7, 3))
    v = sim.marker_voltages(positions, axes / np.linalg.norm(axes[0, 0]))[0]
    ratio = v[-1] / v[0]
    np.testing.assert_allclose(ratio, (f[-1] / f[0]) ** 1.5, rtol=1e-9)
    assert abs((f[-1] / f[0]) ** 1.5 - 2.62) < 0.01


def test_rotation_error_of_known_turns_from_either_side():
    rng = np.random.default_rng(4)
    truth_rot = Rotation.random(200, random_state=5)
    axis = rng.normal(size=(200, 3))
    turn = Rotation.from_rotvec(np.radians(10.0) * axis / np.linalg.norm(axis, axis=1, keepdims=True))
    pose = np.zeros((200, 32))
    truth, left, right = pose.copy(), pose.copy(), pose.copy()
    truth[:, 3:7] = truth_rot.as_quat()
    left[:, 3:7] = (turn * truth_rot).as_quat()
    right[:, 3:7] = (truth_rot * turn).as_quat()
    np.testing.assert_allclose(palm_rotation_error_deg(left, truth), 10.0, atol=1e-9)
    np.testing.assert_allclose(palm_rotation_error_deg(right, truth), 10.0, atol=1e-9)
    flipped = right.copy()
    flipped[:, 3:7] *= -1  # q and -q are the same rotation
    np.testing.assert_allclose(palm_rotation_error_deg(flipped, truth), 10.0, atol=1e-9)


def test_noise_sigma_at_40_db_by_hand():
    """The 40 dB reference: the median-frequency marker 100 mm above the array centre, axis +z; its largest coil
    voltage over sigma is 10^(40/20). Every factor from its documented formula: V_j = omega g B_ex,z b_j,z."""
    sim = Simulator()
    coils, markers, excitation = sim.tracker.coils, sim.tracker.markers, sim.tracker.excitation
    f = sorted(markers.frequencies_hz)[len(markers.frequencies_hz) // 2]
    g = 2 * np.pi * f * (markers.turns * markers.mu_eff * markers.area) ** 2 / (markers.r_ac * np.sqrt(f / 100e3))
    b_ex_z = sum(
        loop_bz(r, i, 0.0, 0.1 - h) for r, h, i in zip(excitation.radii, excitation.heights, excitation.ampere_turns)
    )
    radii, turns = coils.loop_radii()
    rho = np.hypot(coils.centers[:, 0], coils.centers[:, 1])
    b_j = sum(n * loop_bz(r, 1.0, rho, 0.1) for r, n in zip(radii, turns))
    peak = np.max(np.abs(2 * np.pi * f * g * b_ex_z * b_j))
    np.testing.assert_allclose(sim.noise_std, peak / 100.0, rtol=1e-9)


def test_exported_outputs_are_eq2_inverted_outside_the_graph(derived_runs):
    """The network's normalised outputs y' in [-1, 1] through Eq. 2's inverse y = (y' + 1) / 2 (high - low) + low,
    written here, with the training statistics (the generalist's: the general motion's palm box and the joint
    limits), equal what the exported models return."""

    import keras

    from maghand.net.estimator import load
    from maghand.net.generalist import TargetScaling
    from maghand.net.runtimes import open_runtime

    run = derived_runs / "general"
    palm, fingers = load(run).keras_models
    sim = Simulator()
    rec = sim.session("free", 40, seed=9)
    from maghand.io.recording import history_windows

    x = history_windows(rec.voltages, 5)
    stats = TargetScaling.for_motion()
    normalised = keras.Model(fingers.input, fingers.get_layer("denormalize").input)(x)
    expected = (np.asarray(normalised) + 1) / 2 * (stats.finger_high - stats.finger_low) + stats.finger_low
    np.testing.assert_allclose(fingers(x), expected, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(
        open_runtime(run, "onnx").serve(x.astype(np.float32))["finger_angles"], expected, rtol=1e-5, atol=1e-3
    )  # the exported ONNX file, another engine
    raw_palm = np.asarray(keras.Model(palm.input, palm.get_layer("palm_output").input)(x))
    position = (raw_palm[:, :3] + 1) / 2 * (stats.position_high - stats.position_low) + stats.position_low
    np.testing.assert_allclose(np.asarray(palm(x))[:, :3], position, rtol=1e-5, atol=1e-7)


def test_demodulation_of_independently_generated_tones():
    """numpy cosines of known amplitude and phase (not the project's synthesiser), on and between FFT bins and
    near Nyquist: the demodulated value is the in-phase part A cos(phi) where the tone is on a bin."""
    from maghand.io.demodulate import demodulate_block

    fs, n, lsb = 1_000_000, 1000, 1e-6  # 1 kHz bins
    freqs = np.array([100e3, 150e3, 490e3])  # the last 10 kHz below Nyquist
    rng = np.random.default_rng(3)
    amp = rng.uniform(0.5e-3, 5e-3, (3, 32))  # V
    phase = rng.uniform(-np.pi, np.pi, (3, 32))
    t = np.arange(n) / fs
    volts = np.einsum("mj,mjt->jt", amp, np.cos(2 * np.pi * freqs[:, None, None] * t + phase[..., None]))
    samples = np.rint(volts / lsb).astype(np.int16)
    got = demodulate_block(samples, freqs, fs, lsb)
    np.testing.assert_allclose(got, amp * np.cos(phase), atol=3 * lsb)
    # A tone between two bins leaks: it is not read as a marker on the neighbouring bin.
    between = np.rint(np.outer(np.full(32, 2e-3), np.cos(2 * np.pi * 125.5e3 * t)) / lsb).astype(np.int16)
    assert np.all(np.abs(demodulate_block(between, freqs, fs, lsb)) < 2e-3 * 0.05)
