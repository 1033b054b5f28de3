"""The hand size's refinement in its parts (maghand.classical.handsize): one frame's size step and information
against the joint least-squares problem solved densely (every nuisance parameter kept, no Schur complement, no
normal equations), the selection's spread at its thresholds, and the refiner's bookkeeping (which frames it uses,
the clip of a frame's step, when a rebuild is due, what an estimator's frame passes on with free gains)."""

from __future__ import annotations

from dataclasses import replace

from types import SimpleNamespace

import numpy as np
import pytest

from maghand.classical.handsize import (
    MAX_FRAME_STEP,
    SIZE_STEP,
    START_STD,
    SizeRefiner,
    frame_size_information,
    scaled_model,
    selection_std,
)
from maghand.classical.ik import default_start
from maghand.forward import ForwardModel, HandModel
from maghand.forward.device import DeviceProfile
from maghand.pose import N_PARAMS, PARAM_FINGER_SLICE


@pytest.fixture()
def frame():
    """The nominal model, a pose over the array, marker gains off one, and a 1.03-size hand's noisy voltages."""
    model = ForwardModel()
    pose = default_start(model.hand)
    gains = np.array([0.95, 1.04, 1.0, 0.97, 1.02, 1.06, 0.99])
    data = gains[:, None] * scaled_model(model, "right", 1.03).voltages(pose)[0]
    data = data + model.noise_v * np.random.default_rng(5).normal(size=data.shape)
    return model, pose, gains, data


def dense_size_step(model, pose, data, sigma, gains, prior_deg, gain_prior, prediction=None):
    """The linearised one-frame problem over (pose step, gains, size) as one stacked least-squares system, solved
    by SVD: rows of the data (noise units), the finger prior, the gains' prior about 1 and the prediction's
    information (its Cholesky factor), each prior centred where the module says; columns scaled to unit norm
    first (metres against degrees). Returns the size's step and its information, 1 / its variance."""
    unit, jac = model.jacobian(pose)
    moved = scaled_model(model, "right", 1.0 + SIZE_STEP).voltages(pose)[0]
    m, c = unit.shape
    g = gains[:, None]
    columns = [(jac * (g[..., None] / sigma)).reshape(m * c, N_PARAMS)]
    rows, targets = [], []
    if gain_prior is not None:
        gain_block = np.zeros((m * c, m))
        for k in range(m):
            gain_block[k * c : (k + 1) * c, k] = unit[k] / sigma
        columns.append(gain_block)
    columns.append((g * (moved - unit) / (SIZE_STEP * sigma)).reshape(-1, 1))
    a = np.hstack(columns)
    n = a.shape[1]
    rows.append(a)
    targets.append(-((g * unit - data) / sigma).ravel())
    finger = np.zeros((25, n))
    finger[np.arange(25), np.arange(N_PARAMS)[PARAM_FINGER_SLICE]] = 1.0 / prior_deg
    rows.append(finger)
    targets.append(np.zeros(25))
    if gain_prior is not None:
        gain_rows = np.zeros((m, n))
        gain_rows[np.arange(m), N_PARAMS + np.arange(m)] = 1.0 / gain_prior
        rows.append(gain_rows)
        targets.append(-(gains - 1.0) / gain_prior)  # the gains' prior pulls them toward 1
    if prediction is not None:
        information, offset = prediction
        factor = np.linalg.cholesky(information).T
        block = np.zeros((N_PARAMS, n))
        block[:, :N_PARAMS] = factor
        rows.append(block)
        targets.append(-factor @ offset)  # the pose sits ``offset`` from the prediction
    system, target = np.vstack(rows), np.concatenate(targets)
    scale = 1.0 / np.linalg.norm(system, axis=0)
    solution, *_ = np.linalg.lstsq(system * scale, target, rcond=None)
    _, singular, vt = np.linalg.svd(system * scale, full_matrices=False)
    variance = scale[-1] ** 2 * np.sum((vt[:, -1] / singular) ** 2)
    return solution[-1] * scale[-1], 1.0 / variance


@pytest.mark.parametrize(
    ("prior_deg", "gain_prior", "with_prediction", "noise_factor"),
    [
        (30.0, None, False, 1.0),
        (2.0, None, False, 1.0),  # a finger prior strong enough to matter
        (30.0, 0.05, False, 1.0),  # free marker gains, off one, under their prior
        (30.0, 0.05, True, 1.0),  # and the filter's prediction a little away from the pose
        (30.0, None, False, 3e3),  # noise so high that a frame's information is below one
    ],
)
def test_a_frames_size_step_and_information_are_the_dense_joint_fits(
    frame, prior_deg, gain_prior, with_prediction, noise_factor
):
    model, pose, gains, data = frame
    sigma = model.noise_v * noise_factor
    prediction = None
    if with_prediction:
        rng = np.random.default_rng(8)
        root = rng.normal(size=(N_PARAMS, N_PARAMS)) / np.sqrt(N_PARAMS)
        information = root @ root.T + np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e2), np.full(25, 0.5)])
        offset = np.r_[np.full(3, 1e-3), np.full(3, 0.01), np.full(25, 1.0)] * rng.normal(size=N_PARAMS)
        prediction = (information, offset)
    shifted = scaled_model(model, "right", 1.0 + SIZE_STEP)
    delta, information = frame_size_information(
        model, shifted, SIZE_STEP, pose, data, sigma, gains, prior_deg, gain_prior, prediction
    )
    expected_delta, expected_information = dense_size_step(
        model, pose, data, sigma, gains, prior_deg, gain_prior, prediction
    )
    assert information == pytest.approx(expected_information, rel=1e-6)
    assert delta == pytest.approx(expected_delta, rel=1e-5)
    if noise_factor > 1:
        assert 0 < information < 1


