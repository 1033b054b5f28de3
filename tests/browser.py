"""Debian's Chromium, headless and driven by playwright, as the browser-view tests (tests/test_web_view.py) and
benchmarks/bench_web.py run it: one list of the flags it needs here, one way to start it."""

from __future__ import annotations

import shutil
import socket
from typing import Any

#: The system's Chromium (None where it is not installed: apt-get install chromium).
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: What the environment probe found Chromium needs here: no sandbox as root, no GPU, no background connections.
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def free_port() -> int:
    """A TCP port on loopback that was free a moment ago (for a server told to use it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(playwright: Any) -> Any:
    """The headless :data:`CHROMIUM` of a started ``sync_playwright()``, with :data:`FLAGS`."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)
