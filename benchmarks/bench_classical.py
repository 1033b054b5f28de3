"""Speed of the classical estimators: marker inverse, hand IK, direct fit (frames/s, median of repeats).

python benchmarks/bench_classical.py [--frames 150] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys


from _common import median_time

from maghand.classical.ik import DirectFit, HandIK
from maghand.classical.inverse import MarkerInverse
from maghand.sim.simulator import Simulator


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    sim = Simulator()
    rec = sim.session("paper", args.frames, seed=2)
    inverse, ik, direct = MarkerInverse(sim), HandIK(sim.hand), DirectFit(sim)
    fits = inverse.fit_session(rec.voltages)
    rows = {
        "marker inverse (7 markers x 5 DOF, warm-started)": lambda: inverse.fit_session(rec.voltages),
        "hand IK from marker fits": lambda: ik.fit_session(fits),
        "direct fit to voltages": lambda: direct.fit_session(rec.voltages),
    }
    print(f"paper session, {args.frames} frames, median of {args.repeats} runs")
    for name, fn in rows.items():
        seconds, _ = median_time(fn, args.repeats, warmup=0)
        print(f"  {name:50s} {args.frames / seconds:7.1f} frames/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
