"""Objects near the tracker (maghand.sim.objects) and the closed-form loop kernel, against independent computations."""

import numpy as np
import pytest
from magpylib.func import circle_field, dipole_field
from scipy.integrate import solve_ivp

from maghand.sim.groundtruth import GroundTruthModel
from maghand.sim.motion import CLOSED_HAND_DEG
from maghand.forward.kernels import MU0
from maghand.sim.objects import (
    MATERIALS,
    Material,
    Plate,
    Sphere,
    dipole_terms,
    plate_terms,
    object_from_dict,
    object_signals,
    plate_reflection,
    ring_polarizability,
    skin_depth,
    sphere_chi,
)
from maghand.forward.physics import Tracker, loop_field
from maghand.sim.simulator import Simulator, SimulatorConfig

FREQS = np.array([100e3, 145e3, 190e3])


def chi_by_integration(radius, mat: Material, frequency):
    """chi from the radial equation of the l = 1 field inside the sphere, integrated numerically.

    Inside, A_phi = u(r) sin(theta) with u'' + 2u'/r + (k^2 - 2/r^2) u = 0, k^2 = -j omega mu sigma; matching
    A_phi and H_theta at r = a to the outside field B0 r / 2 + D / r^2 gives chi = (2 - s) / (1 + s),
    s = (1 + a u'(a) / u(a)) / mu_r. The log-derivative w = u'/u (Riccati form) stays bounded.
    """
    k2 = -1j * 2 * np.pi * frequency * MU0 * mat.relative_permeability * mat.conductivity_s_per_m
    r0 = 1e-4 * radius

    def riccati(r, w):
        return -(w**2) - 2 * w / r - (k2 - 2 / r**2)

    w0 = 1 / r0 - k2 * r0 / 5  # u = r (1 - k^2 r^2 / 10 + ...)
    sol = solve_ivp(riccati, (r0, radius), [complex(w0)], rtol=1e-10, atol=1e-12, method="DOP853")
    s = (1 + radius * sol.y[0, -1]) / mat.relative_permeability
    return (2 - s) / (1 + s)


@pytest.mark.parametrize(
    "radius, mat",
    [
        (0.001, MATERIALS["copper"]),  # a few skin depths
        (0.0005, MATERIALS["steel"]),  # conductive and magnetic
        (0.01, MATERIALS["ferrite"]),  # magnetic insulator
        (0.002, Material(1e6, 5.0)),
    ],
)
def test_sphere_response_matches_the_integrated_field_equation(radius, mat):
    for f in FREQS:
        assert abs(sphere_chi(radius, mat, f) - chi_by_integration(radius, mat, f)) < 1e-6


def test_sphere_limits():
    # Low frequency (radius far below the skin depth): chi = -j omega mu0 sigma a^2 / 15.
    a, mat = 1e-5, MATERIALS["aluminium"]
    expected = -1j * 2 * np.pi * FREQS * MU0 * mat.conductivity_s_per_m * a**2 / 15
    np.testing.assert_allclose(sphere_chi(a, mat, FREQS), expected, rtol=1e-3)
    # Perfect conductor: chi -> -1 + 3 delta / (2a) (1 - j) for a >> delta.
    a = 0.03
    delta = skin_depth(mat, FREQS)
    np.testing.assert_allclose(
        sphere_chi(a, mat, FREQS), -1 + 1.5 * delta / a * (1 - 1j), atol=2 * (delta.max() / a) ** 2
    )
    # No conduction: the magnetostatic 2 (mu_r - 1) / (mu_r + 2); plastic does nothing.
    np.testing.assert_allclose(sphere_chi(0.01, MATERIALS["ferrite"], FREQS), 2 * 999 / 1002, rtol=1e-12)
    assert np.all(sphere_chi(0.01, MATERIALS["plastic"], FREQS) == 0)


def test_ring_limits():
    radius, wire = 0.009, 0.001
    # Perfect conductor: the ring keeps its flux out, kappa = -pi^2 R^4 / L, L = mu0 R (ln(8R/w) - 2).
    inductance = MU0 * radius * (np.log(8 * radius / wire) - 2)
    kappa = ring_polarizability(radius, wire, Material(1e15), FREQS)
    np.testing.assert_allclose(kappa, -(np.pi**2) * radius**4 / inductance, rtol=1e-4)
    # Poor conductor (resistance-dominated, delta > wire): kappa = -j omega pi^2 R^4 / R_dc, R_dc = 2 pi R / (sigma pi w^2).
    mat = Material(1e2)
    r_dc = 2 * np.pi * radius / (mat.conductivity_s_per_m * np.pi * wire**2)
    np.testing.assert_allclose(
        ring_polarizability(radius, wire, mat, FREQS), -1j * 2 * np.pi * FREQS * np.pi**2 * radius**4 / r_dc, rtol=1e-3
    )


