"""Fixed-lag smoothing of poses (maghand.classical.smoothing) against numpy's own least-squares polynomials: the
value at a frame of the quadratic (from 4 frames) or line (3 frames) through the window, quaternions put in one
hemisphere and renormalised, the window cut at a run's ends."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.classical.smoothing import smooth_trajectory, smoothed_pose


def poses_of(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = rng.normal(0.0, 1.0, (n, 32))
    poses[:, 3:7] = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_quat() + rng.normal(0, 0.01, (n, 4))
    poses[:, 3:7] /= np.linalg.norm(poses[:, 3:7], axis=1, keepdims=True)
    return poses


def by_polyfit(window: np.ndarray, position: int) -> np.ndarray:
    """Each column's least-squares polynomial (degree 2 from 4 rows, 1 for 3) at row ``position``, by np.polyfit;
    the quaternion renormalised with w >= 0."""
    x = np.arange(len(window), dtype=float)
    degree = 2 if len(window) >= 4 else 1
    out = np.array([np.polyval(np.polyfit(x, window[:, j], degree), position) for j in range(window.shape[1])])
    q = out[3:7] / np.linalg.norm(out[3:7])
    out[3:7] = -q if q[3] < 0 else q
    return out


@pytest.mark.parametrize(("size", "position"), [(3, 0), (3, 1), (4, 3), (5, 2), (7, 0), (7, 6), (9, 4)])
def test_a_smoothed_pose_is_the_least_squares_polynomial_through_its_window(size, position):
    window = poses_of(size, seed=size + position)
    np.testing.assert_allclose(smoothed_pose(window, position), by_polyfit(window, position), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("size", [1, 2])
def test_a_window_of_one_or_two_poses_leaves_the_pose_as_it_is(size):
    window = poses_of(size)
    out = smoothed_pose(window, size - 1)
    np.testing.assert_array_equal(out, window[size - 1])
    out[0] = 99.0
    assert window[size - 1, 0] != 99.0  # a copy


def test_quaternions_of_the_other_hemisphere_are_the_same_rotations():
    window = poses_of(6, seed=3)
    flipped = window.copy()
    flipped[[0, 2, 5], 3:7] *= -1.0
    np.testing.assert_allclose(smoothed_pose(flipped, 2), smoothed_pose(window, 2), atol=1e-12)
    negated = window.copy()
    negated[:, 3:7] *= -1.0  # every quaternion with w < 0: the output is still the one with w >= 0, of norm 1
    out = smoothed_pose(negated, 2)
    np.testing.assert_allclose(out, smoothed_pose(window, 2), atol=1e-12)
    assert np.linalg.norm(out[3:7]) == pytest.approx(1.0) and out[6] >= 0


def test_a_trajectory_is_smoothed_over_the_frames_within_the_lag_cut_at_its_ends():
    poses = poses_of(10, seed=4)
    out = smooth_trajectory(poses, 2)
    assert out.shape == poses.shape
    for k in range(10):
        start = max(0, k - 2)
        np.testing.assert_allclose(out[k], by_polyfit(poses[start : k + 3], k - start), rtol=1e-9, atol=1e-12)
    same = smooth_trajectory(poses, 0)
    np.testing.assert_array_equal(same, poses)
    assert same is not poses
    np.testing.assert_array_equal(smooth_trajectory(poses, -1), poses)
    t = np.arange(8.0)
    quadratic = np.tile(np.r_[0.0, 0, 0, 0, 0, 0, 1, np.zeros(25)], (8, 1))
    quadratic[:, 0] = 0.01 * t**2 - 0.1 * t + 0.3  # a quadratic palm path is its own smoothing
    np.testing.assert_allclose(smooth_trajectory(quadratic, 3)[:, 0], quadratic[:, 0], atol=1e-12)


def test_a_lag_of_one_smooths_with_a_line_through_three_frames():
    poses = poses_of(5, seed=6)
    out = smooth_trajectory(poses, 1)
    np.testing.assert_allclose(out[2], by_polyfit(poses[1:4], 1), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[0], poses[0], atol=1e-12)  # a window of two at the start: as it is
    assert not np.allclose(out[2], poses[2])


def test_integer_poses_and_an_empty_run_are_smoothed_as_floats_of_their_shape():
    ints = np.zeros((5, 32), dtype=np.int64)
    ints[:, 6] = 1  # identity quaternions, integer
    ints[:, 0] = [0, 1, 2, 3, 4]
    out = smooth_trajectory(ints, 2)
    assert out.dtype == float
    np.testing.assert_allclose(out[:, 0], [0, 1, 2, 3, 4], atol=1e-12)  # a line is its own smoothing
    np.testing.assert_allclose(smoothed_pose(ints[:4], 1)[:7], [1, 0, 0, 0, 0, 0, 1], atol=1e-12)
    assert smooth_trajectory(ints, 0).dtype == float
    assert smooth_trajectory(np.zeros((0, 32)), 2).shape == (0, 32)
