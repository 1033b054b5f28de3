"""End-to-end latency of the live path: emulator write -> adapter pose, on a real pseudo-terminal.

    python benchmarks/bench_live.py [--model models/general] [--seconds 8] [--estimators refined net] [--repeats 5]

For each estimator (refined: the network's pose fitted by the physics; net: the network with the field
check), adapter runtime (LiteRT, ONNX Runtime, TensorFlow), 30, 120 and
240 frames/s and both frame types, runs the emulator and the adapter as
separate processes and prints p50 and p99 of (pose emission time - frame
write time) from the emulator's host-monotonic device timestamps, the frames
lost on the clean link (sent - poses out) and the adapter's CPU time per
frame; p99 once after the first second and once from the first frame (the
start-up's tail included). With ``--repeats N`` each setting runs N times and
the medians are printed after the runs. Each pose goes through both models
(one call).
"""

from __future__ import annotations

import argparse
import itertools
import json
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import cpu_model, process_cpu_s  # benchmarks/ is the script's folder

from maghand.live.testing import start_emulator_and_adapter

ROOT = Path(__file__).resolve().parents[1]


def one_run(model: Path, rate: int, frame_type: str, seconds: float, runtime: str, estimator: str = "refined") -> dict:
    frames = int(rate * seconds)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poses.jsonl"
        emulator, adapter = start_emulator_and_adapter(
            ["--session", "free", "--frames", str(frames), "--rate", str(rate), "--frame-type", frame_type],
            model,
            out,
            ["--runtime", runtime, "--estimator", estimator],
        )
        cpu_at_start = process_cpu_s(adapter.pid)
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        emulator.wait()
        time.sleep(0.5)
        cpu_s = process_cpu_s(adapter.pid) - cpu_at_start
        adapter.send_signal(signal.SIGINT)
        adapter.communicate(timeout=30)
        poses = [json.loads(line) for line in out.read_text().splitlines()]
    latency = np.array([p["emitted_monotonic_us"] - p["device_time_us"] for p in poses]) / 1e3
    steady = latency[rate:] if len(latency) > 2 * rate else latency  # skip the first second
    return {
        "sent": frames,
        "lost": frames - len(poses),
        "p50_ms": float(np.percentile(steady, 50)),
        "p99_ms": float(np.percentile(steady, 99)),
        "p99_all_ms": float(np.percentile(latency, 99)),
        "max_ms": float(latency.max()),
        "cpu_ms_per_frame": 1e3 * cpu_s / max(len(poses), 1),
    }


COLUMNS = ("sent", "lost", "p50_ms", "p99_ms", "p99_all_ms", "max_ms", "cpu_ms_per_frame")


def row(estimator: str, runtime: str, rate: int, frame_type: str, r: dict, label: str = "") -> str:
    return (
        f"{estimator:>9s} {runtime:>8s} {rate:5d} {frame_type:>12s} {label:>6s} {r['sent']:6.0f} {r['lost']:5.0f} "
        f"{r['p50_ms']:7.2f} {r['p99_ms']:7.2f} {r['p99_all_ms']:9.2f} {r['max_ms']:7.2f} {r['cpu_ms_per_frame']:12.2f}"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "general")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--rates", type=int, nargs="+", default=[30, 120, 240], help="frames/s")
    parser.add_argument("--runtimes", nargs="+", default=["litert", "onnx", "tf"], help="adapter --runtime values")
    parser.add_argument("--estimators", nargs="+", default=["refined", "net"], help="adapter --estimator values")
    parser.add_argument("--frame-types", nargs="+", default=["demodulated", "raw"], choices=["demodulated", "raw"])
    parser.add_argument("--repeats", type=int, default=1, help="runs of each setting; their medians printed last")
    args = parser.parse_args(argv)
    if not (args.model / "metadata.json").exists():
        print(f"{args.model}/metadata.json not found: train a run first")
        return 2
    cpu = cpu_model()
    print(
        f"model {args.model}; {args.seconds:.0f} s per setting; latency = pose emitted - frame acquired (its device stamp, on schedule); {cpu}"
    )
    print(
        f"{'estimator':>9s} {'runtime':>8s} {'rate':>5s} {'type':>12s} {'run':>6s} {'sent':>6s} {'lost':>5s} "
        f"{'p50 ms':>7s} {'p99 ms':>7s} {'p99 all':>9s} {'max ms':>7s} {'CPU ms/frame':>12s}"
    )
    medians = []
    for estimator, runtime, rate, frame_type in itertools.product(
        args.estimators, args.runtimes, args.rates, args.frame_types
    ):
        runs = []
        for k in range(args.repeats):
            runs.append(one_run(args.model, rate, frame_type, args.seconds, runtime, estimator))
            print(row(estimator, runtime, rate, frame_type, runs[-1], str(k + 1)), flush=True)
        median = {c: float(np.median([r[c] for r in runs])) for c in COLUMNS}
        medians.append(row(estimator, runtime, rate, frame_type, median, "median"))
    if args.repeats > 1:
        print("\n".join(medians))
    return 0


if __name__ == "__main__":
    sys.exit(main())
