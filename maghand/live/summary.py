"""What a session did, in readable lines: the summary every long-running command logs at its end, and the
``--status`` line of the live adapter.

A user who stops ``maghand live`` after a minute wants to know at a glance whether it went well: how many
frames at what rate, how many poses were valid, how late they were (p50/p99), how well the physics explained
them (the residual's median), what was lost or refused, and which files hold the session. The adapter's
counters (maghand.io.frames.LiveCounters) stay available as JSON (``--status-format json``, and the
``counters`` line at exit that scripts read).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

import numpy as np

#: Latencies and residuals kept for the percentiles: the newest, about an hour at 240 frames/s.
KEPT = 1 << 20


def percent(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.1f} %" if whole else "-"


def rate_line(frames: int, first_s: float | None, last_s: float | None, what: str = "frames") -> str:
    """``N frames in T s (R frames/s)``: the rate from the first and last frame's time (device time, s)."""
    if first_s is None or last_s is None or frames < 2 or last_s <= first_s:
        return f"{frames} {what}"
    span = last_s - first_s
    return f"{frames} {what} in {span:.1f} s ({(frames - 1) / span:.1f} {what}/s)"


def quantiles_line(name: str, values, unit: str, digits: int = 1) -> str | None:
    """``name p50 X unit, p99 Y unit`` of the finite ``values``, or None without any."""
    values = np.asarray(list(values), dtype=float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    p50, p99 = np.percentile(values, [50, 99])
    return f"{name} p50 {p50:.{digits}f} {unit}, p99 {p99:.{digits}f} {unit}"


def counts_line(counts: dict[str, int]) -> str:
    """``lost 0, rejected 3 (shape 3)``: the named counts, a breakdown only of what is not zero."""
    parts = []
    for name, value in counts.items():
        if isinstance(value, dict):
            total = sum(value.values())
            inner = ", ".join(f"{k} {v}" for k, v in value.items() if v)
            parts.append(f"{name} {total}" + (f" ({inner})" if inner else ""))
        else:
            parts.append(f"{name} {value}")
    return ", ".join(parts)


def files_line(paths: Iterable) -> str | None:
    paths = [str(p) for p in paths if p is not None]
    return "wrote " + ", ".join(paths) if paths else None


class PoseTally:
    """The poses of a session as they are emitted (:meth:`add`): their count, valid share, latency and residual
    (the newest :data:`KEPT`) and the device time of the first and last (s)."""

    def __init__(self) -> None:
        self.poses = 0
        self.valid = 0
        self.latencies_ms: deque[float] = deque(maxlen=KEPT)
        self.residuals: deque[float] = deque(maxlen=KEPT)
        self.first_s: float | None = None
        self.last_s: float | None = None

    def add(self, record: dict) -> None:
        """One pose record (docs/live-output.md)."""
        self.poses += 1
        self.valid += bool(record.get("valid"))
        if record.get("latency_ms") is not None:
            self.latencies_ms.append(record["latency_ms"])
        if record.get("residual") is not None:
            self.residuals.append(record["residual"])
        device_us = record.get("device_time_us")
        if device_us is not None:
            self.first_s = device_us * 1e-6 if self.first_s is None else self.first_s
            self.last_s = device_us * 1e-6

    def lines(self, frames: int, counts: dict, files: Iterable = ()) -> list[str]:
        """The summary: frames that arrived, poses and their rate (device time), valid share, latency, residual,
        counts, files."""
        lines = [
            f"{frames} frames; "
            + rate_line(self.poses, self.first_s, self.last_s, "poses")
            + f", {percent(self.valid, self.poses)} valid"
        ]
        latency = quantiles_line("latency", self.latencies_ms, "ms")
        residual = None
        if self.residuals:
            residual = f"residual median {np.median(np.asarray(self.residuals)):.2f}"
        if latency or residual:
            lines.append("; ".join(x for x in (latency, residual) if x))
        lines.append(counts_line(counts))
        written = files_line(files)
        if written:
            lines.append(written)
        return lines


def live_counts(counters: dict) -> dict:
    """The adapter's counters (LiveCounters.as_dict) grouped for a person: lost, rejected by reason, corrupt
    packets, and the rest that happened."""
    rejected = {k.removeprefix("rejected_"): v for k, v in counters.items() if k.startswith("rejected_")}
    rejected["bad header"] = counters.get("decoder_bad_headers", 0)
    corrupt = {
        "cobs": counters.get("decoder_cobs_errors", 0),
        "crc": counters.get("decoder_crc_errors", 0),
        "oversized": counters.get("decoder_oversized", 0),
    }
    counts: dict = {"lost": counters.get("lost_frames", 0), "rejected": rejected, "corrupt packets": corrupt}
    for key, name in (
        ("duplicate_frames", "duplicates"),
        ("sequence_restarts", "device restarts"),
        ("clock_jumps", "clock jumps"),
        ("clock_stalls", "clock stalls"),
        ("reconnects", "reconnects"),
        ("backlog_dropped", "dropped at start"),
    ):
        if counters.get(key):
            counts[name] = counters[key]
    return counts


def status_line(counters: dict) -> str:
    """The adapter's ``--status`` line: frames in, poses out and the counts of :func:`live_counts`."""
    return f"{counters.get('frames_in', 0)} frames in, {counters.get('poses_out', 0)} poses out; " + counts_line(
        live_counts(counters)
    )
