"""Physics against independent computations: quadrature of the dipole flux, closed forms, symmetries."""

import magpylib as magpy
import numpy as np
import pytest
from magpylib.func import dipole_field
from scipy.spatial.transform import Rotation

from maghand.layout import CoilArray, grid_permutation
from maghand.forward.device import DeviceSpread
from maghand.forward.physics import ExcitationCoil, Tracker
from maghand.forward.model import REFERENCE_POSITION_M
from maghand.sim.simulator import Simulator, SimulatorConfig

MU0 = 4e-7 * np.pi  # magpylib uses CODATA 2022 (1.25663706127e-6), 1e-10 apart


def dipole_flux_through_disk(moment, position, center, radius, n_r=64, n_phi=128):
    """Flux (Wb) of a point dipole through a horizontal disk, by Gauss-Legendre x uniform quadrature."""
    x, w = np.polynomial.legendre.leggauss(n_r)
    r = 0.5 * radius * (x + 1)
    wr = 0.5 * radius * w
    phi = np.arange(n_phi) * 2 * np.pi / n_phi
    rr, pp = np.meshgrid(r, phi, indexing="ij")
    pts = np.stack([center[0] + rr * np.cos(pp), center[1] + rr * np.sin(pp), np.full_like(rr, center[2])], -1)
    b = dipole_field("B", pts.reshape(-1, 3), moment, position).reshape(n_r, n_phi, 3)
    return np.sum(b[..., 2] * rr * wr[:, None]) * (2 * np.pi / n_phi)


def single_turn_tracker():
    return Tracker(coils=CoilArray(turns=1))


@pytest.mark.parametrize("seed", range(4))
def test_reciprocity_matches_direct_flux_integration(seed):
    rng = np.random.default_rng(seed)
    tracker = single_turn_tracker()
    radius = tracker.coils.radius
    position = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), rng.uniform(0.04, 0.15)])
    moment = rng.normal(size=3)
    b = tracker.coil_field_per_ampere(position[None])[0]
    flux_reciprocity = b @ moment
    scale = np.abs(flux_reciprocity).max()  # floor for coils whose flux happens to cross zero
    for j, center in enumerate(tracker.coils.centers):
        if np.linalg.norm(position - center) <= 2 * radius:
            continue
        flux_direct = dipole_flux_through_disk(moment, position, center, radius)
        assert abs(flux_reciprocity[j] - flux_direct) <= 1e-3 * abs(flux_direct) + 1e-6 * scale


def test_far_field_is_a_dipole():
    tracker = single_turn_tracker()
    radius = tracker.coils.radius
    center = tracker.coils.centers[10]
    direction = np.array([0.3, -0.4, 0.866])
    for distance in (20 * radius, 40 * radius):
        point = center + distance * direction / np.linalg.norm(direction)
        b = tracker.coil_field_per_ampere(point[None])[0, 10]
        expected = dipole_field("B", point, (0, 0, np.pi * radius**2), center)
        rel = np.linalg.norm(b - expected) / np.linalg.norm(expected)
        assert rel < 2 * (radius / distance) ** 2


def test_excitation_on_axis_closed_form():
    coil = ExcitationCoil(radii=(0.16,), heights=(0.0,), ampere_turns=(10.0,))
    z = np.array([0.05, 0.1, 0.2])
    b = coil.field(np.stack([0 * z, 0 * z, z], 1))
    np.testing.assert_allclose(b[:, 2], MU0 * 10 * 0.16**2 / (2 * (0.16**2 + z**2) ** 1.5), rtol=1e-8)
    np.testing.assert_allclose(b[:, :2], 0, atol=1e-15)


def test_finite_winding_equals_its_loops_by_object_api():
    coils = CoilArray(turns=40, winding_width=0.006, winding_layers=4)
    tracker = Tracker(coils=coils)
    point = np.array([[0.013, -0.021, 0.07]])
    radii, turns = coils.loop_radii()
    for j in (0, 17):
        loops = [
            magpy.current.Circle(current=t, diameter=2 * r, position=coils.centers[j]) for r, t in zip(radii, turns)
        ]
        expected = magpy.Collection(*loops).getB(point[0])
        np.testing.assert_allclose(tracker.coil_field_per_ampere(point)[0, j], expected, rtol=1e-9)  # two kernels
    assert np.isclose(turns.sum(), 40)


def random_marker_config(rng, n=5, m=7):
    positions = np.stack(
        [rng.uniform(-0.1, 0.1, (n, m)), rng.uniform(-0.1, 0.1, (n, m)), rng.uniform(0.03, 0.16, (n, m))], -1
    )
    axes = rng.normal(size=(n, m, 3))
    return positions, axes / np.linalg.norm(axes, axis=-1, keepdims=True)


