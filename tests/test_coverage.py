"""What a motion determines of a unit (maghand.classical.coverage) and the live guide built on it
(maghand.live.guide): the predicted standard errors against a dense finite-difference computation, and what a
still hand and a free motion leave undetermined."""

import logging
from dataclasses import replace

import numpy as np
import pytest

from maghand.classical.coverage import FEW_COILS, MOTIONS, Coverage, PALM_MOTION, TARGET_SE, predicted_coverage
from maghand.classical.handsize import scaled_model
from maghand.classical.refined import PALM_LOWER_M, PALM_UPPER_M, apply_step
from maghand.classical.selfcal import (
    GAUGE_WEIGHT,
    PRIOR_BACKGROUND_SIGMAS,
    PRIOR_FINGER_DEG,
    PRIOR_LOG_GAIN,
    PRIOR_PHYSICS,
    told_quality,
)
from maghand.forward.model import ForwardModel
from maghand.live.guide import CalibrationGuide
from maghand.pose import MARKER_NAMES
from maghand.sim.motion import generate


@pytest.fixture(scope="module")
def motion():
    """The nominal model and a minute (30 frames/s) of the free protocol, kept above the array (its floor)."""
    model = ForwardModel()
    return model, generate("free", 1800, np.random.default_rng(3), model.hand, 30.0)


def tilted_low_wide(model: ForwardModel, seed: int) -> np.ndarray:
    """A minute of the motion PALM_MOTION asks for (the calibration protocol), kept above the array."""
    return generate("calibration", 1800, np.random.default_rng(seed), model.hand, 30.0)


@pytest.fixture(scope="module")
def rich(motion):
    return tilted_low_wide(motion[0], 5)


def dense_standard_errors(model: ForwardModel, poses: np.ndarray) -> np.ndarray:
    """The unit's standard errors from the whole Jacobian of every residual and prior row by central differences
    of the forward model told each parameter (the coil and marker gains, the hand's size, 1 / Q inside the model;
    the backgrounds analytic), poses and unit in one dense matrix, inverted whole: no Schur complement."""
    k, m, c, sigma, h = len(poses), model.n_markers, 32, model.noise_v, 1e-5
    lower = np.r_[PALM_LOWER_M, np.full(3, -np.inf), model.hand.joint_limits_deg[:, 0]]
    upper = np.r_[PALM_UPPER_M, np.full(3, np.inf), model.hand.joint_limits_deg[:, 1]]
    q = model.device.quality_factor

    def unit_model(kind: str, index: int, delta: float) -> ForwardModel:
        device = model.device
        if kind == "coil":
            gains = device.coil_gains.copy()
            gains[index] *= np.exp(delta)
            return model.with_device(replace(device, coil_gains=gains))
        if kind == "marker":
            gains = device.marker_gains.copy()
            gains[index] *= np.exp(delta)
            return model.with_device(replace(device, marker_gains=gains))
        if kind == "scale":
            return scaled_model(model, model.hand.side, np.exp(delta))
        return told_quality(model, 1.0 / (1.0 / q + delta))

    n_pose, n_unit = 31 * k, c + m + m * c + 2
    data = np.zeros((k * m * c, n_pose + n_unit))
    for n, pose in enumerate(poses):
        for i in range(31):
            step = np.zeros(31)
            step[i] = h
            diff = model.voltages(apply_step(pose, step, lower, upper)) - model.voltages(
                apply_step(pose, -step, lower, upper)
            )
            data[n * m * c : (n + 1) * m * c, n * 31 + i] = diff.ravel() / (2 * h * sigma)
    columns = [("coil", j) for j in range(c)] + [("marker", i) for i in range(m)]
    for col, (kind, index) in enumerate(columns):
        diff = unit_model(kind, index, h).voltages(poses) - unit_model(kind, index, -h).voltages(poses)
        data[:, n_pose + col] = diff.ravel() / (2 * h * sigma)
    data[:, n_pose + c + m : n_pose + c + m + m * c] = np.tile(np.eye(m * c), (k, 1)) / sigma
    for col, kind in enumerate(("scale", "quality")):
        diff = unit_model(kind, 0, h).voltages(poses) - unit_model(kind, 0, -h).voltages(poses)
        data[:, n_pose + c + m + m * c + col] = diff.ravel() / (2 * h * sigma)
    widths = np.r_[
        np.tile(np.r_[np.full(6, np.inf), np.full(25, PRIOR_FINGER_DEG)], k),
        np.full(c + m, PRIOR_LOG_GAIN),
        np.full(m * c, PRIOR_BACKGROUND_SIGMAS * sigma),
        PRIOR_PHYSICS["log_hand_scale"],
        PRIOR_PHYSICS["inverse_quality"],
    ]
    gauge = np.zeros(n_pose + n_unit)
    gauge[n_pose : n_pose + c] = np.sqrt(GAUGE_WEIGHT)
    jacobian = np.vstack([data, np.diag(1.0 / widths), gauge])
    covariance = np.linalg.inv(jacobian.T @ jacobian)
    return np.sqrt(np.diag(covariance))[n_pose:]


