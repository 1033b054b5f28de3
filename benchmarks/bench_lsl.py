"""The adapter's Lab Streaming Layer outlet at the tracker's rate: poses received and time-stamp error.

    python benchmarks/bench_lsl.py                       # 240 frames/s, 20 s, refined and net, 3 runs each
    python benchmarks/bench_lsl.py --rate 120 --seconds 60 --estimators refined

Emulator (pty) -> adapter ``--lsl`` -> a pylsl inlet in this process. Per run: the poses the adapter wrote as JSON
lines after the inlet connected, how many of them the inlet received, and the time-stamp error: each sample's
LSL time stamp minus its frame's device time, less the run's median (the link's constant delay), as p50 / p99 /
max |ms|. Targets: >= 99.9 % received at 240 frames/s, |error| within 1 ms. Prints the CPU model; figures, not a
test. Run it alone: a benchmark beside a training run or the test suite measures the other load.
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import cpu_model  # benchmarks/ is the script's folder

from maghand.live.testing import start_emulator_and_adapter

ROOT = Path(__file__).resolve().parents[1]


def one_run(model: Path, rate: int, seconds: float, estimator: str, seed: int) -> dict:
    import pylsl

    name = f"maghand-bench-{time.monotonic_ns()}"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poses.jsonl"
        emulator, adapter = start_emulator_and_adapter(
            ["--session", "free", "--frames", str(int(rate * seconds)), "--rate", str(rate), "--seed", str(seed)],
            model,
            out,
            ["--estimator", estimator, "--lsl", name],
        )
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        inlet = pylsl.StreamInlet(pylsl.resolve_byprop("name", name, timeout=30)[0], max_buflen=360)
        stamps, samples = [], []
        while emulator.poll() is None:
            chunk, times = inlet.pull_chunk(timeout=0.2, max_samples=4096)
            samples += chunk
            stamps += times
        time.sleep(1.0)
        for _ in range(5):
            chunk, times = inlet.pull_chunk(timeout=0.3, max_samples=8192)
            samples += chunk
            stamps += times
        adapter.send_signal(signal.SIGINT)
        adapter.communicate(timeout=60)
        records = [json.loads(line) for line in out.read_text().splitlines()]
    device_s = np.array([r["device_time_us"] for r in records]) * 1e-6
    stamps = np.array(stamps)
    # each sample is the JSON line with the same 32 pose values (float32), the nearest in time if several are equal:
    # device times alone cannot tell apart frames that a blocked emulator wrote back to back
    by_pose: dict[bytes, list[int]] = {}
    for j, r in enumerate(records):
        values = r["palm_position"] + r["palm_quaternion"] + r["finger_angles"]
        if None not in values:
            by_pose.setdefault(np.array(values, dtype=np.float32).tobytes(), []).append(j)
    matched = [
        (k, min(by_pose[key], key=lambda j: abs(stamps[k] - device_s[j])))
        for k, key in enumerate(
            np.array(samples, dtype=np.float32)[:, :32].tobytes()[i * 128 : (i + 1) * 128] for i in range(len(samples))
        )
        if key in by_pose
    ]
    kept, nearest = (np.array(v) for v in zip(*matched))
    stamps = stamps[kept]
    first = int(nearest.min())
    error_ms = (stamps - device_s[nearest]) * 1e3
    error_ms -= np.median(error_ms)
    settled = device_s[nearest] > device_s[0] + 2.0  # after the first 2 s: the clock mapping has 4 buckets
    return {
        "p99_settled": float(np.percentile(np.abs(error_ms[settled]), 99)) if settled.any() else float("nan"),
        "max_settled": float(np.abs(error_ms[settled]).max()) if settled.any() else float("nan"),
        "frames": int(rate * seconds),
        "poses": len(records),
        "after_connect": len(records) - first,
        "received": len(stamps),
        "p50": float(np.percentile(np.abs(error_ms), 50)),
        "p99": float(np.percentile(np.abs(error_ms), 99)),
        "max": float(np.abs(error_ms).max()),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "general")
    parser.add_argument("--rate", type=int, default=240, help="frames/s")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--estimators", nargs="+", default=["refined", "net"])
    args = parser.parse_args(argv)
    print(f"CPU: {cpu_model()}; {args.rate} frames/s, {args.seconds:.0f} s per run")
    print(
        f"{'estimator':>9} {'frames':>7} {'poses':>6} {'after':>6} {'received':>8} {'share %':>8} "
        f"{'|err| p50 ms':>12} {'p99 ms':>7} {'max ms':>7} {'after 2 s: p99':>14} {'max':>6}"
    )
    for estimator in args.estimators:
        shares = []
        for k in range(args.runs):
            r = one_run(args.model, args.rate, args.seconds, estimator, seed=k)
            shares.append(100 * r["received"] / max(r["after_connect"], 1))
            print(
                f"{estimator:>9} {r['frames']:7d} {r['poses']:6d} {r['after_connect']:6d} {r['received']:8d} "
                f"{shares[-1]:8.2f} {r['p50']:12.3f} {r['p99']:7.3f} {r['max']:7.3f} {r['p99_settled']:14.3f} "
                f"{r['max_settled']:6.3f}",
                flush=True,
            )
        print(f"{estimator:>9} median share received {statistics.median(shares):.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
