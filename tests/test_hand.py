import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.pose import FINGER_NAMES, POSE_NAMES, canonical_quaternions
from maghand.forward.hand import HandModel


def random_poses(rng, hand, n=20):
    pose = np.zeros((n, 32))
    pose[:, :3] = rng.uniform(-0.05, 0.05, (n, 3)) + (0, 0, 0.12)
    pose[:, 3:7] = canonical_quaternions(Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat())
    lo, hi = hand.joint_limits_deg.T
    pose[:, 7:] = rng.uniform(lo, hi, (n, 25))
    return pose


def test_pose_names():
    assert len(POSE_NAMES) == 32 and len(set(POSE_NAMES)) == 32
    assert POSE_NAMES[7] == "thumb_proximal_flexion" and POSE_NAMES[31] == "little_distal_flexion"
    assert len(FINGER_NAMES) == 25


@pytest.mark.parametrize("side", ["right", "left"])
def test_bone_lengths_preserved_and_axes_unit(side):
    hand = HandModel(side=side)
    kin = hand.forward(random_poses(np.random.default_rng(0), hand))
    lengths = np.linalg.norm(np.diff(kin["joints"], axis=2), axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(hand.bone_lengths, lengths.shape), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(kin["marker_axes"], axis=-1), 1.0, rtol=1e-12)


def test_palm_pose_moves_hand_rigidly():
    hand = HandModel()
    rng = np.random.default_rng(1)
    pose = random_poses(rng, hand, 1)
    base = pose.copy()
    base[:, :3], base[:, 3:7] = 0.0, (0, 0, 0, 1)
    local = hand.forward(base)["joints"][0].reshape(-1, 3)
    world = hand.forward(pose)["joints"][0].reshape(-1, 3)
    expected = Rotation.from_quat(pose[0, 3:7]).apply(local) + pose[0, :3]
    np.testing.assert_allclose(world, expected, atol=1e-12)


def test_flexion_curls_toward_palm_and_open_hand_points_plus_y():
    hand = HandModel()
    pose = np.zeros((2, 32))
    pose[:, 6] = 1.0
    pose[1, 7 + 5 * 2] = 60.0  # middle proximal flexion
    joints = hand.forward(pose)["joints"]
    tip_open, tip_flexed = joints[0, 2, 3], joints[1, 2, 3]
    base = joints[0, 2, 0]
    assert tip_open[1] - base[1] == pytest.approx(hand.bone_lengths[2].sum(), rel=1e-9)
    assert tip_flexed[2] < base[2] - 0.05  # palm-ward is -z for a palm-down right hand


def test_thumb_on_minus_x_for_right_and_plus_x_for_left():
    pose = np.zeros((1, 32))
    pose[:, 6] = 1.0
    right = HandModel("right").forward(pose)["joints"][0]
    left = HandModel("left").forward(pose)["joints"][0]
    assert right[0, 3, 0] < right[4, 3, 0]
    np.testing.assert_allclose(left * [-1, 1, 1], right, atol=1e-15)


def test_left_hand_with_same_angles_is_the_mirror_image():
    rng = np.random.default_rng(2)
    right, left = HandModel("right"), HandModel("left")
    pose = random_poses(rng, right, 5)
    pose[:, :3], pose[:, 3:7] = 0.0, (0, 0, 0, 1)
    r = right.forward(pose)
    lf = left.forward(pose)
    np.testing.assert_allclose(lf["joints"] * [-1, 1, 1], r["joints"], atol=1e-12)
    np.testing.assert_allclose(lf["marker_axes"] * [-1, 1, 1], r["marker_axes"], atol=1e-12)


def test_seven_markers_default_and_bad_mounting():
    assert HandModel().n_markers == 7
    with pytest.raises(ValueError, match="mounting"):
        HandModel(fingertip_mounting="glued").marker_sites
    with pytest.raises(ValueError, match="side"):
        HandModel(side="middle")


@pytest.mark.parametrize("side", ["right", "left"])
def test_each_mounting_puts_the_fingertip_marker_where_it_says(side):
    """``"along"``: the fingertip marker lies along its distal bone (axis from the last joint to the tip), half
    the bone out and 8 mm dorsal; ``"nail"``: it stands on the nail, its axis across the bone, 60 % out and 13.5 mm
    dorsal. Checked against the skeleton's own joints with the fingers bent (any pose: the sites ride the bone)."""
    rng = np.random.default_rng(4)
    for mounting, out, dorsal in (("along", 0.5, 0.008), ("nail", 0.6, 0.0135)):
        hand = HandModel(side, fingertip_mounting=mounting)
        kin = hand.forward(random_poses(rng, hand, 5))
        joint, tip = kin["joints"][:, :, 2], kin["joints"][:, :, 3]
        bone = (tip - joint) / np.linalg.norm(tip - joint, axis=-1, keepdims=True)
        axes, positions = kin["marker_axes"][:, :5], kin["marker_positions"][:, :5]
        along = np.sum(axes * bone, axis=-1)
        np.testing.assert_allclose(along, 1.0 if mounting == "along" else 0.0, atol=1e-12)
        offset = positions - joint
        lengths = hand.bone_lengths[:, 2]
        np.testing.assert_allclose(np.sum(offset * bone, axis=-1), np.broadcast_to(out * lengths, (5, 5)), atol=1e-12)
        np.testing.assert_allclose(
            np.linalg.norm(offset - np.sum(offset * bone, axis=-1, keepdims=True) * bone, axis=-1), dorsal, atol=1e-12
        )


def test_clipping_to_the_joint_limits_moves_only_the_angles_outside_them():
    """clip_to_limits: an angle below its lower limit becomes the limit, above its upper limit the upper one,
    inside them it is kept."""
    hand = HandModel()
    lo, hi = hand.joint_limits_deg.T
    angles = np.stack([lo - 5, hi + 5, (lo + hi) / 2])
    np.testing.assert_array_equal(hand.clip_to_limits(angles), np.stack([lo, hi, (lo + hi) / 2]))


@pytest.mark.parametrize("side", ["right", "left"])
def test_forward_names_the_palm_at_the_poses_position_as_a_copy_and_refuses_another_length(side):
    """forward()["palm"] (what the C3D export and the skeleton figure draw) is the pose's palm position (N, 3) m,
    not a view a caller could change the pose through; a pose of another length is named with its shape."""
    hand = HandModel(side=side)
    pose = random_poses(np.random.default_rng(4), hand, n=3)
    out = hand.forward(pose)
    np.testing.assert_array_equal(out["palm"], pose[:, :3])
    out["palm"][:] = 0.0
    assert np.all(pose[:, 2] > 0.0)
    one = hand.forward(pose[0])  # one pose vector: one frame
    assert one["palm"].shape == (1, 3) and one["marker_positions"].shape == (1, 7, 3)
    with pytest.raises(ValueError, match=r"pose vectors must have 32 values, got shape \(3, 31\)"):
        hand.forward(pose[:, :31])
