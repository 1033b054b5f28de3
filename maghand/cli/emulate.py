"""A simulated IM3D device on a serial port: plays a session in real time, with seeded fault injection.

    maghand emulate --pty                          # a pseudo-terminal; prints its path
    maghand emulate --socket 7777 --rate 120 --frame-type raw
    maghand emulate --pty --session data/paper/eval.h5 --bit-flip 1e-5 --lose 0.01

The session is a simulated one (``--session paper`` or ``free``) or a
recorded HDF5 file. Device timestamps are this host's monotonic clock in
microseconds at each frame's scheduled acquisition (evenly spaced at
``--rate``, even when the player falls behind and catches up), so a reader
on the same machine can measure end-to-end latency. ``--socket`` serves pyserial's
``socket://127.0.0.1:PORT`` (localhost only unless ``--host`` says otherwise).
"""

# ``maghand emulate``'s options and start-up; the emulator itself (its ports, the fault injection, the player) is
# maghand.live.emulator. The docstring above is the command's help.

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import host, in_range, non_negative_int, positive_int, probability, seed
from maghand.cli.options import port as port_number

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from maghand import logs
from maghand.config import command_parser
from maghand.io import protocol
from maghand.io.outputs import OutputUnavailable, check_output, write_text_atomically
from maghand.live.emulator import Faults, PtyPort, SocketPort, load_session, play

log = logging.getLogger(__name__)

#: Frames/s of a simulated session unless ``--rate`` says otherwise (a recording plays at its own rate).
DEFAULT_RATE_HZ = 30.0


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    """``maghand emulate``'s options."""
    parser = command_parser(__doc__, prog)
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--socket", type=port_number, metavar="PORT", help="serve socket://HOST:PORT (0: any free port)")
    parser.add_argument(
        "--host", type=host, default="127.0.0.1", help="interface for --socket (default localhost only)"
    )
    parser.add_argument(
        "--session",
        default="paper",
        help="'paper', 'free', 'calibration' (what a guided calibration asks for), 'two-hands' (14 markers) or a recording .h5",
    )
    parser.add_argument(
        "--frames", type=positive_int, default=498, help="frames of a simulated session (then it ends or loops)"
    )
    parser.add_argument("--seed", type=seed, default=2, help="seed of a simulated session's motion")
    parser.add_argument(
        "--rate",
        type=in_range(float, 1, 1000),
        default=None,
        help=f"frames/s (30 to 240 tested); default a recording's own rate, else {DEFAULT_RATE_HZ:g}",
    )
    parser.add_argument(
        "--frame-type",
        choices=("demodulated", "raw"),
        default="demodulated",
        help="send demodulated amplitudes, or raw ADC blocks the reader demodulates (docs/protocol.md)",
    )
    parser.add_argument("--loop", action="store_true", help="replay the session forever")
    parser.add_argument(
        "--max-frames", type=positive_int, default=None, help="stop after this many frames (with --loop too)"
    )
    parser.add_argument(
        "--start-delay", type=in_range(float, 0.0, 3600.0), default=0.5, help="seconds before the first frame"
    )
    parser.add_argument("--wait-stdin", action="store_true", help="start streaming when a line arrives on stdin")
    parser.add_argument("--fault-seed", type=seed, default=0, help="seed of the injected faults")
    for name, what in FAULT_HELP.items():
        parser.add_argument(f"--{name}", type=probability, default=0.0, help=what)
    parser.add_argument(
        "--stall-s", type=in_range(float, 0.0, 3600.0), default=0.3, help="length of each --stall pause, s"
    )
    parser.add_argument(
        "--close-after", type=non_negative_int, default=0, help="close the port every N frames (socket only)"
    )
    parser.add_argument(
        "--reopen-after", type=in_range(float, 0.0, 3600.0), default=1.0, help="seconds the port stays closed"
    )
    parser.add_argument(
        "--log",
        type=Path,
        default=None,
        help="write the emulator's log (fault counts, decodable sequence numbers) as JSON here",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --log")
    logs.add_arguments(parser)
    return parser


#: The fault options of ``maghand emulate`` and what each injects.
FAULT_HELP = {
    "bit-flip": "probability that each byte has one bit flipped",
    "drop-byte": "probability that each byte is left out",
    "garbage": "probability of random bytes before a frame",
    "truncate": "probability that a frame is cut short",
    "lose": "probability that a frame is not sent (its sequence number still advances)",
    "stall": "probability of a --stall-s pause before a frame",
}


def summary(frames: int, seconds: float, record: dict | None = None) -> str:
    """The emulator's line at exit: frames sent, for how long, at what rate, and (with ``--log``) the faults."""
    line = f"sent {frames} frames in {seconds:.1f} s ({frames / max(seconds, 1e-9):.1f} frames/s)"
    if record:
        faults = ("lost", "altered", "stalls", "port_closes")
        line += "; " + ", ".join(f"{name.replace('_', ' ')} {record.get(name, 0)}" for name in faults)
    return line


@error_boundary("maghand emulate")
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, "emulator")
    if args.log is not None:
        check_output(args.log, (args.session,), args.overwrite, "--log")
    voltages, frequencies, own_rate = load_session(args.session, args.frames, args.seed)
    if args.rate is None and own_rate is not None and 1 <= own_rate <= 1000:
        args.rate = own_rate
        log.info(f"{args.session}: played at its own {own_rate:.6g} frames/s (--rate to change it)")
    elif args.rate is None:
        if own_rate is not None:
            log.warning(
                f"{args.session}: its rate {own_rate:.6g} frames/s is outside 1-1000; played at {DEFAULT_RATE_HZ:g}"
            )
        args.rate = DEFAULT_RATE_HZ
    faults = Faults(
        args.bit_flip,
        args.drop_byte,
        args.garbage,
        args.truncate,
        args.lose,
        args.stall,
        args.stall_s,
        args.close_after,
        args.reopen_after,
    )
    if args.close_after and args.pty:
        parser.error("--close-after needs --socket: a pseudo-terminal cannot come back under the same path")
    try:
        port = PtyPort() if args.pty else SocketPort(args.socket, args.host)
    except OSError as err:  # the port taken, or an address not of this machine
        where = "a pseudo-terminal" if args.pty else f"--socket {args.host}:{args.socket}"
        raise OutputUnavailable(f"{where} cannot be opened: {err.strerror or err}") from err
    print(f"port: {port.url}", flush=True)
    kind = protocol.FRAME_RAW if args.frame_type == "raw" else protocol.FRAME_DEMODULATED
    if args.wait_stdin:
        sys.stdin.readline()
    time.sleep(args.start_delay)
    started = time.monotonic()
    try:
        record: dict | None = {} if args.log else None
        try:
            n = play(
                port,
                voltages,
                frequencies,
                args.rate,
                kind,
                faults,
                args.fault_seed,
                args.loop,
                args.max_frames,
                record=record,
            )
            log.info(summary(n, time.monotonic() - started, record))
        finally:
            if record is not None:
                write_text_atomically(args.log, json.dumps(record))
                log.info(f"wrote {args.log}")
        port.drain()  # the reader has every byte before the port disappears
    except KeyboardInterrupt:
        pass
    finally:
        (port.shutdown if isinstance(port, SocketPort) else port.close)()
    return 0


if __name__ == "__main__":
    sys.exit(main())
