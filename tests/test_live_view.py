"""The desktop view's matplotlib backend: an interactive one where a display exists, a one-line refusal (exit 2)
where none does; and no maghand module chooses a backend on import (the figure writers need none)."""

from __future__ import annotations

import ctypes.util
import importlib.util
import os
import socket
import subprocess
import sys
from pathlib import Path

import matplotlib
import pytest
from matplotlib.backends import BackendFilter, backend_registry

from maghand.errors import MaghandError
from maghand.live.view import view_backend

ROOT = Path(__file__).resolve().parents[1]
INTERACTIVE = backend_registry.list_builtin(BackendFilter.INTERACTIVE)
#: The toolkits of the backends matplotlib tries where a display exists.
GUI_TOOLKITS = ("PyQt6", "PySide6", "PyQt5", "PySide2", "gi", "tkinter", "wx")


def run_python(args: list[str], **env: str) -> subprocess.CompletedProcess:
    """``python ARGS`` in a fresh process where matplotlib has chosen nothing: no display or backend from this
    shell, only those in ``env``."""
    base = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MPLBACKEND")}
    return subprocess.run(
        [sys.executable, *args], cwd=ROOT, env={**base, "PYTHONPATH": str(ROOT), **env}, capture_output=True, text=True
    )


def test_importing_maghand_chooses_no_backend_and_writing_a_figure_needs_none(tmp_path):
    code = """if True:
        import sys, matplotlib
        import maghand.plots, maghand.live.view, maghand.cli.plot, maghand.cli.score
        print(matplotlib.get_backend(auto_select=False))
        maghand.plots.plot_roc({"clean": ([1e-3, 1.0], [0.5, 1.0])}, 3.0, sys.argv[1])
        print(matplotlib.get_backend(auto_select=False))
    """
    figure = tmp_path / "roc.png"
    done = run_python(["-c", code, str(figure)])
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["None", "None"]  # at the base, plots.py had forced 'agg' on import
    assert figure.read_bytes().startswith(b"\x89PNG")


@pytest.mark.skipif(ctypes.util.find_library("wayland-client") is None, reason="no libwayland-client to connect")
def test_the_view_draws_with_an_interactive_backend_where_a_display_exists(tmp_path):
    """A listening socket stands in for a Wayland compositor: matplotlib connects to it, finds a display, and
    resolves its first GUI toolkit that loads; the view takes that backend though maghand.plots was imported."""
    if not any(importlib.util.find_spec(toolkit) for toolkit in GUI_TOOLKITS):
        pytest.skip("no GUI toolkit for matplotlib to choose")
    display = socket.socket(socket.AF_UNIX)
    display.bind(str(tmp_path / "w0"))
    display.listen(1)
    try:
        code = "import maghand.plots\nfrom maghand.live.view import view_backend\nprint(view_backend())"
        done = run_python(["-c", code], XDG_RUNTIME_DIR=str(tmp_path), WAYLAND_DISPLAY="w0")
    finally:
        display.close()
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() in INTERACTIVE


def test_the_view_is_refused_where_no_display_exists():
    done = run_python(["-m", "maghand.cli", "live", "--port", "/nonexistent", "--model", "models/general", "--view"])
    assert done.returncode == 2
    assert done.stderr.startswith("maghand live: error: --view needs a desktop display")
    assert "--web PORT" in done.stderr and len(done.stderr.splitlines()) == 1


@pytest.mark.parametrize("backend", ["tkagg", "qtagg"])
def test_an_interactive_backend_is_taken_as_resolved(monkeypatch, backend):
    monkeypatch.delenv("MPLBACKEND", raising=False)
    monkeypatch.setattr(matplotlib, "get_backend", lambda: backend)
    assert view_backend() == backend


def test_a_non_interactive_backend_is_refused_unless_mplbackend_names_it(monkeypatch):
    monkeypatch.setattr(matplotlib, "get_backend", lambda: "agg")
    monkeypatch.delenv("MPLBACKEND", raising=False)
    with pytest.raises(MaghandError, match="--view needs a desktop display"):
        view_backend()
    monkeypatch.setenv("MPLBACKEND", "agg")  # the headless tests' view, drawing nowhere
    assert view_backend() == "agg"
