"""The whole recorder on this machine: three device emulators, server and client as separate processes.

    python -m maghand.record.rig --duration 20 --out data/recorded/sim.h5

A try-out without hardware, the tests' end-to-end rig and the recorder
benchmark's. Every device gets its own clock offset and drift, the optical
ones latency jitter, 3 % packet loss and occlusion dropouts (noise is off,
so the merged ground truth can be compared with the simulated hand), and
the client's clock is shifted by 37.25 s as if it ran on a second PC. The
emulators' per-sample logs (``*.npz``) land beside the recording.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import in_range, positive_float, seed

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

TOKEN = "rig-token"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, *args], stdout=subprocess.PIPE, stderr=kw.pop("stderr", None), text=True, env=env, **kw
    )


def read_port(proc: subprocess.Popen) -> str:
    assert proc.stdout is not None, "started with stdout=PIPE (start)"
    line = proc.stdout.readline()
    assert line.startswith("port: "), f"expected a port line, got {line!r}"
    return line.split(": ", 1)[1].strip()


#: Device addresses no server reaches (the discard port, 9): a server given them waits for its devices and
#: meanwhile serves clients.
NO_DEVICES = ("socket://127.0.0.1:9", "127.0.0.1:9")


def server_command(im3d: str, optitrack: str, status_s: float, *more: str) -> list[str]:
    """``python`` arguments of a record server with the rig's token on a free port (it prints ``port: N``):
    devices at ``im3d`` (a URL) and ``optitrack`` (HOST:PORT), a status line every ``status_s`` s (0: none)."""
    device_args = ["--im3d", im3d, "--optitrack", optitrack]
    return [
        "-m",
        "maghand.cli.record",
        "server",
        *device_args,
        "--port",
        "0",
        "--token",
        TOKEN,
        "--status",
        f"{status_s:g}",
        *more,
    ]


def client_command(server: str, token: str, leap: str, out: Path, *more: str) -> list[str]:
    """``python`` arguments of a record client of ``server`` (HOST:PORT) with ``token``, its Leap at ``leap``,
    recording to ``out``."""
    return [
        "-m",
        "maghand.cli.record",
        "client",
        "--server",
        server,
        "--token",
        token,
        "--leap",
        leap,
        "--out",
        str(out),
        *more,
    ]


def optical_faults(clock_offset_s: float, drift_ppm: float, jitter_ms: float) -> tuple[str, ...]:
    """An optical emulator's clock (offset s, drift ppm), latency jitter (ms), 3 % packet loss and occlusion
    dropouts (5 % of the time, 8 frames each): its options."""
    clock = ("--clock-offset", f"{clock_offset_s:g}", "--drift-ppm", f"{drift_ppm:g}", "--jitter-ms", f"{jitter_ms:g}")
    return (*clock, "--loss", "0.03", "--dropout", "0.05", "--dropout-frames", "8")


@dataclass
class Rig:
    """Processes and files of one loopback recording."""

    tmp: Path
    duration: float = 6.0
    seed: int = 3
    session: str = "paper"
    im3d_rate: float = 60.0
    optitrack: tuple = optical_faults(123.4, 80, 2)
    leap: tuple = optical_faults(55.5, -60, 3)
    #: the optical systems' own noise, off so that the merged truth can be compared with the simulated hand
    optical_noise: tuple = ("--position-noise", "0", "--rotation-noise", "0", "--finger-noise", "0")
    leap_format: str = "leapc"
    im3d_frame_type: str = "demodulated"
    client_clock_offset: float = 37.25
    #: the longest set-up waited for (imports take long on a busy machine); the session starts as soon as the
    #: client is recording (``--start-from-stdin``), so a quick set-up waits for nothing
    lead_s: float = 60.0
    #: from the client's "recording to" to the session's first sample, s
    start_margin_s: float = 0.5
    procs: dict = field(default_factory=dict)

    client_args: tuple = ()  # more options of the record client (e.g. --lsl NAME)
    out_name: str = "session.h5"
    overwrite: bool = False  # replace an existing recording of that name

    @property
    def out(self) -> Path:
        return self.tmp / self.out_name

    def log(self, name: str) -> Path:
        """The per-sample truth an emulator wrote (name: im3d, optitrack, leap)."""
        return self.tmp / f"{Path(self.out_name).stem}.{name}.npz"

    def stderr_of(self, name: str) -> Path:
        """What the server or client printed (name: server, client)."""
        return self.tmp / f"{Path(self.out_name).stem}.{name}.log"

    def launch(self) -> None:
        """Start everything; the emulators first and together, so that no set-up work overlaps the session."""
        deadline = time.monotonic() + self.lead_s
        common = ["--session", self.session, "--duration", str(self.duration), "--seed", str(self.seed)]
        common.append("--start-from-stdin")  # told when everything is up, below
        leap_port = free_udp_port()
        self.start_emulator(
            "im3d",
            common,
            "--socket",
            "0",
            "--rate",
            str(self.im3d_rate),
            "--clock-offset",
            "7.0",
            "--drift-ppm",
            "40",
            "--frame-type",
            self.im3d_frame_type,
        )
        self.start_emulator("optitrack", common, "--port", "0", *self.optitrack, *self.optical_noise)
        self.start_emulator(
            "leap", common, "--to", str(leap_port), "--format", self.leap_format, *self.optical_noise, *self.leap
        )
        im3d_url = read_port(self.procs["im3d"])
        natnet_port = read_port(self.procs["optitrack"])
        assert self.procs["leap"].stdout.readline().strip() == "ready", "the Leap emulator did not start"
        self.server_err = open(self.stderr_of("server"), "w")
        self.procs["server"] = start(server_command(im3d_url, f"127.0.0.1:{natnet_port}", 0.5), stderr=self.server_err)
        server_port = read_port(self.procs["server"])
        self.server_port = int(server_port)
        self.client_err = open(self.stderr_of("client"), "w")
        self.procs["client"] = start(
            client_command(
                f"127.0.0.1:{server_port}",
                TOKEN,
                f"emulated:{leap_port}",
                self.out,
                "--status",
                "0.2",
                "--clock-offset",
                str(self.client_clock_offset),
                *(["--overwrite"] if self.overwrite else []),
                *self.client_args,
            ),
            stderr=self.client_err,
        )
        while "recording to" not in self.stderr_of("client").read_text():
            if self.procs["client"].poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(
                    f"the rig's set-up outlasted its {self.lead_s:.1f} s lead, or the "
                    f"client failed:\n{self.stderr_of('client').read_text()[-1000:]}"
                )
            time.sleep(0.05)
        self.start_at = time.monotonic() + self.start_margin_s
        for name in ("im3d", "optitrack", "leap"):  # one start for all three: they watch the same motion
            stdin = self.procs[name].stdin
            assert stdin is not None, "emulators are started with stdin=PIPE (start_emulator)"
            stdin.write(f"{self.start_at:.6f}\n")
            stdin.flush()

    def start_emulator(self, kind: str, common: list[str], *args: str) -> None:
        """Start the emulator of device ``kind`` (im3d, optitrack, leap) with its own ``args``, its per-sample log
        and the session's ``common`` options; quiet on stderr."""
        self.procs[kind] = start(
            ["-m", "maghand.record.emulators", kind, *args, "--log", str(self.log(kind)), *common],
            stderr=subprocess.DEVNULL,
            stdin=subprocess.PIPE,
        )

    def stop_server_when_done(self, timeout: float = 60.0) -> None:
        """Wait for the emulators to finish, then stop the server cleanly (SIGTERM); the client follows."""
        for name in ("im3d", "optitrack", "leap"):
            self.procs[name].wait(timeout=timeout)
        self.procs["server"].terminate()
        self.procs["server"].wait(timeout=20)
        self.procs["client"].wait(timeout=20)

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            for stream in (proc.stdout, proc.stdin):
                if stream:
                    try:
                        stream.close()
                    except BrokenPipeError:  # the emulator exited before reading its start
                        pass
        for f in (getattr(self, "server_err", None), getattr(self, "client_err", None)):
            if f:
                f.close()


