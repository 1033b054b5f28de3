"""One way to open an HDF5 file to read (a recording, a run's weights): only what the file itself holds.

HDF5 can make a file read other things: an external link or a virtual dataset reads another file (a secret the
output then copies, or a FIFO that blocks for ever), a soft link may loop, a dataset's raw data may live in an
external file. maghand never writes any of these, so :func:`open_contained` refuses a file holding one before
any value is read: it opens regular files only, walks every link without following it (hard links only, each
group once), and refuses virtual datasets and external storage. An h5py failure on a damaged file (OSError,
RuntimeError, KeyError, UnicodeDecodeError...) inside the ``with`` block becomes the caller's error class, naming
the file, never a traceback.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py

from maghand.errors import MaghandError

#: What h5py raises on a damaged or crafted file (UnicodeDecodeError is a ValueError).
#: What h5py raises on a damaged file. SystemError: a member name that is not UTF-8 (a flipped byte) fails to decode
#: inside h5py's link walk, and its Cython lock reports that UnicodeDecodeError as a SystemError.
H5PY_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, AttributeError, SystemError)


class HDF5Error(MaghandError, ValueError):
    """An HDF5 file that cannot be read safely; the message names the file (and the member)."""


def _link_kind(link) -> str | None:
    """What a link is, when it is not a hard link (None for a hard link)."""
    if isinstance(link, h5py.HardLink):
        return None
    if isinstance(link, h5py.ExternalLink):
        return f"an external link to {link.filename!r}:{link.path!r}"
    if isinstance(link, h5py.SoftLink):
        return f"a soft link to {link.path!r}"
    return f"a link of kind {type(link).__name__}"


def contained_datasets(f: h5py.File, path: Path, error: type[Exception] = HDF5Error) -> dict[str, h5py.Dataset]:
    """Every dataset of an open file by name, after checking that the file reads nothing outside itself: every
    link a hard link, no virtual dataset, no external raw data (``error`` names the member otherwise)."""
    refused: list[tuple[str, str]] = []
    names: list[str] = []

    def visit(name: str, link) -> bool | None:
        kind = _link_kind(link)
        if kind is not None:
            refused.append((name, kind))
            return True  # stops the walk
        names.append(name)
        return None

    f.visititems_links(visit)
    if refused:
        name, kind = refused[0]
        raise error(f"{path}: field '{name}': {kind}; a recording or weights file must hold its own data")
    datasets = {}
    for name in names:
        member = f.get(name, getlink=False)
        if not isinstance(member, h5py.Dataset):
            continue
        if member.is_virtual:
            raise error(f"{path}: field '{name}': a virtual dataset (its data is read from other files); refused")
        if member.external:
            raise error(f"{path}: field '{name}': its raw data lies in an external file; refused")
        datasets[name] = member
    return datasets


def check_regular_file(path: Path, error: type[Exception] = HDF5Error, what: str = "HDF5 file") -> None:
    """``path`` is a regular file (a FIFO or a device would block or never end); ``error`` says what it is."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as err:
        raise error(f"{path}: cannot be read ({err.strerror or err})") from None
    if not stat.S_ISREG(mode):
        kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
        raise error(f"{path}: {kind}, not a {what}")


@contextmanager
def open_contained(
    path: str | Path, error: type[Exception] = HDF5Error, what: str = "HDF5 file", swmr: bool = False
) -> Iterator[tuple[h5py.File, dict[str, h5py.Dataset]]]:
    """The open file and its datasets (:func:`contained_datasets`), read-only; any h5py failure in the block
    (a damaged file) is an ``error`` naming the file and ``what`` it should be (``"recording file"``), one that
    HDF5 cannot open "not a readable HDF5 file". With ``swmr``, a file that the plain open refuses is tried
    in SWMR mode (a streaming writer that died with it open); ``f.swmr_mode`` then says so."""
    path = Path(path)
    check_regular_file(path, error, what)
    try:
        f = h5py.File(path, "r")
    except H5PY_ERRORS as err:
        if not swmr:
            raise error(f"{path}: not a readable HDF5 file ({err})") from None
        try:
            f = h5py.File(path, "r", libver="latest", swmr=True)
        except H5PY_ERRORS:
            raise error(f"{path}: not a readable HDF5 file ({err})") from None
    try:
        with f:
            yield f, contained_datasets(f, path, error)
    except MaghandError:
        raise
    except H5PY_ERRORS as err:
        raise error(f"{path}: the {what} is damaged ({type(err).__name__}: {err})") from None
