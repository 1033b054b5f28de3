"""The compiled kernels' small parts (maghand.forward.kernels) against independent computations: superposition of
loops that share a channel, each loop's field taken alone at the point relative to its own centre, and a
quaternion that is not of unit length against scipy's rotation. Fast compiled and as plain Python
(benchmarks/mutation_score.py runs them so)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.forward.kernels import LoopArrays, channel_fields, loop_fields, quaternion_matrix


def loops(centres, radii, currents, channel) -> LoopArrays:
    return LoopArrays(
        np.asarray(centres, dtype=float),
        np.asarray(radii, dtype=float),
        np.asarray(currents, dtype=float),
        np.asarray(channel, dtype=np.int64),
    )


CENTRES = [[0.03, -0.01, 0.002], [0.0, 0.0, 0.0], [-0.02, 0.04, -0.001]]
RADII, CURRENTS = [0.02, 0.01, 0.005], [-0.7, 1.0, 2.5]
#: Off every loop's axis, and on the second loop's axis (within 1e-4 of its radius: its axial closed form; second,
#: so that it adds to what the first loop put in the channel).
POINTS = np.array([[0.01, 0.02, 0.05], [-0.03, 0.01, 0.02], [0.0, 0.0, 0.04], [1e-7, 0.0, 0.03]])


def test_loops_sharing_a_channel_add_up_to_the_sum_of_each_alone():
    shared = channel_fields(POINTS, loops(CENTRES, RADII, CURRENTS, [1, 1, 1]), 2)
    alone = channel_fields(POINTS, loops(CENTRES, RADII, CURRENTS, [0, 1, 2]), 3)
    np.testing.assert_allclose(shared[0][:, 1], alone[0].sum(axis=1), rtol=1e-12, atol=1e-22)
    np.testing.assert_allclose(shared[1][:, 1], alone[1].sum(axis=1), rtol=1e-12, atol=1e-20)
    assert not shared[0][:, 0].any() and not shared[1][:, 0].any(), "no loop on channel 0"


def test_each_loops_field_is_its_own_at_the_point_relative_to_its_centre():
    fields, _ = channel_fields(POINTS, loops(CENTRES, RADII, CURRENTS, [0, 1, 2]), 3)
    for k, centre in enumerate(CENTRES):
        relative = POINTS - np.asarray(centre)
        alone = loop_fields(relative, np.full(len(POINTS), RADII[k]), np.full(len(POINTS), CURRENTS[k]))
        np.testing.assert_allclose(fields[:, k], alone, rtol=1e-12, atol=1e-22)


def test_the_rotation_of_a_quaternion_not_of_unit_length_is_that_of_its_direction():
    q = Rotation.from_euler("xyz", [30, -20, 75], degrees=True).as_quat()
    for scale in (0.5, 1.0, 3.0):
        np.testing.assert_allclose(quaternion_matrix(scale * q), Rotation.from_quat(q).as_matrix(), atol=1e-14)


#: A marker on every segment of the fingers (proximal, intermediate, distal), each off its segment's axes in all three
#: components and turned off them (the study's hand has its finger markers on the distal segments only).
EVERY_SEGMENT = (
    (0, 0, (0.004, 0.012, 0.006), (0.3, -0.2, 0.93)),
    (1, 1, (-0.003, 0.008, 0.005), (-0.4, 0.3, 0.87)),
    (2, 2, (0.002, 0.010, -0.004), (0.2, 0.5, -0.84)),
    (3, 1, (0.005, -0.004, 0.007), (0.6, -0.1, 0.79)),
    (4, 0, (-0.006, 0.015, 0.003), (-0.1, -0.7, 0.71)),
)


def every_segment_hand(side: str):
    from maghand.forward.hand import HandModel, MarkerSite

    return HandModel(side=side, fingertip_sites=tuple(MarkerSite(*site) for site in EVERY_SEGMENT))


def test_markers_on_every_segment_move_and_turn_as_the_numpy_hand_and_their_derivatives_are_its_differences():
    """hand_markers against maghand.forward.hand's scipy route (positions and axes), and its derivatives in the 31
    parameters against central differences of that route through maghand.classical.lm.move_pose, both hands."""
    from maghand.classical.filter import UNBOUNDED
    from maghand.classical.lm import move_pose
    from maghand.forward import ForwardModel
    from maghand.forward.kernels import hand_markers

    rng = np.random.default_rng(8)
    for side in ("right", "left"):
        model = ForwardModel(hand=every_segment_hand(side))
        pose = np.r_[0.01, -0.02, 0.09, Rotation.from_euler("xyz", [20, -10, 35], degrees=True).as_quat()]
        pose = np.r_[pose, rng.uniform(5.0, 40.0, 25)]
        pos, axis, d_pos, d_axis = hand_markers(pose, model.hand_arrays)
        want_pos, want_axis = (a[0] for a in model.hand.marker_poses(pose[None]))
        np.testing.assert_allclose(pos, want_pos, atol=1e-12)
        np.testing.assert_allclose(axis, want_axis / np.linalg.norm(want_axis, axis=-1, keepdims=True), atol=1e-12)
        steps = np.r_[np.full(3, 1e-6), np.full(3, 1e-6), np.full(25, 1e-4)]
        for q in range(31):
            up, down = (move_pose(pose, sign * steps[q] * np.eye(31)[q], -UNBOUNDED, UNBOUNDED) for sign in (1, -1))
            (p_up, n_up), (p_down, n_down) = ((a[0] for a in model.hand.marker_poses(p[None])) for p in (up, down))
            np.testing.assert_allclose(d_pos[:, :, q], (p_up - p_down) / (2 * steps[q]), atol=1e-8, err_msg=f"{q}")
            np.testing.assert_allclose(d_axis[:, :, q], (n_up - n_down) / (2 * steps[q]), atol=1e-7, err_msg=f"{q}")


def test_the_dipole_coupling_is_the_dipole_field_along_the_observer_and_its_derivatives_are_its_differences():
    """D = n_obs . B of a unit dipole along n_src at the offset r, against B = mu0 / 4 pi (3 r (r . m) / r^5 - m /
    r^3) written here; its derivative through d_r, d_src, d_obs (each moved by its own columns) against central
    differences of that closed form."""
    from maghand.forward.kernels import dipole_coupling

    mu0 = 4e-7 * np.pi

    def closed_form(r, n_src, n_obs):
        distance = np.linalg.norm(r)
        field = mu0 / (4 * np.pi) * (3 * r * (r @ n_src) / distance**5 - n_src / distance**3)
        return n_obs @ field

    rng = np.random.default_rng(2)
    r, n_src, n_obs = np.array([0.02, -0.01, 0.015]), rng.normal(size=3), rng.normal(size=3)
    n_src, n_obs = n_src / np.linalg.norm(n_src), n_obs / np.linalg.norm(n_obs)
    d_r, d_src, d_obs = (rng.normal(size=(3, 31)) for _ in range(3))
    out = np.empty(31)
    value = dipole_coupling(r, n_src, n_obs, d_r, d_src, d_obs, True, out)
    assert value == pytest.approx(closed_form(r, n_src, n_obs), rel=1e-12)
    assert dipole_coupling(r, n_src, n_obs, d_r, d_src, d_obs, False, np.empty(31)) == value
    h = 1e-7
    for q in range(31):
        moved = [
            closed_form(r + s * h * d_r[:, q], n_src + s * h * d_src[:, q], n_obs + s * h * d_obs[:, q])
            for s in (1, -1)
        ]
        assert out[q] == pytest.approx((moved[0] - moved[1]) / (2 * h), rel=1e-6, abs=1e-9 * abs(value) / 0.02)