def test_plate_reflection_limits_and_the_boundary_condition():
    f = FREQS
    np.testing.assert_allclose(plate_reflection(0.05, MATERIALS["copper"], f), -1, atol=5e-3)
    np.testing.assert_allclose(plate_reflection(0.05, MATERIALS["ferrite"], f), 999 / 1001, rtol=1e-12)
    assert np.all(plate_reflection(0.05, MATERIALS["plastic"], f) == 0)
    # With R = -1, the excitation and its image leave no normal field on the plate's surface (perfect conductor);
    # with R = +1 no tangential field (perfect magnetic mirror).
    tracker = Tracker()
    plate = Plate(0.04)
    rng = np.random.default_rng(0)
    surface = np.column_stack([rng.uniform(-0.2, 0.2, (50, 2)), np.full(50, -0.04)])[:, None, :]
    for axis, sign in (((0, 0, 1.0), -1), ((1.0, 0, 0), +1)):
        axes = np.broadcast_to(axis, surface.shape)
        drive, _, _, _ = plate_terms(plate, tracker, surface, axes)
        direct = np.sum(tracker.excitation.field(surface) * axes, -1)
        np.testing.assert_allclose(direct + sign * drive, 0, atol=1e-9 * np.abs(direct).max())


def test_the_coils_image_leaves_no_normal_field_on_a_conducting_plate():
    """The pickup path's image: each coil's field plus its image (R = -1) has no normal component on the plate."""
    tracker = Tracker()
    rng = np.random.default_rng(1)
    surface = np.column_stack([rng.uniform(-0.2, 0.2, (40, 2)), np.full(40, -0.03)])[:, None, :]
    axes = np.broadcast_to((0.0, 0.0, 1.0), surface.shape)
    _, pickup, _, _ = plate_terms(Plate(0.03), tracker, surface, axes)
    direct = tracker.coil_field_per_ampere(surface[:, 0])[..., 2]  # (K, 32)
    np.testing.assert_allclose(direct - pickup[:, 0], 0, atol=1e-9 * np.abs(direct).max())


def test_a_lossless_objects_direct_term_is_in_quadrature():
    """A ferrite answers in phase with the excitation current, so the EMF it induces directly is 90 degrees off
    the marker signal; only a conductor's losses put part of it in phase."""
    tracker, hand = Tracker(), Simulator().hand
    pose = np.zeros((3, 32))
    pose[:, 2], pose[:, 6] = 0.12, 1
    positions, axes = hand.marker_poses(pose)
    for metal, lossy in (("ferrite", False), ("aluminium", True)):
        seen = Sphere(0.02, metal, (0.05, 0.0, 0.03))
        hidden = Sphere(0.02, metal, (0.05, 0.0, 0.03), in_background=True)
        direct = object_signals([seen], tracker, hand, pose, positions, axes) - object_signals(
            [hidden], tracker, hand, pose, positions, axes
        )
        assert np.abs(direct.imag).max() > 0
        assert (np.abs(direct.real).max() > 1e-3 * np.abs(direct.imag).max()) == lossy