def test_the_predicted_errors_are_the_dense_finite_difference_ones(motion):
    model, poses = motion
    model = told_quality(model, 100.0)  # 1 / Q inside its bound: central differences on both sides
    few = poses[::450][:4]
    coverage = predicted_coverage(model, few, frames=4)
    dense = dense_standard_errors(model, few)
    c, m = 32, model.n_markers
    np.testing.assert_allclose(coverage.coil_gain_se, dense[:c], rtol=2e-3)
    np.testing.assert_allclose(coverage.marker_gain_se, dense[c : c + m], rtol=2e-3)
    np.testing.assert_allclose(coverage.physics_se["hand_scale"], dense[-2], rtol=2e-3)
    np.testing.assert_allclose(coverage.physics_se["inverse_quality"], dense[-1], rtol=2e-3)
    assert coverage.frames == 4


def test_a_still_hand_leaves_the_far_coils_and_the_hands_size_undetermined_and_says_what_to_do(motion):
    model, poses = motion
    still = np.repeat(poses[:1], 300, axis=0)
    coverage = predicted_coverage(model, still)
    missing = coverage.undetermined()
    coils = sum(name.startswith("coil ") for name in missing)
    assert "hand_scale" in missing and coils > FEW_COILS
    prompts = coverage.prompts()
    assert prompts[0] == f"move the hand over the whole array, low and high ({coils} coils not yet determined)"
    assert MOTIONS["hand_scale"] in prompts
    assert len(prompts) == len(set(prompts))  # the two palm markers' motion asked for once
    report = coverage.as_report()
    assert report["undetermined"] == missing and report["coil_gain_se_max"] > TARGET_SE["coil_gain"]


def test_a_minute_of_free_motion_leaves_the_palm_markers_to_a_tilted_palm_low_over_the_array(motion):
    model, poses = motion
    free = predicted_coverage(model, poses)
    assert free.undetermined() == ["palm_marker_a", "palm_marker_b"] and free.prompts() == [PALM_MOTION]
    assert np.max(free.coil_gain_se) < 0.6 * TARGET_SE["coil_gain"]  # the rest within about half of its target
    assert np.max(free.marker_gain_se[:5]) < 0.5 * TARGET_SE["marker_gain"]
    # that motion determines them in 4 of the 5 minutes measured (seeds 3-7; in seed 3's the floor lifts the hand
    # by up to 41 mm and they stay at 0.6 %)
    for seed in (4, 5, 6, 7):
        tilted = predicted_coverage(model, tilted_low_wide(model, seed))
        assert tilted.complete() and tilted.prompts() == [], seed
        assert np.all(tilted.marker_gain_se[5:] < 0.7 * free.marker_gain_se[5:]), seed
    assert set(tilted.as_report()["marker_gain_se"]) == set(MARKER_NAMES)


