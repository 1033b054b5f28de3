"""Where a command may write, and the one way it writes: never over one of its inputs, another of its outputs or a
special file, never over an existing file it was not told to replace, and always under a temporary name that is
flushed, synced, checked and renamed into place (a process killed mid-write, or a full disk, leaves the old file
intact and no temporary behind)."""

from __future__ import annotations

import io
import os
import stat
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from pathlib import Path

from maghand.errors import MaghandError


class OutputError(MaghandError, ValueError):
    """An output path a command must not write; the message names the path and why."""


class OutputWriteError(MaghandError, OSError):
    """An output that could not be written (a full disk, a read-only folder, a writer that wrote a truncated
    file); the message names the final path and the reason, the previous file there is intact."""

    def __init__(self, message: str, errno: int | None = None):
        super().__init__(message)
        self.errno = errno


class OutputUnavailable(MaghandError, RuntimeError):
    """A stream output asked for (a Lab Streaming Layer outlet, the web view's port) cannot be opened: its library
    is missing or its port is taken; the message names which and why."""


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # links count: the same file under another name
    except OSError:
        return a.resolve() == b.resolve()


def _kind(mode: int) -> str:
    """What a file that is not a regular one is, in words."""
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_directory(path: Path, option: str = "--out") -> None:
    """The folder a file ``path`` goes in exists or can be made, and is writable; else OutputError."""
    folder = path.parent
    while not os.path.lexists(folder) and folder != folder.parent:
        folder = folder.parent  # the nearest existing ancestor: the rest is made by the writer
    if not folder.is_dir():
        raise OutputError(f"{path}: {option}'s folder {folder} is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: {option}'s folder {folder} is not writable")


def check_output(
    path: str | Path,
    inputs: Iterable = (),
    overwrite: bool = False,
    option: str = "--out",
    others: Iterable[tuple[str, str | Path | None]] = (),
) -> Path:
    """``path`` if a command may write it, before any work starts: not one of ``inputs`` (compared as files, so
    a hard or symbolic link to an input counts), not one of ``others`` (the command's other outputs, as
    ``(option, path)``), absent or a regular file (never a device, FIFO, socket or directory), an existing file
    only with ``overwrite``, in a folder that exists or can be made and is writable; else OutputError naming it."""
    path = Path(path)
    for source in inputs:
        if source is not None and _same(path, Path(source)):
            raise OutputError(
                f"{path}: {option} is the input {source}; give another file (nothing read is written over)"
            )
    for other_option, other in others:
        if other is not None and _same(path, Path(other)):
            raise OutputError(f"{path}: {option} is also {other_option}; give each output its own file")
    try:
        mode = os.stat(path).st_mode  # a symbolic link: what it points to
    except (FileNotFoundError, NotADirectoryError):  # absent, or under a file: check_directory names which
        mode = None
    except OSError as err:
        raise OutputError(f"{path}: {option} cannot be checked: {err.strerror}") from err
    if mode is not None and not stat.S_ISREG(mode):
        raise OutputError(f"{path}: {option} is {_kind(mode)}, not a regular file; give a file's name")
    if os.path.lexists(path) and not overwrite:
        raise OutputError(f"{path}: {option} exists; give --overwrite to replace it")
    check_directory(path, option)
    return path


def check_outputs(
    outputs: dict[str, str | Path | None], inputs: Iterable = (), overwrite: bool = False
) -> dict[str, Path]:
    """:func:`check_output` for each of a command's outputs (``{option: path}``, None for one not asked for), each
    also checked against the others; the outputs asked for, as paths."""
    given = {option: Path(path) for option, path in outputs.items() if path is not None}
    inputs = tuple(inputs)
    for k, (option, path) in enumerate(given.items()):
        check_output(path, inputs, overwrite, option, list(given.items())[:k])
    return given


def _partial_of(path: Path) -> Path:
    return path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")  # the suffix kept: writers read it


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _commit(partial: Path, path: Path, verify: Callable[[Path], None] | None) -> None:
    """Sync ``partial``, check it (not empty; ``verify`` raises on a bad one) and rename it onto ``path``."""
    if not partial.is_file():
        raise OutputWriteError(f"{path}: not written: the writer left no file")
    _fsync(partial)
    if os.stat(partial).st_size == 0:
        raise OutputWriteError(f"{path}: not written: the writer left an empty file")
    if verify is not None:
        try:
            verify(partial)
        except OutputWriteError as err:
            raise OutputWriteError(f"{path}: not written: {err}") from err
    os.replace(partial, path)
    try:
        _fsync(path.parent)  # the rename itself on disk
    except OSError:
        pass  # a folder that cannot be opened for syncing (some network file systems): the rename stands


