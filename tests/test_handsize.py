"""The hand size refined after its selection (maghand.classical.handsize), against the simulator's own hand size."""

import numpy as np
import pytest

from maghand.classical.handsize import (
    SELECTION_STD_FLOOR,
    SIZE_STEP,
    START_STD,
    SizeRefiner,
    frame_size_information,
    scaled_model,
    selection_std,
)
from maghand.classical.refined import SCALE_FRAMES, SCALE_STEPS, HandSelectingEstimator, refined_estimator
from maghand.forward import ForwardModel, HandModel
from maghand.sim.simulator import Simulator, SimulatorConfig

TRUE_SCALE = 1.06


@pytest.fixture(scope="module")
def recorded():
    """A right hand 6 % above the default size, paper motion, 46 dB: the simulator's voltages and exact poses."""
    sim = Simulator(SimulatorConfig(snr_db=46.0), hand=HandModel("right").scaled(TRUE_SCALE))
    rec = sim.session("paper", 2 * SCALE_FRAMES * len(SCALE_STEPS) + 60, seed=21)
    return ForwardModel(noise_v=float(sim.noise_std[0, 0])), rec


def frame_estimates(model, rec, scale, frames=60):
    """Each frame's size step and information at the exact pose, the model at ``scale``."""
    at, shifted = scaled_model(model, "right", scale), scaled_model(model, "right", scale + SIZE_STEP)
    out = [
        frame_size_information(at, shifted, SIZE_STEP, pose, volts, model.noise_v, np.ones(7), 30.0, None)
        for pose, volts in zip(rec.pose_true[:frames], rec.voltages[:frames])
    ]
    return np.array(out).T


@pytest.mark.parametrize("model_scale", [TRUE_SCALE, TRUE_SCALE + 0.02])
def test_a_frames_size_estimate_is_the_true_size_within_its_stated_spread(recorded, model_scale):
    """At the exact pose, from the true size or 2 % off it: the information-weighted mean of the frames' estimates
    is the simulator's size within 3 of its standard deviations, and their scatter is what the information says."""
    model, rec = recorded
    delta, information = frame_estimates(model, rec, model_scale)
    estimates = model_scale + delta
    mean, std = np.sum(information * estimates) / information.sum(), 1 / np.sqrt(information.sum())
    assert abs(mean - TRUE_SCALE) < 3 * std
    assert std < 1e-3  # 60 frames at 46 dB: better than a tenth of a percent
    assert 0.5 < np.mean((estimates - TRUE_SCALE) ** 2 * information) < 2.0  # the stated spread is the spread


def test_free_gains_take_information_from_the_size(recorded):
    """With the 7 marker gains free as well, a frame says less about the size (a gain scales a marker's voltages
    as a size change partly does), and still the true size."""
    model, rec = recorded
    at, shifted = scaled_model(model, "right", TRUE_SCALE), scaled_model(model, "right", TRUE_SCALE + SIZE_STEP)
    pose, volts = rec.pose_true[0], rec.voltages[0]
    _, fixed = frame_size_information(at, shifted, SIZE_STEP, pose, volts, model.noise_v, np.ones(7), 30.0, None)
    _, free = frame_size_information(at, shifted, SIZE_STEP, pose, volts, model.noise_v, np.ones(7), 30.0, 0.1)
    assert 0 < free < fixed


def test_the_refined_size_of_a_session_is_the_true_size(recorded):
    """Through the hand-selecting estimator: after the selection, the refiner's estimate is the simulator's size
    within 0.3 % and 3 of its standard deviations, and the estimator tracks with it; without refinement the size
    stays the selection's vertex."""
    model, rec = recorded
    rng = np.random.default_rng(4)
    starts = rec.pose_true + np.r_[np.full(3, 2e-3), np.zeros(4), np.full(25, 3.0)] * rng.normal(
        size=rec.pose_true.shape
    )
    starts[:, 3:7] = rec.pose_true[:, 3:7]
    refined = refined_estimator(model, "right")
    plain = refined_estimator(model, "right", refine_size=False)
    assert isinstance(refined, HandSelectingEstimator) and isinstance(plain, HandSelectingEstimator)
    refined.fit_session(rec.voltages, starts)
    plain.fit_session(rec.voltages, starts)
    refiner = refined.size_refiner
    assert refiner is not None and refiner.frames > 40 and plain.size_refiner is None
    assert abs(refiner.estimate - TRUE_SCALE) < min(3e-3, 3 * refiner.std + 5e-4)
    assert refined.scale == refiner.fitted and abs(refiner.fitted - refiner.estimate) <= max(refiner.std, 2e-4)
    expected = HandModel("right").scaled(refined.scale).bone_lengths
    np.testing.assert_allclose(refined.model.hand.bone_lengths, expected, rtol=1e-12)
    np.testing.assert_allclose(plain.model.hand.bone_lengths, HandModel("right").scaled(plain.scale).bone_lengths)


def test_frames_above_the_residual_limit_are_left_out(recorded):
    model, rec = recorded
    refiner = SizeRefiner(model, "right", 1.0, residual_below=1.5)
    args = (scaled_model(model, "right", 1.0), rec.voltages[0], rec.pose_true[0])
    assert not refiner.observe(*args, 1.6, np.ones(7), None, 30.0, None)
    assert refiner.frames == 0 and refiner.std == pytest.approx(START_STD)
    refiner.observe(*args, 1.4, np.ones(7), None, 30.0, None)
    assert refiner.frames == 1 and refiner.std < START_STD


