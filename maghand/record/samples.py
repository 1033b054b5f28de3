"""Tiny sample logs in the formats the importers read, made from the emulators' simulated world.

    python -m maghand.record.samples --out tests/data

Writes, for one free-motion session of ``--seconds`` (default 1.5 s):
``im3d_frames.bin`` (the IM3D byte stream as a serial capture records it, 60 Hz,
device clock starting at 5 s), ``motive_take.csv`` (a Motive rigid-body CSV
export, 120 Hz, millimetres, Y up, Motive's clock 100 s ahead, a short
occlusion), ``leap_unity.csv`` and ``leap_unity.json`` (Leap logs, 110 Hz,
Unity 0-360 degree angles, clock 9 s ahead, a short loss of the hand) and
``samples.json`` (the clock offsets and world seed, for the import command
and the tests).
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import positive_float

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from maghand.io.outputs import write_bytes_atomically, write_text_atomically
from maghand.pose import PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, PALM_SLICE

WORLD_SEED = 7
IM3D_START_S, MOTIVE_AHEAD_S, LEAP_AHEAD_S = 5.0, 100.0, 9.0


def write_motive_csv(path: Path, times, pos_m, quat, valid, units: str = "Meters", rotation: str = "Quaternion"):
    """A Motive 'rigid body' CSV export (format 1.23): header rows, then one row per sample, empty cells when lost."""
    lines = [
        f"Format Version,1.23,Take Name,fixture,Capture Frame Rate,120.000000,Rotation Type,{rotation},"
        f"Length Units,{units},Coordinate Space,Global",
        "",
        ",Type," + ",".join(["Rigid Body"] * 8 + ["Rigid Body Marker"] * 3),
        ",Name," + ",".join(["palm"] * 8 + ["palm:Marker1"] * 3),
        ",ID," + ",".join(["1"] * 8 + ["2"] * 3),
        ",," + ",".join(["Rotation"] * 4 + ["Position"] * 3 + ["Mean Marker Error"] + ["Position"] * 3),
        "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,X,Y,Z",
    ]
    scale = 1000.0 if units == "Millimeters" else 1.0
    for k, t in enumerate(times):
        if valid[k]:
            cells = [*quat[k], *(pos_m[k] * scale), 0.0001, 0.0, 0.0, 0.0]
            lines.append(f"{k},{t:.6f}," + ",".join(f"{c:.9f}" for c in cells))
        else:
            lines.append(f"{k},{t:.6f}," + "," * 10)
    write_text_atomically(path, "\n".join(lines) + "\n")


def write_samples(out: Path, seconds: float = 1.5) -> dict:
    """Write the sample logs into ``out``; returns what they were made from (times, truth, offsets)."""
    import pandas as pd

    from maghand.io import protocol
    from maghand.pose import FINGER_NAMES
    from maghand.record import leap, optitrack
    from maghand.record.world import World
    from maghand.sim.simulator import Simulator

    out.mkdir(parents=True, exist_ok=True)
    world, rng = World("free", seconds, seed=WORLD_SEED), np.random.default_rng(WORLD_SEED + 1)
    frame_t = np.arange(0, seconds, 1 / 60)
    volts = Simulator().voltages(world.pose(frame_t), rng=rng)
    start_us = int(IM3D_START_S * 1e6)
    write_bytes_atomically(
        out / "im3d_frames.bin",
        b"".join(
            protocol.encode_demodulated(k, start_us + int(round(t * 1e6)), v)
            for k, (t, v) in enumerate(zip(frame_t, volts))
        ),
    )
    opti_t = 0.003 + np.arange(int(seconds * 120)) / 120
    palm = world.pose(opti_t)[:, PALM_SLICE]
    occluded = (opti_t > 0.5) & (opti_t < 0.6)
    pos_m, quat_m = optitrack.MotiveFrame("y").from_array(palm[:, PALM_POSITION_SLICE], palm[:, PALM_QUATERNION_SLICE])
    write_motive_csv(out / "motive_take.csv", opti_t + MOTIVE_AHEAD_S, pos_m, quat_m, ~occluded, units="Millimeters")
    leap_t = 0.002 + np.arange(int(seconds * 110)) / 110
    pose = world.pose(leap_t)
    lost = (leap_t > 1.0) & (leap_t < 1.05)
    table = {"timestamp_us": ((leap_t + LEAP_AHEAD_S) * 1e6).round(), "tracked": (~lost).astype(int)}
    table.update({name: np.round(np.mod(pose[:, 7 + k], 360.0), 4) for k, name in enumerate(FINGER_NAMES)})
    write_text_atomically(out / "leap_unity.csv", pd.DataFrame(table).to_csv(index=False))
    entries = [
        json.loads(
            leap.encode_frame(k, int(table["timestamp_us"][k]), "right", not lost[k], "unity", angles_deg=pose[k, 7:])
        )
        for k in range(len(leap_t))
    ]
    write_text_atomically((out / "leap_unity.json"), json.dumps(entries, separators=(",", ":")))
    info = {
        "world": "free",
        "seconds": seconds,
        "world_seed": WORLD_SEED,
        "motive_offset_s": IM3D_START_S - MOTIVE_AHEAD_S,
        "leap_offset_s": IM3D_START_S - LEAP_AHEAD_S,
    }
    write_text_atomically((out / "samples.json"), json.dumps(info, indent=2) + "\n")
    return {**info, "frame_t": frame_t, "truth": world.pose(frame_t)}


@error_boundary("python -m maghand.record.samples")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("tests/data"))
    parser.add_argument("--seconds", type=positive_float, default=1.5)
    args = parser.parse_args(argv)
    write_samples(args.out, args.seconds)
    print(f"wrote {args.out}/: " + ", ".join(sorted(p.name for p in args.out.iterdir())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
