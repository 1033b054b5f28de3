"""The fixed-lag smoother (maghand.live.lag): one implementation for the adapter and the offline estimate."""

import numpy as np
import pytest

from maghand.live.lag import FixedLag, record_pose, smooth_trajectory


def record(k, value, valid=True, gap=0, hand="right"):
    return {
        "seq": k,
        "hand": hand,
        "valid": valid,
        "gap_before": gap,
        "palm_position": [value, 0.0, 0.1],
        "palm_quaternion": [0.0, 0.0, 0.0, 1.0],
        "finger_angles": [10.0 * value] * 25,
    }


def stream(lag, records, states=None):
    """What the adapter emits for one hand's records (with their filter states, if any): every frame as it
    leaves, then the tail."""
    smoother = FixedLag(lag)
    states = states or [None] * len(records)
    frames = [f for r, s in zip(records, states) for f in smoother.push([r], [s])] + smoother.flush()
    assert all(len(f) == 1 for f in frames)
    return [f[0] for f in frames]


def independent(values, valid, gaps, lag):
    """The smoothed palm x of every frame by numpy's polyfit over the frames of its run within ``lag`` of it (a
    quadratic from 4 frames, a line through 3, the value itself below that); None where a frame is not valid."""
    starts = [k == 0 or not valid[k - 1] or gaps[k] != 0 for k in range(len(values))]
    out = []
    for k, v in enumerate(values):
        if not valid[k]:
            out.append(None)
            continue
        lo = k
        while lo > k - lag and not starts[lo] and valid[lo - 1]:
            lo -= 1
        hi = k
        while hi < k + lag and hi + 1 < len(values) and valid[hi + 1] and gaps[hi + 1] == 0:
            hi += 1
        x = np.arange(lo, hi + 1)
        if len(x) < 3:
            out.append(v)
            continue
        fit = np.polyfit(x, values[lo : hi + 1], 2 if len(x) >= 4 else 1)
        out.append(float(np.polyval(fit, k)))
    return out


@pytest.mark.parametrize("lag", [1, 2, 3])
def test_streamed_poses_equal_an_independent_batch_fit_with_gaps_and_edges(lag):
    rng = np.random.default_rng(lag)
    n = 40
    values = 0.001 * np.arange(n) + rng.normal(0, 1e-4, n)
    valid = np.ones(n, bool)
    valid[[12, 25, 26]] = False
    gaps = np.zeros(n, int)
    gaps[[18, 33]] = [2, 9]  # one gap the window bridges, one that restarts it
    out = stream(lag, [record(k, float(values[k]), bool(valid[k]), int(gaps[k])) for k in range(n)])
    assert [r["seq"] for r in out] == list(range(n))  # every frame once, in order
    expected = independent(values, valid, gaps, lag)
    for r, want in zip(out, expected):
        if want is None:
            assert r["lag_frames"] == 0 and r["palm_position"][0] == pytest.approx(values[r["seq"]])
        else:
            assert r["palm_position"][0] == pytest.approx(want, abs=2e-6), r["seq"]  # the records' 1 um rounding
            assert r["finger_angles"][0] == pytest.approx(10 * want, abs=2e-3)
    # the session's edges and the frames next to an invalid one or a gap are smoothed too (cut windows; at lag 1
    # the frames at an edge have one neighbour only, and a line through two poses is the pose)
    smoothed = {r["seq"] for r in out if r["lag_frames"] == lag}
    assert ({0, 11, 13, 17, 18, n - 1} if lag > 1 else {1, 10, 14, 16, 19, n - 2}) <= smoothed
    assert {12, 25, 26} & smoothed == set()


@pytest.mark.parametrize("lag", [1, 2, 3])
@pytest.mark.parametrize(
    "valid",
    [np.arange(20) >= 5, np.arange(20) < 15, np.arange(20) == 9, np.arange(20) < 1],
    ids=["first frames invalid", "last frames invalid", "a single valid frame", "only the first frame valid"],
)
def test_session_edges_leave_every_frame_once_and_smooth_only_valid_runs(lag, valid):
    """Invalid frames at the start or the end, or one valid frame alone: every frame leaves once and in order, an
    invalid one as it came (lag_frames 0), a valid one as the independent fit over its run says (a lone frame:
    itself)."""
    values = 0.002 * np.arange(20) + np.random.default_rng(lag).normal(0, 1e-4, 20)
    out = stream(lag, [record(k, float(values[k]), bool(valid[k])) for k in range(20)])
    assert [r["seq"] for r in out] == list(range(20))
    expected = independent(values, valid, np.zeros(20, int), lag)
    for r, want in zip(out, expected):
        assert r["valid"] is bool(valid[r["seq"]])
        if want is None:
            assert r["lag_frames"] == 0 and r["palm_position"][0] == pytest.approx(values[r["seq"]])
        else:
            assert r["palm_position"][0] == pytest.approx(want, abs=2e-6), r["seq"]