def test_a_frame_that_says_nothing_of_the_size_gives_no_step_and_no_information(frame):
    """A shifted model identical to the model: the size has no column, its information is exactly 0, and the
    frame gives (0, 0) instead of a division by it."""
    model, pose, gains, data = frame
    assert frame_size_information(model, model, SIZE_STEP, pose, data, model.noise_v, gains, 30.0, None) == (0.0, 0.0)
    refiner = SizeRefiner(model, "right", 1.0)
    refiner._shifted = model  # the refiner's shifted model made the same: every frame says nothing
    assert refiner.observe(model, data, pose, 1.0, gains, None, 30.0, None) is False
    assert refiner.frames == 0 and refiner.std == START_STD


def test_the_scaled_model_keeps_the_side_and_the_fingertip_mounting():
    base = ForwardModel().with_hand(HandModel("left", fingertip_mounting="along"))
    out = scaled_model(base, "left", 1.1)
    assert out.hand.side == "left" and out.hand.fingertip_mounting == "along"
    expected = HandModel("left", fingertip_mounting="along").scaled(1.1).bone_lengths
    np.testing.assert_allclose(out.hand.bone_lengths, expected, rtol=1e-12)


@pytest.mark.parametrize(("information", "expected"), [(100.0, START_STD), (1500.0, 1 / np.sqrt(1500.0))])
def test_a_selection_too_shallow_for_the_start_spread_keeps_it_and_a_steeper_one_its_curvatures(information, expected):
    """The curvature's information a dof frames per size^2 against 1 / START_STD^2 (1111): 100 keeps START_STD
    (not 0.1), 1500 is given 1 / sqrt(1500) = 2.6 %."""
    sizes = np.array([0.97, 1.0, 1.03])
    dof, frames = 193, 25
    scores = information / (dof * frames) * (sizes - 1.0) ** 2 + 1.0
    assert selection_std(sizes, scores, frames, dof) == pytest.approx(expected, rel=1e-9)


def test_the_default_residual_limit_is_one_and_a_half_and_a_frame_at_the_limit_is_left_out(frame):
    model, pose, gains, data = frame
    refiner = SizeRefiner(model, "right", 1.0)
    assert refiner.residual_below == 1.5
    for residual in (2.0, 1.5):
        assert refiner.observe(model, data, pose, residual, gains, None, 30.0, None) is False
    assert refiner.frames == 0
    refiner.observe(model, data, pose, 1.49, gains, None, 30.0, None)
    assert refiner.frames == 1


@pytest.mark.parametrize("residual_below", [0.5, 1e-6])
def test_a_small_positive_residual_limit_is_accepted(residual_below):
    assert SizeRefiner(ForwardModel(), "right", 1.0, residual_below=residual_below).residual_below == residual_below


def test_a_zero_residual_limit_is_refused():
    with pytest.raises(ValueError, match="residual_below must be > 0, got 0"):
        SizeRefiner(ForwardModel(), "right", 1.0, residual_below=0.0)


def test_the_data_are_divided_by_the_coil_gains_they_were_measured_with(frame):
    """Voltages through coils of gains off one, divided back: the same step as the frame without them."""
    model, pose, gains, data = frame
    coil_gains = np.linspace(0.9, 1.1, 32)
    plain, through = SizeRefiner(model, "right", 1.0), SizeRefiner(model, "right", 1.0)
    plain.observe(model, data, pose, 1.0, gains, None, 30.0, None)
    through.observe(model, data * coil_gains, pose, 1.0, gains, coil_gains, 30.0, None)
    assert through.estimate == pytest.approx(plain.estimate, abs=1e-12)
    assert through.information == pytest.approx(plain.information, rel=1e-9)


def test_free_gains_reach_the_frames_information(frame):
    model, pose, gains, data = frame
    fixed, free = SizeRefiner(model, "right", 1.0), SizeRefiner(model, "right", 1.0)
    fixed.observe(model, data, pose, 1.0, gains, None, 30.0, None)
    free.observe(model, data, pose, 1.0, gains, None, 30.0, 0.05)
    assert free.information < fixed.information  # the gains take some of what the frame says of the size


