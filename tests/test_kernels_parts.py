"""The compiled kernels' small parts (maghand.forward.kernels) against independent computations: superposition of
loops that share a channel, each loop's field taken alone at the point relative to its own centre, and a
quaternion that is not of unit length against scipy's rotation. Fast compiled and as plain Python
(benchmarks/mutation_score.py runs them so)."""

import numpy as np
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