@pytest.mark.parametrize("quarters", range(4))
@pytest.mark.parametrize("mirror", [False, True])
def test_grid_symmetries_permute_voltages(quarters, mirror):
    """Rotating/mirroring the whole marker configuration permutes the coils, with no sign change.

    The coil and excitation fields are axisymmetric, so b(Sp) = S b(p) for every
    symmetry S of the square grid (reflections included), and the induced moment
    transforms as m -> S m; the flux S m . S b = m . b is unchanged.
    """
    sim = Simulator()
    positions, axes = random_marker_config(np.random.default_rng(quarters + 10 * mirror))
    mat = Rotation.from_euler("z", quarters * 90, degrees=True).as_matrix()
    if mirror:
        mat = mat @ np.diag([-1.0, 1.0, 1.0])
    v = sim.marker_voltages(positions, axes)
    v_moved = sim.marker_voltages(positions @ mat.T, axes @ mat.T)
    perm = grid_permutation(quarters, mirror)
    np.testing.assert_allclose(v_moved[..., perm], v, rtol=1e-9, atol=1e-12 * np.abs(v).max())


def test_dead_angle_and_axis_sign_invariance():
    sim = Simulator()
    rng = np.random.default_rng(3)
    positions, axes = random_marker_config(rng)
    b_ex = sim.tracker.excitation.field(positions)
    perpendicular = np.cross(b_ex, rng.normal(size=b_ex.shape))
    perpendicular /= np.linalg.norm(perpendicular, axis=-1, keepdims=True)
    dark = sim.marker_voltages(positions, perpendicular)
    lit = sim.marker_voltages(positions, axes)
    assert np.abs(dark).max() < 1e-9 * np.abs(lit).max()
    np.testing.assert_array_equal(sim.marker_voltages(positions, -axes), lit)


def test_marker_amplitudes_differ_by_frequency():
    sim = Simulator()
    positions = np.broadcast_to(REFERENCE_POSITION_M, (1, 7, 3))
    axes = np.broadcast_to((0.0, 0.0, 1.0), (1, 7, 3))
    peak = np.abs(sim.marker_voltages(positions, axes)[0]).max(axis=1)
    assert np.all(np.diff(peak) > 0)  # frequencies rise with the marker index by default
    assert peak[-1] / peak[0] > 1.5


def test_noise_calibrated_to_40_db_and_seeded():
    sim = Simulator()
    positions = np.broadcast_to(REFERENCE_POSITION_M, (1, 7, 3))
    axes = np.broadcast_to((0.0, 0.0, 1.0), (1, 7, 3))
    peak = np.abs(sim.marker_voltages(positions, axes)[0, 3]).max()  # marker of median frequency
    assert np.isclose(20 * np.log10(peak / sim.noise_std[3, 0]), 40.0)
    assert sim.noise_std.shape == (7, 32)
    pose = np.zeros((2000, 32))
    pose[:, 6], pose[:, 2] = 1.0, 0.12
    clean = sim.voltages(pose, noise=False)
    noisy = sim.voltages(pose, rng=np.random.default_rng(5))
    assert np.isclose((noisy - clean).std() / sim.noise_std[0, 0], 1.0, atol=0.01)
    np.testing.assert_array_equal(noisy, sim.voltages(pose, rng=np.random.default_rng(5)))


def test_coil_gains_are_a_seeded_device_property():
    config = SimulatorConfig(device=DeviceSpread(coil_gain_std=0.02), device_seed=4)
    a, b = Simulator(config), Simulator(config)
    np.testing.assert_array_equal(a.coil_gains, b.coil_gains)
    assert 0.005 < a.coil_gains.std() < 0.05
    pose = np.zeros((3, 32))
    pose[:, 6], pose[:, 2] = 1.0, 0.12
    np.testing.assert_allclose(
        a.voltages(pose, noise=False), Simulator().voltages(pose, noise=False) * a.coil_gains, rtol=1e-9
    )


def loop_vector_potential(radius, current, rho, z):
    """A_phi (T m) of a circular loop (radius m, current A) at distance rho from its axis and height z above it,
    the closed form of Jackson (Classical Electrodynamics, 3rd ed., eq. 5.37) with k^2 = 4 a rho / ((a + rho)^2 +
    z^2): A_phi = mu0 I / (pi k) sqrt(a / rho) [(1 - k^2 / 2) K(k^2) - E(k^2)] (scipy's parameter m = k^2)."""
    from scipy.special import ellipe, ellipk

    m = 4 * radius * rho / ((radius + rho) ** 2 + z**2)
    return MU0 * current / (np.pi * np.sqrt(m)) * np.sqrt(radius / rho) * ((1 - m / 2) * ellipk(m) - ellipe(m))


