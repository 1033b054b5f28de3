"""The adapter's fixed-lag smoother (maghand.live.lag)."""

import numpy as np

from maghand.live.lag import FixedLag


def test_the_adapters_fixed_lag_delays_smooths_and_loses_nothing():
    def record(k, value, valid=True, gap=0):
        return {
            "seq": k,
            "hand": "right",
            "valid": valid,
            "gap_before": gap,
            "palm_position": [value, 0.0, 0.1],
            "palm_quaternion": [0.0, 0.0, 0.0, 1.0],
            "finger_angles": [10.0 * value] * 25,
        }

    rng = np.random.default_rng(9)
    truth = 0.001 * np.arange(40)
    noisy = truth + rng.normal(0, 1e-4, 40)
    lag = FixedLag(3)
    out = []
    for k in range(40):
        out += lag.push([record(k, float(noisy[k]), valid=k != 20, gap=6 if k == 30 else 0)])
    out += lag.flush()
    assert [r["seq"] for r in out] == list(range(40))  # every frame once, in order
    smoothed = [r for r in out if r["lag_frames"] == 3]
    assert smoothed and all(abs(r["seq"] - 20) > 3 for r in smoothed)  # the invalid frame's window stays raw
    assert all(r["seq"] not in range(27, 30) for r in smoothed)  # the restart drains what waited
    error_raw = np.abs(noisy[[r["seq"] for r in smoothed]] - truth[[r["seq"] for r in smoothed]]).mean()
    error_smooth = np.mean([abs(r["palm_position"][0] - truth[r["seq"]]) for r in smoothed])
    assert error_smooth < error_raw
    assert [r["lag_frames"] for r in FixedLag(0).push([record(0, 0.0)])] == [0]


def test_a_bridged_gap_keeps_the_windows_across_it_unsmoothed():
    """A gap the window bridges (2 lost frames, below --max-fill) does not restart it, but no window that spans
    it is smoothed: the poses on either side are not consecutive frames."""

    def record(k, gap=0):
        return {
            "seq": k,
            "hand": "right",
            "valid": True,
            "gap_before": gap,
            "palm_position": [0.001 * k, 0.0, 0.1],
            "palm_quaternion": [0.0, 0.0, 0.0, 1.0],
            "finger_angles": [float(k)] * 25,
        }

    lag = FixedLag(2, max_fill=5)
    out = []
    for k in range(20):
        out += lag.push([record(k, gap=2 if k == 10 else 0)])
    out += lag.flush()
    assert [r["seq"] for r in out] == list(range(20))
    raw = {r["seq"] for r in out if r["lag_frames"] == 0}
    assert {8, 9, 10, 11} <= raw  # their windows hold frame 10, which follows the gap
    assert {5, 6, 7, 12, 13, 14} & raw == set()  # windows on one side of it are smoothed