@pytest.mark.parametrize("count", [2, FEW_COILS + 1, FEW_COILS + 2])  # 1, FEW_COILS and one more undetermined
def test_a_few_undetermined_coils_are_named_with_where_they_are_more_ask_for_the_whole_array(count):
    centers = np.c_[np.arange(32) * 0.01, -np.arange(32) * 0.02, np.zeros(32)]
    se = np.full(32, 0.5 * TARGET_SE["coil_gain"])
    se[3 : 3 + count] = 2 * TARGET_SE["coil_gain"]
    se[3] = TARGET_SE["coil_gain"]  # at the target: determined
    coverage = Coverage(se, np.zeros(7), {"hand_scale": 0.0}, 240, centers)
    undetermined = list(range(4, 3 + count))
    assert coverage.undetermined() == [f"coil {j}" for j in undetermined]
    x, y = np.mean(undetermined) * 10, -np.mean(undetermined) * 20  # mm
    if count - 1 <= FEW_COILS:
        named = ", ".join(map(str, undetermined))
        assert coverage.prompts() == [
            f"move the hand over coils {named} (around x {x:.0f} mm, y {y:.0f} mm), low and high"
        ]
    else:
        assert coverage.prompts()[0].startswith("move the hand over the whole array")


@pytest.mark.parametrize("fit_scale, fit_quality", [(True, False), (False, True)])
def test_a_physics_parameter_told_is_not_asked_for(motion, fit_scale, fit_quality):
    model, poses = motion
    coverage = predicted_coverage(model, np.repeat(poses[:1], 50, axis=0), fit_scale, fit_quality)
    assert ("hand_scale" in coverage.physics_se) == fit_scale
    assert ("inverse_quality" in coverage.physics_se) == fit_quality
    assert ("hand_scale" in coverage.undetermined()) == fit_scale


def test_fewer_than_two_usable_frames_determine_nothing(motion):
    model, poses = motion
    one = np.vstack([poses[:1], np.full((5, 32), np.nan)])
    coverage = predicted_coverage(model, one)
    assert coverage.frames == 0 and len(coverage.undetermined()) == 32 + 7 + 2
    assert predicted_coverage(model, poses[:2]).frames == 2


def record_of(pose: np.ndarray, seconds: float, valid: bool = True) -> dict:
    return {
        "seq": 0,
        "device_time_us": int(round(seconds * 1e6)),
        "hand": "right",
        "valid": valid,
        "palm_position": list(pose[:3]),
        "palm_quaternion": list(pose[3:7]),
        "finger_angles": list(pose[7:]),
    }


def test_the_guide_keeps_valid_finite_poses_one_per_interval(motion):
    model, poses = motion
    guide = CalibrationGuide(lambda side: model, keep_every_s=0.1)
    guide.on_pose(record_of(poses[0], 0.0))
    guide.on_pose(record_of(poses[1], 0.089))  # too soon after the last kept (0.9 of the interval)
    guide.on_pose(record_of(poses[2], 0.095))
    guide.on_pose(record_of(poses[3], 0.25, valid=False))
    guide.on_pose(record_of(np.full(32, np.nan), 0.3))
    guide.on_pose(record_of(poses[4], 0.4))
    assert guide.frames() == 3


def test_the_guide_asks_for_motion_until_every_parameter_is_determined(motion, rich, caplog):
    model, _ = motion
    poses = rich
    guide = CalibrationGuide(lambda side: model, min_frames=300)
    for n, pose in enumerate(poses[:1] for _ in range(300)):
        guide.on_pose(record_of(pose[0], n / 30.0))
    with caplog.at_level(logging.INFO, logger="maghand.live.guide"):
        still = guide.check()
    assert not guide.done.is_set() and not still.complete()
    assert "undetermined: coil" in caplog.text and "next, move the hand over the whole array" in caplog.text
    record = record_of(poses[0], 9.0)
    guide.on_pose(record)  # the latest prompt goes with each pose (the browser view shows it)
    assert record["calibration"].startswith(f"{len(still.undetermined())} undetermined (coil ")
    assert "next: move the hand over the whole array" in record["calibration"]
    for n, pose in enumerate(poses):
        guide.on_pose(record_of(pose, 10.0 + n / 30.0))
    guide.check()
    assert guide.done.is_set() and guide.reason is None
    record = record_of(poses[0], 99.0)
    guide.on_pose(record)
    assert record["calibration"] == "every parameter determined"


