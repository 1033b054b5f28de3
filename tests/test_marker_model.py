"""The single-marker model the live field check searches and steps with (maghand.classical.inverse: MarkerModel,
the search grid, the axes' tangent bases), against independent computations: Archimedes' equal-area zones and the
golden angle for the grid's axes, a right-handed orthonormal frame for every axis, the coil gains as a factor of
the voltages, and the gradients and Jacobian against central differences (exact in the axis: the voltage is
quadratic in it)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from maghand.classical.inverse import (
    SEARCH_AXES,
    MarkerModel,
    _cross,
    _fibonacci_hemisphere,
    grid_patterns,
    tangent_basis,
    upper_hemisphere,
)
from maghand.forward import ForwardModel
from maghand.forward.device import DeviceProfile
from maghand.sim.simulator import Simulator

GOLDEN_ANGLE_DEG = 180.0 * (3.0 - np.sqrt(5.0))  # 137.51: 360 / phi^2


def unit_with_gains() -> ForwardModel:
    """A unit whose coil and marker gains are off one (as a calibrated profile gives)."""
    unit = replace(
        DeviceProfile.nominal(7), coil_gains=np.linspace(0.85, 1.15, 32), marker_gains=np.linspace(0.9, 1.1, 7)
    )
    return ForwardModel().with_device(unit)


@pytest.mark.parametrize("n", [1, 24, 200])
def test_the_search_axes_are_one_per_equal_area_zone_of_the_upper_hemisphere_a_golden_angle_apart(n):
    """Archimedes: zones of equal height have equal area; point k sits at the middle height of zone k, on the unit
    sphere, the azimuths of consecutive points a golden angle apart (either way round: a mirror spiral covers as
    well)."""
    axes = _fibonacci_hemisphere(n)
    assert axes.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(axes[:, 2], 1.0 - (np.arange(n) + 0.5) / n, rtol=1e-12)
    if n > 1:
        step = np.degrees(np.diff(np.unwrap(np.arctan2(axes[:, 1], axes[:, 0])))) % 360.0
        np.testing.assert_allclose(np.minimum(step, 360.0 - step), GOLDEN_ANGLE_DEG, atol=1e-9)


def test_the_grids_24_axes_leave_no_direction_far_from_one():
    """Every direction of the upper hemisphere (10 000 random ones, signs folded: n and -n are one axis) is within
    30 degrees of one of the search's axes."""
    rng = np.random.default_rng(0)
    directions = upper_hemisphere(rng.normal(size=(10000, 3)))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    nearest = np.degrees(np.arccos(np.clip(np.abs(directions @ SEARCH_AXES.T).max(axis=1), -1, 1)))
    assert nearest.max() < 30.0


@pytest.mark.parametrize(
    "axis",
    [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
        [1.0, 0.0, 1.0],  # along the helpers tried if a constant were wrong
        [0.0, 1.0, 1.0],
        [1.0, 1.0, 0.0],
        [0.3, -0.2, 0.9],
    ],
)
def test_each_axis_gets_a_right_handed_orthonormal_tangent_basis(axis):
    n = np.asarray(axis) / np.linalg.norm(axis)
    u, w = tangent_basis(n[None])
    u, w = u[0], w[0]
    np.testing.assert_allclose([u @ u, w @ w, u @ w, u @ n, w @ n], [1, 1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.cross(u, w), n, atol=1e-12)  # (u, w, n) right-handed: w = n x u


def test_tangent_bases_and_cross_products_of_a_batch_of_any_shape():
    """Axes (2, 4, 3): the products and norms over the last axis (not the second)."""
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 4, 3)), rng.normal(size=(2, 4, 3))
    np.testing.assert_allclose(_cross(a, b), np.cross(a, b), rtol=1e-12)
    axes = a / np.linalg.norm(a, axis=-1, keepdims=True)
    u, w = tangent_basis(axes)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.sum(u * axes, -1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(u, w), axes, atol=1e-12)


def test_axes_below_the_array_are_flipped_and_those_in_its_plane_kept():
    axes = np.array([[0.0, 0.6, -0.8], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.6, 0.0, 0.8]])
    np.testing.assert_array_equal(
        upper_hemisphere(axes), [[0.0, -0.6, 0.8], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.6, 0.0, 0.8]]
    )


