"""The symmetry group: its laws, and its exactness against the simulator for all 8 elements."""

import numpy as np
import pytest

from maghand.pose import canonical_quaternions
from maghand.sim.simulator import Simulator, SimulatorConfig
from maghand.sim.symmetry import (
    GROUPS,
    Symmetry,
    augment_windows,
    condition,
    transform_pose,
    transform_recording,
    transform_voltages,
)

ELEMENTS = GROUPS["d4"]


def random_poses(n=6, seed=0):
    sim = Simulator()
    return sim.session("free", n, seed).pose_true


def same_pose(a, b):
    np.testing.assert_allclose(a[:, :3], b[:, :3], atol=1e-12)
    np.testing.assert_allclose(canonical_quaternions(a[:, 3:7]), canonical_quaternions(b[:, 3:7]), atol=1e-9)
    np.testing.assert_allclose(a[:, 7:], b[:, 7:], atol=1e-12)


def test_group_laws_on_permutations_and_poses():
    pose = random_poses()
    v = np.random.default_rng(0).normal(size=(3, 7, 32))
    identity = Symmetry()
    for a in ELEMENTS:
        same_pose(transform_pose(transform_pose(pose, a), a.inverse()), pose)
        assert a.compose(a.inverse()) == identity and a.inverse().compose(a) == identity
        np.testing.assert_array_equal(transform_voltages(transform_voltages(v, a), a.inverse()), v)
        for b in ELEMENTS:
            ab = a.compose(b)
            np.testing.assert_allclose(ab.matrix, a.matrix @ b.matrix, atol=1e-12)
            np.testing.assert_array_equal(ab.permutation, a.permutation[b.permutation])
            same_pose(transform_pose(transform_pose(pose, b), a), transform_pose(pose, ab))
    same_pose(transform_pose(pose, identity), pose)


@pytest.mark.parametrize("g", ELEMENTS, ids=lambda g: g.name)
def test_simulating_the_transformed_pose_gives_the_transformed_voltages(g):
    """The reason the augmentation can be trusted on real recordings: it commutes with the physics."""
    pose = random_poses(8, seed=3)
    right = Simulator()
    other = Simulator(SimulatorConfig(hand_side="left" if g.mirror else "right"))
    expected = transform_voltages(right.voltages(pose, noise=False), g)
    simulated = other.voltages(transform_pose(pose, g), noise=False)
    np.testing.assert_allclose(simulated, expected, rtol=1e-8, atol=1e-12 * np.abs(expected).max())


def test_left_hand_pose_mirrors_back_to_right():
    pose = random_poses()
    left = Simulator(SimulatorConfig(hand_side="left"))
    g = Symmetry(1, True)
    back = Simulator().voltages(transform_pose(transform_pose(pose, g), g), noise=False)
    np.testing.assert_allclose(back, Simulator().voltages(pose, noise=False), rtol=1e-9)
    assert left.hand.side == "left"


def test_transform_recording_keeps_length_dtypes_flags_and_flips_hand():
    rec = Simulator().session("paper", 120, seed=4)
    for g in ELEMENTS:
        out = transform_recording(rec, g)
        assert out.n_frames == rec.n_frames and out.voltages.dtype == np.float32
        np.testing.assert_array_equal(out.valid, rec.valid)
        assert np.all(np.isnan(out.pose[~rec.valid]))
        assert out.attrs["hand"] == ("left" if g.mirror else "right")
        assert out.attrs["augmentation"] == g.name


def test_augment_windows_and_conditions():
    rec = Simulator().session("paper", 30, seed=5)
    windows = np.repeat(rec.voltages[:, None], 6, axis=1)
    x, y = augment_windows(windows, rec.pose_true, "d4")
    assert x.shape == (8 * 30, 6, 7, 32) and y.shape == (8 * 30, 32)
    assert augment_windows(windows, rec.pose_true, "rotations")[0].shape[0] == 4 * 30
    assert condition("left", "+x") == Symmetry(1, True)
    with pytest.raises(ValueError, match="edge"):
        condition("right", "top")
    with pytest.raises(ValueError, match="augmentation"):
        augment_windows(windows, rec.pose_true, "all")


def test_split_sessions_augments_training_windows_only():
    from maghand.config import load_config
    from maghand.net.training import split_sessions

    config = load_config()
    recs = [Simulator().session("paper", 100, seed=6), Simulator().session("paper", 80, seed=7)]
    plain = split_sessions(recs, config)
    config["training"]["augment"] = "d4"
    augmented = split_sessions(recs, config)
    assert len(augmented.x_train) == 8 * len(plain.x_train) and len(augmented.x_test) == len(plain.x_test)
    np.testing.assert_array_equal(augmented.x_train[: len(plain.x_train)], plain.x_train)
    assert len(plain.x_test) == round(0.1 * recs[0].valid.sum()) + round(0.1 * recs[1].valid.sum())


