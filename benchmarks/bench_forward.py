"""Voltages + Jacobian of one frame: the compiled forward model against today's central differences.

    python benchmarks/bench_forward.py [--frames 200] [--repeats 5]

Side by side in one run, per frame (median of repeats over the same poses of a free session):
- compiled: maghand.forward.ForwardModel.jacobian (analytic fields and gradients, structured Jacobian, numba);
- numpy route, central differences of the whole chain: the 62 shifted poses of maghand.classical.posefit's
  central_jacobian through the simulator's voltages (what DirectFit does per Jacobian);
- and the compiled voltages alone.
Prints ms per frame, the ratio, and the CPU model.
"""

from __future__ import annotations

import argparse
import sys

from _common import cpu_model, median_time

from maghand.classical.posefit import central_jacobian, params_to_pose, pose_to_params
from maghand.forward import ForwardModel
from maghand.sim.simulator import Simulator


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    sim = Simulator()
    poses = sim.session("free", args.frames, seed=4).pose_true
    model = ForwardModel(hand=sim.hand)
    model.jacobian(poses[0])  # compile (cached on disk after the first run)

    def compiled():
        for pose in poses:
            model.jacobian(pose)

    def compiled_voltages():
        for pose in poses:
            model.voltages(pose)

    few = poses[: max(args.frames // 10, 5)]  # the reference is slow: a tenth of the frames

    def differences():
        for pose in few:
            params, reference = pose_to_params(pose)
            central_jacobian(
                lambda rows: sim.voltages(params_to_pose(rows, reference), noise=False).reshape(len(rows), -1), params
            )

    rows = {}
    for name, fn, n in (
        ("compiled voltages + Jacobian", compiled, len(poses)),
        ("compiled voltages alone", compiled_voltages, len(poses)),
        ("central differences of the simulator (62 poses)", differences, len(few)),
    ):
        seconds, _ = median_time(fn, args.repeats)
        rows[name] = seconds / n * 1e3
    print(f"forward model per frame; {cpu_model()}; median of {args.repeats} runs")
    for name, ms in rows.items():
        print(f"  {name:50s} {ms:8.3f} ms")
    ratio = rows["central differences of the simulator (62 poses)"] / rows["compiled voltages + Jacobian"]
    print(f"  speed-up of the compiled Jacobian: {ratio:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