def test_lag_1_smooths():
    rng = np.random.default_rng(1)
    truth = 0.001 * np.arange(60)
    noisy = truth + rng.normal(0, 1e-4, 60)
    out = stream(1, [record(k, float(noisy[k])) for k in range(60)])
    assert [r["lag_frames"] for r in out] == [0] + [1] * 58 + [0]  # the ends have one neighbour
    smooth = np.array([r["palm_position"][0] for r in out])
    np.testing.assert_allclose(smooth[1:-1], (noisy[:-2] + noisy[1:-1] + noisy[2:]) / 3, atol=1e-6)
    assert np.abs(smooth - truth).mean() < 0.75 * np.abs(noisy - truth).mean()


def test_a_record_leaves_lag_frames_late_or_when_its_run_ends():
    smoother = FixedLag(2)
    assert smoother.push([record(0, 0.0)]) == []
    assert smoother.push([record(1, 0.1)]) == []
    assert [f[0]["seq"] for f in smoother.push([record(2, 0.2)])] == [0]
    assert [f[0]["seq"] for f in smoother.push([record(3, 0.3)])] == [1]
    left = smoother.push([record(4, 0.4, valid=False)])  # the run ends: what waited leaves, then the frame itself
    assert [f[0]["seq"] for f in left] == [2, 3, 4]
    assert smoother.flush() == []
    assert [r["lag_frames"] for f in FixedLag(0).push([record(0, 0.0)]) for r in f] == [0]
    with pytest.raises(ValueError, match="lag"):
        FixedLag(-1)


def test_two_hands_leave_as_whole_frames_even_when_one_hands_run_ends():
    smoother = FixedLag(2)
    frames = []
    for k in range(12):
        frames += smoother.push([record(k, 0.01 * k), record(k, 0.02 * k, valid=k != 5, hand="left")])
    frames += smoother.flush()
    assert [[r["seq"] for r in f] for f in frames] == [[k, k] for k in range(12)]
    assert [[r["hand"] for r in f] for f in frames] == [["right", "left"]] * 12


def test_quaternions_are_smoothed_on_one_hemisphere_and_stay_unit():
    angles = np.linspace(0, 0.5, 9)
    quats = np.column_stack([np.zeros(9), np.zeros(9), np.sin(angles / 2), np.cos(angles / 2)])
    quats[1::2] *= -1  # the same rotations, every other one written as -q
    poses = np.zeros((9, 32))
    poses[:, 3:7] = quats
    out = smooth_trajectory(poses, 3)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:7], axis=1), 1.0)
    np.testing.assert_allclose(np.abs(out[:, 3:7]), np.abs(quats), atol=2e-3)
    assert np.all(out[:, 6] >= 0)


def test_record_pose_reads_missing_values_as_nan():
    r = {**record(0, 0.0), "palm_position": None}
    assert np.isnan(record_pose(r)[:3]).all() and record_pose(r)[6] == 1.0
    for field, where in (("palm_quaternion", slice(3, 7)), ("finger_angles", slice(7, 32))):
        pose = record_pose({**record(0, 0.2), field: None})
        assert pose.shape == (32,) and np.isnan(pose[where]).all()
        assert np.isfinite(np.delete(pose, np.arange(32)[where])).all()


def test_a_lagged_record_is_the_smoothed_pose_at_the_live_records_precision():
    """A turning palm (its quaternion not the identity): each lagged record's position and quaternion are the
    smoothed trajectory's to 6 decimals (1 um; 1e-6) and its angles to 3 (a thousandth of a degree), as the live
    records are written (docs/live-output.md)."""
    rng = np.random.default_rng(6)
    angles = np.linspace(0.0, 0.6, 12) + rng.normal(0, 0.01, 12)
    records = []
    for k, a in enumerate(angles):
        r = record(k, 0.0123456789 * k + rng.normal(0, 1e-4))
        r["palm_quaternion"] = [0.0, float(np.sin(a / 2)), 0.0, float(np.cos(a / 2))]
        r["finger_angles"] = [float(v) for v in 20.0 + 1.23456789 * k + rng.normal(0, 0.1, 25)]
        records.append(r)
    out = stream(2, records)
    smooth = smooth_trajectory(np.array([record_pose(r) for r in records]), 2)
    for k in range(2, 10):  # full windows
        assert out[k]["lag_frames"] == 2
        assert out[k]["palm_position"] == [round(float(v), 6) for v in smooth[k, :3]]
        assert out[k]["palm_quaternion"] == [round(float(v), 6) for v in smooth[k, 3:7]]
        assert out[k]["finger_angles"] == [round(float(v), 3) for v in smooth[k, 7:]]


