"""Progress bars of the steps that take more than a few seconds (estimate, calibrate, the recorder's rig...).

A bar on a terminal, nothing in a pipe or a log file (tqdm's ``disable=None``), always on stderr so that a
command's output stays clean: a user waiting 30 s sees that something happens and how long it will take.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], desc: str, total: int | None = None, unit: str = "frame") -> Iterator[T]:
    """``items`` with a tqdm bar named ``desc`` on a terminal's stderr (none when stderr is not a terminal)."""
    import sys

    from tqdm import tqdm

    yield from tqdm(items, desc=desc, total=total, unit=unit, disable=None, leave=False, file=sys.stderr)
