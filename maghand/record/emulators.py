"""Stand-ins for the recorder's three devices, all observing one simulated hand (maghand.record.world).

    python -m maghand.record.emulators im3d --socket 7777 --rate 60 --start-at T
    python -m maghand.record.emulators optitrack --port 1510 --start-at T --loss 0.01 --dropout 0.03
    python -m maghand.record.emulators leap --to 6438 --start-at T --format unity

``--start-at`` is the session's time zero on this host's monotonic clock
(``python -c "import time; print(time.monotonic() + 3)"``), so that separate
processes watch the same motion (give all three the same ``--session``,
``--duration`` and ``--seed``); by default it is 1 s after start-up. With
``--start-from-stdin`` an emulator sets itself up, then reads that start from a
line of its standard input (maghand.record.rig tells all three once the client
is recording). Each
device has its own clock (``--clock-offset`` s and ``--drift-ppm``) and rate;
the optical ones add latency jitter (``--jitter-ms``: mean of an exponential
extra delay, which also makes frames arrive in bursts), packet loss
(``--loss``) and bursty dropouts while markers are occluded (``--dropout``,
``--dropout-frames``). ``--log FILE.npz`` writes, per sample, its session
time, device time, when it was due to be written (host monotonic s), valid
flag and whether it was sent: the truth a test checks the merged recording
against. Everything binds to localhost. The lines an emulator prints on
standard output (its port, ``ready``) are flushed at once: a rig reads them
through a pipe before it starts the session.

- ``im3d``: the live adapter's serial protocol on a pty or ``socket://``
  (maghand.live.emulator), voltages from the simulator at each frame's time.
- ``optitrack``: a NatNet 4.1 server (unicast) streaming rigid body 1 in
  Motive's Y-up frame; tracking-valid drops during occlusion.
- ``leap``: JSON frames over UDP to a localhost port, ``--format unity``
  (the paper's 0-360 degree Euler angles) or ``leapc`` (bone quaternions);
  a lost hand is a frame with no hands.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.errors import MaghandError
from maghand.cli.options import (
    finite_float,
    host,
    in_range,
    non_negative_float,
    port,
    positive_float,
    probability,
    seed,
)

import argparse
import select
import socket
import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from maghand import logs
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, PALM_SLICE
from maghand.record.world import World
from maghand.sim.groundtruth import GroundTruthModel


@dataclass(frozen=True)
class DeviceClockModel:
    """A device's clock: ``device = offset_s + (1 + drift_ppm * 1e-6) * session_time``, s."""

    offset_s: float = 0.0
    drift_ppm: float = 0.0

    def device_time(self, session_t: float | np.ndarray) -> np.ndarray:
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * np.asarray(session_t, dtype=float)

    def session_time(self, device_t: np.ndarray) -> np.ndarray:
        return (np.asarray(device_t, dtype=float) - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)


@dataclass
class Schedule:
    """When each sample of a stream is measured (session time, s) and written (host monotonic, s)."""

    session_t: np.ndarray
    device_t: np.ndarray
    send_at: np.ndarray

    @classmethod
    def make(
        cls,
        rate_hz: float,
        duration_s: float,
        clock: DeviceClockModel,
        start_at: float,
        jitter_ms: float,
        rng: np.random.Generator,
        latency_ms: float = 0.5,
    ) -> "Schedule":
        """Samples evenly spaced on the device's own clock; sent in order after a latency plus jitter."""
        device_t = clock.device_time(0.0) + np.arange(0.0, duration_s, 1.0 / rate_hz)
        session_t = clock.session_time(device_t)
        delay = latency_ms * 1e-3 + (rng.exponential(jitter_ms * 1e-3, session_t.size) if jitter_ms > 0 else 0.0)
        send_at = np.maximum.accumulate(start_at + session_t + delay)  # a link delivers in order
        return cls(session_t, device_t, send_at)

    def started(self, start_at: float) -> "Schedule":
        """This schedule made with start 0, moved to a session that starts at ``start_at`` (host monotonic s)."""
        return replace(self, send_at=self.send_at + start_at)


def wait_until(t_monotonic: float) -> None:
    delay = t_monotonic - time.monotonic()
    if delay > 0:
        time.sleep(delay)


def write_log(path, schedule: Schedule, valid: np.ndarray, sent: np.ndarray, **extra) -> None:
    """The per-sample truth of what was sent (session and device times, s; when each was due to be written,
    host monotonic s; valid and sent flags; ``extra`` arrays), as .npz at ``path`` (numpy's suffix added if
    missing), written under a temporary name renamed into place."""
    if path:
        import io

        from maghand.io.outputs import write_bytes_atomically

        data = io.BytesIO()
        np.savez(
            data,
            session_t=schedule.session_t,
            device_t=schedule.device_t,
            send_at=schedule.send_at,
            valid=valid,
            sent=sent,
            **extra,
        )
        write_bytes_atomically(path if str(path).endswith(".npz") else f"{path}.npz", data.getbuffer())


