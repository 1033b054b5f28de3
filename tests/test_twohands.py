import numpy as np

from maghand.forward.physics import MarkerSet, Tracker
from maghand.sim.twohands import (
    MIN_SEPARATION_M,
    hand_simulators,
    min_hand_distance,
    simulate_two_hands,
    two_hand_poses,
)


def test_two_hands_never_interpenetrate():
    poses = two_hand_poses(3000, seed=1)
    assert min_hand_distance(poses).min() >= MIN_SEPARATION_M
    assert np.median(poses["right"][:, 0]) > 0.05 and np.median(poses["left"][:, 0]) < -0.05


def test_each_hands_channels_equal_that_hand_simulated_alone():
    poses = two_hand_poses(20, seed=2)
    sims = hand_simulators()
    alone = {side: sims[side].voltages(poses[side], noise=False) for side in sims}
    # one tracker with all 14 markers at once, independently of the per-hand simulators
    freqs = sims["right"].tracker.markers.frequencies_hz + sims["left"].tracker.markers.frequencies_hz
    tracker = Tracker(sims["right"].tracker.coils, sims["right"].tracker.excitation, MarkerSet(frequencies_hz=freqs))
    positions = np.concatenate([sims[s].marker_poses(poses[s])[0] for s in ("right", "left")], axis=1)
    axes = np.concatenate([sims[s].marker_poses(poses[s])[1] for s in ("right", "left")], axis=1)
    together = tracker.voltages(positions, axes)
    np.testing.assert_allclose(together[:, :7], alone["right"], rtol=1e-12)
    np.testing.assert_allclose(together[:, 7:], alone["left"], rtol=1e-12)


def test_two_hand_session_scored_per_hand():
    combined, recs = simulate_two_hands(60, seed=3)
    assert combined.shape == (60, 14, 32)
    assert recs["left"].attrs["hand"] == "left" and recs["right"].n_markers == 7
    np.testing.assert_array_equal(combined[:, 7:], recs["left"].voltages)
    assert (
        len(set(recs["right"].attrs["marker_frequencies_hz"]) & set(recs["left"].attrs["marker_frequencies_hz"])) == 0
    )


def test_the_adapter_gives_each_hand_the_pose_from_its_own_channels(derived_runs):
    """Two different motions on channels 0-6 and 7-13, two different runs: each hand's records equal its own run
    on its own channels offline (a swap or a shared channel block would give the other motion's poses)."""

    from maghand.io import protocol
    from maghand.io.recording import history_windows
    from maghand.live.estimate import LiveEstimator
    from maghand.net.runtimes import open_runtime
    from maghand.sim.simulator import Simulator

    root = derived_runs
    sim = Simulator()
    right, left = sim.session("paper", 12, seed=31), sim.session("free", 12, seed=32)
    both = np.concatenate([right.voltages, left.voltages], axis=1)  # (N, 14, 32)
    live = LiveEstimator({"right": root / "paper", "left": root / "general"}, runtime="litert", estimator="net")
    got = {"right": [], "left": []}
    for k, v in enumerate(both):
        records, _, _ = live.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 14, voltages=v), k / 30)
        for r in records:
            got[r["hand"]].append(r["palm_position"] + r["finger_angles"])
    for hand, run, rec in (("right", "paper", right), ("left", "general", left)):
        offline = open_runtime(root / run, "litert").serve(history_windows(rec.voltages, 5))
        expected = np.concatenate([offline["palm_position"], offline["finger_angles"]], axis=1)
        np.testing.assert_allclose(np.array(got[hand]), expected, atol=2e-3)
