"""Two-hand live recordings in the commands that read an estimate: ``--hand`` picks the hand's 32 values of
``extras/estimate`` and its ``estimate_valid`` column (maghand.io.recording.hand_index); the first by default.
Expected values are the blocks as built here."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from maghand.io.recording import Recording, RecordingError, hand_index, save
from maghand.forward.hand import HandModel
from tests.test_exports import TRACKER_ATTRS, random_poses

N = 40


def two_hand_recording(hands=("right", "left")) -> tuple[Recording, np.ndarray, np.ndarray]:
    right = random_poses(N, HandModel("right"), 1)
    left = random_poses(N, HandModel("left"), 2)
    flags = np.ones((N, 2))
    flags[3, 0] = 0.0  # the first hand lost frame 3, the second frames 7 and 8
    flags[7:9, 1] = 0.0
    device = 10.0 + np.arange(N) / 60.0
    attrs = {**TRACKER_ATTRS, "marker_frequencies_hz": [1.0] * 14, "hand": hands[0], "hands": list(hands)}
    rec = Recording(
        device - 10.0 + np.arange(N) * 1e-6,
        np.full((N, 14, 32), 1e-3, np.float32),
        np.full((N, 32), np.nan),
        np.zeros(N, bool),
        attrs={**attrs, "source": "maghand.live.adapter"},
        extras={
            "estimate": np.hstack([right, left]),
            "estimate_valid": flags,
            "device_time_s": device,
            "sequence": np.arange(N, dtype=float),
        },
    )
    return rec, np.stack([right, left]), flags > 0


def test_hand_index_of_one_and_of_two_hands():
    rec, _, _ = two_hand_recording()
    assert [hand_index(rec, h) for h in (None, "right", "left")] == [0, 0, 1]
    one = Recording(rec.time, rec.voltages[:, :7], rec.pose, rec.valid, attrs={"hand": "right"})
    assert hand_index(one, "left") == 0  # one hand: its only block (export's --hand then sets the skeleton's side)


def test_a_side_the_recording_lacks_or_holds_twice_is_refused():
    rec, _, _ = two_hand_recording(("right", "right"))
    with pytest.raises(RecordingError, match="no left hand"):
        hand_index(rec, "left", "two.h5")
    with pytest.raises(RecordingError, match="two right hands"):
        hand_index(rec, "right", "two.h5")


def test_the_recorded_estimate_of_a_side_the_recording_lacks_is_refused_naming_the_file():
    from maghand.live.scoring import recorded_estimate

    rec, _, _ = two_hand_recording(("right", "right"))
    with pytest.raises(RecordingError, match=r"^session\.h5: field 'hands': its hands are right, right; no left"):
        recorded_estimate(rec, "left", "session.h5")


@pytest.mark.parametrize("hand, k", [(None, 0), ("right", 0), ("left", 1)])
def test_poses_and_estimates_of_the_chosen_hand(hand, k):
    from maghand.exports import poses_of
    from maghand.live.scoring import recorded_estimate

    rec, blocks, flags = two_hand_recording()
    poses, valid, source = poses_of(rec, None, "two.h5", hand=hand)
    assert source == "estimate"
    np.testing.assert_array_equal(poses, blocks[k])
    np.testing.assert_array_equal(valid, flags[:, k])
    pose, estimate_valid = recorded_estimate(rec, hand)
    np.testing.assert_array_equal(pose, blocks[k])
    np.testing.assert_array_equal(estimate_valid, flags[:, k])


@pytest.mark.parametrize("hand", ["right", "left"])
def test_export_csv_of_each_hand(tmp_path, hand):
    from maghand.cli.export import main

    rec, blocks, flags = two_hand_recording()
    save(rec, tmp_path / "two.h5")
    assert main([str(tmp_path / "two.h5"), "--csv", str(tmp_path / "x.csv"), "--hand", hand]) == 0
    table = pd.read_csv(tmp_path / "x.csv")
    k = ("right", "left").index(hand)
    values = table.iloc[:, -32:].to_numpy()  # the pose's 32 columns come last (after time and valid)
    good = flags[:, k]
    np.testing.assert_allclose(values[good], blocks[k][good], rtol=1e-8, atol=1e-9)
    assert np.isnan(values[~good]).all()


def test_plot_of_the_second_hand_and_of_a_missing_one(tmp_path, capsys):
    from maghand.cli.plot import main

    rec, _, _ = two_hand_recording()
    save(rec, tmp_path / "two.h5")
    assert main([str(tmp_path / "two.h5"), "--out", str(tmp_path / "left.png"), "--hand", "left"]) == 0
    assert (tmp_path / "left.png").stat().st_size > 0
    one = Recording(rec.time, rec.voltages, rec.pose, rec.valid, attrs={**rec.attrs, "hands": ["right", "right"]})
    one.extras.update(rec.extras)
    save(one, tmp_path / "same.h5")
    assert main([str(tmp_path / "same.h5"), "--out", str(tmp_path / "no.png"), "--hand", "left"]) == 2
    assert "no left hand" in capsys.readouterr().err
    assert not (tmp_path / "no.png").exists()


def test_the_view_replays_the_chosen_hand_and_its_side():
    from maghand.cli.view import Replay
    from maghand.exports import poses_of

    rec, blocks, _ = two_hand_recording()
    poses, valid, _ = poses_of(rec, None, "two.h5", hand="left")
    record = Replay(rec, poses, valid, 1.0, "two.h5", "left").record(0)
    assert record["hand"] == "left" and record["finger_angles"] == blocks[1][0, 7:].tolist()
