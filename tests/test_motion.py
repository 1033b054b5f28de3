import numpy as np
import pytest

from maghand.forward.hand import HandModel
from maghand.sim.motion import FLOOR_M, generate


@pytest.mark.parametrize("protocol", ["paper", "free", "calibration"])
def test_motion_smooth_within_limits_above_floor_and_seeded(protocol):
    hand = HandModel()
    pose = generate(protocol, 1500, np.random.default_rng(7), hand)
    assert pose.shape == (1500, 32)
    lo, hi = hand.joint_limits_deg.T
    assert np.all(pose[:, 7:] >= lo - 1e-9) and np.all(pose[:, 7:] <= hi + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(pose[:, 3:7], axis=1), 1.0)
    assert np.all(pose[:, 6] >= 0)
    # 30 Hz: no joint moves more than 25 degrees, the palm no more than 10 mm, per frame
    assert np.abs(np.diff(pose[:, 7:], axis=0)).max() < 25.0
    assert np.linalg.norm(np.diff(pose[:, :3], axis=0), axis=1).max() < 0.010
    kin = hand.forward(pose)
    assert kin["joints"][..., 2].min() >= FLOOR_M - 1e-3
    np.testing.assert_array_equal(pose, generate(protocol, 1500, np.random.default_rng(7), hand))
    assert not np.allclose(pose, generate(protocol, 1500, np.random.default_rng(8), hand))


def test_paper_motion_palm_still_fingers_open_and_close():
    pose = generate("paper", 3000, np.random.default_rng(0), HandModel())
    assert pose[:, :3].std(axis=0).max() < 0.006
    assert np.all(pose[:, 1] < 0)  # the hand comes in from the -y edge
    middle_mcp = pose[:, 7 + 10]
    assert middle_mcp.max() - middle_mcp.min() > 50
    crossings = np.sum(np.diff(np.sign(middle_mcp - middle_mcp.mean())) != 0)
    assert 20 < crossings < 200  # 100 s of cycles of 1.2-4 s


def test_free_motion_covers_volume():
    pose = generate("free", 4000, np.random.default_rng(0), HandModel())
    assert np.ptp(pose[:, 0]) > 0.06 and np.ptp(pose[:, 2]) > 0.03
    with pytest.raises(ValueError, match="protocol"):
        generate("dance", 10, np.random.default_rng(0), HandModel())


def test_the_calibration_protocol_tilts_the_palm_further_lower_and_wider_than_the_free_one():
    """What a guided calibration asks for (maghand.classical.coverage.PALM_MOTION): the palm's roll and pitch about
    twice the free protocol's, its mean height lower, its sweep over the array wider."""
    from scipy.spatial.transform import Rotation

    hand = HandModel()
    free, calibration = (generate(p, 4000, np.random.default_rng(0), hand) for p in ("free", "calibration"))

    def tilt_deg(pose):  # roll and pitch RMS
        return np.sqrt(np.mean(Rotation.from_quat(pose[:, 3:7]).as_euler("xyz", degrees=True)[:, :2] ** 2, axis=0))

    assert np.all(tilt_deg(calibration) > 1.6 * tilt_deg(free))
    assert np.median(calibration[:, 2]) < np.median(free[:, 2]) - 0.005
    assert np.all(np.ptp(calibration[:, :2], axis=0) > 1.3 * np.ptp(free[:, :2], axis=0))


def test_smooth_noise_has_unit_variance_and_short_sessions_are_not_blown_up():
    from maghand.sim.motion import smooth_noise

    long = smooth_noise(np.random.default_rng(0), 200_000, 2, 20.0)
    assert abs(long.std() - 1) < 0.05
    short = np.concatenate([smooth_noise(np.random.default_rng(k), 10, 1, 45.0) for k in range(400)])
    assert 0.7 < short.std() < 1.3  # each 10-frame stretch varies little, but the level is the process's
    hand = HandModel()
    pose = generate("paper", 20, np.random.default_rng(8), hand)
    assert np.abs(pose[:, 0]).max() < 0.02 and np.abs(pose[:, 2] - 0.12).max() < 0.03
