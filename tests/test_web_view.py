"""The browser view in a real headless Chromium (Debian's chromium, driven by playwright): the page connects to an
adapter on the emulator, draws the frames, and the palm it drew is the stream's; the replay's slider seeks. And
who may connect: the page's own Origin and the bound Host only (a WebSocket client sending another), a token
beyond loopback.

Chromium comes from the system (``.ci/run`` installs Debian's package when it is missing); without it the tests
skip, unless MAGHAND_REQUIRE_BROWSER=1 (set by CI) makes that a failure.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.browser import CHROMIUM, free_port, launch
from tests.conftest import COMMITTED, ROOT
from maghand.live.testing import start_adapter, start_emulator
from tests.test_live_e2e import wait_until_quiet

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

try:
    from playwright import sync_api
except ImportError:
    sync_api = None  # type: ignore[assignment]

GENERAL = COMMITTED / "general"


@pytest.fixture(scope="module")
def browser():
    if os.environ.get("MAGHAND_REQUIRE_BROWSER") != "1":
        if CHROMIUM is None:
            pytest.skip("no chromium on this machine (apt-get install chromium)")
        if sync_api is None:
            pytest.skip("no playwright")
    assert sync_api is not None, "MAGHAND_REQUIRE_BROWSER=1 but playwright is not installed"
    assert CHROMIUM is not None, "MAGHAND_REQUIRE_BROWSER=1 but no chromium is installed"
    with sync_api.sync_playwright() as playwright:
        browser = launch(playwright)
        yield browser
        browser.close()


def open_page(browser, url: str, limit_s: float = 60.0):
    page = browser.new_page(viewport={"width": 1100, "height": 700})
    deadline = time.monotonic() + limit_s
    while True:  # the server may still be starting
        try:
            page.goto(url, timeout=10_000)
            return page
        except sync_api.Error:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def test_the_page_draws_the_live_stream_and_its_palm_is_the_streams(browser, tmp_path):
    port = free_port()
    emulator, tty = start_emulator("--frames", "1800", "--rate", "120", "--pty", "--session", "free")
    out = tmp_path / "poses.jsonl"
    adapter = start_adapter(
        tty, GENERAL, out, "--estimator", "net", "--runtime", "litert", "--web", str(port), "--duration", "90"
    )
    try:
        page = open_page(browser, f"http://127.0.0.1:{port}/")
        page.wait_for_function(
            "() => document.getElementById('connection').textContent === 'connected'", timeout=30_000
        )
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        page.wait_for_function("() => window.maghandView.drawn >= 20", timeout=60_000)
        start, drawn_before = time.monotonic(), page.evaluate("window.maghandView.drawn")
        page.wait_for_function("() => window.maghandView.drawn >= 100", timeout=60_000)
        rate = (page.evaluate("window.maghandView.drawn") - drawn_before) / (time.monotonic() - start)
        print(f"page drew {rate:.0f} frames/s of a 120 frames/s stream")  # a figure, not a verdict (-s shows it)
        recent = page.evaluate("window.maghandView.recent")
        assert page.locator("#seq").inner_text() != "–"
        if os.environ.get("MAGHAND_SCREENSHOT"):  # the README's picture: MAGHAND_SCREENSHOT=docs/images/web-view.png
            page.screenshot(path=os.environ["MAGHAND_SCREENSHOT"])
        emulator.kill()  # every drawn frame's line is written before the page gets it: enough frames were seen
        emulator.wait(timeout=30)
        wait_until_quiet(out)
    finally:
        adapter.send_signal(signal.SIGINT)
        adapter.communicate(timeout=30)
        emulator.kill()
    records = {r["seq"]: r for r in map(json.loads, out.read_text().splitlines())}
    assert len(recent) >= 100 and len({d["seq"] for d in recent}) == len(recent)  # frames drawn once each, in order
    assert [d["seq"] for d in recent] == sorted(d["seq"] for d in recent)
    for drawn in recent:
        assert drawn["palm"] == records[drawn["seq"]]["palm_position"]  # the drawn palm is the stream's


def test_the_replay_page_seeks_with_its_slider(browser, tmp_path):
    from maghand.io.recording import load

    port = free_port()
    sim = subprocess.run(
        [
            sys.executable,
            "-m",
            "maghand.cli",
            "simulate",
            "--protocol",
            "free",
            "--frames",
            "120",
            "--seed",
            "4",
            "--out",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert sim.returncode == 0, sim.stderr
    path = tmp_path / "free_4.h5"
    viewer = subprocess.Popen(
        [sys.executable, "-m", "maghand.cli", "view", str(path), "--port", str(port), "--duration", "120"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "view: http://" in viewer.stdout.readline()
        page = open_page(browser, f"http://127.0.0.1:{port}/")
        page.wait_for_function("() => window.maghandView.drawn >= 5", timeout=60_000)
        assert page.locator("#controls").is_visible()
        page.locator("#play").click()  # pause, then seek to frame 77
        page.locator("#slider").evaluate("(s) => { s.value = 77; s.dispatchEvent(new Event('input')); }")
        page.wait_for_function("() => window.maghandView.recent.at(-1).index === 77", timeout=30_000)
        drawn = page.evaluate("window.maghandView.recent.at(-1)")
    finally:
        viewer.send_signal(signal.SIGINT)
        viewer.communicate(timeout=30)
    rec = load(path)
    expected = rec.pose[77, :3] if rec.valid[77] else None
    if expected is None:
        assert drawn["palm"] is None
    else:
        np.testing.assert_allclose(drawn["palm"], expected, atol=1e-12)
    assert page.locator("#position").inner_text() == f"78 / {rec.n_frames}"


# -- who may connect (no browser needed) -------------------------------------------------------------------------


@pytest.fixture()
def view():
    from maghand.live.webview import ViewServer

    server = ViewServer(0, "127.0.0.1", "replay")
    yield server
    server.close()


def ws_connect(server, origin, name="127.0.0.1"):
    from websockets.sync.client import connect

    return connect(f"ws://{name}:{server.port}/ws", origin=origin, open_timeout=5)


def raw_status(server, path: str, headers: str) -> str:
    """The status line the view answers to a hand-made request (a Host header of our choosing)."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=5) as sock:
        sock.sendall(f"GET {path} HTTP/1.1\r\n{headers}\r\n".encode())
        return sock.recv(200).decode().split("\r\n")[0]


