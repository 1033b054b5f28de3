import numpy as np
import pytest

from maghand.layout import COIL_CELLS, CoilArray, from_grid, grid_permutation, to_grid


def test_coil_order_walks_rows_and_skips_corners():
    assert COIL_CELLS.shape == (32, 2)
    assert tuple(COIL_CELLS[0]) == (0, 1) and tuple(COIL_CELLS[3]) == (0, 4)
    assert tuple(COIL_CELLS[4]) == (1, 0) and tuple(COIL_CELLS[-1]) == (5, 4)
    corners = {(0, 0), (0, 5), (5, 0), (5, 5)}
    assert not corners & {tuple(c) for c in COIL_CELLS.tolist()}


def test_centres_follow_design_formula():
    layout = CoilArray(pitch=0.05)
    r, c = COIL_CELLS[7]
    np.testing.assert_allclose(layout.centers[7], [(c - 2.5) * 0.05, (r - 2.5) * 0.05, 0.0])
    np.testing.assert_allclose(layout.centers.mean(axis=0), 0.0, atol=1e-15)
    assert layout.radius == 0.015


def test_grid_round_trip_and_zero_corners():
    values = np.random.default_rng(0).normal(size=(4, 7, 32))
    grid = to_grid(values)
    assert grid.shape == (4, 7, 6, 6)
    assert np.all(grid[..., [0, 0, 5, 5], [0, 5, 0, 5]] == 0)
    np.testing.assert_array_equal(from_grid(grid), values)
    with pytest.raises(ValueError, match="32"):
        to_grid(np.zeros((3, 31)))


def test_grid_permutation_matches_rotated_centres():
    layout = CoilArray()
    for quarters in range(4):
        for mirror in (False, True):
            perm = grid_permutation(quarters, mirror)
            pts = layout.centers.copy()
            if mirror:
                pts[:, 0] *= -1
            angle = quarters * np.pi / 2
            rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
            moved = pts @ rot.T
            np.testing.assert_allclose(layout.centers[perm], moved, atol=1e-12)
            assert sorted(perm) == list(range(32))
