"""Simulator speed: noise-free frames/s (7 markers x 32 coils) and the time to synthesize both paper sessions.

    python benchmarks/bench_simulator.py [--repeats 5]

Prints medians over repeats (this is a shared machine: single timings mislead).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path


from _common import cpu_model, median_time

from maghand.config import load_config
from maghand.sim.sessions import simulate_paper_sessions
from maghand.forward import physics
from maghand.sim.simulator import Simulator


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=20_000)
    args = parser.parse_args(argv)
    sim = Simulator()
    pose = sim.session("free", args.frames, seed=0).pose_true
    positions, axes = sim.marker_poses(pose)
    print(f"{cpu_model()}; {args.frames} frames, noise-free, medians of {args.repeats}")
    # Side by side in one run: magpylib as the physics computed it before (20,000-frame pieces), magpylib in
    # today's pieces, and the closed-form kernel (the default).
    rates = {}
    for label, kernel, chunk in (
        ("magpylib, 20,000-frame pieces (before)", "magpylib", 20_000),
        (f"magpylib, {physics.CHUNK_FRAMES:,}-frame pieces", "magpylib", physics.CHUNK_FRAMES),
        (f"closed form, {physics.CHUNK_FRAMES:,}-frame pieces (default)", "closed_form", physics.CHUNK_FRAMES),
    ):
        tracker = physics.Tracker(sim.tracker.coils, sim.tracker.excitation, sim.tracker.markers, kernel)
        default_chunk, physics.CHUNK_FRAMES = physics.CHUNK_FRAMES, chunk
        try:
            median, _ = median_time(lambda: tracker.voltages(positions, axes), args.repeats)
        finally:
            physics.CHUNK_FRAMES = default_chunk
        rates[label] = args.frames / median
        print(f"physics only, {label}: median {median * 1e3:.0f} ms = {rates[label]:,.0f} frames/s")
    first, last = list(rates.values())[0], list(rates.values())[-1]
    print(f"closed form / magpylib before: {last / first:.2f}x")
    median, _ = median_time(lambda: sim.voltages(pose, noise=False), args.repeats)
    print(f"pose -> voltages (kinematics + physics): {args.frames / median:,.0f} frames/s")
    config = load_config()
    with tempfile.TemporaryDirectory() as tmp:
        median, times = median_time(lambda: simulate_paper_sessions(config, Path(tmp)), args.repeats)
    print(
        f"both paper sessions (5120 + 498 frames, motion + physics + noise + HDF5): median {median:.2f} s "
        f"(runs: {', '.join(f'{t:.2f}' for t in times)})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