def test_the_pickup_path_obeys_reciprocity():
    """Marker -> sphere -> coil, computed forwards: the marker's field polarises the sphere, and the flux of the
    sphere's dipole field through the coil is integrated numerically over the coil's disc. The module gets it from
    the coil's own field at the sphere (reciprocity); both must agree."""
    tracker = Tracker()
    sphere = Sphere(0.02, "aluminium", (0.03, 0.01, 0.09))
    marker_pos = np.array([[[0.0, -0.02, 0.06]]])
    axis = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
    pose = np.zeros((1, 32))
    pose[0, 6] = 1
    _, pickup, _, _ = dipole_terms(sphere, tracker, Simulator().hand, pose, marker_pos, axis[None, None])
    alpha = 2 * np.pi * sphere.radius_m**3 * sphere_chi(sphere.radius_m, MATERIALS["aluminium"], 145e3) / MU0
    induced = alpha * dipole_field("B", np.array([sphere.position_m]), axis, positions=marker_pos[0, 0]).reshape(3)
    n_r, n_phi, radius = 200, 128, tracker.coils.radius
    r = (np.arange(n_r) + 0.5) * radius / n_r
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    disc = np.stack(
        [np.outer(r, np.cos(phi)).ravel(), np.outer(r, np.sin(phi)).ravel(), np.zeros(r.size * phi.size)], 1
    )
    area = np.repeat(r * (radius / n_r) * (2 * np.pi / n_phi), n_phi)
    for coil in (0, 5, 17, 31):
        pts = disc + tracker.coils.centers[coil]

        def flux(moment):
            return tracker.coils.turns * dipole_field("B", pts, moment, positions=sphere.position_m)[:, 2] @ area

        forward = flux(induced.real) + 1j * flux(induced.imag)
        assert abs(alpha * pickup[0, 0, coil] - forward) < 2e-3 * abs(forward)


def test_loop_kernel_matches_magpylib():
    rng = np.random.default_rng(1)
    obs = rng.uniform(-0.3, 0.3, (40_000, 3))
    obs[:5, :2] = 0.0  # on the axis
    obs[5:10, :2] = 1e-9  # next to it
    obs[10:15] = [0.0151, 0.0, 0.0005]  # next to the wire
    ref = circle_field("B", obs, 0.03, 50.0)
    err = np.linalg.norm(loop_field(obs, 0.015, 50.0) - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert err.max() < 1e-9
    sim = Simulator()
    pose = sim.session("free", 300, seed=0).pose_true
    p, n = sim.marker_poses(pose)
    fast, reference = Tracker().voltages(p, n), Tracker(kernel="magpylib").voltages(p, n)
    np.testing.assert_allclose(fast, reference, rtol=0, atol=1e-9 * np.abs(reference).max())


def test_objects_in_the_simulator_and_its_configuration():
    cup = {
        "kind": "sphere",
        "radius_m": 0.03,
        "material": "aluminium",
        "position_m": [0, 0.05, -0.05],
        "anchor": "palm",
    }
    config = SimulatorConfig.from_dict({"objects": [cup]})
    assert config.objects == (object_from_dict(cup),)
    assert SimulatorConfig.from_dict(config.to_dict()).objects == config.objects
    clean = Simulator().session("paper", 60, seed=4)
    held = Simulator(config).session("paper", 60, seed=4)
    plastic = Simulator(SimulatorConfig.from_dict({"objects": [{**cup, "material": "plastic"}]})).session(
        "paper", 60, seed=4
    )
    np.testing.assert_array_equal(plastic.voltages, clean.voltages)  # the magnetic field passes through plastic
    change = np.abs(held.voltages - clean.voltages).max(axis=(0, 2)) / np.abs(clean.voltages).max(axis=(0, 2))
    assert change.max() > 0.05  # a metal cup in the hand bends the fields of the fingertips it is near
    with pytest.raises(ValueError, match="material"):
        object_from_dict({**cup, "material": "unobtainium"})
    with pytest.raises(ValueError, match="kind"):
        object_from_dict({"kind": "cube"})


def test_occlusion_hides_curled_fingertips_from_above_and_a_held_object_hides_more():
    hand = Simulator().hand
    model = GroundTruthModel(occlusion=True)
    pose = np.zeros((2, 32))
    pose[:, 2] = 0.12
    pose[:, 6] = 1
    pose[1, 7:] = CLOSED_HAND_DEG  # a fist: the fingertips curl under the palm
    hidden, lost = model.occlusion_losses(hand, pose)
    assert not hidden[0].any() and hidden[1, 1:].all() and not lost.any()
    # A sphere held below the open hand's fingers hides nothing from above (the fingers are on top) ...
    under = Sphere(0.03, "plastic", (0, 0.09, -0.05), "palm")
    assert not model.occlusion_losses(hand, pose[:1], [under])[0].any()
    # ... one on top of the fingers hides them, and one over the back of the hand hides the rigid body.
    over_fingers = Sphere(0.04, "plastic", (0, 0.09, 0.04), "palm")
    assert model.occlusion_losses(hand, pose[:1], [over_fingers])[0][0, 1:4].all()
    over_palm = Sphere(0.06, "plastic", (0, 0.0, 0.08), "palm")
    assert model.occlusion_losses(hand, pose[:1], [over_palm])[1].all()
