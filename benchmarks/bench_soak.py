"""Soak: the live adapter for minutes with every fault of the emulator injected; the recorder under a flood.

    python benchmarks/bench_soak.py                      # 10 minutes at 120 frames/s, then the recorder part
    python benchmarks/bench_soak.py --minutes 1 --recorder-seconds 20

Adapter part: the emulator streams the free session on a pseudo-terminal at
``--rate`` with bit flips, dropped bytes, inserted garbage, truncated and lost
frames and stalls, and logs which sequence numbers a receiver of exactly the
bytes it wrote can decode; the adapter (models/paper) must emit one pose for
each of those and no other, and its counters must add up. Its resident memory
is sampled every 10 s (the first minute is warm-up).

Recorder part: the loopback rig (IM3D, OptiTrack and Leap emulators, server,
client) records a session while 300 connections that never authenticate are
opened and held against the server (re-opened when it evicts them); every
IM3D frame the emulator sent must be in the client's file.

Prints its figures; nothing here is a pass/fail test (exit 1 only when a
count does not match).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from _common import cpu_model, process_cpu_s  # benchmarks/ is the script's folder

from maghand.live.testing import start_emulator_and_adapter

ROOT = Path(__file__).resolve().parents[1]

FAULTS = [
    "--bit-flip",
    "2e-6",
    "--drop-byte",
    "2e-6",
    "--garbage",
    "0.002",
    "--truncate",
    "0.002",
    "--lose",
    "0.002",
    "--stall",
    "0.0005",
    "--stall-s",
    "0.2",
]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def adapter_soak(minutes: float, rate: float, model: Path) -> dict:
    frames = int(minutes * 60 * rate)
    with tempfile.TemporaryDirectory() as tmp:
        out, log_path = Path(tmp) / "poses.jsonl", Path(tmp) / "emulator.json"
        emulator, adapter = start_emulator_and_adapter(
            [
                "--session",
                "free",
                "--frames",
                "3000",
                "--loop",
                "--max-frames",
                str(frames),
                "--rate",
                str(rate),
                "--log",
                str(log_path),
                "--fault-seed",
                "7",
                *FAULTS,
            ],
            model,
            out,
        )
        started, cpu_at_start = time.monotonic(), process_cpu_s(adapter.pid)
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        memory = []
        while emulator.poll() is None:
            time.sleep(10)
            memory.append((time.monotonic() - started, rss_mb(adapter.pid)))
        time.sleep(1.0)
        cpu_s = process_cpu_s(adapter.pid) - cpu_at_start
        adapter.send_signal(signal.SIGINT)
        _, err = adapter.communicate(timeout=60)
        counters = json.loads(err.split("counters ", 1)[1].splitlines()[0]) if "counters " in err else {}
        emitted = [json.loads(line)["seq"] for line in out.read_text().splitlines()]
        log = json.loads(log_path.read_text())
    decodable = log.pop("decodable")
    after_warmup = [m for t, m in memory if t > 60] or [m for _, m in memory]
    return {
        "minutes": minutes,
        "rate": rate,
        "emulator": log,
        "decodable": len(decodable),
        "poses": len(emitted),
        "poses_match_decodable": sorted(emitted) == sorted(decodable),
        "adapter_counters": counters,
        "rss_mb_first": after_warmup[0],
        "rss_mb_last": after_warmup[-1],
        "rss_mb_max": max(after_warmup),
        "adapter_cpu_ms_per_frame": 1e3 * cpu_s / max(len(emitted), 1),
    }


def recorder_under_flood(seconds: float, idle: int = 300) -> dict:
    from maghand.io import recording
    from maghand.record.rig import Rig

    with tempfile.TemporaryDirectory() as tmp:
        rig = Rig(Path(tmp), duration=seconds)
        held, stop = [], threading.Event()

        def flood():
            while not stop.is_set():
                for sock in [s for s in held if s.fileno() < 0]:
                    held.remove(sock)
                while len(held) < idle and not stop.is_set():
                    try:
                        held.append(socket.create_connection(("127.0.0.1", rig.server_port), timeout=2))
                    except OSError:
                        break
                time.sleep(0.5)
                for sock in list(held):  # the server shuts evicted ones down: find and replace them
                    try:
                        sock.setblocking(False)
                        if sock.recv(1) == b"":
                            sock.close()
                    except BlockingIOError:
                        pass
                    except OSError:
                        sock.close()

        try:
            rig.launch()
            flooder = threading.Thread(target=flood, daemon=True)
            flooder.start()
            rig.stop_server_when_done(timeout=seconds + 60)
        finally:
            stop.set()
            for sock in held:
                sock.close()
            rig.kill_all()
        rec = recording.load(rig.out)
        sent = len(np.load(rig.log("im3d"))["session_t"])
        return {
            "seconds": seconds,
            "idle_connections_held": idle,
            "im3d_frames_sent": sent,
            "frames_recorded": rec.n_frames,
            "server_summary": rig.stderr_of("server").read_text().splitlines()[-1],
        }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=120.0)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "paper")
    parser.add_argument("--recorder-seconds", type=float, default=60.0, help="0: skip the recorder part")
    args = parser.parse_args(argv)
    cpu = cpu_model()
    print(f"CPU: {cpu}")
    ok = True
    if args.minutes > 0:
        soak = adapter_soak(args.minutes, args.rate, args.model)
        print(json.dumps(soak, indent=1))
        ok &= soak["poses_match_decodable"]
    if args.recorder_seconds > 0:
        flood = recorder_under_flood(args.recorder_seconds)
        print(json.dumps(flood, indent=1))
        ok &= flood["frames_recorded"] == flood["im3d_frames_sent"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
