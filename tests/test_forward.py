"""The forward model (maghand.forward): compiled fields and gradients, voltages and the structured Jacobian, each
against an independent computation (magpylib, scipy, the numpy route, central differences of the whole chain)."""

import numpy as np
import pytest
from magpylib.func import circle_field
from scipy.special import ellipe, ellipk

from maghand.classical.posefit import params_to_pose, pose_to_params
from maghand.forward import ForwardModel, HandModel
from maghand.forward import kernels
from maghand.forward.device import DeviceProfile
from maghand.sim.motion import generate
from maghand.sim.simulator import Simulator


def test_elliptic_integrals_by_the_agm_equal_scipys():
    m = np.r_[0.0, np.geomspace(1e-8, 0.5, 20), 1 - np.geomspace(1e-9, 0.5, 20)]
    for value in m:
        k, e = kernels.ellip_ke(float(value))
        assert k == pytest.approx(ellipk(value), rel=1e-13)
        assert e == pytest.approx(ellipe(value), rel=1e-13)


def _loop_points(rng, n=200):
    """Points around a loop of radius 15 mm: off axis, near the axis (rho < 1e-4 a) and on it, above and below."""
    points = rng.uniform([-0.1, -0.1, -0.05], [0.1, 0.1, 0.2], (n, 3))
    points[:10, :2] = rng.uniform(-1e-6, 1e-6, (10, 2))  # within the on-axis branch
    points[10:15, :2] = 0.0
    return points[np.abs(np.hypot(points[:, 0], points[:, 1]) - 0.015) + np.abs(points[:, 2]) > 3e-3]


def test_loop_field_and_gradient_against_magpylib():
    rng = np.random.default_rng(0)
    points = _loop_points(rng)
    radius, current = 0.015, 2.5
    loop = kernels.LoopArrays(np.zeros((1, 3)), np.array([radius]), np.array([current]), np.zeros(1, dtype=np.int64))
    b, g = kernels.channel_fields(points, loop, 1)
    reference = circle_field("B", points, 2 * radius, current)
    np.testing.assert_allclose(
        b[:, 0], reference, rtol=1e-8, atol=1e-12 * np.abs(reference).max()
    )  # 1e-8: the axis branch
    step = 1e-6
    for j in range(3):  # dB_i/dx_j against central differences of magpylib's field
        shift = np.zeros(3)
        shift[j] = step
        numeric = (
            circle_field("B", points + shift, 2 * radius, current)
            - circle_field("B", points - shift, 2 * radius, current)
        ) / (2 * step)
        np.testing.assert_allclose(g[:, 0, :, j], numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())


def test_the_field_alone_is_the_field_of_the_field_and_gradient_kernel():
    """kernels.loop_fields (physics.loop_field's kernel) gives to the bit the field channel_fields gives with
    the gradient, on and off the axis; physics.loop_field broadcasts scalar radii and currents."""
    from maghand.forward.physics import loop_field

    points = _loop_points(np.random.default_rng(2))
    loop = kernels.LoopArrays(np.zeros((1, 3)), np.array([0.015]), np.array([2.5]), np.zeros(1, dtype=np.int64))
    b, _ = kernels.channel_fields(points, loop, 1)
    n = len(points)
    np.testing.assert_array_equal(kernels.loop_fields(points, np.full(n, 0.015), np.full(n, 2.5)), b[:, 0])
    np.testing.assert_array_equal(loop_field(points, 0.015, 2.5), b[:, 0])


def test_field_gradient_is_symmetric_and_traceless():
    """curl B = 0 and div B = 0 outside the wire: the gradient matrix is symmetric with zero trace."""
    rng = np.random.default_rng(1)
    points = _loop_points(rng)
    loop = kernels.LoopArrays(np.zeros((1, 3)), np.array([0.02]), np.array([1.0]), np.zeros(1, dtype=np.int64))
    _, g = kernels.channel_fields(points, loop, 1)
    g = g[:, 0]
    scale = np.abs(g).max(axis=(1, 2))
    np.testing.assert_allclose(g - g.transpose(0, 2, 1), 0, atol=1e-9 * scale.max())
    np.testing.assert_allclose(np.trace(g, axis1=1, axis2=2) / scale, 0, atol=1e-9)


def _poses(side="right", n=20, seed=0, scale=1.0):
    hand = HandModel(side).scaled(scale)
    return hand, generate("free", n, np.random.default_rng(seed), hand, 30.0)


