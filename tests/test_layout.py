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


def test_the_pitch_must_exceed_the_coils_outer_diameter_strictly():
    from maghand.layout import CoilArray

    outer = 2 * (0.015 + 0.004 / 2)
    with pytest.raises(ValueError, match="coil pitch .* is too small for coils of radius 0.015 m"):
        CoilArray(pitch=outer, radius=0.015, winding_width=0.004)
    CoilArray(pitch=outer * (1 + 1e-9), radius=0.015, winding_width=0.004)
    with pytest.raises(ValueError):  # the winding's width counts: thin coils of that radius would fit
        CoilArray(pitch=0.033, radius=0.015, winding_width=0.004)
    CoilArray(pitch=0.033, radius=0.015, winding_width=0.0)


def test_a_wide_winding_is_loops_spread_evenly_over_its_width_sharing_the_turns():
    from maghand.layout import CoilArray

    radii, turns = CoilArray(radius=0.015, turns=60, winding_width=0.004, winding_layers=3).loop_radii()
    np.testing.assert_allclose(radii, [0.013, 0.015, 0.017], rtol=1e-12)
    np.testing.assert_allclose(turns, [20.0, 20.0, 20.0])
    radii, turns = CoilArray(radius=0.015, turns=50, winding_width=0.0).loop_radii()
    assert radii.tolist() == [0.015] and turns.tolist() == [50.0]


def test_grid_keeps_the_dtype_and_refuses_other_shapes():
    from maghand.layout import from_grid, to_grid

    values = np.arange(32, dtype=np.float32) + 0.5
    grid = to_grid(values)
    assert grid.dtype == np.float32 and from_grid(grid).dtype == np.float32
    with pytest.raises(ValueError, match="to_grid expects a last axis of 32 coils"):
        to_grid(np.zeros(31))
    with pytest.raises(ValueError, match=r"from_grid expects \(\.\.\., 6, 6\), got shape \(6, 5\)"):
        from_grid(np.zeros((6, 5)))
    with pytest.raises(ValueError, match="from_grid expects"):
        from_grid(np.zeros((5, 6)))


def test_grid_rotations_are_taken_modulo_four_quarters():
    from maghand.layout import grid_permutation

    for quarters in range(4):
        np.testing.assert_array_equal(grid_permutation(quarters + 4), grid_permutation(quarters))
        np.testing.assert_array_equal(grid_permutation(quarters - 4, True), grid_permutation(quarters, True))
    assert not np.array_equal(grid_permutation(1), grid_permutation(0))


def test_canonical_quaternions_normalise_and_put_w_non_negative_per_row():
    from maghand.pose import canonical_quaternions

    q = np.array([[0.0, 0.0, 0.6, -0.8], [0.0, 0.0, 1.2, 1.6], [0.1, 0.2, 0.3, 0.4]])
    out = canonical_quaternions(q)
    np.testing.assert_allclose(out[0], [0.0, 0.0, -0.6, 0.8])
    np.testing.assert_allclose(out[1], [0.0, 0.0, 0.6, 0.8])  # normalised, w already positive: kept
    np.testing.assert_allclose(out[2], q[2] / np.linalg.norm(q[2]))
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0)
    batch = canonical_quaternions(q.reshape(3, 1, 4)).reshape(3, 4)  # any leading shape, the last axis normalised
    np.testing.assert_allclose(batch, out)
    single = np.float32([0.1, 0.2, 0.3, -0.4])  # a network's float32 output: normalised in float64
    expected = -single.astype(float) / np.sqrt(np.sum(single.astype(float) ** 2))
    assert canonical_quaternions(single).dtype == np.float64
    np.testing.assert_allclose(canonical_quaternions(single), expected, rtol=1e-15)


def test_the_default_grid_permutation_is_the_identity():
    np.testing.assert_array_equal(grid_permutation(), np.arange(32))


def test_the_pose_and_fit_parameter_slices_partition_their_vectors_by_name():
    """The pose's slices cover its 32 values once, in order, each finger's 5 angles at FINGER_START + 5 f; the
    31 fit parameters are the pose with the quaternion's 4 values replaced by a rotation vector's 3."""
    from maghand import pose as p

    names = np.array(p.POSE_NAMES)
    assert list(names[p.PALM_SLICE]) == list(p.PALM_NAMES) and list(names[p.FINGER_SLICE]) == list(p.FINGER_NAMES)
    parts = [p.PALM_POSITION_SLICE, p.PALM_QUATERNION_SLICE, p.FINGER_SLICE]
    np.testing.assert_array_equal(np.concatenate([np.arange(p.POSE_SIZE)[s] for s in parts]), np.arange(32))
    assert list(names[p.PALM_QUATERNION_SLICE]) == ["palm_qx", "palm_qy", "palm_qz", "palm_qw"]
    for f, finger in enumerate(p.FINGERS):
        first = p.FINGER_START + p.JOINTS_PER_FINGER * f
        assert names[first] == f"{finger}_proximal_flexion" and names[first + 4] == f"{finger}_distal_flexion"
    params = [p.PARAM_PALM_SLICE, p.PARAM_FINGER_SLICE]
    np.testing.assert_array_equal(np.concatenate([np.arange(p.N_PARAMS)[s] for s in params]), np.arange(31))
    assert np.arange(p.N_PARAMS)[p.PARAM_ROTATION_SLICE].tolist() == [3, 4, 5]
    assert np.arange(p.N_PARAMS)[p.PALM_POSITION_SLICE].tolist() == [0, 1, 2]
    assert len(np.arange(p.N_PARAMS)[p.PARAM_FINGER_SLICE]) == p.N_FINGER_ANGLES == 25
    assert p.PARAM_FINGER_START == p.PARAM_FINGER_SLICE.start
