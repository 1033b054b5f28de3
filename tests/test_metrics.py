"""Error measures against hand-computed cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand import metrics
from maghand.report import summarize


def poses(n=1):
    p = np.zeros((n, 32))
    p[:, 6] = 1.0
    return p


def test_position_error_known_offset():
    a, b = poses(2), poses(2)
    b[0, :3] = (0.003, 0.004, 0.0)
    b[1, :3] = (0.0, 0.0, -0.001)
    np.testing.assert_allclose(metrics.palm_position_error_m(a, b), [0.005, 0.001])


def test_quaternion_sign_paper_vs_signless_vs_geodesic():
    a, b = poses(), poses()
    b[0, 3:7] = (0, 0, 0, -1)  # the same rotation, other sign
    assert metrics.quaternion_distance_paper(a, b)[0] == pytest.approx(2.0)
    assert metrics.quaternion_distance_signless(a, b)[0] == pytest.approx(0.0)
    assert metrics.palm_rotation_error_deg(a, b)[0] == pytest.approx(0.0, abs=1e-6)


def test_geodesic_angle_of_known_rotation():
    a, b = poses(), poses()
    b[0, 3:7] = Rotation.from_euler("y", 10, degrees=True).as_quat()
    assert metrics.palm_rotation_error_deg(a, b)[0] == pytest.approx(10.0)
    # |q - p| for a 10 degree turn: 2 sin(theta / 4)
    assert metrics.quaternion_distance_paper(a, b)[0] == pytest.approx(2 * np.sin(np.radians(10) / 4))


def test_finger_angle_wrap():
    a, b = poses(), poses()
    a[0, 7], b[0, 7] = 179.0, -179.0
    a[0, 8], b[0, 8] = 10.0, 40.0
    err = metrics.finger_angle_errors_deg(a, b)
    assert err.shape == (1, 25)
    assert err[0, 0] == pytest.approx(2.0) and err[0, 1] == pytest.approx(30.0) and err[0, 2] == 0


def test_summary_and_report_keys():
    s = summarize(np.arange(101.0))
    assert s["median"] == 50 and s["mean"] == 50 and s["p90"] == pytest.approx(90) and s["p99"] == pytest.approx(99)
    a, b = poses(10), poses(10)
    b[:, 7:] = 1.0
    report = metrics.summary_report(metrics.per_frame_errors(a, b), np.arange(10) >= 5)
    for key in ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg"):
        assert set(report[key]) >= {"median", "mean", "p90", "p99"}
    assert report["finger_angle_deg_per_finger"]["thumb"]["median"] == pytest.approx(1.0)
    assert report["full_history"]["finger_angle_deg"]["n"] == 5 * 25


def test_per_finger_per_dof_and_full_history_summaries_pick_the_right_columns_and_frames():
    """Every joint and every frame with its own error (equal errors would hide a summary that drops or shifts a
    joint): dof k of frame n is off by k + 1 + 0.01 n degrees."""
    n = 10
    a, b = poses(n), poses(n)
    offsets = (np.arange(25)[None, :] + 1.0) + 0.01 * np.arange(n)[:, None]
    b[:, 7:] = a[:, 7:] + offsets
    full = np.arange(n) >= 4
    report = metrics.summary_report(metrics.per_frame_errors(a, b), full)
    for i, finger in enumerate(metrics.FINGERS):
        np.testing.assert_allclose(
            report["finger_angle_deg_per_finger"][finger]["median"], np.median(offsets[:, 5 * i : 5 * i + 5]), atol=1e-9
        )
    for k, name in enumerate(metrics.FINGER_NAMES):
        np.testing.assert_allclose(
            report["finger_angle_deg_per_dof"][name]["median"], np.median(offsets[:, k]), atol=1e-9
        )
    np.testing.assert_allclose(
        report["full_history"]["finger_angle_deg"]["median"], np.median(offsets[full]), atol=1e-9
    )
    np.testing.assert_allclose(report["finger_angle_deg"]["mean"], offsets.mean(), atol=1e-9)
    s = summarize(np.array([5.0, 1.0, 3.0, 2.0, 4.0]))
    assert (s["median"], s["mean"], s["n"]) == (3.0, 3.0, 5)
    assert s["p90"] == pytest.approx(np.percentile([1, 2, 3, 4, 5], 90))


def test_position_and_rotation_errors_per_frame_with_a_palm_away_from_the_origin():
    """Estimates and truths with non-zero palms and distinct per-frame errors (a sum instead of a difference, or
    a norm over the whole batch, cannot pass)."""
    truth = poses(3)
    truth[:, :3] = [[0.10, -0.05, 0.12], [0.02, 0.03, 0.20], [-0.1, 0.1, 0.05]]
    estimate = truth.copy()
    estimate[:, :3] += [[0.003, 0.004, 0.0], [0.0, 0.0, 0.01], [0.0, 0.0, 0.0]]
    np.testing.assert_allclose(metrics.palm_position_error_m(estimate, truth), [0.005, 0.01, 0.0], atol=1e-12)
    angles = np.array([10.0, 30.0, 0.0])
    estimate[:, 3:7] = Rotation.from_euler("x", angles[:, None], degrees=True).as_quat()
    truth[:, 3:7] = [0, 0, 0, 1]
    np.testing.assert_allclose(metrics.palm_rotation_error_deg(estimate, truth), angles, atol=1e-9)
    half = np.radians(angles) / 2  # |q - p| for p = identity: sqrt((1 - cos)^2 + sin^2) of the half angle
    expected = np.sqrt((1 - np.cos(half)) ** 2 + np.sin(half) ** 2)
    np.testing.assert_allclose(metrics.quaternion_distance_signless(estimate, truth), expected, atol=1e-12)
    estimate[:, 3:7] *= -1  # the same rotations: the signless distance does not change, per frame
    np.testing.assert_allclose(metrics.quaternion_distance_signless(estimate, truth), expected, atol=1e-12)


def test_roc_curve_rates_and_area_against_pairwise_counting():
    """The area equals the fraction of (positive, negative) pairs ordered correctly, ties half (Mann-Whitney),
    counted pair by pair; the rates are those of "score > t" at each threshold."""
    rng = np.random.default_rng(6)
    pos = np.r_[rng.normal(1.0, 1.0, 40), [0.5, 0.5]]
    neg = np.r_[rng.normal(0.0, 1.0, 60), [0.5]]
    fpr, tpr, auc = metrics.roc_curve(pos, neg)
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert auc == pytest.approx(pairs, abs=1e-12)
    assert fpr[0] == tpr[0] == 0.0 and fpr[-1] == tpr[-1] == 1.0
    assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
    t = np.unique(np.r_[pos, neg])[::-1][10]
    k = 1 + 10
    assert tpr[k] == pytest.approx((pos > t).mean()) and fpr[k] == pytest.approx((neg > t).mean())
    fpr, tpr, auc = metrics.roc_curve([], [1.0])
    assert np.isnan(auc)
    assert metrics.roc_curve([2.0, 3.0], [0.0, 1.0])[2] == 1.0 and metrics.roc_curve([0.0], [1.0])[2] == 0.0


def test_per_frame_errors_names_every_measure():
    p = np.zeros((2, 32))
    p[:, 6] = 1.0
    assert set(metrics.per_frame_errors(p, p)) == {
        "palm_position_m",
        "palm_rotation_quat",
        "palm_rotation_quat_signless",
        "palm_rotation_deg",
        "finger_angle_deg",
    }


def test_roc_curve_of_an_empty_side_is_the_diagonal_without_an_area():
    for pos, neg in (([], [1.0]), ([1.0], []), ([], [])):
        fpr, tpr, auc = metrics.roc_curve(pos, neg)
        assert fpr.tolist() == [0.0, 1.0] and tpr.tolist() == [0.0, 1.0] and np.isnan(auc)


def test_angles_are_wrapped_and_differenced_in_float64_whatever_their_type():
    """float32 angles (a network's output) come back float64, computed from their exact values: computed in
    float32, the wrap of 190.3 is 1.5e-5 degrees off and the difference of 0.01 and -359.99 1e-5."""
    from maghand.angles import angle_difference_deg, to_leap_degrees, wrap_degrees

    a = np.float32([190.3, -179.99, 0.01])
    b = np.float32([-169.7, 179.99, -359.99])
    a64, b64 = a.astype(float), b.astype(float)
    for got, want in (
        (wrap_degrees(a), a64 - 360 * np.array([1, 0, 0])),
        (to_leap_degrees(a), np.mod(a64, 360.0)),
        (angle_difference_deg(a, b), np.abs(np.mod(a64 - b64 + 180.0, 360.0) - 180.0)),
        (angle_difference_deg(a.tolist(), b), np.abs(np.mod(a64 - b64 + 180.0, 360.0) - 180.0)),
    ):
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-12)