@dataclass(frozen=True)
class EmulatorSettings:
    """One emulated device of the recorder's rig (``python -m maghand.record.emulators DEVICE``'s options).

    Attributes:
        device: ``im3d``, ``optitrack`` or ``leap``.
        session: simulated motion protocol, ``paper`` or ``free``.
        duration: session length, s.
        seed: motion seed (the same for all three emulators of one rig).
        hand: ``right`` or ``left``.
        start_at: session start on this host's monotonic clock, s (None: one second from now).
        start_from_stdin: wait, once everything is computed, for the session start (host monotonic s) on a line
            of standard input instead (a rig that starts its processes first and tells them when all are ready).
        rate: samples per second, 1/s.
        clock_offset: the device clock's offset, s.
        drift_ppm: the device clock's rate error, parts per million.
        fault_seed: seed of noise, jitter, loss and dropouts.
        host: interface (im3d) or destination (leap), localhost by default.
        log: write the per-sample truth of what was sent to this .npz (None: no log).
        pty: im3d: serve a pseudo-terminal.
        socket: im3d: serve ``socket://HOST:PORT`` (0: any free port).
        frame_type: im3d: ``demodulated`` or ``raw``.
        loss: fraction of frames lost on the link.
        jitter_ms: mean extra latency, ms (exponential).
        dropout: fraction of frames lost to occlusion.
        dropout_frames: mean occlusion burst, frames.
        position_noise: palm position noise, m.
        rotation_noise: palm rotation noise, degrees.
        finger_noise: finger angle noise, degrees.
        port: optitrack: NatNet command port (0: any free).
        up: optitrack: Motive's up axis.
        to: leap: UDP port of the recorder client's Leap source.
        format: leap: ``unity`` or ``leapc`` packets.
    """

    # a field list, one field an option: alike in shape to the client's and server's settings, no shared logic
    device: str
    session: str = "paper"
    duration: float = 20.0
    seed: int = 0
    hand: str = "right"
    start_at: float | None = None
    start_from_stdin: bool = False
    rate: float = 60.0
    clock_offset: float = 0.0
    drift_ppm: float = 0.0
    fault_seed: int = 1
    host: str = "127.0.0.1"
    log: str | None = None
    pty: bool = False
    socket: int | None = None
    frame_type: str = "demodulated"
    loss: float = 0.0
    jitter_ms: float = 2.0
    dropout: float = 0.03
    dropout_frames: float = 6.0
    position_noise: float = 0.0
    rotation_noise: float = 0.0
    finger_noise: float = 0.0
    port: int = 1510
    up: str = "y"
    to: int | None = None
    format: str = "unity"


class StartError(MaghandError, ValueError):
    """``--start-from-stdin``: standard input closed before the session's start came, or gave no time."""


def session_start(args: EmulatorSettings, sock: socket.socket | None = None, answer=None) -> float:
    """The session's time zero on this host's monotonic clock, s: ``start_at``, which main sets when not given,
    or with ``start_from_stdin`` the first line of standard input (``sock``'s requests answered by ``answer(sock)``
    while it waits: a NatNet client connects before the session starts)."""
    if not args.start_from_stdin:
        if args.start_at is None:
            raise ValueError("the emulator's start_at is not set (main sets it to one second from now)")
        return args.start_at
    while True:
        ready, _, _ = select.select([sys.stdin, *([sock] if sock is not None else [])], [], [])
        if sock is not None and sock in ready:
            answer(sock)
        if sys.stdin in ready:
            line = sys.stdin.readline()
            if not line:
                raise StartError("--start-from-stdin: standard input closed before the session's start time came")
            try:
                start = float(line)
            except ValueError:
                start = float("nan")
            if not np.isfinite(start):
                raise StartError(f"--start-from-stdin: expected the session's start time (s), got {line.strip()!r}")
            return start


