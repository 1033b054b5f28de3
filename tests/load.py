"""Load that a test creates for itself: busy processes beside it, so that what it asserts is shown to hold on a
machine that is doing other work (a CI runner, a recording PC)."""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager

BUSY_LOOP = "import os\nwhile True:\n    os.getpid()\n"


@contextmanager
def busy_processes(n: int = 2):
    """``n`` processes that spin on the CPU for as long as the block runs (at the same priority as the test).
    Under pytest-xdist one fewer: the suite's other worker process is busy beside the test already (with both, a
    2-core machine ran 5+ busy processes: the rig's and the view's sessions then lost their timing, and the
    burners slowed the whole suite while they ran)."""
    if os.environ.get("PYTEST_XDIST_WORKER") and int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
        n = max(n - 1, 0)
    procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(n)]
    try:
        yield procs
    finally:
        for proc in procs:
            proc.kill()
        for proc in procs:
            proc.wait()
