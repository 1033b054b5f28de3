"""End-to-end latency of the live path: emulator write -> adapter pose, on a real pseudo-terminal.

    python benchmarks/bench_live.py [--model models/paper] [--seconds 8]

For 30 and 120 frames/s and both frame types, runs the emulator and the
adapter as separate processes and prints p50 and p99 of (pose emission time
- frame write time) from the emulator's host-monotonic device timestamps,
plus frames sent vs poses out on the clean link. Each pose goes through both
models (one SavedModel call).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def one_run(model: Path, rate: int, frame_type: str, seconds: float) -> dict:
    frames = int(rate * seconds)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poses.jsonl"
        emulator = subprocess.Popen([sys.executable, "-m", "maghand.live.emulator", "--pty", "--wait-stdin",
                                     "--session", "free", "--frames", str(frames), "--rate", str(rate),
                                     "--frame-type", frame_type], cwd=ROOT, stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        port = emulator.stdout.readline().split("port: ")[1].strip()
        adapter = subprocess.Popen([sys.executable, "-m", "maghand.live.adapter", "--port", port, "--model",
                                    str(model), "--out", str(out)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
        for line in adapter.stderr:
            if "adapter: reading" in line:
                break
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        emulator.wait()
        time.sleep(0.5)
        adapter.send_signal(signal.SIGINT)
        adapter.communicate(timeout=30)
        poses = [json.loads(line) for line in out.read_text().splitlines()]
    latency = np.array([p["emitted_monotonic_us"] - p["device_time_us"] for p in poses]) / 1e3
    steady = latency[rate:] if len(latency) > 2 * rate else latency  # skip the first second
    return {"sent": frames, "poses": len(poses), "p50_ms": float(np.percentile(steady, 50)),
            "p99_ms": float(np.percentile(steady, 99))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "paper")
    parser.add_argument("--seconds", type=float, default=8.0)
    args = parser.parse_args(argv)
    if not (args.model / "savedmodel").exists():
        print(f"{args.model}/savedmodel not found: train a run first")
        return 2
    print(f"model {args.model}; {args.seconds:.0f} s per setting; latency = pose emitted - frame written")
    print(f"{'rate':>5s} {'type':>12s} {'sent':>6s} {'poses':>6s} {'p50 ms':>7s} {'p99 ms':>7s}")
    for rate in (30, 120):
        for frame_type in ("demodulated", "raw"):
            r = one_run(args.model, rate, frame_type, args.seconds)
            print(f"{rate:5d} {frame_type:>12s} {r['sent']:6d} {r['poses']:6d} {r['p50_ms']:7.2f} {r['p99_ms']:7.2f}",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
