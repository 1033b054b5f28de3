"""The two-PC recorder on loopback: alignment accuracy, clock-chain bias and the processes' CPU load.

    python benchmarks/bench_record.py [--runs 3] [--seconds 10] [--session free]
    python benchmarks/bench_record.py --runs 1 --train     # and a quick training run on the recorded session

Each run starts the three emulators, the server and the client
(maghand.record.rig: device clock offsets and drifts, jitter, 3 % packet loss,
occlusion dropouts, the client's clock 37.25 s off), records, and scores the
merged ground truth against the simulated hand. Prints per run and the
medians over runs: palm position / rotation / finger errors on valid frames,
each source's time error (the shift that best explains the recorded values as the truth a little
later or earlier), the clock-offset error, validity flags
that differ from the emulators' logs, and CPU seconds per recorded second of
the server and the client. ``--train`` trains ``reproduce/train.py --quick --epochs 1 --data`` on the last
run's recording (a recorded session as a drop-in training set; the suite checks its windows only,
tests/test_recorder_e2e.py) and prints its time and whether the run's metadata carries the recording's layout.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


from maghand.record.rig import Rig, score


def cpu_seconds(proc) -> float:
    """Wait for a child and return its user + system CPU time (s)."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return usage.ru_utime + usage.ru_stime


def train_on(recording_path: Path, where: Path) -> dict:
    """A quick training run on the recording (one epoch, weights only): its wall time and the metadata's check."""
    import json
    import subprocess

    root = Path(__file__).resolve().parents[1]
    command = [sys.executable, str(root / "reproduce" / "train.py"), "--quick", "--epochs", "1", "--progress", "0"]
    command += ["--data", str(recording_path), "--run", "recorded", "--export", "weights"]
    command += ["--models-dir", str(where / "models"), "--results-dir", str(where / "results")]
    start = time.perf_counter()
    done = subprocess.run(command, cwd=root, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        raise RuntimeError(f"training on {recording_path} failed:\n{done.stderr[-2000:]}")
    from maghand.io import recording

    meta = json.loads((where / "models" / "recorded" / "metadata.json").read_text())
    same = meta["marker_frequencies_hz"] == recording.load(recording_path).attrs["marker_frequencies_hz"]
    return {"train_s": time.perf_counter() - start, "metadata_layout_matches": float(same)}


def one_run(seconds: float, session: str, seed: int, train: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        rig = Rig(Path(tmp), duration=seconds, session=session, seed=seed)
        try:
            rig.launch()
            for name in ("im3d", "optitrack", "leap"):
                rig.procs[name].wait(timeout=seconds + 60)
            rig.procs["server"].terminate()
            server_cpu = cpu_seconds(rig.procs["server"])
            client_cpu = cpu_seconds(rig.procs["client"])
        finally:
            rig.kill_all()
        log = rig.stderr_of("client").read_text()
        if "done" not in log:
            raise RuntimeError(f"the client did not finish (exit {rig.procs['client'].returncode}):\n{log[-2000:]}")
        s = score(rig)
        summary = log.split("done", 1)[1]
        offset = float(summary.split('"clock_offset_s": ', 1)[1].split(",", 1)[0])
        trained = train_on(rig.out, Path(tmp)) if train else {}
        return {
            **trained,
            "frames": s["rec"].n_frames,
            "valid": int(s["rec"].valid.sum()),
            "palm_um_median": 1e6 * np.median(s["position_error_m"]),
            "palm_um_max": 1e6 * np.max(s["position_error_m"]),
            "rot_deg_max": float(np.max(s["rotation_error_deg"])),
            "finger_deg_median": float(np.median(s["finger_error_deg"])),
            "finger_deg_max": float(np.max(s["finger_error_deg"])),
            "optitrack_dt_ms": 1e3 * s["optitrack"]["time_error_s"],
            "leap_dt_ms": 1e3 * s["leap"]["time_error_s"],
            "offset_error_us": 1e6 * (offset + rig.client_clock_offset),
            "flag_mismatches": int(s["optitrack"]["mismatch"].sum() + s["leap"]["mismatch"].sum()),
            "server_cpu_per_s": server_cpu / seconds,
            "client_cpu_per_s": client_cpu / seconds,
        }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--session", choices=("paper", "free"), default="free")
    parser.add_argument("--train", action="store_true", help="also train on the last run's recording")
    args = parser.parse_args()
    runs = []
    for k in range(args.runs):
        start = time.perf_counter()
        result = one_run(args.seconds, args.session, seed=10 + k, train=args.train and k == args.runs - 1)
        runs.append(result)
        print(
            f"run {k + 1}: "
            + ", ".join(f"{key} {value:.4g}" for key, value in result.items())
            + f" ({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
    print(f"median of {args.runs} runs ({args.session} motion, {args.seconds:g} s each):")
    for key in runs[-1]:
        print(f"  {key:20s} {statistics.median(r[key] for r in runs if key in r):.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
