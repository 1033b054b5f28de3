"""Logging set-up for maghand's commands: one line per message on stderr, TensorFlow's start-up noise kept out.

Library modules log through ``logging.getLogger(__name__)`` and never print;
each command calls :func:`configure` once with its ``--verbose``/``--quiet``
choice and the prefix its lines carry (``adapter: ...``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile


def quiet_tensorflow() -> None:
    """Keep TensorFlow's C++ and absl start-up lines out of the output (set before TensorFlow is imported)."""
    os.environ["TF_CPP_MIN_LOG_LEVEL"] = "3"
    logging.getLogger("absl").setLevel(logging.ERROR)
    logging.getLogger("tensorflow").setLevel(logging.ERROR)


#: Whether the command asked for TensorFlow's own start-up lines (``--verbose``); set by :func:`configure`.
_show_tensorflow = False


def import_tensorflow_quietly() -> None:
    """Import TensorFlow with the process's stderr (fd 2) pointed at /dev/null for the duration.

    A command calls it just before its first TensorFlow work (not at start-up, so
    that cheap checks stay fast); after ``configure(verbose=True)`` it imports nothing.

    TensorFlow's C++ core writes its start-up notices (oneDNN, absl's "before
    InitializeLog") straight to file descriptor 2 during import, before any
    Python or environment setting can filter them; redirecting the descriptor
    is the only way to keep them out. An import error still raises here, with
    stderr restored, so nothing that matters is hidden.
    """
    import sys

    if _show_tensorflow or "tensorflow" in sys.modules:
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            try:
                import tensorflow  # noqa: F401
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)


@contextlib.contextmanager
def native_notices_to(logger: logging.Logger):
    """Route what a native library writes straight to fd 2 inside the block through ``logger``.

    LiteRT prints "INFO: Created TensorFlow Lite XNNPACK delegate for CPU." from C++ when its interpreter first
    allocates tensors; it has no Python switch (TFLite's minimum log severity is not exposed to Python), so the
    descriptor is pointed at a temporary file for the block. Afterwards each captured line is logged: an
    ``INFO:`` notice at DEBUG (seen with ``--verbose``), anything else at WARNING, so no error is hidden.
    With ``--verbose`` nothing is captured.
    """
    if _show_tensorflow:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            for line in captured.read().decode("utf-8", "replace").splitlines():
                if line.strip():
                    logger.log(logging.DEBUG if line.startswith("INFO:") else logging.WARNING, line.strip())


def configure(verbose: bool = False, quiet: bool = False, prefix: str | None = None, tensorflow: bool = False) -> None:
    """Send maghand's log records to stderr: INFO by default, DEBUG with ``verbose``, WARNING only with ``quiet``.

    ``verbose`` also lets TensorFlow's own start-up lines through; a command
    that will use TensorFlow passes ``tensorflow=True`` so that it is imported
    here, quietly.
    """
    global _show_tensorflow
    _show_tensorflow = verbose
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    if not verbose:
        quiet_tensorflow()
        if tensorflow:
            import_tensorflow_quietly()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"{prefix}: %(message)s" if prefix else "%(message)s"))
    # "__main__": a module run with ``python -m`` logs under that name, not its package path.
    for name in ("maghand", "__main__"):
        logger = logging.getLogger(name)
        logger.handlers[:] = [handler]
        logger.setLevel(level)
        logger.propagate = False


def add_arguments(parser) -> None:
    """The ``--verbose`` and ``--quiet`` flags of every command."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--verbose", action="store_true", help="debug messages and TensorFlow's own log lines")
    group.add_argument("--quiet", action="store_true", help="warnings and errors only")


def cpu_model() -> str:
    """This machine's CPU model name (Linux /proc/cpuinfo), for the headers of benchmarks and timed results."""
    from pathlib import Path

    return next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        "unknown CPU",
    )


def progress(items, desc: str, total: int | None = None, unit: str = "frame"):
    """``items`` with a tqdm bar named ``desc`` on a terminal's stderr, none in a pipe or a log file (tqdm's
    ``disable=None``): a step of more than a few seconds (estimate, calibrate, the rig) shows that it moves."""
    import sys

    from tqdm import tqdm

    yield from tqdm(items, desc=desc, total=total, unit=unit, disable=None, leave=False, file=sys.stderr)