def test_the_guide_waits_for_the_frames_and_the_motion_the_fit_needs(motion, rich):
    model, _ = motion
    poses = rich
    guide = CalibrationGuide(lambda side: model, min_frames=2000)
    for n, pose in enumerate(poses):
        guide.on_pose(record_of(pose, n / 30.0))
    assert guide.check().complete() and not guide.done.is_set()
    assert guide.reason == "1800 of the 2000 frames needed"


def test_the_guide_reminds_of_what_stays_undetermined_every_few_checks(motion, caplog):
    from maghand.live.guide import REMIND_EVERY

    model, poses = motion
    guide = CalibrationGuide(lambda side: model)
    for n in range(100):
        guide.on_pose(record_of(poses[0], n / 30.0))
    with caplog.at_level(logging.INFO, logger="maghand.live.guide"):
        for _ in range(REMIND_EVERY + 1):
            guide.check()
    said = [line for line in caplog.messages if "undetermined:" in line]
    assert len(said) == 2  # the first check's, then one reminder REMIND_EVERY checks later


def made_up_coverage(coil_se, marker_se, physics_se, centers=None) -> Coverage:
    centers = np.zeros((32, 3)) if centers is None else centers
    return Coverage(np.asarray(coil_se, float), np.asarray(marker_se, float), physics_se, 100, centers)


def test_a_standard_error_exactly_at_its_target_counts_as_determined():
    at = made_up_coverage(
        np.full(32, TARGET_SE["coil_gain"]),
        np.full(7, TARGET_SE["marker_gain"]),
        {"hand_scale": TARGET_SE["hand_scale"], "inverse_quality": TARGET_SE["inverse_quality"]},
    )
    assert at.undetermined() == [] and at.complete()
    above = made_up_coverage(
        np.full(32, 0.001),
        np.r_[0.001, np.nextafter(TARGET_SE["marker_gain"], 1.0), np.full(5, 0.001)],
        {"hand_scale": 0.001, "inverse_quality": np.nextafter(TARGET_SE["inverse_quality"], 1.0)},
    )
    assert above.undetermined() == [MARKER_NAMES[1], "inverse_quality"]


def test_the_coils_to_visit_are_placed_at_their_mean_position_in_millimetres():
    centers = np.zeros((32, 3))
    centers[[4, 9], :2] = [[1.0, -0.25], [1.0, -0.75]]  # far apart, so that a factor's error shows in whole mm
    coil_se = np.full(32, 0.001)
    coil_se[[4, 9]] = 0.05
    coverage = made_up_coverage(coil_se, np.full(7, 0.001), {}, centers)
    assert coverage.prompts() == ["move the hand over coils 4, 9 (around x 1000 mm, y -500 mm), low and high"]


def test_a_report_names_its_frames_targets_undetermined_and_prompts():
    coverage = made_up_coverage(np.full(32, 0.001), np.full(7, 0.001), {"hand_scale": 0.02})
    report = coverage.as_report()
    assert set(report) == {
        "frames",
        "coil_gain_se_max",
        "marker_gain_se",
        "hand_scale_se",
        "targets",
        "undetermined",
        "prompts",
    }
    assert report["frames"] == 100 and report["targets"] == TARGET_SE and report["undetermined"] == ["hand_scale"]
    assert report["prompts"] == [MOTIONS["hand_scale"]]


def test_the_coverage_places_the_coils_where_the_trackers_are_with_frames_or_without(motion):
    model, poses = motion
    centers = np.asarray(model.tracker.coils.centers, float)
    for few in (poses[:1], poses[:2]):
        np.testing.assert_array_equal(predicted_coverage(model, few).coil_centers_m, centers)