@pytest.mark.parametrize("name", ["127.0.0.1", "localhost"])
def test_the_pages_own_origin_gets_the_stream(view, name):
    with ws_connect(view, f"http://{name}:{view.port}", name) as ws:
        assert json.loads(ws.recv(timeout=5))["type"] == "info"
    assert view.refused == 0


@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example.com",  # another site's page in the user's browser
        None,  # no Origin: not the page
        "http://127.0.0.1:1",  # another port of this machine is another origin
        "http://localhost:{port}",  # the page's name, but not the Host this connection used
    ],
)
def test_a_foreign_origin_is_refused_with_403_and_counted(view, origin):
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as refused:
        ws_connect(view, origin and origin.format(port=view.port))
    assert refused.value.response.status_code == 403
    assert view.refused == 1


WS_HEADERS = "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
WS_HEADERS += "Sec-WebSocket-Version: 13\r\n"


@pytest.mark.parametrize("path", ["/", "/ws"])
def test_a_foreign_or_doubled_host_is_refused(view, path):
    own = f"127.0.0.1:{view.port}"
    upgrade = WS_HEADERS if path == "/ws" else ""
    assert raw_status(view, path, f"Host: {own}\r\nOrigin: http://{own}\r\n{upgrade}").split()[1] in ("101", "200")
    rebound = f"evil.example.com:{view.port}"  # DNS rebinding: the foreign name resolves to 127.0.0.1
    assert raw_status(view, path, f"Host: {rebound}\r\nOrigin: http://{rebound}\r\n{upgrade}").split()[1] == "403"
    doubled = f"Host: {own}\r\nHost: {rebound}\r\nOrigin: http://{own}\r\n{upgrade}"
    assert raw_status(view, path, doubled).split()[1] == "403"
    assert view.refused == 2


def test_a_view_shared_beyond_localhost_needs_its_token():
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from maghand.live.webview import ViewServer

    server = ViewServer(0, "0.0.0.0", "replay")
    try:
        assert server.token and f"?token={server.token}" in server.url
        own = f"http://127.0.0.1:{server.port}"
        with connect(f"ws://127.0.0.1:{server.port}/ws?token={server.token}", origin=own, open_timeout=5) as ws:
            assert json.loads(ws.recv(timeout=5))["type"] == "info"
        for query in ("", "?token=wrong"):
            with pytest.raises(InvalidStatus) as refused:
                connect(f"ws://127.0.0.1:{server.port}/ws{query}", origin=own, open_timeout=5)
            assert refused.value.response.status_code == 403
        with pytest.raises(InvalidStatus):  # the token does not make a foreign page's connection the page's own
            connect(f"ws://127.0.0.1:{server.port}/ws?token={server.token}", origin="http://evil.example.com")
        assert server.refused == 3
    finally:
        server.close()