def excitation_flux_by_stokes(excitation, center, radius, n=2048):
    """Flux (Wb) of the excitation field through a horizontal disk, as the line integral of the vector potential
    around its rim (Stokes; the trapezoid rule on a periodic integrand converges exponentially)."""
    theta = 2 * np.pi * np.arange(n) / n
    x, y = center[0] + radius * np.cos(theta), center[1] + radius * np.sin(theta)
    rho = np.hypot(x, y)
    total = 0.0
    for a, height, current in zip(excitation.radii, excitation.heights, excitation.ampere_turns):
        a_phi = loop_vector_potential(a, current, rho, center[2] - height)
        # A = A_phi (-y, x, 0) / rho and dl = radius (-sin, cos, 0) dtheta
        total += np.sum(a_phi * (y * np.sin(theta) + x * np.cos(theta)) / rho * radius) * 2 * np.pi / n
    return total


#: Two excitation loops, the second smaller, raised and weaker: every sum over loops and every height matters.
TWO_LOOPS = ExcitationCoil(radii=(0.160, 0.100), heights=(0.0, 0.030), ampere_turns=(10.0, 4.0))


def test_two_excitation_loops_on_the_axis_add_their_closed_form_fields():
    """On the axis a loop of radius a at height h gives B_z = mu0 I a^2 / (2 (a^2 + (z - h)^2)^(3/2)), B_x = B_y
    = 0; both the per-call field and the one-kernel-call ``fields`` of the live checks are the two loops' sum."""
    z = np.array([-0.02, 0.01, 0.03, 0.05, 0.12])
    points = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    expected = sum(
        MU0 * i * a**2 / (2 * (a**2 + (z - h) ** 2) ** 1.5)
        for a, h, i in zip(TWO_LOOPS.radii, TWO_LOOPS.heights, TWO_LOOPS.ampere_turns)
    )
    tracker = Tracker(excitation=TWO_LOOPS)
    for b in (TWO_LOOPS.field(points), tracker.fields(points)[0]):
        np.testing.assert_allclose(b[:, 2], expected, rtol=1e-9)
        np.testing.assert_allclose(b[:, :2], 0.0, atol=1e-12 * expected.max())


@pytest.mark.parametrize(
    "excitation, coils",
    [
        (ExcitationCoil(), CoilArray()),
        (TWO_LOOPS, CoilArray()),
        (ExcitationCoil(), CoilArray(winding_width=0.006, winding_layers=3)),  # three loops a coil: their sum
    ],
    ids=["one loop", "two loops", "a wide winding"],
)
def test_feedthrough_equals_the_excitation_flux_by_stokes(excitation, coils):
    """The direct excitation-to-pickup EMF, 2 pi f x turns x flux of B_ex through each pickup turn, against the
    flux computed independently from the loops' vector potential around each turn's rim (to 2e-4: the midpoint
    rule on 16 rings x 64 sectors near the excitation wire)."""
    tracker = Tracker(coils=coils, excitation=excitation)
    radii, turns = tracker.coils.loop_radii()
    flux = np.array(
        [
            sum(t * excitation_flux_by_stokes(excitation, c, r) for r, t in zip(radii, turns))
            for c in tracker.coils.centers
        ]
    )
    expected = 2 * np.pi * np.asarray(tracker.markers.frequencies_hz)[:, None] * flux[None, :]
    np.testing.assert_allclose(tracker.feedthrough_voltages(), expected, rtol=2e-4)


@pytest.mark.parametrize("kernel", ["closed_form", "magpylib"])
def test_each_field_kernel_gives_the_loops_closed_form_on_its_axis_and_agrees_with_the_other_off_it(kernel):
    """circle_b by either kernel: on the axis B_z = mu0 I a^2 / (2 (a^2 + z^2)^1.5) with no radial part; off it
    the two kernels agree (1e-9: magpylib's CODATA mu0)."""
    from maghand.forward.physics import circle_b

    z = np.array([-0.05, 0.001, 0.02, 0.3])
    radii, currents = np.array([0.015, 0.16, 0.04, 0.015]), np.array([50.0, 10.0, 1.0, 2.0])
    on_axis = circle_b(np.column_stack([np.zeros(4), np.zeros(4), z]), radii, currents, kernel)
    expected = MU0 * currents * radii**2 / (2 * (radii**2 + z**2) ** 1.5)
    np.testing.assert_allclose(on_axis[:, 2], expected, rtol=1e-9)
    np.testing.assert_allclose(on_axis[:, :2], 0.0, atol=1e-12 * expected.max())
    observers = np.random.default_rng(3).uniform(-0.2, 0.2, (50, 3))
    other = {"closed_form": "magpylib", "magpylib": "closed_form"}[kernel]
    b = circle_b(observers, 0.03, 5.0, kernel)
    np.testing.assert_allclose(b, circle_b(observers, 0.03, 5.0, other), rtol=1e-9, atol=1e-12 * np.abs(b).max())


