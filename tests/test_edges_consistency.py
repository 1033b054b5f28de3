"""The field-consistency check's refusals and its reset (maghand.live.consistency.FieldConsistency): a noise
sigma that is not a positive voltage, the first frame after a reset without a usable pose (none, or one with a
NaN), and after a frame the track carried on without one."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.forward import ForwardModel
from maghand.live.consistency import FieldConsistency
from maghand.sim.simulator import Simulator


@pytest.mark.parametrize("sigma", [0.0, -1e-5, float("nan"), float("inf")])
def test_a_noise_sigma_must_be_a_positive_finite_voltage(sigma):
    with pytest.raises(ValueError, match="noise sigma must be a positive voltage"):
        FieldConsistency(ForwardModel(), noise_v=sigma)


def test_the_first_frame_after_a_reset_needs_a_finite_pose_and_later_ones_do_not():
    rec = Simulator().session("paper", 3, seed=5)
    truth = rec.pose_true
    assert truth is not None
    check = FieldConsistency()
    nan_pose = truth[0].copy()
    nan_pose[10] = np.nan
    for pose in (None, nan_pose):
        with pytest.raises(ValueError, match=r"^the first frame after a reset needs a pose to start the fit from$"):
            check.check(rec.voltages[0], pose)
    first = check.check(rec.voltages[0], truth[0])
    assert first.per_marker.shape == (rec.n_markers,) and first.score < 3.0
    assert check.check(rec.voltages[1], None).score < 3.0  # the track carries on without a pose
    assert check.check(rec.voltages[2], nan_pose).score < 3.0  # an unusable pose is not needed either
    check.reset()
    with pytest.raises(ValueError, match="first frame after a reset"):
        check.check(rec.voltages[2], None)


def test_after_a_reset_a_poor_start_is_rescued_as_on_a_fresh_check():
    """The reset forgets the streak of distorted frames too: a frame whose start pose is 12 cm off scores above the
    threshold after the tracked fit, so the fallbacks (more steps, the global search) run at once and rescue it,
    on a check that was reset after a distorted streak exactly as on a fresh one."""
    rec = Simulator().session("paper", 2, seed=5)
    truth = rec.pose_true
    assert truth is not None
    poor = truth[1].copy()
    poor[0] += 0.12
    fresh = FieldConsistency().check(rec.voltages[1], poor)
    assert fresh.score < 3.0
    used = FieldConsistency()
    used.check(rec.voltages[0], truth[0])
    for _ in range(3):  # a streak of distorted frames: the voltages of another frame, doubled
        used.check(2 * rec.voltages[1])
    used.reset()
    again = used.check(rec.voltages[1], poor)
    np.testing.assert_array_equal(again.per_marker, fresh.per_marker)


def test_a_start_far_from_every_marker_is_found_by_the_global_search():
    """Started 12 cm off (beyond the tracked fit's and its extra steps' reach at 2 cm a step), each marker is
    found by the coarse search over the grid (the candidate of largest positive projection) and fits to the noise."""
    rec = Simulator().session("paper", 1, seed=5)
    truth = rec.pose_true
    assert truth is not None
    lost = truth[0].copy()
    lost[0] += 0.12
    result = FieldConsistency().check(rec.voltages[0], lost)
    assert np.all(result.per_marker < 3.0), result.per_marker


def test_a_frame_scores_the_mean_of_its_markers_so_one_bent_marker_shows():
    """One marker's 32 voltages shuffled over the coils (a pattern no marker pose produces) and six clean markers:
    that marker alone scores far above the threshold, the median marker as the noise, and the frame's score is the
    mean over the seven (computed here), above the threshold: one distorted marker is enough to call the frame."""
    rec = Simulator().session("paper", 1, seed=5)
    truth = rec.pose_true
    assert truth is not None
    volts = rec.voltages[0].copy()
    volts[2] = volts[2][np.random.default_rng(1).permutation(32)]
    check = FieldConsistency()
    result = check.check(volts, truth[0])
    assert result.per_marker[2] > 7 * check.threshold
    assert np.median(result.per_marker) < check.threshold
    assert result.score == pytest.approx(result.per_marker.sum() / rec.n_markers, rel=1e-12)
    assert result.score > check.threshold


def numpy_marker_step(model, volts, positions, axes, markers, sigma, max_step_m):
    """The damped Gauss-Newton step of single-marker fits in numpy, from maghand.classical.inverse.MarkerModel's
    fields with the position derivatives by central differences (the check's route before it was compiled):
    the reference maghand.forward.kernels.marker_step is held to."""
    from maghand.classical.inverse import tangent_basis

    d_pos, d_axis, v = model.gradients(markers, positions, axes, with_voltages=True)
    u, w = tangent_basis(axes)
    jac = (
        np.concatenate(
            [d_pos, np.einsum("kjc,kc->kj", d_axis, u)[..., None], np.einsum("kjc,kc->kj", d_axis, w)[..., None]],
            axis=-1,
        )
        / sigma
    )
    resid = (volts[markers] - v) / sigma
    normal = np.einsum("kja,kjb->kab", jac, jac)
    normal += (1e-6 * np.trace(normal, axis1=1, axis2=2)[:, None, None] + 1e-12) * np.eye(5)
    delta = np.linalg.solve(normal, np.einsum("kja,kj->ka", jac, resid)[..., None])[..., 0]
    predicted = np.einsum("kja,ka->kj", jac, delta)
    chi2 = np.sum((resid - predicted) ** 2, axis=1) / (volts.shape[1] - 5)
    shrink = np.minimum(1.0, max_step_m / np.maximum(np.linalg.norm(delta[:, :3], axis=1), 1e-12))[:, None]
    new_axes = axes + shrink * (delta[:, 3:4] * u + delta[:, 4:5] * w)
    new_axes /= np.linalg.norm(new_axes, axis=1, keepdims=True)
    return chi2, positions + shrink * delta[:, :3], new_axes, np.sum(predicted**2, axis=1)


@pytest.mark.parametrize("max_step_m", [0.02, 1e-4])
def test_the_compiled_step_is_the_numpy_gauss_newton_step(max_step_m):
    """Markers 2 mm and a few degrees off their true poses, on a unit with gains: the compiled step's chi-square
    after the step (per 27 degrees of freedom), new poses and expected gain equal the numpy step's with central
    differences (to their truncation, 1e-6 relative); with a 0.1 mm bound the position step is clipped to it."""
    from maghand.forward import kernels
    from maghand.live.consistency import MAX_STEP_M
    from maghand.sim.units import unit_session

    sim, rec = unit_session(2, 20, seed=3)
    check = FieldConsistency(sim)
    rng = np.random.default_rng(4)
    positions, axes = check._from_pose(rec.pose_true[5])
    positions = positions + rng.normal(0.0, 2e-3, positions.shape)
    axes = axes + rng.normal(0.0, 0.05, axes.shape)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    markers = np.array([0, 2, 3, 6])  # a subset, in the check's own order of calls
    volts = rec.voltages[5]
    expected = numpy_marker_step(
        check.model, volts, positions[markers], axes[markers], markers, check.sigma, max_step_m
    )
    args = (volts[markers], positions[markers], axes[markers], check.model.omega_gain[markers], check.model.coil_gains)
    got = kernels.marker_step(*args, check.forward.loop_arrays, check.sigma, max_step_m)
    if max_step_m == MAX_STEP_M:  # the check's own step is this one: bit for bit where compiled; as plain Python
        # (benchmarks/mutation_score.py's copy) to 1e-6, the test's float32 voltages against the check's float64
        # (NumPy 2 keeps float32 against a Python float where numba promotes to float64)
        compiled = hasattr(kernels.marker_step, "py_func")
        for have, want in zip(check._step(volts, positions[markers], axes[markers], markers), got):
            np.testing.assert_allclose(have, want, rtol=0 if compiled else 1e-6, atol=0 if compiled else 1e-7)
    for have, want in zip(got, expected):
        np.testing.assert_allclose(have, want, rtol=1e-5, atol=1e-9)
    moved = np.linalg.norm(got[1] - positions[markers], axis=1)
    assert np.all(moved <= max_step_m * (1 + 1e-9)) and (max_step_m > 0.01 or np.allclose(moved, max_step_m))


def test_the_compiled_search_picks_the_largest_positive_projection_per_marker():
    """maghand.forward.kernels.best_projections against numpy written out: for each marker the candidate of
    largest max(p . v, 0)^2 / |p|^2 (an amplitude-free least-squares fit), index 0 where nothing projects
    positively; candidates of other norms, so that the norm's division matters."""
    from maghand.forward import kernels

    rng = np.random.default_rng(3)
    patterns = rng.normal(size=(500, 32)) * rng.uniform(0.1, 10.0, size=(500, 1))
    norms = np.sum(patterns**2, axis=1)
    volts = rng.normal(size=(6, 32))
    volts[5] = -patterns[0] * 0  # a marker of no signal: no positive projection
    dots = patterns @ volts.T
    expected = np.argmax(np.where(dots > 0, dots**2 / norms[:, None], 0.0), axis=0)
    got = kernels.best_projections(patterns, norms, volts)
    np.testing.assert_array_equal(got, expected)
    assert got[5] == 0
    # a pattern equal to a marker's voltages times any positive amplitude is that marker's best candidate
    planted = patterns.copy()
    planted[123] = 7.5 * volts[2]
    assert kernels.best_projections(planted, np.sum(planted**2, axis=1), volts)[2] == 123
    # and times a negative one is not (a marker's moment has one sign along its axis)
    planted[123] = -7.5 * volts[2]
    assert kernels.best_projections(planted, np.sum(planted**2, axis=1), volts)[2] != 123


def test_the_start_up_readies_the_field_checks_search_which_clean_frames_never_reach(derived_runs):
    """maghand.live.startup.warm_up: the network estimator's field check has its coarse grid after the warm-up
    (its synthetic frames are clean: the search itself never runs on them), and none before."""
    from maghand.live.estimate import LiveEstimator
    from maghand.live.startup import warm_up

    live = LiveEstimator({"auto": derived_runs / "paper"}, runtime="litert", estimator="net")
    check = live.hands[0].consistency
    assert check is not None and check._grid is None
    warm_up(live)
    assert check._grid is not None
    positions, axes, shape, flat, norms = check._grid
    assert flat.shape == (shape[0] * shape[1], 32) and norms.shape == (flat.shape[0],)


def test_a_marker_whose_axis_is_along_z_or_x_gets_a_finite_step_the_numpy_steps():
    """The tangent basis takes z as its helper unless the axis is near z, then x: a marker pointing straight up (the
    palm's, flat) or along x still gets a finite step, the numpy step's (whose basis follows the same rule)."""
    from maghand.forward import kernels
    from maghand.sim.units import unit_session

    sim, rec = unit_session(2, 20, seed=3)
    check = FieldConsistency(sim)
    positions, _ = check._from_pose(rec.pose_true[5])
    markers = np.array([0, 2, 5, 6])
    axes = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [-0.95, 0.0, 0.31225]])
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    volts = rec.voltages[5]
    expected = numpy_marker_step(check.model, volts, positions[markers], axes, markers, check.sigma, 0.02)
    args = (volts[markers], positions[markers], axes, check.model.omega_gain[markers], check.model.coil_gains)
    got = kernels.marker_step(*args, check.forward.loop_arrays, check.sigma, 0.02)
    assert all(np.all(np.isfinite(a)) for a in got)
    for have, want in zip(got, expected):
        np.testing.assert_allclose(have, want, rtol=1e-5, atol=1e-9)