def test_the_offline_estimate_gives_the_adapters_lagged_poses_with_gaps_and_invalid_frames(derived_runs):
    """``maghand estimate --lag N`` (estimate_recording) and the adapter's loop (estimate_frame, then FixedLag) on
    the same frames, a lost stretch and frames without a hand among them: the same poses, lags 1 to 3."""
    from maghand.live.estimate import LiveEstimator
    from maghand.live.offline import estimate_recording
    from maghand.sim.simulator import Simulator

    n = 24
    rec = Simulator().session("free", n, seed=4)
    rec.voltages[[7, 8]] = 0.0  # no hand over the array: invalid records
    sequence = np.arange(n) + np.where(np.arange(n) >= 15, 3, 0)  # 3 frames lost before frame 15
    rec.extras["sequence"] = sequence
    run = {"right": derived_runs / "general"}
    live = LiveEstimator(run, runtime="litert", hand_scale=1.0)
    records, states = [], []
    for k in range(n):
        records.append(
            live.estimate_frame(int(sequence[k]), int(rec.time[k] * 1e6), rec.voltages[k].astype(float), 0.0)[0][0]
        )
        states.append(live.filter_states()[0])  # the session's lag stage gets them beside the records
    assert not records[7]["valid"] and records[15]["gap_before"] == 3
    assert states[0] is not None and states[7] is None  # the filter tracks; no fit without a hand
    for lag in (1, 2, 3):
        streamed = stream(lag, records, states)
        offline = estimate_recording(rec, LiveEstimator(run, runtime="litert", hand_scale=1.0), lag)
        poses = np.array([record_pose(r) for r in streamed])
        good = offline["valid"]
        np.testing.assert_allclose(offline["pose"][good, :7], poses[good, :7], atol=2e-6)  # the records' rounding
        np.testing.assert_allclose(offline["pose"][good, 7:], poses[good, 7:], atol=2e-3)
        assert [r["valid"] for r in streamed] == list(good)
        assert sum(r["lag_frames"] > 0 for r in streamed) >= n - 8


def filtered_track(n, seed, restart_at=()):
    """A synthetic tracking-filter run (maghand.classical.filter): poses moving at a constant rate, measured with
    noise; the track restarts at ``restart_at``. Its filter states and a record per frame."""
    from maghand.classical import filter as track
    from maghand.pose import N_PARAMS

    rng = np.random.default_rng(seed)
    base = np.r_[0.02, -0.03, 0.1, 0.0, 0.0, 0.0, 1.0, np.full(25, 20.0)]
    data = np.eye(N_PARAMS) * 1e6
    noise = track.process_noise(np.full(N_PARAMS, 1e-8))
    states, records = [], []
    for k in range(n):
        pose = base.copy()
        pose[:3] += 1e-3 * k + rng.normal(0, 1e-3, 3)
        pose[7:] += 0.5 * k + rng.normal(0, 1.0, 25)
        if not states or k in restart_at:
            states.append((track.initial_state(pose, data, np.full(N_PARAMS, 1e-2)), None))
        else:
            prediction = track.predict(states[-1][0], noise)
            information = track.symmetric_inverse(prediction.covariance[:N_PARAMS, :N_PARAMS])
            states.append((track.update(prediction, information, pose, data + information), prediction))
        rec = record(k, 0.0)
        rec.update(palm_position=list(pose[:3]), palm_quaternion=list(pose[3:7]), finger_angles=list(pose[7:]))
        records.append(rec)
    return states, records