def test_condition_sessions_are_independent_simulations(tmp_path):
    from maghand.config import load_config
    from maghand.sim.sessions import condition_sessions

    config = load_config()
    paths = condition_sessions(config, tmp_path, 40, 500, "session")
    assert len(paths) == 8
    from maghand.io import recording

    recs = [recording.load(p) for p in paths]
    assert [r.attrs["hand"] for r in recs] == ["right"] * 4 + ["left"] * 4
    assert recs[5].attrs["entry_edge"] == "+x"
    # left, +x: fingers point along -x, palm on the +x side of the array
    assert np.median(recs[5].pose_true[:, 0]) > 0.01


def test_symmetries_normalise_quarters_invert_and_flip_either_hand():
    from maghand.sim.symmetry import Symmetry, condition, flip_hand

    assert Symmetry(5).quarters == 1 and Symmetry(-1).quarters == 3 and Symmetry(4, True).quarters == 0
    for k in range(4):
        g = Symmetry(k)
        assert g.compose(g.inverse()) == Symmetry() and g.inverse().mirror is False
    assert flip_hand("left", Symmetry(0, True)) == "right" and flip_hand("right", Symmetry(2, True)) == "left"
    assert flip_hand("left", Symmetry(3)) == "left"
    with pytest.raises(ValueError, match="hand must be 'right' or 'left', got 'both'"):
        condition("both", "-y")
    with pytest.raises(ValueError, match="unknown entry edge '\\+z'"):
        condition("right", "+z")


def test_transforming_a_pose_leaves_its_input_alone_and_an_unnamed_hand_is_right():
    from maghand.sim.symmetry import Symmetry, transform_pose, transform_recording

    rec = Simulator().session("paper", 20, seed=4)
    before = rec.pose.copy()
    transform_pose(rec.pose, Symmetry(1, True))
    np.testing.assert_array_equal(rec.pose, before)
    attrs = {k: v for k, v in rec.attrs.items() if k != "hand"}
    from maghand.io.recording import Recording

    unnamed = Recording(rec.time, rec.voltages, rec.pose, rec.valid, attrs=attrs)
    assert transform_recording(unnamed, Symmetry(0, True)).attrs["hand"] == "left"
    assert transform_recording(unnamed, Symmetry(2)).attrs["hand"] == "right"


def test_transforming_a_left_hand_recording_mirrors_it_to_a_right_one_with_its_truth_and_extras():
    from maghand.io.recording import Recording
    from maghand.sim.symmetry import Symmetry, transform_pose, transform_recording

    rec = Simulator().session("paper", 10, seed=5)
    left = Recording(
        rec.time,
        rec.voltages,
        rec.pose,
        rec.valid,
        pose_true=rec.pose_true,
        attrs={**rec.attrs, "hand": "left"},
        extras=dict(rec.extras),
    )
    g = Symmetry(1, True)
    out = transform_recording(left, g)
    assert out.attrs["hand"] == "right" and out.attrs["augmentation"] == g.name
    np.testing.assert_allclose(out.pose_true, transform_pose(rec.pose_true, g))
    assert set(out.extras) == set(rec.extras) and out.extras


def test_the_training_hemisphere_flips_only_the_quaternions_on_its_far_side_and_keeps_yaws_off_its_edge():
    """align_hemisphere (the palm's training targets): q where q . HEMISPHERE >= 0, else -q (the same rotation),
    over any leading shape; the nominal yaws (0, 90, 180, 270 degrees) lie well inside, so a sweep through 180
    degrees of yaw (where w >= 0 jumps sign) stays continuous."""
    from scipy.spatial.transform import Rotation

    from maghand.sim.symmetry import HEMISPHERE, align_hemisphere

    q = Rotation.random(200, random_state=4).as_quat()
    out = align_hemisphere(q)
    near = q @ HEMISPHERE >= 0
    assert near.any() and (~near).any()
    np.testing.assert_array_equal(out[near], q[near])
    np.testing.assert_array_equal(out[~near], -q[~near])
    np.testing.assert_array_equal(align_hemisphere(q.reshape(2, 100, 4)), out.reshape(2, 100, 4))
    for yaw in (0, 90, 180, 270):
        assert abs(Rotation.from_euler("z", yaw, degrees=True).as_quat() @ HEMISPHERE) > 0.2
    sweep = align_hemisphere(Rotation.from_euler("z", np.linspace(150, 210, 61)[:, None], degrees=True).as_quat())
    assert np.all(np.sum(sweep[1:] * sweep[:-1], axis=1) > 0.99)