def run_im3d(args: EmulatorSettings, world: World, rng: np.random.Generator) -> int:
    from maghand.io import protocol
    from maghand.live import emulator
    from maghand.sim.simulator import Simulator

    if not args.pty and args.socket is None:
        raise ValueError("the im3d emulator serves a pseudo-terminal (pty) or a socket port: neither is set")
    sim = Simulator()
    clock = DeviceClockModel(args.clock_offset, args.drift_ppm)
    n = int(args.duration * args.rate)
    session_t = np.arange(n) / args.rate
    voltages = sim.voltages(world.pose(session_t), rng=rng)
    port = emulator.PtyPort() if args.socket is None else emulator.SocketPort(args.socket, args.host)  # else pty
    print(f"port: {port.url}", flush=True)
    kind = protocol.FRAME_RAW if args.frame_type == "raw" else protocol.FRAME_DEMODULATED
    faults = emulator.Faults()  # the serial faults are maghand.live.emulator's business; here the link is clean
    start_at = session_start(args)  # everything computed and the port open: the session can start

    def stamp_us(scheduled_monotonic_s: float) -> int:
        return int(round(float(clock.device_time(scheduled_monotonic_s - start_at)) * 1e6))

    write_log(
        args.log,
        Schedule(session_t, clock.device_time(session_t), start_at + session_t),
        np.ones(n, bool),
        np.ones(n, bool),
    )
    try:
        sent = emulator.play(
            port,
            voltages,
            list(sim.tracker.markers.frequencies_hz),
            args.rate,
            kind,
            faults,
            args.fault_seed,
            start=start_at,
            stamp_us=stamp_us,
        )
        print(f"im3d: sent {sent} frames", file=sys.stderr)  # stderr is line-buffered (Python >= 3.9)
        port.drain()  # every byte read before the port disappears, however busy the machine is
    finally:
        (port.shutdown if isinstance(port, emulator.SocketPort) else port.close)()
    return 0


