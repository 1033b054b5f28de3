"""The ranges of every command's options, as argparse ``type=`` functions: a value out of range is refused where
it enters, by argparse, with the option's name and exit 2, before any work starts.

One table for every parser (maghand's subcommands, the recorder, ``reproduce/*.py``), as the configuration's
ranges are one table (maghand.config): ``--frames 0``, ``--duration -1``, ``--port 70000`` or ``--bind
300.1.1.1`` never reach the code that would misread them. Each function takes the option's text and returns its
value or raises ``argparse.ArgumentTypeError`` naming the range.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any


def _number(kind: type, text: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def in_range(
    kind: type, low: float | None = None, high: float | None = None, low_open: bool = False, high_open: bool = False
) -> Callable[[str], int | float]:
    """An argparse type: a finite ``kind`` (int or float) within ``low``-``high`` (None: unbounded; ``*_open``: the
    bound itself excluded)."""
    lo = "" if low is None else f"{'above' if low_open else 'at least'} {low:g}"
    hi = "" if high is None else f"{'below' if high_open else 'at most'} {high:g}"
    wanted = " and ".join(part for part in (lo, hi) if part)

    def parse(text: str):
        value = _number(kind, text)
        if (low is not None and (value <= low if low_open else value < low)) or (
            high is not None and (value >= high if high_open else value > high)
        ):
            raise argparse.ArgumentTypeError(f"must be {wanted}, got {text}")
        return value

    parse.__name__ = f"{kind.__name__} ({wanted or 'finite'})"  # argparse names the type in its messages
    return parse


def in_range_or(words: dict[str, Any], kind: type, low: float | None = None, high: float | None = None):
    """An argparse type: one of ``words`` (each to its value) or, as :func:`in_range`, a number within the range;
    a refusal names the range and the words."""
    number = in_range(kind, low, high)

    def parse(text: str):
        if text in words:
            return words[text]
        try:
            return number(text)
        except argparse.ArgumentTypeError as err:
            raise argparse.ArgumentTypeError(f"{err} (or {', '.join(words)})") from None

    parse.__name__ = number.__name__
    return parse


#: The ranges, by meaning. Units are the options' own (s, V, m, frames...): each says which in its help.
finite_float = in_range(float)
positive_int = in_range(int, 1)
non_negative_int = in_range(int, 0)
positive_float = in_range(float, 0, low_open=True)
non_negative_float = in_range(float, 0)
probability = in_range(float, 0, 1)
fraction_below_one = in_range(float, 0, 1, high_open=True)
port = in_range(int, 0, 65535)
#: Physical limits of the options that name a voltage, a residual or a clock (no unit reads 1 kV, a reduced
#: chi-square of a million is no threshold, a host clock a day off is a mistake): beyond them a typo, not a setting.
volts = in_range(float, 0, 1000, low_open=True)
volts_or_zero = in_range(float, 0, 1000)
residual = in_range(float, 0, 1e6, low_open=True)
clock_offset_s = in_range(float, -86400, 86400)
timeout_s = in_range(float, 0, 3600, low_open=True)
seed = in_range(int, 0, 2**32 - 1)

_HOSTNAME = re.compile(r"(?=.{1,253}$)(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*\.?$")


def host(text: str) -> str:
    """An argparse type: an IPv4 or IPv6 address or a host name (``300.1.1.1`` or ``a b`` is neither)."""
    try:
        ipaddress.ip_address(text)
        return text
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", text) or not _HOSTNAME.match(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not an IP address or a host name")
    return text


def host_port(text: str) -> tuple[str, int]:
    """An argparse type: ``HOST:PORT`` (HOST as :func:`host`, PORT 0-65535), as a tuple."""
    name, sep, number = text.rpartition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT")
    return host(name.strip("[]")), int(port(number))


def plain_name(text: str) -> str:
    """An argparse type: a plain file or folder name (a run's): no path separator, not ``.`` or ``..``, not
    hidden, not empty, so that it names a folder inside the one it is joined to."""
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*", text) or text in (".", ".."):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a plain name (letters, digits, '_', '-', '.', '+'; no '/', '..' or leading '.')"
        )
    return text


def add_pose_source(parser: argparse.ArgumentParser) -> None:
    """The ``--source`` option of the commands that read a recording's poses (export, view): its pose or the
    adapter's estimate (maghand.exports.poses_of); None: the pose, or the estimate where no pose is valid."""
    parser.add_argument(
        "--source",
        choices=("pose", "estimate"),
        default=None,
        help="which poses: the recording's pose or the adapter's extras/estimate (default: the pose, or the "
        "estimate where no frame has a valid pose, as in a live recording made with --record)",
    )


def add_hand_choice(parser: argparse.ArgumentParser, what: str) -> None:
    """The ``--hand`` option of the commands that read a recording's estimate (plot, score, view): which hand of
    a two-hand live recording (maghand.io.recording.hand_index); a one-hand recording has only its own."""
    parser.add_argument(
        "--hand",
        choices=("right", "left"),
        default=None,
        help=f"of a two-hand recording, the hand to {what} (default: the first, channels 0-6)",
    )


#: The figure formats the commands write (matplotlib's, by the file's suffix).
FIGURE_SUFFIXES = (".png", ".pdf", ".svg")


def figure_path(text: str):
    """An argparse type: the path of a figure to write, its suffix one of :data:`FIGURE_SUFFIXES`."""
    from pathlib import Path

    path = Path(text)
    if path.suffix.lower() not in FIGURE_SUFFIXES:
        raise argparse.ArgumentTypeError(
            f"{text}: give a {', '.join(FIGURE_SUFFIXES[:-1])} or {FIGURE_SUFFIXES[-1]} file"
        )
    return path


# The option table: an option that more than one command takes is declared here once, as data -------------------


@dataclass(frozen=True)
class Option:
    """One command-line option, declared once: its flags and argparse's ``add_argument`` keywords."""

    flags: tuple[str, ...]
    keywords: Mapping[str, Any]

    def but(self, **changes: Any) -> Option:
        """This option with some keywords changed (the default or help of one command that differs)."""
        return Option(self.flags, {**self.keywords, **changes})


def option(*flags: str, **keywords: Any) -> Option:
    """An :class:`Option` of these flags and ``add_argument`` keywords."""
    return Option(flags, keywords)


def add_options(parser: Any, options: Iterable[Option], title: str | None = None) -> None:
    """Add ``options`` to ``parser`` (an argparse parser or group), in a group of this ``title`` where given."""
    target = parser.add_argument_group(title) if title else parser
    for each in options:
        target.add_argument(*each.flags, **each.keywords)


def overwrite(what: str) -> Option:
    """``--overwrite``: replace the existing outputs ``what`` names (never an input)."""
    return option("--overwrite", action="store_true", help=f"replace an existing {what}")


#: How long a streaming command runs, and its status line (``maghand live``, ``maghand record server|client``).
DURATION = option("--duration", type=positive_float, default=None, help="stop after this many seconds")
STATUS = option("--status", type=non_negative_float, default=1.0, help="status line every N s (0: off)")