def test_an_unknown_field_kernel_is_refused_with_the_kernels_named():
    from maghand.forward.physics import KERNELS, circle_b

    with pytest.raises(ValueError, match=r"unknown field kernel 'Closed_Form'; expected one of \('closed_form'"):
        circle_b(np.zeros((1, 3)), 0.01, 1.0, "Closed_Form")
    assert KERNELS == ("closed_form", "magpylib")


def test_a_tracker_on_the_magpylib_kernel_takes_every_field_from_magpylib(monkeypatch):
    """Tracker(kernel="magpylib"): the excitation at the markers, the pickup coils' fields, the fields of the
    live check and the feedthrough all come from magpylib (the kernel is not dropped on the way), with the closed
    form's values; the default kernel never calls it."""
    from maghand.forward import physics

    calls = []
    real = physics.circle_field

    def counted(*args, **kwargs):
        calls.append(len(args[1]))
        return real(*args, **kwargs)

    monkeypatch.setattr(physics, "circle_field", counted)
    positions = np.random.default_rng(1).uniform([-0.05, -0.05, 0.05], [0.05, 0.05, 0.12], (2, 7, 3))
    axes = np.broadcast_to([0.0, 0.6, 0.8], positions.shape)
    fast, reference = Tracker(), Tracker(kernel="magpylib")
    computations = {
        "moments": lambda tracker: tracker.moments(positions, axes),
        "coil fields": lambda tracker: tracker.coil_field_per_ampere(positions[0]),
        "fields": lambda tracker: tracker.fields(positions[0]),  # excitation and coils' fields, a pair
        "feedthrough": lambda tracker: tracker.feedthrough_voltages(),
        "voltages": lambda tracker: tracker.voltages(positions, axes),
    }
    for name, compute in computations.items():
        calls.clear()
        expected = compute(fast)
        assert calls == [], f"{name}: the closed form took a field from magpylib"
        got = compute(reference)
        assert calls, f"{name}: not from magpylib"
        for a, b in zip(*(x if isinstance(x, tuple) else (x,) for x in (got, expected)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-9 * np.abs(b).max(), err_msg=name)


@pytest.mark.parametrize(
    "positions_shape, axes_shape, message",
    [
        ((7, 3), (7, 3), r"must both be \(N, M, 3\); got \(7, 3\) and \(7, 3\)"),  # one frame without its axis
        ((2, 7, 2), (2, 7, 2), r"must both be \(N, M, 3\); got \(2, 7, 2\)"),
        ((2, 7, 3), (2, 6, 3), r"got \(2, 7, 3\) and \(2, 6, 3\)"),
        ((2, 6, 3), (2, 6, 3), r"6 markers given, the tracker has 7 frequencies"),
    ],
)
def test_voltages_refuse_positions_and_axes_of_another_shape_naming_both(positions_shape, axes_shape, message):
    tracker = Tracker()
    with pytest.raises(ValueError, match=message):
        tracker.voltages(np.full(positions_shape, 0.05), np.full(axes_shape, 0.5))
    assert tracker.voltages(np.full((2, 7, 3), 0.05), np.full((2, 7, 3), 0.5)).shape == (2, 7, 32)  # the other side


def test_voltages_are_computed_in_chunks_of_bounded_size_and_equal_frame_by_frame(monkeypatch):
    """Frames in pieces of CHUNK_FRAMES (the temporaries' bound): each piece's fields are asked for at most that
    many frames' markers, and the pieces together equal each frame computed alone."""
    from maghand.forward import physics

    monkeypatch.setattr(physics, "CHUNK_FRAMES", 4)
    tracker = Tracker()
    asked = []
    real = Tracker.coil_field_per_ampere
    monkeypatch.setattr(Tracker, "coil_field_per_ampere", lambda self, p: asked.append(len(p)) or real(self, p))
    rng = np.random.default_rng(5)
    positions = rng.uniform([-0.06, -0.06, 0.04], [0.06, 0.06, 0.14], (10, 7, 3))
    axes = Rotation.random(70, random_state=6).apply([0.0, 0.0, 1.0]).reshape(10, 7, 3)
    together = tracker.voltages(positions, axes)
    assert asked == [28, 28, 14]  # 4 + 4 + 2 frames of 7 markers
    alone = np.concatenate([tracker.voltages(positions[k : k + 1], axes[k : k + 1]) for k in range(10)])
    np.testing.assert_array_equal(together, alone)