def poses_of_markers(k: int, seed: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    positions = np.c_[rng.uniform(-0.08, 0.08, (k, 2)), rng.uniform(0.04, 0.15, k)]
    axes = rng.normal(size=(k, 3))
    return np.arange(k) % 7, positions, axes / np.linalg.norm(axes, axis=1, keepdims=True)


def test_the_marker_model_takes_the_units_gains_and_the_simulators_model():
    model = unit_with_gains()
    markers = MarkerModel(model)
    assert markers.forward is model
    np.testing.assert_array_equal(markers.coil_gains, model.device.coil_gains)
    np.testing.assert_array_equal(markers.omega_gain, model.omega_gain)
    sim = Simulator(hand=ForwardModel().hand.scaled(1.05))  # a simulator: its own forward model (its hand)
    from_sim = MarkerModel(sim).forward
    np.testing.assert_array_equal(from_sim.hand.bone_lengths, sim.forward_model().hand.bone_lengths)
    assert not np.array_equal(from_sim.hand.bone_lengths, ForwardModel().hand.bone_lengths)


def test_a_units_coil_gains_scale_each_coils_voltage_and_its_gradients():
    """The same markers on the nominal unit and on one with coil gains G and marker gains g: V, dV/dp and dV/dn
    are the nominal ones times g_m G_j."""
    nominal, unit = MarkerModel(ForwardModel()), MarkerModel(unit_with_gains())
    markers, positions, axes = poses_of_markers(5)
    factor = (unit.omega_gain[markers] / nominal.omega_gain[markers])[:, None] * unit.coil_gains[None, :]
    np.testing.assert_allclose(
        unit.voltages(markers, positions, axes), factor * nominal.voltages(markers, positions, axes), rtol=1e-12
    )
    for told, plain in zip(
        unit.gradients(markers, positions, axes, with_voltages=True),
        nominal.gradients(markers, positions, axes, with_voltages=True),
    ):
        np.testing.assert_allclose(told, factor.reshape(factor.shape + (1,) * (told.ndim - 2)) * plain, rtol=1e-7)


def test_the_gradients_and_jacobian_are_central_differences_of_the_voltages():
    """On a unit with gains off one: dV/dp against central differences of 10 um (the field's curvature gives
    ~1e-6 relative), dV/dn against central differences of the voltage as a function of a free vector n (exact:
    V is quadratic in n), the voltages returned on the way equal to voltages(); the Jacobian's last two columns
    the rotation of n toward u and toward w."""
    model = MarkerModel(unit_with_gains())
    markers, positions, axes = poses_of_markers(4)
    d_pos, d_axis, volts = model.gradients(markers, positions, axes, with_voltages=True)
    np.testing.assert_allclose(volts, model.voltages(markers, positions, axes), rtol=1e-12)
    scale = np.abs(d_pos).max()
    for c in range(3):
        step = np.zeros(3)
        step[c] = 1e-5
        numeric = (
            model.voltages(markers, positions + step, axes) - model.voltages(markers, positions - step, axes)
        ) / 2e-5
        np.testing.assert_allclose(d_pos[..., c], numeric, atol=1e-5 * scale)
        step[c] = 1e-3
        numeric = (
            model.voltages(markers, positions, axes + step) - model.voltages(markers, positions, axes - step)
        ) / 2e-3
        np.testing.assert_allclose(d_axis[..., c], numeric, rtol=1e-9, atol=1e-12 * np.abs(d_axis).max())
    jac = model.jacobian(markers, positions, axes)
    u, w = tangent_basis(axes)
    np.testing.assert_array_equal(jac[..., :3], d_pos)
    for column, direction in ((3, u), (4, w)):
        eps = 1e-4
        ahead = model.voltages(markers, positions, np.cos(eps) * axes + np.sin(eps) * direction)
        behind = model.voltages(markers, positions, np.cos(eps) * axes - np.sin(eps) * direction)
        np.testing.assert_allclose(
            jac[..., column], (ahead - behind) / (2 * eps), rtol=1e-6, atol=1e-9 * np.abs(jac).max()
        )


def test_the_search_patterns_are_each_candidates_voltages_per_unit_marker_gain():
    """grid_patterns on a unit with coil gains: pattern (a, p) times a marker's omega-gain is that marker's
    voltages at candidate position p with axis a; the positions span the grid x, y, z in every combination."""
    model = MarkerModel(unit_with_gains())
    positions, axes, shapes = grid_patterns(model)
    assert shapes.shape == (len(axes), len(positions), 32)
    assert len({tuple(p) for p in np.round(positions, 9)}) == len(positions)
    rng = np.random.default_rng(4)
    for a, p, m in zip(rng.integers(len(axes), size=6), rng.integers(len(positions), size=6), range(6)):
        expected = model.voltages(np.array([m]), positions[p][None], axes[a][None])[0]
        np.testing.assert_allclose(model.omega_gain[m] * shapes[a, p], expected, rtol=1e-10)
