"""Where a command may write: never over one of its inputs, never over an existing file it was not told to replace,
and always under a temporary name renamed into place (a process killed mid-write leaves the old file intact)."""

from __future__ import annotations

from maghand.errors import MaghandError
import os
from contextlib import contextmanager
from pathlib import Path


class OutputError(MaghandError, ValueError):
    """An output path a command must not write; the message names the path and why."""


class OutputUnavailable(MaghandError, RuntimeError):
    """A stream output asked for (a Lab Streaming Layer outlet, the web view's port) cannot be opened: its library
    is missing or its port is taken; the message names which and why."""


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # links count: the same file under another name
    except OSError:
        return a.resolve() == b.resolve()


def check_output(path: str | Path, inputs=(), overwrite: bool = False, option: str = "--out") -> Path:
    """``path`` if a command may write it: not one of ``inputs`` (compared as files, so a hard or symbolic link to
    an input counts), and not an existing file unless ``overwrite``; else OutputError naming it."""
    path = Path(path)
    for source in inputs:
        if source is not None and _same(path, Path(source)):
            raise OutputError(
                f"{path}: {option} is the input {source}; give another file (nothing read is written over)"
            )
    if path.exists() and not overwrite:
        raise OutputError(f"{path}: {option} exists; give --overwrite to replace it")
    if path.is_dir():
        raise OutputError(f"{path}: {option} is a directory")
    return path


@contextmanager
def replaced_atomically(path: str | Path):
    """A temporary path beside ``path`` to write to: renamed onto ``path`` when the block ends, removed if it
    raises (the file at ``path`` is then the old one, whole)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")  # the suffix kept: writers read it
    try:
        yield partial
        os.replace(partial, path)
    finally:
        if partial.exists():
            partial.unlink()


def write_text_atomically(path: str | Path, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path`` and rename it into place."""
    with replaced_atomically(path) as partial:
        partial.write_text(text)
    return Path(path)


class GrowingFile:
    """A file written over a session (a streaming recording, JSON lines) under a visible temporary name beside
    its final path (``NAME.partial-PID.EXT``), renamed into place by :meth:`finish` when the session ends, cleanly
    or by an error alike: what was recorded is kept. A process killed outright leaves the temporary file (a
    streaming recording stays loadable) and the old file at ``path``, if any, untouched."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(f"{self.path.stem}.partial-{os.getpid()}{self.path.suffix}")

    def finish(self) -> Path:
        """Rename the temporary file onto ``path`` (once; later calls do nothing)."""
        if self.partial.exists():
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
