"""maghand.live.summary's lines at a session's edges, against values worked out here: the percentiles of the
latency (numpy's linear p50 and p99, non-finite values left out), a latency or residual of exactly zero kept, the
residual's median (not its mean), the rate of poses all stamped at one device time (no rate, no division by
zero), and every counter the status line names under its own name."""

from __future__ import annotations

import numpy as np

from maghand.live.summary import PoseTally, files_line, live_counts, percent, quantiles_line, rate_line, status_line


def test_the_latency_line_is_numpys_p50_and_p99_of_the_finite_values():
    """1..100 ms: p50 50.5 (halfway between the 50th and 51st), p99 99.01 (0.99 x 99 = 98.01 steps from the
    first); NaN and inf are left out, and nothing finite gives no line."""
    values = [*np.arange(1.0, 101.0), np.nan, np.inf]
    assert quantiles_line("latency", values, "ms") == "latency p50 50.5 ms, p99 99.0 ms"
    assert quantiles_line("latency", values, "ms", digits=2) == "latency p50 50.50 ms, p99 99.01 ms"
    assert quantiles_line("latency", [np.nan], "ms") is None and quantiles_line("latency", [], "ms") is None


def test_a_zero_latency_and_a_zero_residual_are_values_not_missing():
    """Three poses with latency 0, 0 and 9 ms and residual 0, 0 and 3: the medians are 0 (a 0 dropped as missing
    would give 9 ms and 3); a pose without them (None) is left out."""
    tally = PoseTally()
    for latency, residual in ((0.0, 0.0), (0.0, 0.0), (9.0, 3.0), (None, None)):
        tally.add({"valid": True, "latency_ms": latency, "residual": residual})
    assert list(tally.latencies_ms) == [0.0, 0.0, 9.0] and list(tally.residuals) == [0.0, 0.0, 3.0]
    assert tally.lines(4, {"lost": 0})[1] == "latency p50 0.0 ms, p99 8.8 ms; residual median 0.00"  # 0 + 0.98 x 9


def test_a_long_session_keeps_only_the_newest_latencies_and_residuals(monkeypatch):
    """The tally's memory is bounded (KEPT values each, 2^20 by default; 4 here): the quantiles are of the newest
    four poses' latencies and residuals while the pose count goes on."""
    from maghand.live import summary

    monkeypatch.setattr(summary, "KEPT", 4)
    tally = PoseTally()
    for k in range(10):
        tally.add({"valid": True, "latency_ms": float(k), "residual": 10.0 * k})
    assert list(tally.latencies_ms) == [6.0, 7.0, 8.0, 9.0] and list(tally.residuals) == [60.0, 70.0, 80.0, 90.0]
    assert tally.poses == 10 and tally.valid == 10
    assert tally.lines(10, {"lost": 0})[1] == "latency p50 7.5 ms, p99 9.0 ms; residual median 75.00"


def test_the_residual_line_is_the_median_not_the_mean():
    """Residuals 1, 2 and 12: the median 2.00 (their mean would be 5.00); no latency recorded: the residual alone."""
    tally = PoseTally()
    for residual in (12.0, 1.0, 2.0):
        tally.add({"valid": False, "residual": residual})
    lines = tally.lines(3, {"lost": 0})
    assert lines == ["3 frames; 3 poses, 0.0 % valid", "residual median 2.00", "lost 0"]


def test_the_rate_needs_two_poses_at_two_device_times():
    """Poses 0.5 s apart give (N - 1) / span; all at one device time, one pose, or no device time give the count
    alone (no rate, no division by zero)."""
    assert rate_line(3, 1.0, 1.5, "poses") == "3 poses in 0.5 s (4.0 poses/s)"
    assert rate_line(2, 1.0, 1.0 + 1e-3) == "2 frames in 0.0 s (1000.0 frames/s)"  # just inside: any later time
    assert rate_line(5, 2.0, 2.0, "poses") == "5 poses"
    assert rate_line(1, 1.0, 2.0) == "1 frames" and rate_line(4, None, 2.0) == "4 frames"
    tally = PoseTally()
    for _ in range(3):
        tally.add({"valid": True, "device_time_us": 7_000_000})
    assert tally.first_s == tally.last_s == 7.0
    assert tally.lines(3, {"lost": 0})[0] == "3 frames; 3 poses, 100.0 % valid"


def test_the_first_and_last_device_times_are_the_first_and_last_poses():
    tally = PoseTally()
    for us in (None, 2_000_000, 2_250_000, None, 2_500_000):
        tally.add({"valid": us is not None, "device_time_us": us})
    assert (tally.first_s, tally.last_s, tally.poses, tally.valid) == (2.0, 2.5, 5, 3)
    assert tally.lines(6, {"lost": 1}, [None, "a.h5"]) == [
        "6 frames; 5 poses in 0.5 s (8.0 poses/s), 60.0 % valid",
        "lost 1",
        "wrote a.h5",
    ]


def test_every_counter_is_shown_under_its_own_name():
    """Distinct counts for each decoder counter: bad headers are rejected frames, cobs/crc/oversized corrupt
    packets; the rest named only where not zero, in the adapter's order."""
    counters = {
        "frames_in": 10,
        "poses_out": 8,
        "lost_frames": 1,
        "rejected_shape": 2,
        "rejected_range": 0,
        "decoder_bad_headers": 3,
        "decoder_cobs_errors": 4,
        "decoder_crc_errors": 5,
        "decoder_oversized": 6,
        "duplicate_frames": 0,
        "sequence_restarts": 7,
        "clock_jumps": 0,
        "clock_stalls": 8,
        "reconnects": 9,
        "backlog_dropped": 11,
    }
    counts = live_counts(counters)
    assert counts["rejected"] == {"shape": 2, "range": 0, "bad header": 3}
    assert counts["corrupt packets"] == {"cobs": 4, "crc": 5, "oversized": 6}
    assert status_line(counters) == (
        "10 frames in, 8 poses out; lost 1, rejected 5 (shape 2, bad header 3), corrupt packets 15 (cobs 4, crc 5, "
        "oversized 6), device restarts 7, clock stalls 8, reconnects 9, dropped at start 11"
    )
    assert status_line({}) == "0 frames in, 0 poses out; lost 0, rejected 0, corrupt packets 0"


def test_percent_and_files_at_their_edges():
    assert percent(1, 3) == "33.3 %" and percent(0, 0) == "-" and percent(3, 3) == "100.0 %"
    assert files_line([None, None]) is None and files_line([]) is None
    assert files_line(["a.jsonl", None, "b.h5"]) == "wrote a.jsonl, b.h5"