@pytest.mark.parametrize("side", ["right", "left"])
def test_compiled_voltages_equal_the_numpy_route_and_the_simulator(side):
    hand, poses = _poses(side)
    model = ForwardModel(hand=hand)
    volts = model.voltages(poses)
    np.testing.assert_allclose(volts, model.reference_voltages(poses), rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(volts, Simulator(hand=hand).voltages(poses, noise=False), rtol=1e-10, atol=1e-13)


def test_marker_and_coil_gains_scale_rows_and_columns():
    """Each factor keeps its own convention: marker gain i scales row i only, coil gain j column j only."""
    rng = np.random.default_rng(2)
    hand, poses = _poses(n=3)
    nominal = ForwardModel(hand=hand)
    device = DeviceProfile.nominal(7)
    marker_gains = rng.uniform(0.8, 1.2, 7)
    coil_gains = rng.uniform(0.9, 1.1, 32)
    unit = ForwardModel(
        hand=hand, device=DeviceProfile(coil_gains, marker_gains, device.background_v, device.background_quadrature_v)
    )
    ratio = unit.voltages(poses) / nominal.voltages(poses)
    np.testing.assert_allclose(
        ratio, np.broadcast_to(marker_gains[:, None] * coil_gains[None, :], ratio.shape), rtol=1e-12
    )


@pytest.mark.parametrize("side, scale", [("right", 1.0), ("left", 1.0), ("right", 1.12)])
def test_jacobian_equals_central_differences_of_the_numpy_route(side, scale):
    hand, poses = _poses(side, n=4, seed=3, scale=scale)
    rng = np.random.default_rng(4)
    device = DeviceProfile.nominal(7)
    model = ForwardModel(
        hand=hand,
        device=DeviceProfile(
            rng.uniform(0.9, 1.1, 32), rng.uniform(0.8, 1.2, 7), device.background_v, device.background_quadrature_v
        ),
    )
    steps = np.r_[np.full(3, 1e-6), np.full(3, 1e-6), np.full(25, 1e-4)]
    for pose in poses:
        volts, jac = model.jacobian(pose)
        np.testing.assert_allclose(volts, model.reference_voltages(pose)[0], rtol=1e-10, atol=1e-13)
        params, reference = pose_to_params(pose)
        for q in range(31):  # every parameter, through the numpy kinematics (scipy rotations) and fields
            shift = np.zeros(31)
            shift[q] = steps[q]
            numeric = (
                model.reference_voltages(params_to_pose(params + shift, reference))
                - model.reference_voltages(params_to_pose(params - shift, reference))
            )[0] / (2 * steps[q])
            scale_q = np.abs(numeric).max()
            np.testing.assert_allclose(jac[..., q], numeric, atol=1e-5 * scale_q, err_msg=f"parameter {q}")


def test_a_parameter_moves_only_the_markers_it_carries():
    """Palm markers do not depend on finger angles, and a finger's angles move only that finger's marker."""
    hand, poses = _poses(n=1)
    _, jac = ForwardModel(hand=hand).jacobian(poses[0])
    fingers = np.array([-1 if s.finger is None else s.finger for s in hand.marker_sites])
    for marker, finger in enumerate(fingers):
        columns = np.zeros(25, bool)
        if finger >= 0:
            columns[5 * finger : 5 * finger + 5] = True
        assert np.all(jac[marker][:, 6:][:, ~columns] == 0)
        assert np.all(np.abs(jac[marker][:, :6]).max(axis=0) > 0)


def test_for_layout_builds_the_tracker_a_run_states():
    model = ForwardModel.for_layout([100e3 + 10e3 * k for k in range(7)], 0.045, 0.016, side="left", noise_v=1e-4)
    assert model.tracker.coils.pitch == 0.045 and model.tracker.coils.radius == 0.016
    assert model.tracker.markers.frequencies_hz[-1] == 160e3
    assert model.side == "left" and model.noise_v == 1e-4
    with pytest.raises(ValueError, match="noise sigma"):
        ForwardModel(noise_v=0.0)


def test_the_axis_branch_ends_where_the_closed_form_is_still_exact():
    """Just off the axis (rho from 2e-4 to 2e-2 of the radius, outside the on-axis branch's rho < 1e-4 a) the
    field is the full closed form: equal to magpylib's to 1e-9, where the on-axis expansion would be off by
    (rho / a)^2 (4e-8 to 4e-4)."""
    radius, current = 0.015, 2.5
    rho = radius * np.array([2e-4, 1e-3, 5e-3, 2e-2])
    z = np.array([-0.01, 0.004, 0.03])
    rr, zz = np.meshgrid(rho, z, indexing="ij")
    points = np.column_stack([rr.ravel() * np.cos(0.7), rr.ravel() * np.sin(0.7), zz.ravel()])
    reference = circle_field("B", points, 2 * radius, current)
    np.testing.assert_allclose(
        kernels.loop_fields(points, np.full(len(points), radius), np.full(len(points), current)),
        reference,
        rtol=1e-9,
        atol=1e-15,
    )
