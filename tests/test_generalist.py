"""The generalist: its motion, its variation, its streamed data, its rotation output and its distributed training."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand.pose import PALM_QUATERNION_SLICE
from maghand.forward.hand import HandModel
from maghand.sim.motion import GeneralMotion, generate
from maghand.sim.variation import ClipSimulator, Variation, apply_device, random_device, random_hand, scaled_hand

ROOT = Path(__file__).resolve().parents[1]


def test_general_motion_covers_the_volume_within_limits_and_speed():
    hand = HandModel()
    pose = generate("general", 6000, np.random.default_rng(0), hand, 30.0)
    params = GeneralMotion()
    kin = hand.forward(pose)
    assert kin["joints"][..., 2].min() >= params.floor_m - 1e-4, "every joint stays above the floor"
    assert pose[:, 0].min() < -0.07 and pose[:, 0].max() > 0.07 and pose[:, 1].min() < -0.07
    speed = np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1) * 30.0
    assert speed.max() <= params.max_palm_speed + 1e-6
    lo, hi = hand.joint_limits_deg[:, 0], hand.joint_limits_deg[:, 1]
    assert np.all(pose[:, 7:] >= lo - 1e-9) and np.all(pose[:, 7:] <= hi + 1e-9)
    tilt = Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE]).as_euler("ZXY", degrees=True)[:, 1:]
    assert np.abs(tilt).max() <= params.tilt_deg + 1e-6
    np.testing.assert_array_equal(pose, generate("general", 6000, np.random.default_rng(0), hand, 30.0))


def test_many_short_clips_cover_every_yaw():
    hand = HandModel()
    yaws = [
        Rotation.from_quat(generate("general", 8, np.random.default_rng(s), hand, 30.0)[0, 3:7]).as_euler(
            "ZXY", degrees=True
        )[0]
        for s in range(400)
    ]
    counts, _ = np.histogram(np.mod(yaws, 360), bins=8, range=(0, 360))
    assert counts.min() > 20, counts


def test_scaled_hand_scales_every_length():
    big, nominal = scaled_hand("right", 1.12), HandModel()
    np.testing.assert_allclose(big.bone_lengths, 1.12 * nominal.bone_lengths)
    np.testing.assert_allclose(big.finger_bases, 1.12 * nominal.finger_bases)
    zero = np.zeros((1, 32))
    zero[0, 6] = 1.0
    tips_big = big.forward(zero)["joints"][0, :, -1]
    tips = nominal.forward(zero)["joints"][0, :, -1]
    np.testing.assert_allclose(tips_big, 1.12 * tips, atol=1e-12)


def test_random_hand_moves_markers_by_about_the_stated_offset():
    v = Variation(mount_offset_m=0.002, mount_tilt_deg=5.0, hand_scale=(1.0, 1.0), left_fraction=0.0)
    moved = [random_hand(np.random.default_rng(s), v) for s in range(50)]
    nominal = HandModel().marker_sites
    shifts = np.array([[np.subtract(a.offset, b.offset) for a, b in zip(h.marker_sites, nominal)] for h in moved])
    assert 0.0015 < shifts.std() < 0.0025
    axes = np.array(
        [[np.dot(a.axis, b.axis) / np.linalg.norm(b.axis) for a, b in zip(h.marker_sites, nominal)] for h in moved]
    )
    assert np.degrees(np.arccos(np.clip(axes, -1, 1))).mean() == pytest.approx(5.0 * np.sqrt(np.pi / 2) * 1.0, rel=0.3)


def test_device_imperfections_match_their_definitions():
    """Gains multiply, background adds, noise has the drawn sigma: checked on a constant clean signal."""
    rng = np.random.default_rng(1)
    v = Variation(crosstalk=0.0, excitation_jitter=0.0, drift_sigmas=0.0)
    device = random_device(rng, v, 1e-4, 7)
    assert np.all(np.abs(device.coil_gains - 1) <= 0.03) and np.all(np.abs(device.marker_gains - 1) <= 0.10)
    clean = np.ones((4000, 7, 32))
    measured = apply_device(clean, device, np.random.default_rng(2))
    expected = device.marker_gains[:, None] * device.coil_gains[None, :] + device.background
    np.testing.assert_allclose(measured.mean(axis=0), expected, atol=5 * device.noise_std / np.sqrt(4000))
    assert measured.std(axis=0).mean() == pytest.approx(device.noise_std, rel=0.02)


def test_crosstalk_leaks_only_between_frequency_neighbours():
    device = random_device(np.random.default_rng(3), Variation(crosstalk=0.02), 1e-4, 7)
    leak = device.crosstalk - np.eye(7)
    assert np.all(leak[np.abs(np.subtract.outer(range(7), range(7))) > 1] == 0)
    assert 0 < leak.max() <= 0.02


def test_clips_are_reproducible_and_new_per_seed():
    source = ClipSimulator()
    a = source.clips(np.random.default_rng(5), 2, 8)
    b = source.clips(np.random.default_rng(5), 2, 8)
    c = source.clips(np.random.default_rng(6), 2, 8)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[0].shape == (16, 6, 7, 32) and a[1].shape == (16, 32)
    assert not np.allclose(a[0], c[0])
    # window k of a clip ends at frame history + k: consecutive windows overlap by 5 frames
    np.testing.assert_array_equal(a[0][1, :-1], a[0][0, 1:])


def test_sixd_output_is_continuous_over_every_yaw_and_returns_unit_quaternions():
    import os

    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    from maghand.net.generalist import TargetScaling
    from maghand.net.layers import sixd_to_quaternion

    rot = Rotation.from_euler("z", np.linspace(0, 360, 721)[:, None], degrees=True) * Rotation.random(random_state=0)
    pose = np.zeros((721, 32))
    pose[:, 2] = 0.1
    pose[:, 3:7] = rot.as_quat()
    target = TargetScaling.for_motion().encode(pose)["palm"][:, 3:]
    # A yaw sweep in 0.5-degree steps: the 6-D target moves in small steps all the way round, while a
    # quaternion kept in the w >= 0 hemisphere jumps somewhere on the way.
    assert np.abs(np.diff(target, axis=0)).max() < 0.02
    hemisphere = np.where(pose[:, 6:7] < 0, -pose[:, 3:7], pose[:, 3:7])
    assert np.abs(np.diff(hemisphere, axis=0)).max() > 0.5
    quat = np.asarray(sixd_to_quaternion(target.astype(np.float32)))
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-6)
    angle = (Rotation.from_quat(quat) * rot.inv()).magnitude()
    assert np.degrees(angle).max() < 1e-3
    assert quat[:, 3].min() >= 0


def test_marker_normalize_features_and_their_statistics_equal_numpy_by_hand():
    """The generalist's input: per marker and frame, the RMS over the 32 coils is sqrt(mean(v^2) + floor^2);
    the pattern is v / RMS and the scale (ln RMS - mean) / std, with mean and std fitted over the windows' last
    frames (set_input_statistics). Markers here differ in amplitude by decades, so a missing square root (a
    log mean-square: twice the log) or a wrong axis shows."""
    import keras

    from maghand.net.generalist import set_input_statistics
    from maghand.net.layers import MarkerNormalize

    rng = np.random.default_rng(3)
    amplitude = 10.0 ** rng.uniform(-6, -3, (40, 1, 7, 1))  # V, per window and marker
    windows = amplitude * rng.standard_normal((40, 3, 7, 32))
    floor = 1e-7
    window = keras.Input((3, 7, 32))
    network = keras.Model(window, MarkerNormalize(7, floor_v=floor, name="marker_normalize")(window))
    set_input_statistics(network, windows)
    last = windows[:, -1]
    log_rms = np.log(np.sqrt((last**2).sum(axis=-1) / 32 + floor**2))  # (40, 7)
    layer = network.get_layer("marker_normalize")
    np.testing.assert_allclose(layer.log_mean.numpy(), log_rms.mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(layer.log_std.numpy(), log_rms.std(axis=0), rtol=1e-4)
    pattern, scale = network(windows.astype("float32"))
    rms = np.sqrt((windows**2).sum(axis=-1) / 32 + floor**2)  # (40, 3, 7)
    np.testing.assert_allclose(np.asarray(pattern), windows / rms[..., None], rtol=1e-4, atol=1e-6)
    expected = (np.log(rms) - log_rms.mean(axis=0)) / log_rms.std(axis=0)
    np.testing.assert_allclose(np.asarray(scale), expected, rtol=1e-4, atol=1e-4)


def test_the_paper_input_statistics_are_the_current_frames_mean_and_standard_deviation():
    """set_input_statistics for the ``paper`` architecture (Eq. 1): per marker and coil, the mean and standard
    deviation over the windows of their last frame (the current one), computed here by hand; the earlier frames,
    drawn at another scale, must not enter."""
    import keras

    from maghand.net.generalist import set_input_statistics
    from maghand.net.layers import Standardize

    rng = np.random.default_rng(8)
    windows = np.empty((50, 3, 7, 32))
    windows[:, :-1] = rng.normal(5e-3, 4e-3, (50, 2, 7, 32))  # the history: another mean and spread
    windows[:, -1] = rng.normal(1e-3, 1e-4, (50, 7, 32)) * np.linspace(0.5, 2.0, 7)[:, None]
    window = keras.Input((3, 7, 32))
    network = keras.Model(window, Standardize(7, name="standardize")(window))
    set_input_statistics(network, windows)
    last = windows[:, -1]
    mean = last.sum(axis=0) / 50
    std = np.sqrt(((last - mean) ** 2).sum(axis=0) / 50)  # the population standard deviation, V (about 1e-4)
    layer = network.get_layer("standardize")
    np.testing.assert_allclose(layer.mean.numpy(), mean, rtol=1e-5)
    np.testing.assert_allclose(layer.std.numpy(), std, rtol=1e-4)
    out = np.asarray(network(windows.astype("float32")))
    np.testing.assert_allclose(out[:, -1], (last - mean) / std, rtol=1e-3, atol=1e-3)


def test_target_scaling_maps_each_range_to_plus_minus_one_and_decodes_to_the_w_positive_quaternion():
    """Eq. 2 by hand: the range's low end encodes to -1, its high end to +1, for the palm position and each finger
    angle; the 6-D rotation is the matrix's first two columns (a quarter turn about z: x -> y, y -> -x); decoding
    gives the pose back with the quaternion in the w >= 0 hemisphere."""
    from maghand.net.generalist import TargetScaling

    scaling = TargetScaling(
        np.array([-0.2, -0.1, 0.0]), np.array([0.2, 0.3, 0.4]), np.full(25, -20.0), np.full(25, 90.0)
    )
    pose = np.zeros((3, 32))
    pose[0, :3], pose[0, 7:] = [-0.2, -0.1, 0.0], -20.0
    pose[1, :3], pose[1, 7:] = [0.2, 0.3, 0.4], 90.0
    pose[2, :3], pose[2, 7:] = [0.0, 0.1, 0.2], 35.0  # the middle of each range
    half = np.sqrt(0.5)
    pose[:, 3:7] = [0.0, 0.0, half, half]  # 90 degrees about z
    pose[1, 3:7] *= -1  # the same rotation from the other hemisphere (w < 0)
    target = scaling.encode(pose)
    np.testing.assert_allclose(target["palm"][:, :3], [[-1, -1, -1], [1, 1, 1], [0, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(target["fingers"], np.array([-1.0, 1.0, 0.0])[:, None].repeat(25, 1), atol=1e-6)
    np.testing.assert_allclose(target["palm"][:, 3:], np.tile([0, 1, 0, -1, 0, 0], (3, 1)), atol=1e-6)
    decoded = scaling.decode(target["palm"].astype(float), target["fingers"].astype(float))
    expected = pose.copy()
    expected[1, 3:7] *= -1
    np.testing.assert_allclose(decoded, expected, atol=1e-5)
    # 200 degrees about z: the half-angle quaternion (0, 0, sin 100, cos 100) has w < 0; decoded, the same turn
    # as (0, 0, -sin 100, -cos 100), whose w is +0.174
    turn = np.radians(100.0)
    pose[:, 3:7] = [0.0, 0.0, np.sin(turn), np.cos(turn)]
    target = scaling.encode(pose)
    decoded = scaling.decode(target["palm"].astype(float), target["fingers"].astype(float))
    np.testing.assert_allclose(decoded[:, 3:7], np.tile([0.0, 0.0, -np.sin(turn), -np.cos(turn)], (3, 1)), atol=1e-5)


def test_a_marker_of_constant_amplitude_gets_the_floor_spread_not_a_division_by_zero():
    """A marker whose RMS is the same in every window (here marker 0, a fixed pattern) has no log-RMS spread: its
    statistic is held at the floor, 1e-3, so its scale stays finite; the other markers keep their own spread."""
    import keras

    from maghand.net.generalist import set_input_statistics
    from maghand.net.layers import MarkerNormalize

    rng = np.random.default_rng(5)
    windows = 10.0 ** rng.uniform(-5, -3, (30, 2, 4, 1)) * rng.standard_normal((30, 2, 4, 32))
    windows[:, :, 0] = 1e-3 * np.sin(np.arange(32))  # the same 32 values in every window
    window = keras.Input((2, 4, 32))
    network = keras.Model(window, MarkerNormalize(4, name="marker_normalize")(window))
    set_input_statistics(network, windows)
    std = network.get_layer("marker_normalize").log_std.numpy()
    assert std[0] == pytest.approx(1e-3) and np.all(std[1:] > 0.1)
    _, scale = network(windows.astype("float32"))
    assert np.all(np.isfinite(np.asarray(scale)))


def test_target_ranges_follow_the_motion_on_each_axis_and_hold_every_generated_finger_angle():
    """for_motion: x and y from the motion's own ranges (distinct here), z from 0; the finger ranges are the joint
    limits, so every finger angle of a generated session encodes within [-1, 1]."""
    from maghand.net.generalist import TargetScaling

    motion = GeneralMotion(x_range=(-0.08, 0.12), y_range=(-0.03, 0.05))
    scaling = TargetScaling.for_motion(motion)
    np.testing.assert_array_equal(scaling.position_low[:2], [-0.08, -0.03])
    np.testing.assert_array_equal(scaling.position_high[:2], [0.12, 0.05])
    assert scaling.position_low[2] == 0.0 and scaling.position_high[2] > motion.z_range[1]
    # headroom above the motion's top, not so much that the height's resolution is spent on empty space
    assert scaling.position_high[2] - motion.z_range[1] <= 0.1
    pose = generate("general", 600, np.random.default_rng(2), HandModel(), 30.0)
    target = TargetScaling.for_motion().encode(pose)
    assert np.abs(target["fingers"]).max() <= 1 + 1e-6
    assert target["palm"].dtype == np.float32 and target["fingers"].dtype == np.float32  # the network's targets


def test_the_history_grows_a_row_per_epoch_through_a_temporary_name(tmp_path, monkeypatch):
    import pandas as pd

    from maghand.io import outputs
    from maghand.net.generalist import append_history_row

    path = tmp_path / "history_general.csv"
    seen = []
    commit = outputs._commit

    def watched(partial, target, verify):  # what is on disk at `path` just before each rename: the old file, whole
        seen.append(pd.read_csv(target) if target.exists() else None)
        commit(partial, target, verify)

    monkeypatch.setattr(outputs, "_commit", watched)
    append_history_row(path, {"epoch": 0, "val_loss": 0.5})
    append_history_row(path, {"epoch": 1, "val_loss": 0.25})
    history = pd.read_csv(path)
    assert history["epoch"].tolist() == [0, 1] and history["val_loss"].tolist() == [0.5, 0.25]
    assert seen[0] is None and seen[1]["epoch"].tolist() == [0]  # never empty, never half a row
    assert sorted(p.name for p in tmp_path.iterdir()) == ["history_general.csv"]  # no temporary left behind


def test_the_validation_score_is_the_headline_medians_computed_by_hand():
    """score(estimate, truth): the median palm distance (m), the median rotation angle between the palms (degrees,
    scipy) and the median finger angle error over every frame and joint (degrees), nothing else."""
    from maghand.net.generalist import score

    rng = np.random.default_rng(8)
    truth = np.zeros((50, 32))
    truth[:, :3] = rng.uniform(-0.1, 0.1, (50, 3))
    truth[:, 3:7] = Rotation.random(50, random_state=1).as_quat()
    truth[:, 7:] = rng.uniform(0, 60, (50, 25))
    estimate = truth.copy()
    estimate[:, :3] += rng.normal(0, 0.002, (50, 3))
    turn = Rotation.from_rotvec(rng.normal(0, 0.05, (50, 3)))
    estimate[:, 3:7] = (turn * Rotation.from_quat(truth[:, 3:7])).as_quat()
    estimate[:, 7:] += rng.normal(0, 3.0, (50, 25))
    out = score(estimate, truth)
    assert set(out) == {"palm_position_m", "palm_rotation_deg", "finger_angle_deg"}
    assert out["palm_position_m"] == pytest.approx(np.median(np.linalg.norm(estimate[:, :3] - truth[:, :3], axis=1)))
    assert out["palm_rotation_deg"] == pytest.approx(np.median(np.degrees(turn.magnitude())), rel=1e-6)
    assert out["finger_angle_deg"] == pytest.approx(np.median(np.abs(estimate[:, 7:] - truth[:, 7:])))


def test_decoding_orthonormalises_a_six_d_output_of_any_column_lengths():
    """The network's 6-D rotation is two columns of any lengths and not at right angles: decode takes the first's
    direction and the second's part at right angles to it (Gram-Schmidt), frame by frame, and gives the rotation of
    that frame whatever the lengths (as sixd_to_quaternion does in the graph)."""
    from maghand.net.generalist import TargetScaling

    scaling = TargetScaling.for_motion()
    rotations = Rotation.random(6, random_state=3)
    matrix = rotations.as_matrix()
    lengths = np.array([0.2, 1.0, 3.0, 7.5, 0.05, 1.7])[:, None]
    first = matrix[:, :, 0] * lengths
    second = matrix[:, :, 1] * lengths[::-1] + 0.4 * first  # longer or shorter, and leaning on the first
    palm = np.concatenate([np.zeros((6, 3)), first, second], axis=1)
    pose = scaling.decode(palm, np.zeros((6, 25)))
    expected = rotations.as_quat()
    expected = np.where(expected[:, 3:4] < 0, -expected, expected)
    np.testing.assert_allclose(pose[:, 3:7], expected, atol=1e-12)
