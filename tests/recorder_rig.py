"""A loopback recording rig for the tests: three emulators and the two recorder processes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "test-token-123"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=kw.pop("stderr", None),
                            text=True, env=env, **kw)


def read_port(proc: subprocess.Popen) -> str:
    line = proc.stdout.readline()
    assert line.startswith("port: "), f"expected a port line, got {line!r}"
    return line.split(": ", 1)[1].strip()


@dataclass
class Rig:
    """Processes and files of one loopback recording."""

    tmp: Path
    duration: float = 6.0
    seed: int = 3
    session: str = "paper"
    im3d_rate: float = 60.0
    optitrack: tuple = ("--clock-offset", "123.4", "--drift-ppm", "80", "--jitter-ms", "2", "--loss", "0.03",
                        "--dropout", "0.05", "--dropout-frames", "8", "--position-noise", "0", "--rotation-noise", "0")
    leap: tuple = ("--clock-offset", "55.5", "--drift-ppm", "-60", "--jitter-ms", "3", "--loss", "0.03",
                   "--dropout", "0.05", "--dropout-frames", "8", "--finger-noise", "0")
    client_clock_offset: float = 37.25
    lead_s: float = 4.0
    procs: dict = field(default_factory=dict)

    @property
    def out(self) -> Path:
        return self.tmp / "session.h5"

    def log(self, name: str) -> Path:
        return self.tmp / f"{name}.npz"

    def launch(self, token: str = TOKEN, client_token: str | None = None) -> None:
        start_at = time.monotonic() + self.lead_s
        common = ["--session", self.session, "--duration", str(self.duration), "--seed", str(self.seed),
                  "--start-at", f"{start_at:.6f}"]
        em = ["-m", "maghand.record.emulators"]
        self.procs["im3d"] = start([*em, "im3d", "--socket", "0", "--rate", str(self.im3d_rate), "--clock-offset",
                                    "7.0", "--drift-ppm", "40", "--log", str(self.log("im3d")), *common],
                                   stderr=subprocess.DEVNULL)
        im3d_url = read_port(self.procs["im3d"])
        self.procs["optitrack"] = start([*em, "optitrack", "--port", "0", "--log", str(self.log("optitrack")),
                                         *self.optitrack, *common], stderr=subprocess.DEVNULL)
        natnet_port = read_port(self.procs["optitrack"])
        self.server_err = open(self.tmp / "server.err", "w")
        self.procs["server"] = start(["-m", "maghand.record", "server", "--im3d", im3d_url, "--optitrack",
                                      f"127.0.0.1:{natnet_port}", "--port", "0", "--token", token, "--status", "0.5"],
                                     stderr=self.server_err)
        server_port = read_port(self.procs["server"])
        leap_port = free_udp_port()
        self.client_err = open(self.tmp / "client.err", "w")
        self.procs["client"] = start(["-m", "maghand.record", "client", "--server", f"127.0.0.1:{server_port}",
                                      "--token", client_token or token, "--leap", f"emulated:{leap_port}",
                                      "--out", str(self.out), "--status", "0.2",
                                      "--clock-offset", str(self.client_clock_offset)], stderr=self.client_err)
        self.procs["leap"] = start([*em, "leap", "--to", str(leap_port), "--log", str(self.log("leap")),
                                    *self.leap, *common], stderr=subprocess.DEVNULL)
        self.start_at = start_at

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
            if proc.stdout:
                proc.stdout.close()
        for f in (getattr(self, "server_err", None), getattr(self, "client_err", None)):
            if f:
                f.close()