def expected_valid(log, session_t: np.ndarray, gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """From an emulator's own log, in true session time: where a frame should be valid for that source
    (the sent samples either side both valid and at most ``gap_s`` apart), and the distance (s) from
    each frame to the nearer of them."""
    t, ok = log["session_t"][log["sent"]], log["valid"][log["sent"]]
    before = np.searchsorted(t, session_t, side="right") - 1
    inside = (before >= 0) & (before + 1 < t.size)
    b = np.clip(before, 0, t.size - 2)
    nearest = np.minimum(np.abs(session_t - t[b]), np.abs(t[b + 1] - session_t))
    return inside & ok[b] & ok[b + 1] & (t[b + 1] - t[b] <= gap_s), nearest


def score(rig: Rig, gap_s: float = 0.030) -> dict:
    """A rig's recording against the simulated world and the emulators' logs.

    Returns the recording, the true session time and pose of each frame, the
    errors of the merged ground truth on valid frames, and per optical source:
    the validity it should have had, where the recorded flag differs, and its
    time error: the shift dt (s) that best explains the recorded values as the
    truth at t + dt (least squares on e = recorded - true ~ velocity * dt).
    """
    from scipy.spatial.transform import Rotation

    from maghand.io import recording
    from maghand.record.world import World

    rec = recording.load(rig.out)
    session_t = np.load(rig.log("im3d"))["session_t"][rec.extras["sequence"].astype(int)]
    world = World(rig.session, rig.duration, rig.seed)
    truth, h = world.pose(session_t), 1e-3
    velocity = (world.pose(session_t + h) - world.pose(session_t - h)) / (2 * h)
    v = rec.valid
    out = {
        "rec": rec,
        "session_t": session_t,
        "truth": truth,
        "position_error_m": np.linalg.norm(rec.pose[v, :3] - truth[v, :3], axis=1),
        "rotation_error_deg": np.degrees(
            (Rotation.from_quat(rec.pose[v, 3:7]).inv() * Rotation.from_quat(truth[v, 3:7])).magnitude()
        ),
        "finger_error_deg": np.abs(rec.pose[v, 7:] - truth[v, 7:]),
    }
    for source, columns in (("optitrack", slice(0, 3)), ("leap", slice(7, 32))):
        log = np.load(rig.log(source))
        expected, nearest = expected_valid(log, session_t, gap_s)
        error, speed = (rec.pose[v, columns] - truth[v, columns]).ravel(), velocity[v, columns].ravel()
        out[source] = {
            "log": log,
            "expected": expected,
            "nearest_s": nearest,
            "mismatch": rec.extras[f"{source}_valid"].astype(bool) != expected,
            "time_error_s": float(error @ speed / (speed @ speed)),
        }
    return out


@error_boundary("python -m maghand.record.rig")
def main(argv=None) -> int:
    import argparse

    from maghand.config import help_formatter

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=help_formatter())
    parser.add_argument("--out", type=Path, default=Path("data/recorded/sim.h5"), help="the recording to write")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    parser.add_argument("--duration", type=positive_float, default=20.0, help="session length, s")
    parser.add_argument("--session", choices=("paper", "free"), default="paper", help="the simulated motion")
    parser.add_argument("--seed", type=seed, default=3, help="seed of the motion and the emulators' faults")
    parser.add_argument("--rate", type=in_range(float, 1, 1000), default=60.0, help="IM3D frames/s")
    parser.add_argument(
        "--noise",
        action="store_true",
        help="the optical systems' own noise (OptiTrack 0.2 mm / 0.1 deg, Leap 2 deg) as in a lab",
    )
    args = parser.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rig = Rig(
        args.out.parent,
        duration=args.duration,
        seed=args.seed,
        session=args.session,
        im3d_rate=args.rate,
        out_name=args.out.name,
        overwrite=args.overwrite,
    )
    if args.noise:
        rig.optical_noise = ()  # the emulators' defaults: a lab's noise
    try:
        rig.launch()
        from maghand.logs import progress

        for _ in progress(range(int(np.ceil(args.duration))), "recording", unit="s"):  # a bar on a terminal
            if rig.procs["im3d"].poll() is not None:
                break
            time.sleep(1.0)
        rig.stop_server_when_done(timeout=args.duration + 60)
    finally:
        rig.kill_all()
    print(rig.stderr_of("client").read_text().rstrip().splitlines()[-1].strip())
    return rig.procs["client"].returncode


if __name__ == "__main__":
    sys.exit(main())
