"""Native libraries' notices on fd 2 go through logging: hidden by default and with ``--quiet``, shown with
``--verbose``, and anything but an ``INFO:`` notice still shown (maghand.logs.native_notices_to)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import pytest

from maghand import logs
from tests.conftest import ROOT

pytestmark = pytest.mark.usefixtures("derived_runs")


def test_a_notice_is_logged_at_debug_and_anything_else_as_a_warning(caplog, capfd, monkeypatch):
    monkeypatch.setattr(logs, "_show_tensorflow", False)
    logger = logging.getLogger("maghand.test_native")
    with caplog.at_level(logging.DEBUG, logger="maghand.test_native"):
        with logs.native_notices_to(logger):
            os.write(2, b"INFO: Created a delegate.\nERROR: the model is broken\n")
        os.write(2, b"after the block\n")
    got = [(r.levelno, r.getMessage()) for r in caplog.records]
    assert got == [(logging.DEBUG, "INFO: Created a delegate."), (logging.WARNING, "ERROR: the model is broken")]
    assert capfd.readouterr().err == "after the block\n"  # fd 2 restored, nothing of the block on it


def test_with_verbose_nothing_is_captured(capfd, monkeypatch):
    monkeypatch.setattr(logs, "_show_tensorflow", True)
    with logs.native_notices_to(logging.getLogger("maghand.test_native")):
        os.write(2, b"INFO: shown as it is\n")
    assert capfd.readouterr().err == "INFO: shown as it is\n"


OPEN_LITERT = """
import sys
from maghand import logs
from maghand.net.runtimes import open_runtime
logs.configure(verbose=sys.argv[2] == "verbose", quiet=sys.argv[2] == "quiet")
open_runtime(sys.argv[1], "litert")
"""


@pytest.mark.parametrize("mode", ["quiet", "default", "verbose"])
def test_litert_delegate_notice_only_with_verbose(derived_runs, mode):
    # a fresh interpreter: LiteRT prints its notice once per process
    out = subprocess.run(
        [sys.executable, "-c", OPEN_LITERT, str(derived_runs / "general"), mode],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert ("XNNPACK delegate" in out.stderr) == (mode == "verbose"), out.stderr
