"""Whether the self-calibration's stated uncertainties hold (issue 37 item 2): a Monte Carlo over simulated units.

    python benchmarks/bench_selfcal_coverage.py                    # 10 units, 20 s of free motion at 30 frames/s
    python benchmarks/bench_selfcal_coverage.py --units 3 --seconds 60

Each unit is the issue's draw (coil gains +-3 %, marker gains +-10 %, an in-phase background of 3 noise sigmas per
channel; maghand.sim.units.planted_unit), recorded without ground truth. The start poses come from the live
estimator (models/general, free marker gains) and the joint fit (maghand.classical.selfcal.self_calibrate) states
each gain's standard error. Printed per unit: the marker gains' errors against the planted unit (in the fit's gauge:
the coil gains' geometric mean 1) over their stated errors (z), and the coil gains' median |z|; then, over all
units, the fraction of gains whose error lies within the stated 90 % interval (|z| < 1.645: ~90 % when the errors
are honest) and within 3 standard errors (the issue's target: >= 95 %), markers and coils apart. Figures, not a test.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import cpu_model  # benchmarks/ is the script's folder

ROOT = Path(__file__).resolve().parents[1]
Z90 = 1.6449


def unit_z(seed: int, seconds: float, frames: int, run: Path) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The marker gains' z (M,), the coil gains' z (32,), the joint fit's reduced chi-square and its wall time (s)."""
    from maghand.classical.selfcal import self_calibrate
    from maghand.config import load_config
    from maghand.forward.model import forward_of
    from maghand.live.estimate import LiveEstimator
    from maghand.live.offline import estimate_recording
    from maghand.sim.sessions import simulator_from_config
    from maghand.sim.units import unit_session, without_truth

    config = load_config()
    config["simulator"]["rate_hz"] = 30.0
    sim, rec = unit_session(seed, int(seconds * 30), 1000 + seed, background_sigmas=3.0, config=config)
    live = LiveEstimator({"right": run}, runtime="litert", free_gains=True)
    starts = estimate_recording(without_truth(rec), live)
    poses = np.where(starts["valid"][:, None], starts["pose"], np.nan)
    start = time.perf_counter()
    result = self_calibrate(rec.voltages, poses, forward_of(simulator_from_config(load_config())), frames=frames)
    wall = time.perf_counter() - start
    profile, unit = result.profile, sim.device
    mean = np.exp(np.mean(np.log(unit.coil_gains)))  # the fit's gauge
    stated = {
        k: np.array([np.inf if v is None else v for v in profile.uncertainty[k]])
        for k in ("marker_gains", "coil_gains")
    }
    z_marker = (profile.marker_gains - unit.marker_gains * mean) / stated["marker_gains"]
    z_coil = (profile.coil_gains - unit.coil_gains / mean) / stated["coil_gains"]
    return z_marker, z_coil, float(result.report["reduced_chi2"]), wall


def main(argv=None) -> int:
    from maghand.net.run import default_run

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--units", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=20.0, help="free motion per unit, s (30 frames/s)")
    parser.add_argument("--frames", type=int, default=240, help="frames fitted jointly")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--model", type=Path, default=None, help="the run whose poses start the fit (models/general)")
    args = parser.parse_args(argv)
    run = args.model or default_run("general")
    print(f"CPU: {cpu_model()}; {args.units} units, {args.seconds:.0f} s each, {args.frames} frames fitted")
    markers, coils = [], []
    for seed in range(args.first_seed, args.first_seed + args.units):
        z_marker, z_coil, chi2, wall = unit_z(seed, args.seconds, args.frames, run)
        markers.append(z_marker)
        coils.append(z_coil)
        print(
            f"unit {seed}: marker z {np.array2string(z_marker, precision=1)}, coil median |z| "
            f"{np.median(np.abs(z_coil)):.2f}, reduced chi2 {chi2:.3f}, joint fit {wall:.0f} s",
            flush=True,
        )
    for name, z in (("marker gains", np.concatenate(markers)), ("coil gains", np.concatenate(coils))):
        z = z[np.isfinite(z)]
        print(
            f"{name}: {np.mean(np.abs(z) < Z90):.0%} within the stated 90 % interval (honest: ~90 %), "
            f"{np.mean(np.abs(z) < 3):.0%} within 3 standard errors (target >= 95 %), of {z.size}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
