"""Cost of the live field-consistency check (maghand.live.consistency) per frame, clean and distorted.

    python benchmarks/bench_consistency.py [--frames 300] [--repeats 3]

Clean sessions of the paper, free and general motions and sessions with a held aluminium cup, a steel mug and a
steel plate brought in after the background; the check is started from the exact pose plus 4 mm (a network's
error), as the adapter starts it from the network's. Prints per-frame median and p99 (ms) over all repeats, the
fraction of frames that needed the fallbacks, and the CPU model (this is a shared machine: single timings mislead).
"""

from __future__ import annotations

import argparse
import sys
import time


import numpy as np

from maghand.live.consistency import DISTORTION_THRESHOLD, FieldConsistency
from maghand.logs import cpu_model
from maghand.sim.objects import Plate, Sphere
from maghand.sim.simulator import Simulator, SimulatorConfig

CASES = {
    "clean, paper motion": ("paper", ()),
    "clean, free motion": ("free", ()),
    "clean, general motion": ("general", ()),
    "aluminium cup r=25 mm": ("paper", (Sphere(0.025, "aluminium", (0.0, 0.05, -0.04), "palm"),)),
    "steel mug r=25 mm": ("paper", (Sphere(0.025, "steel", (0.0, 0.05, -0.04), "palm"),)),
    "steel plate 100 mm, not in background": ("paper", (Plate(0.1, "steel", in_background=False),)),
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"field-consistency check, per frame; {cpu_model()}; threshold {DISTORTION_THRESHOLD}")
    rng = np.random.default_rng(0)
    for name, (protocol, objects) in CASES.items():
        rec = Simulator(SimulatorConfig(objects=objects)).session(protocol, args.frames, seed=41)
        start = rec.pose_true.copy()
        start[:, :3] += 0.004 * rng.standard_normal((rec.n_frames, 3))
        times, flagged = [], []
        for _ in range(args.repeats):
            check = FieldConsistency()
            for volts, pose in zip(rec.voltages, start):
                began = time.perf_counter()
                flagged.append(check.check(volts, pose).score > check.threshold)
                times.append(time.perf_counter() - began)
        ms = np.array(times) * 1e3
        print(
            f"{name:40s} median {np.median(ms):5.2f} ms  p99 {np.percentile(ms, 99):5.2f} ms  "
            f"flagged {np.mean(flagged):.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
