"""The one error boundary of maghand's commands: an expected failure is one line on stderr and exit 2.

Every command's ``main`` is wrapped by :func:`error_boundary` (so it holds whether the command runs as ``maghand
SUB``, as ``python -m``, or is called from Python): a :class:`~maghand.errors.MaghandError` (bad input, a refused
output), an ``OSError`` (a missing file, a full disk, a read-only folder) or a missing optional library becomes

    maghand SUB: error: MESSAGE

and exit :data:`~maghand.errors.EXIT_USER_ERROR` (2); ``--verbose`` (or ``MAGHAND_VERBOSE=1``) adds the traceback.
Ctrl-C is exit 130 without one. Anything else is a bug and keeps its traceback. Threads of a server report
through :func:`report` (one line, counted by the caller), never a thread traceback.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
import traceback
from collections.abc import Callable

from maghand.errors import EXIT_INTERRUPTED, EXIT_USER_ERROR, MaghandError

#: Modules maghand runs without, whose absence is a user's matter (install it), not a bug.
OPTIONAL_MODULES = {
    "ezc3d": "pip install ezc3d (C3D export)",
    "pylsl": "pip install pylsl (Lab Streaming Layer)",
    "leap": "the Ultraleap Gemini Python bindings (or --leap emulated:PORT)",
    "leapc_cffi": "the Ultraleap Gemini Python bindings (or --leap emulated:PORT)",
    "onnxruntime": "pip install onnxruntime (--runtime onnx)",
    "ai_edge_litert": "pip install ai-edge-litert (--runtime litert)",
    "tensorflow": "pip install -r requirements.txt (TensorFlow)",
    "tf2onnx": "pip install tf2onnx (ONNX export)",
    "serial": "pip install pyserial",
    "websockets": "pip install websockets (the web view)",
    "matplotlib": "pip install matplotlib (figures, --view)",
}

EXPECTED = (MaghandError, OSError, ImportError)


def verbose(argv) -> bool:
    """Whether a command's traceback is wanted: ``--verbose`` among its options, or ``MAGHAND_VERBOSE=1``."""
    return os.environ.get("MAGHAND_VERBOSE", "") not in ("", "0") or "--verbose" in (argv or ())


def is_expected(err: BaseException) -> bool:
    """Whether ``err`` is a user's matter (one line, exit 2) rather than a bug (a traceback)."""
    if isinstance(err, ImportError):
        return (err.name or "").split(".")[0] in OPTIONAL_MODULES
    return isinstance(err, (MaghandError, OSError))


def message(err: BaseException) -> str:
    """One line naming what was wrong: an OSError by its file and reason, a missing library and how to get it."""
    if isinstance(err, ImportError) and not isinstance(err, MaghandError):
        top = (err.name or "").split(".")[0]
        return f"the optional library {top!r} is missing ({OPTIONAL_MODULES.get(top, 'install it')})"
    if isinstance(err, OSError) and not isinstance(err, MaghandError) and err.strerror:
        where = f"{err.filename}: " if err.filename is not None else ""
        return f"{where}{err.strerror}"
    text = str(err) or type(err).__name__
    return " ".join(text.split())  # one line


def report(prog: str, err: BaseException, argv=None) -> int:
    """Print ``prog: error: MESSAGE`` on stderr (and the traceback when verbose); the exit code, 2."""
    if verbose(argv if argv is not None else sys.argv[1:]):
        traceback.print_exception(err, file=sys.stderr)
    print(f"{prog}: error: {message(err)}", file=sys.stderr, flush=True)
    return EXIT_USER_ERROR


def error_boundary(default_prog: str) -> Callable:
    """Wrap a command's ``main(argv=None, prog=None, ...)``: its expected failures are :func:`report`\\ ed (exit 2),
    Ctrl-C is exit 130; ``default_prog`` names it when no ``prog`` is passed."""

    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(*args, **kwargs) -> int:
            argv = args[0] if args else kwargs.get("argv")
            prog = kwargs.get("prog") or (args[1] if len(args) > 1 and isinstance(args[1], str) else None)
            try:
                return main(*args, **kwargs)
            except KeyboardInterrupt:
                return EXIT_INTERRUPTED
            except EXPECTED as err:
                if not is_expected(err):
                    raise
                return report(prog or default_prog, err, argv)

        return run

    return wrap


def guarded(target: Callable[..., None], log: logging.Logger, failed: Callable[[], None]) -> Callable[..., None]:
    """``target`` as a thread's function: whatever it raises is one error line on ``log`` naming it (the traceback
    too when verbose), then ``failed()`` (the server counts it and stops, and exits 2), never a thread's
    traceback on stderr and an exit 0."""

    @functools.wraps(target)
    def run(*args, **kwargs) -> None:
        try:
            target(*args, **kwargs)
        except Exception as err:  # noqa: BLE001 - reported through the command's error path
            log.error(f"{target.__name__}: {message(err)}", exc_info=verbose(None))
            failed()

    return run
