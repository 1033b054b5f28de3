"""maghand estimate's frames/s on one process against N worker processes on the same recording (its chunks,
maghand.live.chunked), median of 3 runs each, and the peak RSS of the command with its workers.

    python benchmarks/bench_estimate.py --frames 8000 --workers 2 --warmup-frames 600

Each run is the command as a user runs it (python -m maghand estimate, a fresh process: the model's loading and
the workers' start counted); the CPU model is lscpu's. Whatever else runs on the machine competes for its cores.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
        if line.startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def run(recording: Path, out: Path, workers: int, chunks: list[str], model: str | None) -> tuple[float, float]:
    """Seconds of one ``maghand estimate`` of ``recording`` and the peak RSS (MB) of the command and its workers
    together (sampled every 50 ms with psutil, a dependency of dask[distributed])."""
    import psutil

    command = [sys.executable, "-m", "maghand.cli", "estimate", "--recording", str(recording), "--out", str(out)]
    command += ["--workers", str(workers), *chunks, "--overwrite", "--quiet"]
    command += ["--model", model] if model else []
    start = time.perf_counter()
    process = subprocess.Popen(command, cwd=ROOT)
    parent, peak = psutil.Process(process.pid), 0
    while process.poll() is None:
        try:
            peak = max(peak, sum(p.memory_info().rss for p in [parent, *parent.children(recursive=True)]))
        except psutil.Error:  # a worker that ended between the listing and the reading
            pass
        time.sleep(0.05)
    if process.returncode:
        raise SystemExit(f"maghand estimate failed (exit {process.returncode})")
    return time.perf_counter() - start, peak / 2**20


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=8000, help="frames of the simulated recording")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the parallel runs")
    parser.add_argument("--chunk-frames", type=int, help="frames of a chunk (default: the frames / --workers)")
    parser.add_argument("--warmup-frames", type=int, default=600, help="warm-up frames of a chunk")
    parser.add_argument("--hand-scale", help="the hand's size, given (default: chosen at the start, as by users)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--model", help="the run (default: models/general)")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    from maghand.io import recording
    from maghand.sim.simulator import Simulator

    with tempfile.TemporaryDirectory() as folder:
        source, out = Path(folder) / "in.h5", Path(folder) / "out.h5"
        recording.save(Simulator().session("free", args.frames, seed=7), source)
        size = args.chunk_frames or -(-args.frames // args.workers)
        chunks = ["--chunk-frames", str(size), "--warmup-frames", str(args.warmup_frames)]
        chunks += ["--hand", "right", "--hand-scale", args.hand_scale] if args.hand_scale else []
        print(f"{cpu_model()}; {args.frames} frames, {' '.join(chunks)}; median of {args.repeats} runs")
        rates = {}
        for workers in (1, args.workers):  # one worker: one sequential pass (one chunk), as before chunking
            given = chunks[4:] if workers == 1 else chunks
            runs = [run(source, out, workers, given, args.model) for _ in range(args.repeats)]
            times = [t for t, _ in runs]
            rates[workers] = args.frames / statistics.median(times)
            shown = ", ".join(f"{t:.1f}" for t in times)
            peak = max(m for _, m in runs)
            print(f"  {workers} worker(s): {rates[workers]:.0f} frames/s (runs {shown} s), peak RSS {peak:.0f} MB")
        print(f"  speed-up {rates[args.workers] / rates[1]:.2f}x (peak RSS: the command and its workers together)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
