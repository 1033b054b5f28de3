"""The forward model's resonance crosstalk and first-order mutual coupling (a unit's quality factor > 0)."""

from dataclasses import replace

import numpy as np
import pytest

from maghand.classical.lm import move_pose
from maghand.forward.device import DeviceProfile
from maghand.forward.kernels import dipole_coupling
from maghand.forward.model import ForwardModel
from maghand.sim.simulator import Simulator

N_PARAMS = 31


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    pose = Simulator().session("paper", 3, seed=0).pose_true
    assert pose is not None
    return pose


def coupled_unit(quality_factor: float = 100.0, coupling: bool = True) -> DeviceProfile:
    """A unit with spread gains, a phase error and the given Q and coupling."""
    rng = np.random.default_rng(1)
    return replace(
        DeviceProfile.nominal(7),
        coil_gains=1 + 0.02 * rng.standard_normal(32),
        marker_gains=1 + 0.05 * rng.standard_normal(7),
        quality_factor=quality_factor,
        mutual_coupling=coupling,
        phase_error_rad=0.03,
    )


@pytest.mark.parametrize("coupling", [True, False])
def test_voltages_are_the_simulators_noise_free_readings(poses: np.ndarray, coupling: bool) -> None:
    unit = coupled_unit(coupling=coupling)
    model = ForwardModel(device=unit)
    positions, axes = model.hand.marker_poses(poses)
    expected = unit.measure(model.tracker, positions, axes, None, np.random.default_rng(0))  # device.py's path
    np.testing.assert_allclose(model.voltages(poses), expected, rtol=0, atol=1e-10 * np.abs(expected).max())
    plain = ForwardModel(device=replace(unit, quality_factor=0.0)).voltages(poses)
    assert np.abs(plain - expected).max() > 1e-3 * np.abs(expected).max()  # the effect is there to be modelled
    assert (model.gain_arrays.coupling.size > 0) == coupling


def test_dipole_coupling_hand_computed_and_symmetric() -> None:
    d = 0.03
    k = 1e-7  # mu0 / (4 pi), T m / A
    z = np.array([0.0, 0.0, 1.0])
    x = np.array([1.0, 0.0, 0.0])
    none = np.zeros((3, 0))
    out = np.empty(0)
    coaxial = dipole_coupling(np.array([0.0, 0.0, d]), z, z, none, none, none, False, out)
    side_by_side = dipole_coupling(np.array([d, 0.0, 0.0]), z, z, none, none, none, False, out)
    crossed = dipole_coupling(np.array([d, 0.0, 0.0]), z, x, none, none, none, False, out)
    assert coaxial == pytest.approx(2 * k / d**3, rel=1e-12)
    assert side_by_side == pytest.approx(-k / d**3, rel=1e-12)
    assert crossed == pytest.approx(0.0, abs=1e-12 * k / d**3)
    rng = np.random.default_rng(2)
    r, a, b = rng.standard_normal((3, 3)) * (0.05, 1, 1)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    assert dipole_coupling(r, a, b, none, none, none, False, out) == pytest.approx(
        dipole_coupling(-r, b, a, none, none, none, False, out), rel=1e-12
    )


def test_jacobian_equals_central_differences(poses: np.ndarray) -> None:
    model = ForwardModel(device=coupled_unit())
    pose = poses[1]
    volts, jac = model.jacobian(pose)
    np.testing.assert_array_equal(volts, model.voltages(pose)[0])
    lower, upper = np.full(N_PARAMS, -np.inf), np.full(N_PARAMS, np.inf)
    numeric = np.empty_like(jac)
    for q in range(N_PARAMS):
        h = 1e-6 if q < 6 else 1e-4  # m and rad; degrees
        step = np.zeros(N_PARAMS)
        step[q] = h
        up = model.voltages(move_pose(pose, step, lower, upper))[0]
        down = model.voltages(move_pose(pose, -step, lower, upper))[0]
        numeric[..., q] = (up - down) / (2 * h)
    np.testing.assert_allclose(jac, numeric, rtol=0, atol=1e-6 * np.abs(jac).max())
    coupling_only = jac - ForwardModel(device=coupled_unit(coupling=False)).jacobian(pose)[1]
    assert np.abs(coupling_only).max() > 1e-4 * np.abs(jac).max()  # the coupling's own derivative is checked


def test_quality_factor_zero_changes_nothing(poses: np.ndarray) -> None:
    unit = replace(coupled_unit(), quality_factor=0.0)  # coupling asked for, but without Q there is none
    model = ForwardModel(device=unit)
    assert model.gain_arrays.crosstalk.size == 0 and model.gain_arrays.coupling.size == 0
    np.testing.assert_allclose(model.voltages(poses), model.reference_voltages(poses), rtol=1e-10)
    positions, axes = model.hand.marker_poses(poses)
    plain = unit.measure(model.tracker, positions, axes, None, np.random.default_rng(0))
    np.testing.assert_allclose(model.voltages(poses), plain / np.cos(unit.phase_error_rad), rtol=1e-10)
    nominal = ForwardModel()
    assert nominal.gain_arrays.crosstalk.size == 0
    volts, jac = nominal.jacobian(poses[0])
    assert jac.shape == (7, 32, N_PARAMS) and np.array_equal(volts, nominal.voltages(poses[0])[0])
