"""Simulator speed: noise-free frames/s (7 markers x 32 coils) and the time to synthesize both paper sessions.

    python benchmarks/bench_simulator.py [--repeats 5]

Prints medians over repeats (this is a shared machine: single timings mislead).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import median_time  # noqa: E402

from maghand.config import load_config  # noqa: E402
from maghand.sim.sessions import simulate_paper_sessions  # noqa: E402
from maghand.sim.simulator import Simulator  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=20_000)
    args = parser.parse_args(argv)
    sim = Simulator()
    pose = sim.session("free", args.frames, seed=0).pose_true
    positions, axes = sim.marker_poses(pose)
    median, _ = median_time(lambda: sim.marker_voltages(positions, axes), args.repeats)
    print(f"physics only (marker_voltages), {args.frames} frames: median {median * 1e3:.0f} ms "
          f"= {args.frames / median:,.0f} frames/s")
    median, _ = median_time(lambda: sim.voltages(pose, noise=False), args.repeats)
    print(f"pose -> voltages (kinematics + physics): {args.frames / median:,.0f} frames/s")
    config = load_config()
    with tempfile.TemporaryDirectory() as tmp:
        median, times = median_time(lambda: simulate_paper_sessions(config, Path(tmp)), args.repeats)
    print(f"both paper sessions (5120 + 498 frames, motion + physics + noise + HDF5): median {median:.2f} s "
          f"(runs: {', '.join(f'{t:.2f}' for t in times)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