@contextmanager
def replaced_atomically(path: str | Path, verify: Callable[[Path], None] | None = None):
    """A temporary path beside ``path`` to write to: when the block ends it is synced, checked (not empty, and
    ``verify(partial)`` if given, which raises on a bad file) and renamed onto ``path``; on any failure it is
    removed and the file at ``path`` is the old one, whole. An OSError (a full disk, a read-only folder) becomes
    an :class:`OutputWriteError` naming ``path``."""
    path = Path(path)
    partial = _partial_of(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if os.path.lexists(partial):  # a stale one, or a link or FIFO put there: never written through
            if partial.is_dir() and not partial.is_symlink():
                raise OutputWriteError(f"{path}: not written: its temporary name {partial} is a directory")
            partial.unlink()
        yield partial
        _commit(partial, path, verify)
    except OutputWriteError:
        raise
    except OSError as err:
        raise OutputWriteError(f"{path}: not written: {err.strerror or err}", err.errno) from err
    finally:
        try:
            partial.unlink(missing_ok=True)
        except OSError:
            pass  # the folder went away or read-only: nothing more to clean


def write_bytes_atomically(path: str | Path, data: bytes | memoryview) -> Path:
    """Write ``data`` to a temporary file beside ``path`` (every byte by ``os.write``, so a full disk is an
    error here and not a truncated file), sync it and rename it into place."""
    with replaced_atomically(path) as partial:
        fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o666)  # a new file only
        try:
            view = memoryview(data).cast("B")
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
    return Path(path)


def write_text_atomically(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to a temporary file beside ``path`` and rename it into place."""
    return write_bytes_atomically(path, text.encode("utf-8"))


@contextmanager
def hdf5_atomically(path: str | Path):
    """An HDF5 file (h5py, mode "w") built in memory and written to ``path`` by :func:`write_bytes_atomically`
    when the block ends: HDF5's own writes never meet a full disk (whose errors h5py reports badly, or not)."""
    import h5py

    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        yield f
    write_bytes_atomically(path, buffer.getbuffer())


def check_size(minimum: int) -> Callable[[Path], None]:
    """A ``verify`` for :func:`replaced_atomically`: the written file holds at least ``minimum`` bytes (a writer
    that ignores write errors leaves a shorter one)."""

    def verify(partial: Path) -> None:
        size = os.stat(partial).st_size
        if size < minimum:
            raise OutputWriteError(f"the writer stopped short ({size} bytes of at least {minimum}): is the disk full?")

    return verify


class GrowingFile:
    """A file written over a session (a streaming recording, JSON lines) under a visible temporary name beside
    its final path (``NAME.partial-PID.EXT``), renamed into place by :meth:`finish` when the session ends, cleanly
    or by an error alike: what was recorded is kept. A process killed outright leaves the temporary file (a
    streaming recording stays loadable) and the old file at ``path``, if any, untouched."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(f"{self.path.stem}.partial-{os.getpid()}{self.path.suffix}")
        if os.path.lexists(self.partial) and (self.partial.is_symlink() or not self.partial.is_dir()):
            self.partial.unlink()  # a stale one, or a link or FIFO put there: never written through

    def finish(self) -> Path:
        """Rename the temporary file onto ``path`` (once; later calls do nothing)."""
        if self.partial.exists():
            _fsync(self.partial)
            os.replace(self.partial, self.path)
        return self.path

    def discard(self) -> None:
        """Remove the temporary file (a session that recorded nothing); ``path`` stays as it was."""
        self.partial.unlink(missing_ok=True)


def growing_path(path: str | Path) -> Path:
    """Where a session's output to ``path`` is while the session runs: its temporary file (the newest, if a killed
    session left another), or ``path`` itself once renamed (for tools and tests that watch a file grow)."""
    path = Path(path)

    def modified(p: Path) -> int:
        try:
            return p.stat().st_mtime_ns
        except FileNotFoundError:  # renamed into place between the listing and now
            return -1

    newest = max(path.parent.glob(f"{path.stem}.partial-*{path.suffix}"), key=modified, default=None)
    return newest if newest is not None and newest.exists() else path