def optical_stream(
    args: EmulatorSettings, world: World, rng: np.random.Generator
) -> tuple[Schedule, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What an optical emulator will send: its schedule on its own clock, the true and observed poses (N, 32)
    (noise, occlusion dropouts), the valid flags (N,) and the packets lost on the link (N,)."""
    clock = DeviceClockModel(args.clock_offset, args.drift_ppm)
    schedule = Schedule.make(args.rate, args.duration, clock, 0.0, args.jitter_ms, rng)  # from the start: started()
    model = GroundTruthModel(
        position_std_m=args.position_noise,
        rotation_std_deg=args.rotation_noise,
        finger_std_deg=args.finger_noise,
        dropout_fraction=args.dropout,
        dropout_mean_frames=args.dropout_frames,
    )
    truth = world.pose(schedule.session_t)
    observed, valid = model.observe(truth, rng)
    return schedule, truth, observed, valid, rng.random(valid.size) < args.loss


def run_optitrack(args: EmulatorSettings, world: World, rng: np.random.Generator) -> int:
    from maghand.record import optitrack

    schedule, truth, observed, valid, lost = optical_stream(args, world, rng)
    frame = optitrack.MotiveFrame(up=args.up)
    pos_m, quat_m = frame.from_array(
        np.nan_to_num(observed[:, PALM_POSITION_SLICE]),
        np.where(valid[:, None], observed[:, PALM_QUATERNION_SLICE], [0, 0, 0, 1]),
    )
    pos_m[~valid] = 0.0  # Motive streams zeros for an untracked rigid body
    sent = np.zeros(valid.size, bool)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((args.host, args.port))
    bound_port = sock.getsockname()[1]  # the one chosen where --port 0 asked for any free port
    print(f"port: {bound_port}", flush=True)
    client = None  # the last to connect, streamed to

    def answer(sock: socket.socket) -> None:
        nonlocal client
        data, addr = sock.recvfrom(65536)
        if optitrack.parse_request(data) == optitrack.NAT_CONNECT:
            client = addr
            sock.sendto(optitrack.pack_server_info(data_port=bound_port), addr)  # unicast: data from this socket

    schedule = schedule.started(session_start(args, sock, answer))
    try:
        for j in range(valid.size):
            while True:  # answer requests until this frame is due
                timeout = max(schedule.send_at[j] - time.monotonic(), 0.0)
                ready, _, _ = select.select([sock], [], [], timeout)
                if not ready:
                    break
                answer(sock)
            if client is None or lost[j]:
                continue
            packet = optitrack.pack_frame(
                j,
                float(schedule.device_t[j]),
                1,
                pos_m[j],
                quat_m[j],
                bool(valid[j]),
                clock_ticks=int(schedule.device_t[j] * 1e7),
            )
            sock.sendto(packet, client)
            sent[j] = True
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        write_log(args.log, schedule, valid, sent, pose_true=truth[:, PALM_SLICE])
    print(f"optitrack: sent {sent.sum()} of {sent.size} frames", file=sys.stderr)
    return 0


def run_leap(args: EmulatorSettings, world: World, rng: np.random.Generator) -> int:
    from maghand.record import leap

    schedule, truth, observed, valid, lost = optical_stream(args, world, rng)
    noisy = truth.copy()
    noisy[:, FINGER_SLICE] = np.where(valid[:, None], observed[:, FINGER_SLICE], truth[:, FINGER_SLICE])
    palm, bones = leap.bones_from_pose(noisy, world.hand) if args.format == "leapc" else (None, None)
    sent = np.zeros(valid.size, bool)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target = (args.host, args.to)
    print("ready", flush=True)  # everything is computed: the session can start
    schedule = schedule.started(session_start(args))
    try:
        for j in range(valid.size):
            wait_until(schedule.send_at[j])
            if lost[j]:
                continue
            packet = leap.encode_frame(
                j,
                int(round(schedule.device_t[j] * 1e6)),
                world.side,
                bool(valid[j]),
                args.format,
                angles_deg=noisy[j, FINGER_SLICE],
                palm=None if palm is None else palm[j],
                bones=None if bones is None else bones[j],
            )
            sock.sendto(packet, target)
            sent[j] = True
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
        write_log(args.log, schedule, valid, sent, finger_true=truth[:, FINGER_SLICE])
    print(f"leap: sent {sent.sum()} of {sent.size} frames", file=sys.stderr)
    return 0


@error_boundary("python -m maghand.record.emulators")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="device", required=True)
    rates = {"im3d": 60.0, "optitrack": 120.0, "leap": 110.0}
    for name in ("im3d", "optitrack", "leap"):
        p = sub.add_parser(name)
        p.add_argument("--session", choices=("paper", "free"), default="paper", help="simulated motion protocol")
        p.add_argument("--duration", type=positive_float, default=20.0, help="session length, s")
        p.add_argument("--seed", type=seed, default=0, help="motion seed (the same for all three emulators)")
        p.add_argument("--hand", choices=("right", "left"), default="right")
        start = p.add_mutually_exclusive_group()
        start.add_argument("--start-at", type=finite_float, default=None, help="session start, host monotonic s")
        start.add_argument(
            "--start-from-stdin",
            action="store_true",
            help="once set up, read the session start (host monotonic s) from a line of standard input",
        )
        p.add_argument("--rate", type=in_range(float, 1, 10_000), default=rates[name], help="samples/s")
        p.add_argument("--clock-offset", type=finite_float, default=0.0, help="device clock offset, s")
        p.add_argument("--drift-ppm", type=in_range(float, -1e4, 1e4), default=0.0, help="device clock rate error, ppm")
        p.add_argument("--fault-seed", type=seed, default=1, help="seed of noise, jitter, loss and dropouts")
        p.add_argument("--host", type=host, default="127.0.0.1", help="interface / destination (default localhost)")
        p.add_argument("--log", default=None, help="write the per-sample truth of what was sent (.npz)")
        if name == "im3d":
            where = p.add_mutually_exclusive_group(required=True)
            where.add_argument("--pty", action="store_true")
            where.add_argument("--socket", type=port, metavar="PORT", help="serve socket://HOST:PORT (0: any free)")
            p.add_argument("--frame-type", choices=("demodulated", "raw"), default="demodulated")
            continue
        p.add_argument("--loss", type=probability, default=0.0, help="fraction of frames lost on the link")
        p.add_argument("--jitter-ms", type=non_negative_float, default=2.0, help="mean extra latency, ms (exponential)")
        p.add_argument("--dropout", type=probability, default=0.03, help="fraction of frames lost to occlusion")
        p.add_argument("--dropout-frames", type=positive_float, default=6.0, help="mean occlusion burst, frames")
        p.add_argument(
            "--position-noise", type=non_negative_float, default=0.0002 if name == "optitrack" else 0.0, help="m"
        )
        p.add_argument(
            "--rotation-noise", type=non_negative_float, default=0.1 if name == "optitrack" else 0.0, help="degrees"
        )
        p.add_argument(
            "--finger-noise", type=non_negative_float, default=2.0 if name == "leap" else 0.0, help="degrees"
        )
        if name == "optitrack":
            p.add_argument("--port", type=port, default=1510, help="NatNet command port (0: any free)")
            p.add_argument("--up", choices=("y", "z"), default="y", help="Motive's up axis")
        else:
            p.add_argument(
                "--to",
                type=in_range(int, 1, 65535),
                required=True,
                help="UDP port of the recorder client's Leap source",
            )
            p.add_argument("--format", choices=("unity", "leapc"), default="unity")
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    if args.clock_offset < 0:
        parser.error("--clock-offset must be >= 0 s: device clocks count up from a non-negative value")
    from maghand.config import settings_from

    settings = settings_from(EmulatorSettings, args)
    if settings.start_at is None and not settings.start_from_stdin:
        settings = replace(settings, start_at=time.monotonic() + 1.0)
    world = World(settings.session, settings.duration, settings.seed, settings.hand)
    rng = np.random.default_rng(args.fault_seed)
    return {"im3d": run_im3d, "optitrack": run_optitrack, "leap": run_leap}[settings.device](settings, world, rng)


if __name__ == "__main__":
    sys.exit(main())
