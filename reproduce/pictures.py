"""Pictures of the simulator: the hand over the coil array and one frame's marker heat maps.

python reproduce/pictures.py --out results/simulator
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import seed

import argparse
import sys
from pathlib import Path


import numpy as np

from maghand import logs
from maghand.config import load_config
from maghand.plots import plot_hand_over_array, plot_marker_heatmaps
from maghand.sim.sessions import simulator_from_config


@error_boundary("pictures.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("results/simulator"))
    parser.add_argument("--config", type=Path, default=Path("configs/paper.yaml"))
    parser.add_argument("--seed", type=seed, default=1)
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    sim = simulator_from_config(load_config(args.config))
    rec = sim.session("paper", 300, args.seed)
    grip = np.abs(rec.pose_true[:, 7:]).mean(axis=1)
    frames = [int(np.argmin(grip)), int(np.argsort(grip)[len(grip) // 2]), int(np.argmax(grip))]
    kin = sim.hand.forward(rec.pose_true)
    print(
        plot_hand_over_array(
            sim.layout,
            kin,
            frames,
            args.out / "hand_over_array.png",
            "Simulated right hand over the 32-coil array (open, half, closed)",
        )
    )
    print(
        plot_marker_heatmaps(
            rec.voltages[frames[0]],
            args.out / "marker_heatmaps.png",
            f"Coil voltages of the 7 markers, frame {frames[0]} (open hand)",
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
