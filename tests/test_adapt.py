"""Adaptation from a unit's own recordings: refined-fit labels (maghand.live.labels), the mix of recorded windows
into the simulated stream, and ``train.py --config configs/adapt.yaml --recording`` end to end (quick)."""

import json
import subprocess

import numpy as np
import pytest

from maghand.config import load_config
from maghand.io.recording import Recording, save
from tests.conftest import COMMITTED, ROOT, reproduce_command

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

GENERAL = COMMITTED / "general"
GAP = 110  # the frame of unit_recording before which three frames were lost


@pytest.fixture(scope="module")
def unit_recording(tmp_path_factory):
    """A unit (coils +-3 %, markers +-10 %) recorded for 220 frames of free motion, its pose dropped, with a gap."""
    from maghand.sim.units import unit_session

    _, rec = unit_session(11, 220, seed=12, background_sigmas=0.0)
    sequence = np.arange(rec.n_frames)
    sequence[GAP:] += 3  # three frames lost on the link before frame GAP
    path = tmp_path_factory.mktemp("adapt") / "unit.h5"
    save(
        Recording(
            rec.time,
            rec.voltages,
            np.full_like(rec.pose, np.nan),
            np.zeros(rec.n_frames, bool),
            rec.pose_true,
            rec.attrs,
            {"sequence": sequence},
        ),
        path,
    )
    return path


def test_labels_are_refined_poses_of_well_explained_frames_with_unbroken_history(unit_recording):
    from maghand.io.recording import load
    from maghand.live.labels import labelled_windows

    rec = load(unit_recording)
    windows, poses, info = labelled_windows(rec, GENERAL, max_residual=3.0, history=5, residual_quantile=0.7)
    assert windows.shape[1:] == (6, 7, 32) and len(windows) == len(poses) == info["windows"] > 100
    assert info["residual_limit"] >= 3.0
    # each window is six consecutive recorded frames; none reaches back across the gap before frame GAP
    newest = np.array([np.flatnonzero(np.all(rec.voltages == w[-1], axis=(1, 2)))[0] for w in windows])
    for w, k in zip(windows, newest):
        np.testing.assert_array_equal(w, rec.voltages[k - 5 : k + 1])
    assert not np.any((newest >= GAP) & (newest < GAP + 5)) and newest.min() >= 5
    # the labels are close to the truth (what makes them worth learning from), not copies of it
    palm = np.linalg.norm(poses[:, :3] - rec.pose_true[newest, :3], axis=1)
    assert 0 < np.median(palm) < 0.01


def test_the_stream_carries_the_recorded_share_of_every_batch_reproducibly():
    pytest.importorskip("tensorflow")
    from maghand.net.generalist import TargetScaling, clip_simulator, window_dataset

    config = load_config(ROOT / "configs" / "adapt.yaml")
    config["stream"].update(clips_per_batch=2, windows_per_clip=8, parallel_calls=1, prefetch=0)
    source = clip_simulator(config)
    scaling = TargetScaling.for_motion(source.motion, source.simulator.hand)
    marked = np.full((10, 6, 7, 32), 0.123, dtype=np.float32)
    poses = np.tile(np.r_[0.0, 0.0, 0.12, 0.0, 0.0, 0.0, 1.0, np.zeros(25)], (10, 1))

    def first_batch():
        data = window_dataset(source, scaling, config, 0, 1, recorded=(marked, poses))
        x, _ = next(iter(data))
        return x.numpy()

    x = first_batch()
    recorded = np.all(x == np.float32(0.123), axis=(1, 2, 3))
    assert recorded.tolist() == [False] * 8 + [True] * 8  # training.recorded_fraction 0.5 of 16, at the end
    np.testing.assert_array_equal(first_batch(), x)  # the batch's seed draws the same recorded windows


@pytest.mark.slow
def test_train_adapts_the_generalist_to_a_recording(unit_recording, tmp_path):
    config = tmp_path / "adapt.yaml"  # configs/adapt.yaml, its initial run the tests' copy of models/general
    config.write_text(f"base: adapt\ntraining:\n  initial_run: {GENERAL}\n")
    adapt = ("--config", str(config), "--recording", str(unit_recording), "--run", "adapted", "--export", "weights")
    command = reproduce_command("train.py", tmp_path, "--quick", "--epochs", "1", *adapt, "--progress", "0")
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stderr[-3000:]
    meta = json.loads((tmp_path / "models" / "adapted" / "metadata.json").read_text())
    adapted = meta["training_data"]["adapted_on"]
    assert adapted[0]["path"] == str(unit_recording) and adapted[0]["windows"] > 100
    assert len(adapted[0]["fingerprint"]) == 64
    refused = subprocess.run(
        reproduce_command(
            "train.py",
            tmp_path,
            "--quick",
            "--config",
            "configs/general.yaml",
            "--recording",
            str(unit_recording),
            "--run",
            "x",
        ),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert refused.returncode == 2 and "recorded_fraction" in refused.stderr