@pytest.mark.parametrize("true_scale", [1.25, 0.75])
def test_a_frames_step_is_clipped_to_the_largest_a_frame_may_move_the_size(true_scale):
    """A hand 25 % larger or smaller than the size tracked: each frame's step is clipped to +-MAX_FRAME_STEP before
    it is weighted in, on both sides."""
    model = ForwardModel()
    pose = default_start(model.hand)
    data = scaled_model(model, "right", true_scale).voltages(pose)[0]
    delta, information = frame_size_information(
        model,
        scaled_model(model, "right", 1.0 + SIZE_STEP),
        SIZE_STEP,
        pose,
        data,
        model.noise_v,
        np.ones(7),
        30.0,
        None,
    )
    assert abs(delta) > MAX_FRAME_STEP and np.sign(delta) == np.sign(true_scale - 1.0)
    refiner = SizeRefiner(model, "right", 1.0)
    refiner.observe(model, data, pose, 1.0, np.ones(7), None, 30.0, None)
    step = np.sign(delta) * MAX_FRAME_STEP
    start = 1.0 / START_STD**2
    assert refiner.estimate == pytest.approx((start * 1.0 + information * (1.0 + step)) / (start + information))


def test_a_rebuild_is_due_only_once_the_estimate_has_moved_by_half_its_spread(frame):
    model, pose, gains, data = frame
    near = SizeRefiner(
        model, "right", 1.03, start_std=1e-4
    )  # a tight start at the true size: the frame barely moves it
    assert near.observe(scaled_model(model, "right", 1.03), data, pose, 1.0, gains, None, 30.0, None) is False
    assert abs(near.estimate - near.fitted) < max(0.5 * near.std, 2e-4)
    far = SizeRefiner(model, "right", 1.0)  # a loose start 3 % off: the frame moves it by more than half its spread
    assert far.observe(model, data, pose, 1.0, gains, None, 30.0, None) is True


def test_a_move_beyond_the_least_but_within_half_the_spread_is_no_rebuild(frame):
    """The noise set so that one frame of a 1.03 hand moves a loose 1.0 start by a sixth of the way: 0.5 %, more
    than MIN_MOVE but less than half the estimate's standard deviation (1.4 %): no rebuild yet."""
    model, pose, gains, data = frame
    shifted = scaled_model(model, "right", 1.0 + SIZE_STEP)
    _, nominal = frame_size_information(model, shifted, SIZE_STEP, pose, data, model.noise_v, gains, 30.0, None)
    noisy = ForwardModel(noise_v=model.noise_v * np.sqrt(nominal / (0.2 / START_STD**2)))  # one fifth of the start's
    refiner = SizeRefiner(noisy, "right", 1.0)
    assert refiner.observe(scaled_model(noisy, "right", 1.0), data, pose, 1.0, gains, None, 30.0, None) is False
    moved = abs(refiner.estimate - refiner.fitted)
    assert 2e-4 < moved < 0.5 * refiner.std and 0.003 < moved < 0.008


@pytest.mark.parametrize("free_gains", [False, True])
def test_an_estimators_frame_passes_its_coil_gains_and_gain_prior_only_with_free_gains(monkeypatch, free_gains):
    refiner = SizeRefiner(ForwardModel(), "right", 1.0)
    passed = []
    monkeypatch.setattr(refiner, "observe", lambda *arguments: passed.append(arguments) or False)
    estimator = SimpleNamespace(
        model="model", free_gains=free_gains, coil_gains="coil gains", prior_deg=12.0, gain_prior="gain prior"
    )
    frame = SimpleNamespace(prediction=SimpleNamespace(pose="predicted"), residual=1.1, marker_gains="marker gains")
    refiner.observe_frame(estimator, "volts", frame)
    expected = ("coil gains", 12.0, "gain prior") if free_gains else (None, 12.0, None)
    assert passed == [("model", "volts", "predicted", 1.1, "marker gains", *expected)]


def test_a_unit_told_to_the_refiner_is_the_one_it_refines_on():
    """After use_device, frames of a 1.03 hand through that unit (marker gains off one) move the size up toward
    1.03 from 1.0, as on the nominal unit; the shifted model is the unit's, a step larger."""
    unit = replace(DeviceProfile.nominal(7), marker_gains=np.linspace(0.9, 1.1, 7))
    base = ForwardModel()
    refiner = SizeRefiner(base, "right", 1.0)
    refiner.use_device(unit)
    told = scaled_model(base.with_device(unit), "right", 1.0)
    pose = default_start(base.hand)
    data = scaled_model(base.with_device(unit), "right", 1.03).voltages(pose)[0]
    refiner.observe(told, data, pose, 1.0, np.ones(7), None, 30.0, None)
    assert 1.01 < refiner.estimate < 1.031
    assert refiner._shifted.device is unit
    np.testing.assert_allclose(
        refiner._shifted.hand.bone_lengths, HandModel("right").scaled(1.0 + SIZE_STEP).bone_lengths, rtol=1e-12
    )
