"""Calibration without truth: how long ``maghand calibrate --no-truth`` takes, and what it recovers.

    python benchmarks/bench_selfcal.py                      # 60 s of 120 frames/s, 3 simulated units
    python benchmarks/bench_selfcal.py --seconds 30 --rate 30 --units 1

Each unit is drawn from the documented spread (coils +-3 %, markers +-10 %, background 2 noise sigmas) and
recorded for ``--seconds`` of free motion with no ground truth; the command runs on it as a user would (a new
process: start-up, the network and refined start poses, the joint fit). Prints the wall time (target: <= 2 minutes
for 60 s of 120 frames/s on 2 cores), the gain products' median error against the planted unit (uncalibrated: the
unit's own spread) and the background's median error in noise sigmas, with the CPU model; figures, not a test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import cpu_model  # benchmarks/ is the script's folder

ROOT = Path(__file__).resolve().parents[1]


def simulated_unit_recording(path: Path, seed: int, seconds: float, rate_hz: float):
    from maghand.config import load_config
    from maghand.io.recording import save
    from maghand.sim.units import unit_session, without_truth

    config = load_config()
    config["simulator"]["rate_hz"] = rate_hz
    sim, rec = unit_session(seed, int(seconds * rate_hz), 1000 + seed, config=config)
    save(without_truth(rec), path)
    return sim.device, float(sim.noise_std[0, 0])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=120.0, help="frames/s")
    parser.add_argument("--units", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"CPU: {cpu_model()}; {args.seconds:.0f} s at {args.rate:.0f} frames/s per unit")
    print(
        f"{'unit':>4} {'wall s':>7} {'starts s':>8} {'fit s':>6} {'gain err %':>10} {'uncal %':>8} "
        f"{'bg err sigma':>12} {'chi2':>6}"
    )
    walls = []
    for k in range(args.units):
        with tempfile.TemporaryDirectory() as tmp:
            rec_path, out = Path(tmp) / "unit.h5", Path(tmp) / "device.json"
            unit, sigma = simulated_unit_recording(rec_path, k, args.seconds, args.rate)
            start = time.perf_counter()
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "maghand.cli",
                    "calibrate",
                    "--recording",
                    str(rec_path),
                    "--out",
                    str(out),
                    "--quiet",
                ],
                check=True,
                cwd=ROOT,
            )
            walls.append(time.perf_counter() - start)
            fitted = json.loads(out.read_text())
        product = np.array(fitted["marker_gains"])[:, None] * np.array(fitted["coil_gains"])[None, :]
        truth = unit.marker_gains[:, None] * unit.coil_gains[None, :]
        report = fitted["fit_report"]
        print(
            f"{k:4d} {walls[-1]:7.1f} {report['start_poses_s']:8.1f} {report['joint_fit_s']:6.1f} "
            f"{100 * np.median(np.abs(product / truth - 1)):10.2f} {100 * np.median(np.abs(truth - 1)):8.2f} "
            f"{np.median(np.abs(np.array(fitted['background_v']) - unit.background_v)) / sigma:12.2f} "
            f"{report['reduced_chi2']:6.2f}",
            flush=True,
        )
    print(f"median wall time {np.median(walls):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