def test_the_selections_spread_is_its_parabolas_curvature():
    sizes = np.array([0.97, 1.0, 1.03])
    a, dof, frames = 40.0, 193, 25  # reduced chi-square per size^2
    std = selection_std(sizes, a * (sizes - 1.0) ** 2 + 1.0, frames, dof)
    assert std == pytest.approx(max(1 / np.sqrt(a * dof * frames), SELECTION_STD_FLOOR))
    assert selection_std(sizes, 1e4 * (sizes - 1.0) ** 2 + 1.0, frames, dof) == SELECTION_STD_FLOOR
    assert selection_std(sizes, 1.0 - (sizes - 1.0) ** 2, frames, dof) == START_STD  # no upward curve


@pytest.mark.parametrize(
    ("settings", "message"),
    [({"scale": 0.0}, "scale"), ({"start_std": 0.0}, "start_std"), ({"residual_below": -1.0}, "residual_below")],
)
def test_bad_settings_are_refused(settings, message):
    args = {"scale": 1.0, **settings}
    with pytest.raises(ValueError, match=message):
        SizeRefiner(ForwardModel(), "right", **args)


def test_a_frame_without_a_prediction_is_left_out(recorded):
    """A (re)started track has no pose independent of the frame's noise: its frame is not used; the next one is."""
    from maghand.classical.refined import RefinedEstimator

    model, rec = recorded
    estimator = RefinedEstimator(scaled_model(model, "right", TRUE_SCALE))
    refiner = SizeRefiner(model, "right", TRUE_SCALE)
    first = estimator.step(rec.voltages[0], rec.pose_true[0])
    assert first.prediction is None and not refiner.observe_frame(estimator, rec.voltages[0], first)
    assert refiner.frames == 0
    second = estimator.step(rec.voltages[1], rec.pose_true[1])
    refiner.observe_frame(estimator, rec.voltages[1], second)
    assert second.prediction is not None and refiner.frames == 1


def test_the_size_settles_after_refine_frames_with_a_last_move(recorded):
    """Counted frames, not time: REFINE_FRAMES offered frames after the choice the refiner settles; on that frame
    a last move to the estimate is due when it differs from the size fitted, and none after it."""
    from types import SimpleNamespace

    from maghand.classical.handsize import REFINE_FRAMES

    model, rec = recorded
    refiner = SizeRefiner(model, "right", 1.0, 0.01)
    untracked = SimpleNamespace(prediction=None)  # a frame with no prediction: offered, not used
    for _ in range(REFINE_FRAMES - 1):
        assert refiner.observe_frame(None, rec.voltages[0], untracked) is False
    assert not refiner.settled and refiner.estimate == refiner.fitted == 1.0
    at = scaled_model(model, "right", 1.0)
    refiner.observe(at, rec.voltages[0], rec.pose_true[0], 1.0, np.ones(7), None, 30.0, None)  # a 1.06 hand's frame
    assert refiner.estimate > 1.0
    assert refiner.observe_frame(None, rec.voltages[0], untracked) is True and refiner.settled
    refiner.moved()
    assert refiner.fitted == refiner.estimate and refiner.observe_frame(None, rec.voltages[0], untracked) is False


def test_a_chunk_warming_up_before_the_size_settled_starts_at_the_session_start():
    """maghand estimate's later chunks: a warm-up that would begin before the settled frame begins at 0 (the
    single pass's sizes there are not the carried one); one that begins after keeps its warm-up."""
    from concurrent.futures import Future

    from maghand.live import chunked

    submitted = []

    def submit(fn, *args):
        submitted.append((fn, args))
        future: Future = Future()
        future.set_result(chunked.Carried("right", 1.01, 0, settled_at=450) if fn is chunked.decide_hand else None)
        return future

    job = chunked.ChunkedJob(submit, None, "x.h5", 3000, chunk_frames=1000, warmup=600)
    job.launch()
    firsts = [args[2] for fn, args in submitted if fn is chunked.estimate_span]
    assert firsts == [0, 0, 1400]  # chunk 2 would warm up from 400 < 450; chunk 3 from 1400


def test_a_unit_told_while_the_size_is_refined_reaches_every_later_rebuild(recorded):
    """A profile set while tracking (maghand.live.autocal) reaches the hypotheses, later phases' base and the
    size's refinement: its next rebuild is on the new unit, not the one before."""
    from maghand.forward.device import DeviceProfile

    model, rec = recorded
    estimator = refined_estimator(model, "right")
    estimator.fit_session(rec.voltages, rec.pose_true)
    assert estimator.size_refiner is not None
    unit = DeviceProfile(
        coil_gains=np.ones(32),
        marker_gains=np.linspace(0.9, 1.1, 7),
        background_v=np.zeros((7, 32)),
        background_quadrature_v=np.zeros((7, 32)),
    )
    estimator.use_device(unit)
    assert estimator.base.device is unit and estimator.model.device is unit
    assert estimator.size_refiner.moved().device is unit


@pytest.mark.parametrize("vertex", [0.95, 0.9699, 1.0301, 1.06])
def test_a_selection_whose_minimum_lies_beyond_its_hypotheses_is_given_the_start_spread(vertex):
    """Scores falling toward the edge hypothesis (the parabola's vertex beyond the smallest or largest size) do
    not bracket the size: the choice is the edge, and its spread START_STD, however steep the curve; a vertex just
    inside the hypotheses keeps the curvature's spread (there, the floor: the curve is steep)."""
    sizes = np.array([0.97, 1.0, 1.03])
    scores = 1e4 * (sizes - vertex) ** 2 + 1.0
    inside = 0.97 < vertex < 1.03
    assert selection_std(sizes, scores, 25, 193) == (SELECTION_STD_FLOOR if inside else START_STD)
    assert selection_std(sizes[::-1], scores[::-1], 25, 193) == (SELECTION_STD_FLOOR if inside else START_STD)
