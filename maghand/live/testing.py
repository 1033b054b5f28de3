"""The emulator and the live adapter as processes of their own, started for a test or a benchmark.

``tests/`` and ``benchmarks/`` both try the frame path end to end: ``maghand emulate`` on a new pseudo-terminal
(or a localhost socket), waiting for a line on its stdin before it streams, and ``maghand live`` reading it. This
is their one start-up, in the package so that a benchmark of a fresh clone imports it as a test does. The
children run this very maghand (started in the folder that holds the package).
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

#: The folder holding this maghand package: the children start there, so that ``-m maghand...`` is this one.
PACKAGE_PARENT = Path(__file__).resolve().parents[2]
#: The adapter's line once its estimator is ready and the port open (maghand.live.source).
READY = "adapter: reading"


def start_emulator(
    *args: str, start_delay_s: float | None = 0.2, stderr: int = subprocess.PIPE
) -> tuple[subprocess.Popen[str], str]:
    """``maghand emulate --wait-stdin ARGS`` (``--pty`` or ``--socket`` among ``args``; its first frame
    ``start_delay_s`` after the start line, None: the emulator's default); the process and the port it serves.
    Write a line to its stdin to start the stream. ``stderr``: ``subprocess.DEVNULL`` for a long run whose
    log nobody reads (a full pipe would block it)."""
    delay = () if start_delay_s is None else ("--start-delay", str(start_delay_s))
    emulator = subprocess.Popen(
        [sys.executable, "-m", "maghand.cli.emulate", "--wait-stdin", *delay, *args],
        cwd=PACKAGE_PARENT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
    )
    assert emulator.stdout is not None
    return emulator, emulator.stdout.readline().split("port: ")[1].strip()


def start_adapter(
    port: str,
    model: str | Path | None,
    out: str | Path,
    *args: str,
    models: Sequence[str] | None = None,
    env: Mapping[str, str] | None = None,
) -> subprocess.Popen[str]:
    """``maghand live --port PORT --model MODEL --out OUT ARGS`` (``models``: other model options instead of
    ``--model MODEL``; ``env``: its environment), returned once it reads the port (model loaded, estimator warmed up); its stderr is a pipe
    the caller reads (the summary and the counters at exit). Raises RuntimeError if it ends before that."""
    model_options = list(models) if models else ["--model", str(model)]
    adapter = subprocess.Popen(
        [sys.executable, "-m", "maghand.cli.live", "--port", port, *model_options, "--out", str(out), *args],
        cwd=PACKAGE_PARENT,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert adapter.stderr is not None
    for line in adapter.stderr:  # wait until it has the model loaded and the port open
        if READY in line:
            return adapter
    raise RuntimeError(f"the adapter never opened {port} (exit {adapter.wait()})")


def start_emulator_and_adapter(
    emulator_args: Sequence[str], model: str | Path, out: str | Path, adapter_args: Sequence[str] = ()
) -> tuple[subprocess.Popen[str], subprocess.Popen[str]]:
    """The emulator on a new pty (its log dropped, its own start delay) and the adapter reading it, ready to go:
    (emulator, adapter). Write a line to the emulator's stdin to start the stream."""
    emulator, port = start_emulator("--pty", *emulator_args, start_delay_s=None, stderr=subprocess.DEVNULL)
    return emulator, start_adapter(port, model, out, *adapter_args)