def test_with_the_filters_states_each_hand_gets_the_filters_rts_smoother_in_its_own_runs():
    """Two hands with tracking-filter states: each hand's poses are maghand.classical.filter.smooth of its own
    run (the right hand's invalid frame ends its run, the left's restart ends its smoothing); without the
    states the same records are smoothed by Savitzky-Golay."""
    from maghand.classical import filter as track

    lag, n = 3, 14
    right, right_records = filtered_track(n, 1)
    left, left_records = filtered_track(n, 2, restart_at=(9,))
    right_records[6]["valid"] = False
    smoother = FixedLag(lag)
    frames = [f for k in range(n) for f in smoother.push([right_records[k], left_records[k]], [right[k], left[k]])]
    frames += smoother.flush()
    assert len(frames) == n and all(len(f) == 2 for f in frames)
    got = np.array([[record_pose(r) for r in f] for f in frames])
    runs = {0: [range(0, 6), range(7, n)], 1: [range(0, n)]}
    for slot, states in ((0, right), (1, left)):
        expected = np.full((n, 32), np.nan)
        for run in runs[slot]:
            expected[run] = track.smooth([states[k][0] for k in run], [states[k][1] for k in run], lag)
        ok = np.arange(n) != (6 if slot == 0 else -1)
        np.testing.assert_allclose(got[ok, slot, :7], expected[ok, :7], atol=2e-6)  # the records' rounding
        np.testing.assert_allclose(got[ok, slot, 7:], expected[ok, 7:], atol=2e-3)
    own = [k for k in range(n) if frames[k][1]["lag_frames"] == 0]
    assert own == [8, n - 1]  # the left track restarted after frame 8; the last frame has no later one
    assert [k for k in range(n) if frames[k][0]["lag_frames"] == 0] == [5, 6, n - 1]
    plain = stream(lag, right_records[:6])
    sg = smooth_trajectory(np.array([record_pose(r) for r in right_records[:6]]), lag)
    np.testing.assert_allclose([record_pose(r)[:3] for r in plain], sg[:, :3], atol=2e-6)
    assert not np.allclose(sg[:6, :3], got[:6, 0, :3], atol=1e-5)


def test_estimate_lag_is_refine_sessions_filter_smoother_and_the_network_alone_stays_savitzky_golay(
    tmp_path, derived_runs
):
    """``maghand estimate --lag 3`` with the refined filter: refine_session(lag=3)'s ``pose`` (an independent
    path: the whole session's RTS over the network's poses); lag 0: its ``live_pose``; ``--estimator net --lag
    3``: Savitzky-Golay over the network's poses."""
    from maghand.classical.refined import refine_session
    from maghand.cli.estimate import main
    from maghand.io import recording
    from maghand.live.estimate import LiveEstimator
    from maghand.sim.simulator import Simulator

    rec = Simulator().session("free", 20, seed=5)
    path = tmp_path / "s.h5"
    recording.save(rec, path)
    known = ["--model", str(derived_runs / "general"), "--hand", "right", "--hand-scale", "1.0"]
    known += ["--runtime", "litert", "--workers", "1"]
    out = {}
    net = ["--estimator", "net"]
    for name, options in {"0": [], "3": ["--lag", "3"], "net0": net, "net3": [*net, "--lag", "3"]}.items():
        assert main(["--recording", str(path), "--out", str(tmp_path / f"{name}.h5"), *known, *options]) == 0
        out[name] = recording.load(tmp_path / f"{name}.h5")
    assert all(o.valid.all() for o in out.values())
    network = out["net0"].extras["estimate"]
    live = LiveEstimator({"right": derived_runs / "general"}, runtime="litert", hand_scale=1.0)
    independent = refine_session(live.hands[0].refined, rec.voltages, network, lag=3)
    np.testing.assert_allclose(out["0"].extras["estimate"], independent["live_pose"], atol=1e-9)
    np.testing.assert_allclose(out["3"].extras["estimate"][:, :7], independent["pose"][:, :7], atol=2e-6)
    np.testing.assert_allclose(out["3"].extras["estimate"][:, 7:], independent["pose"][:, 7:], atol=2e-3)
    savitzky_golay = smooth_trajectory(out["0"].extras["estimate"], 3)
    assert not np.allclose(out["3"].extras["estimate"][:, :3], savitzky_golay[:, :3], atol=1e-5)
    np.testing.assert_allclose(out["net3"].extras["estimate"][:, :3], smooth_trajectory(network, 3)[:, :3], atol=2e-6)
    assert not np.allclose(out["net3"].extras["estimate"], network, atol=1e-5)


def test_lag_0_passes_every_record_through_at_once_and_a_negative_lag_is_refused():
    smoother = FixedLag(0)
    records = [record(0, 0.5), record(1, 0.7, valid=False), record(2, 0.9, gap=3)]
    out = [smoother.push([r]) for r in records]
    assert out == [[[{**r, "lag_frames": 0}]] for r in records]  # each frame leaves with its own pose
    assert smoother.flush() == []
    with pytest.raises(ValueError, match="lag must be 0 or more frames, got -1"):
        FixedLag(-1)
