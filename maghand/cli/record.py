"""The two-PC recorder of the paper: ``maghand record server|client|import``.

    # PC 1 (IM3D on a serial port, Motive streaming NatNet):
    maghand record server --im3d /dev/ttyUSB0 --optitrack 127.0.0.1:1510 --bind 192.168.1.10 --token-file t
    # PC 2 (Leap Motion attached; optionally any Lab Streaming Layer stream beside it):
    maghand record client --server 192.168.1.10:9876 --token-file t --leap ultraleap --out data/rec/s1.h5 --lsl EMG
    # sessions recorded elsewhere:
    maghand record import --im3d frames.bin --motive take.csv --leap leap.csv --out data/rec/s2.h5

See docs/recorder.md; emulators for all three devices: python -m maghand.record.emulators.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import sys

from maghand import logs
from maghand.cli.options import (
    DURATION,
    STATUS,
    add_options,
    finite_float,
    host,
    host_port,
    in_range,
    port,
    positive_float,
    option,
    positive_int,
    clock_offset_s,
    timeout_s,
)
from maghand.record.wire import SEND_TIMEOUT_S


#: A marker's resonant frequency, Hz: above 0 and below the raw frames' Nyquist frequency (256 kHz).
FREQUENCY = in_range(float, 0, 256_000, low_open=True, high_open=True)
#: A coil's pitch or radius, m.
LENGTH = in_range(float, 0.001, 1.0)

#: Options that more than one of the recorder's subcommands take, declared once.
MOTIVE_UP = option("--motive-up", choices=("y", "z"), default="y", help="Motive's up axis")
FREQUENCIES = option(
    "--frequencies",
    type=FREQUENCY,
    nargs="+",
    default=None,
    help="marker resonant frequencies, Hz (for raw ADC frames and the recording; default the "
    "paper's markers, maghand.forward.physics.MarkerSet)",
)
GAPS = (
    option(
        "--optitrack-gap",
        type=positive_float,
        default=0.030,
        help="widest OptiTrack bracket interpolated across, s (default 30 ms: 2 lost frames at 120 Hz)",
    ),
    option("--leap-gap", type=positive_float, default=0.030, help="widest Leap bracket interpolated across, s"),
)


def address(text: str) -> str:
    """An argparse type: ``HOST:PORT`` (maghand.cli.options.host_port), kept as the text."""
    host_port(text)
    return text


def leap_spec(text: str) -> str:
    """An argparse type: ``ultraleap`` or ``emulated:PORT`` (PORT 0-65535; 0: any free)."""
    kind, _, number = text.partition(":")
    if text != "ultraleap" and not (kind == "emulated" and number.isdigit() and int(number) <= 65535):
        raise argparse.ArgumentTypeError(
            f"must be 'ultraleap' or 'emulated:PORT' (PORT 0-65535, 0: any free), got {text!r}"
        )
    return text


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from maghand.config import help_formatter

    formatter = help_formatter()
    parser = argparse.ArgumentParser(prog=prog or "maghand record", description=__doc__, formatter_class=formatter)
    logs.add_arguments(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, summary, options in (
        ("server", "read IM3D and OptiTrack, stream them to the client", server_options),
        ("client", "receive the stream, read Leap Motion, align and record", client_options),
        ("import", "merge logs recorded elsewhere into one recording", import_options),
    ):
        options(sub.add_parser(name, help=summary, description=summary, formatter_class=formatter))
    return parser


def token_options(p: argparse.ArgumentParser) -> None:
    """The options the server and the client share: the token, the status line, the duration, the clock."""
    p.add_argument("--token", default=None, help="shared token (or --token-file, or $MAGHAND_RECORD_TOKEN)")
    p.add_argument("--token-file", default=None, help="a file holding the shared token (kept out of the process list)")
    clock = "add N s to this host's clock (testing: two processes on one PC act as two PCs)"
    add_options(p, (STATUS, DURATION, option("--clock-offset", type=clock_offset_s, default=0.0, help=clock)))


def server_options(server: argparse.ArgumentParser) -> None:
    from maghand.layout import CoilArray

    server.add_argument("--im3d", required=True, help="serial port or pyserial URL of the IM3D tracker")
    server.add_argument("--optitrack", type=address, default="127.0.0.1:1510", help="Motive's NatNet HOST:COMMAND_PORT")
    server.add_argument("--rigid-body", type=positive_int, default=1, help="Motive rigid-body id of the palm")
    server.add_argument("--natnet-local", type=host, default="127.0.0.1", help="this PC's address on Motive's network")
    server.add_argument(
        "--natnet-multicast",
        type=host,
        default=None,
        metavar="GROUP",
        help="join Motive's multicast stream (e.g. 239.255.42.99) instead of unicast",
    )
    add_options(server, (MOTIVE_UP, FREQUENCIES))
    server.add_argument("--coil-pitch", type=LENGTH, default=CoilArray().pitch, help="pickup-coil pitch, m")
    server.add_argument("--coil-radius", type=LENGTH, default=CoilArray().radius, help="pickup-coil radius, m")
    server.add_argument(
        "--bind",
        type=host,
        default="127.0.0.1",
        help="interface to listen on (default localhost only; the client PC's network needs "
        "an explicit address, e.g. 0.0.0.0)",
    )
    server.add_argument("--port", type=port, default=9876, help="TCP port (0: any free)")
    server.add_argument(
        "--backlog",
        type=in_range(float, 1, 3600),
        default=60.0,
        help="seconds of samples kept while no client is there",
    )
    server.add_argument(
        "--send-timeout",
        type=timeout_s,
        default=SEND_TIMEOUT_S,
        help="a client that takes no data for this many seconds is dropped (its seat freed)",
    )
    token_options(server)


def client_options(client: argparse.ArgumentParser) -> None:
    client.add_argument("--server", type=address, default="127.0.0.1:9876", help="HOST:PORT of the record server")
    client.add_argument(
        "--leap", type=leap_spec, default="ultraleap", help="'ultraleap' (the Python bindings) or 'emulated:UDP_PORT'"
    )
    client.add_argument("--out", required=True, help="the recording to write (.h5)")
    client.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    client.add_argument("--hand", choices=("right", "left"), default="right", help="the hand that is recorded")
    add_options(client, GAPS)
    client.add_argument(
        "--lsl",
        default=None,
        metavar="NAME",
        help="also record this Lab Streaming Layer stream (any numeric stream: another tracker, EMG, "
        "a glove), interpolated at the frames' times (extras lsl, lsl_valid, lsl_gap_s)",
    )
    client.add_argument(
        "--lsl-gap",
        type=positive_float,
        default=0.100,
        help="widest bracket of the LSL stream interpolated across, s (default 100 ms)",
    )
    client.add_argument("--stale", type=positive_float, default=0.25, help="a source silent this long (s) is missing")
    token_options(client)


def import_options(imp: argparse.ArgumentParser) -> None:
    imp.add_argument("--im3d", required=True, help="IM3D frame log: the raw serial byte stream (.bin)")
    imp.add_argument(
        "--motive", default=None, help="Motive rigid-body CSV export (without it and --leap: no ground truth)"
    )
    imp.add_argument(
        "--leap",
        default=None,
        help="Leap bone-rotation log, .csv or .json/.jsonl (without it and --motive: no ground truth)",
    )
    imp.add_argument("--out", required=True, help="the recording to write (.h5)")
    imp.add_argument("--overwrite", action="store_true", help="replace an existing --out (never an input)")
    imp.add_argument("--rigid-body", default=None, help="rigid-body name in the Motive CSV (default: the only one)")
    add_options(imp, (MOTIVE_UP,))
    imp.add_argument("--hand", choices=("right", "left"), default="right", help="the hand that was recorded")
    imp.add_argument(
        "--motive-offset", type=finite_float, default=0.0, help="s to add to Motive times to put them on the IM3D clock"
    )
    imp.add_argument("--leap-offset", type=finite_float, default=0.0, help="s to add to Leap times (IM3D clock)")
    add_options(imp, (FREQUENCIES, *GAPS))


def check_frequencies(parser: argparse.ArgumentParser, frequencies: list[float]) -> None:
    """The markers' frequencies: one hand's 7 or two hands' 14, all different (else argparse's error, exit 2)."""
    if len(frequencies) not in (7, 14) or len(set(frequencies)) != len(frequencies):
        parser.error(f"--frequencies: give 7 (one hand) or 14 (two hands) different frequencies, got {frequencies}")


@error_boundary("maghand record")
def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from maghand.config import settings_from

    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, {"server": "record server", "client": "record client"}.get(args.command))
    if getattr(args, "frequencies", "") is None:  # the default, read from the physics only when a command runs
        from maghand.forward.physics import MarkerSet

        args.frequencies = list(MarkerSet().frequencies_hz)
    if args.command in ("server", "import"):
        check_frequencies(parser, args.frequencies)
    if args.command == "server" and not args.coil_radius < args.coil_pitch / 2:
        parser.error(f"--coil-radius {args.coil_radius} m must be below half --coil-pitch {args.coil_pitch} m")
    if args.command == "server":
        from maghand.record.server import ServerSettings, main as server_main

        return server_main(settings_from(ServerSettings, args, leave=("command",)))
    from maghand.io.outputs import check_output

    if args.command == "client":
        check_output(args.out, (args.token_file,), args.overwrite)  # before the server is reached: nothing written over
        from maghand.record.client import ClientSettings, main as client_main

        return client_main(settings_from(ClientSettings, args, leave=("command", "overwrite")))
    from maghand.io.recording import RecordingError
    from maghand.record.importers import import_session

    check_output(args.out, (args.im3d, args.motive, args.leap), args.overwrite)  # before the logs are read
    try:
        rec = import_session(
            args.im3d,
            args.motive,
            args.leap,
            hand=args.hand,
            frequencies_hz=args.frequencies,
            rigid_body=args.rigid_body,
            motive_up=args.motive_up,
            motive_offset_s=args.motive_offset,
            leap_offset_s=args.leap_offset,
            optitrack_gap_s=args.optitrack_gap,
            leap_gap_s=args.leap_gap,
        )
    except (ValueError, RecursionError) as err:  # a malformed log, named by its parser
        raise RecordingError(str(err) if isinstance(err, ValueError) else "a log is nested too deeply") from err
    from maghand.io import recording

    recording.save(rec, args.out)
    print(f"{args.out}: {rec.n_frames} frames, {int(rec.valid.sum())} valid")
    return 0


if __name__ == "__main__":
    sys.exit(main())
