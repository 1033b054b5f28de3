"""The hand in a browser: ``maghand live --web PORT`` (live) and ``maghand view REC.h5`` (a recording, with a time
slider), one page for both.

One port serves the page (``/``, its script ``/view.js`` and style ``/view.css``, both shipped in maghand/live/static: no CDN, nothing
fetched from elsewhere) and a WebSocket (``/ws``, the ``websockets`` library) that carries one JSON message per
drawn frame: the record's seq, device time, hand (and its label), valid, warnings and residual, the palm
position, the joint centres and markers from forward kinematics (m, array frame), and the 7 x 32 coil
intensities (|V|) with the range of their colour bar. Localhost
only unless told otherwise.

Who may connect (cross-site WebSocket hijacking, DNS rebinding): a request whose ``Host`` header is not the bound
address is refused (HTTP 403), and so is a WebSocket whose ``Origin`` is not the page's own. Bound to a loopback
address, the page is ``http://localhost:PORT``, ``http://127.0.0.1:PORT`` or ``http://[::1]:PORT``; bound to any
other address (``0.0.0.0`` shares the view on the network, where any name may reach it), the server makes a
random token, the page's URL carries it (``/?token=...``, printed at start) and a WebSocket without it is refused.
Each refusal is counted (``ViewServer.refused``).

The server runs in a thread of its own with an asyncio loop. The adapter hands it each frame by replacing one
slot (no copy, no wait); the server sends the newest frame at most ``SEND_HZ`` times a second, so a page that
draws at its display rate never falls behind a 120 or 240 frames/s tracker, and the kinematics cost (about a
tenth of a millisecond) is paid for the frames drawn, not for every frame.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import logging
import secrets
import threading
import time
from http import HTTPStatus
from importlib import resources
from urllib.parse import parse_qs, urlsplit

import numpy as np

from maghand.io.outputs import OutputUnavailable

log = logging.getLogger(__name__)

#: Most messages per second to each page (a display's rate; the page draws the newest).
SEND_HZ = 60.0
#: Decades of |V| the heat map's colours span, down from the frame's largest.
HEAT_DECADES = 3
STATIC_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/view.js": ("view.js", "text/javascript; charset=utf-8"),
    "/view.css": ("view.css", "text/css; charset=utf-8"),
}
#: The names a loopback-bound view answers to (the page's own origin is one of them).
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or address to bind) reaches this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def allowed_hosts(host: str, port: int) -> set[str]:
    """The ``Host`` header values a view bound to ``host:port`` accepts: the loopback names when bound to loopback,
    else the bound address itself (any host name when bound to every interface: the token decides then)."""
    bound = f"[{host}]" if ":" in host and not host.startswith("[") else host
    names = {bound, *LOOPBACK_NAMES} if is_loopback(host) else {bound}
    return {f"{name}:{port}" for name in names} | (names if port == 80 else set())  # a browser omits port 80


def frame_message(record: dict, volts: np.ndarray | None, channels: slice, kinematics) -> dict:
    """The message of one record: its fields for the page, forward kinematics of its pose, the coil intensities."""
    message = {
        key: record.get(key) for key in ("seq", "device_time_us", "hand", "valid", "warnings", "residual", "latency_ms")
    }
    message["hand_label"] = side_label(record.get("hand"))
    if record.get("calibration"):  # a guided calibration's prompt (maghand.live.guide), shown under the state
        message["calibration"] = record["calibration"]
    message["palm"] = record.get("palm_position")
    pose = _pose(record)
    if pose is not None:
        out = kinematics(record.get("hand", "right")).forward(pose[None])
        message["joints"] = np.round(out["joints"][0], 5).tolist()
        message["markers"] = np.round(out["marker_positions"][0], 5).tolist()
    if volts is not None:
        coils = np.abs(np.asarray(volts, dtype=np.float64)[channels])  # float64: rounding float32 near 3e38 overflows
        message["coils"] = np.round(coils, 7).tolist()
        top = float(max(coils.max(initial=0.0), 1e-9))
        message["coil_range_v"] = [top / 10**HEAT_DECADES, top]  # the heat map's colour bar, V (log scale)
    return message


def side_label(side: str | None) -> str:
    """The page's name of a record's hand: ``right hand``, ``left hand``, or that its side is not known."""
    return f"{side} hand" if side in ("right", "left") else "hand (side not known)"


def _pose(record: dict) -> np.ndarray | None:
    parts = [record.get("palm_position"), record.get("palm_quaternion"), record.get("finger_angles")]
    if any(p is None or any(v is None for v in p) for p in parts):
        return None
    return np.array([v for p in parts if p is not None for v in p], dtype=float)


class Kinematics:
    """Hand models by side, made once (a HandModel per frame would cost more than its forward kinematics)."""

    def __init__(self):
        from maghand.forward.hand import HandModel

        self.hands = {side: HandModel(side) for side in ("right", "left")}

    def __call__(self, side: str):
        return self.hands.get(side, self.hands["right"])


class ViewServer:
    """The page and its WebSocket on ``host:port``, in a thread; ``publish`` hands it the newest frame."""

    def __init__(
        self, port: int, host: str = "127.0.0.1", mode: str = "live", on_message=None, token: str | None = None
    ):
        try:
            import websockets  # noqa: F401
        except ImportError as err:
            raise OutputUnavailable(f"--web needs the websockets library: {err}") from err
        self.host, self.port, self.mode = host, port, mode
        self.on_message = on_message  # the replay's controls: called with each message a page sends
        self.info: dict = {"mode": mode}
        self._latest: tuple[int, dict] | None = None  # (version, message)
        self._version = 0
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.clients = 0
        self.sent = 0
        #: Requests refused: a foreign Host header, a WebSocket of a foreign Origin or without the token.
        self.refused = 0
        #: The WebSocket's token: made for a bind wider than loopback (None: the Origin and Host checks alone).
        self.token = token if token is not None else (None if is_loopback(host) else secrets.token_urlsafe(16))
        self._thread = threading.Thread(target=self._run, name="maghand-web", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            raise OutputUnavailable(f"--web {host}:{port}: {self._error}")
        log.info(f"web view on {self.url}")

    @property
    def url(self) -> str:
        """The page's address (with its token when the view needs one)."""
        name = f"[{self.host}]" if ":" in self.host and not self.host.startswith("[") else self.host
        return f"http://{name}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def publish(self, message: dict) -> None:
        """The newest frame's message (replaces any not yet sent)."""
        self._version += 1
        self._latest = (self._version, message)

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as err:  # reported to the constructor, or logged once the view runs
            if not self._ready.is_set():
                self._error = err
                self._ready.set()
            else:
                log.error(f"web view stopped: {err}")

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._client, self.host, self.port, process_request=self._http, max_size=2**16) as server:
            self.port = server.sockets[0].getsockname()[1]  # port 0: the one the system chose
            self._ready.set()
            await self._stop.wait()

    def _http(self, connection, request):
        """Serve the page's files; let ``/ws`` through to the WebSocket handshake."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        if request.method not in ("GET", "HEAD"):  # a page and a handshake are only ever fetched
            response = connection.respond(HTTPStatus.METHOD_NOT_ALLOWED, "method not allowed\n")
            response.headers["Allow"] = "GET, HEAD"
            return response
        refusal = self.refusal(request)
        if refusal is not None:
            self.refused += 1
            log.info(f"web view: refused a request for {request.path.split('?')[0]!r}: {refusal}")
            return connection.respond(HTTPStatus.FORBIDDEN, f"forbidden: {refusal}\n")
        path = request.path.split("?")[0]
        if path == "/ws":
            return None
        if path not in STATIC_FILES:
            return connection.respond(HTTPStatus.NOT_FOUND, "not found\n")
        name, content_type = STATIC_FILES[path]
        body = resources.files("maghand.live").joinpath("static", name).read_bytes()
        headers = Headers(
            [
                ("Content-Type", content_type),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-store"),
                ("Content-Security-Policy", "default-src 'self'; connect-src 'self' ws: wss:"),
            ]
        )
        return Response(HTTPStatus.OK, "OK", headers, body)

    def refusal(self, request) -> str | None:
        """Why a request may not be served (None: it may): its Host header is not the bound address, or, for the
        WebSocket, its Origin is not the page's own or (for a bind wider than loopback) it lacks the token."""
        hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
        if len(hosts) != 1 or len(origins) > 1:
            return f"{len(hosts)} Host and {len(origins)} Origin headers"
        host, origin = hosts[0], (origins or [None])[0]
        if self.host in ("0.0.0.0", "::", ""):  # every interface: any name may reach it, the token decides
            if host is None or not host.endswith(f":{self.port}"):
                return f"Host {host!r} is not this view's port {self.port}"
        elif host not in allowed_hosts(self.host, self.port):
            return f"Host {host!r} is not the view's address"
        url = urlsplit(request.path)
        if url.path != "/ws":
            return None
        if origin != f"http://{host}":
            return f"Origin {origin!r} is not the page's own (http://{host})"
        if self.token is not None:
            given = parse_qs(url.query).get("token", [""])[0]
            if not hmac.compare_digest(given.encode("utf-8", "replace"), self.token.encode()):
                return "no valid token (open the URL the view printed at start)"
        return None

    async def _client(self, connection) -> None:
        """One page: the view's description, then the newest frame whenever there is a new one."""
        self.clients += 1
        sent_version = 0
        stop = self._stop
        assert stop is not None, "clients are served only while the server runs"
        receiver = asyncio.ensure_future(self._receive(connection))
        try:
            await connection.send(json.dumps({"type": "info", **self.info}))
            while not stop.is_set() and not receiver.done():
                latest = self._latest
                if latest is not None and latest[0] != sent_version:
                    sent_version = latest[0]
                    await connection.send(json.dumps({"type": "frame", **latest[1]}, allow_nan=False))
                    self.sent += 1
                await asyncio.sleep(1.0 / SEND_HZ)
        except Exception as err:  # a page that went away or misbehaved ends its own connection only
            log.debug(f"web view client: {err!r}")
        finally:
            receiver.cancel()
            self.clients -= 1

    async def _receive(self, connection) -> None:
        async for text in connection:
            if self.on_message is None:
                continue
            try:
                message = json.loads(text)
                if isinstance(message, dict):
                    self.on_message(message)
            except (ValueError, TypeError, KeyError) as err:  # a bad control message is ignored, not fatal
                log.debug(f"web view: ignored message ({err!r})")

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=5.0)


class LiveWebView:
    """The adapter's ``--web`` output: each frame's records and voltages to the page (the first hand's record)."""

    def __init__(self, port: int, host: str, n_markers: int):
        self.server = ViewServer(port, host, "live")
        self.kinematics = Kinematics()
        self.channels = slice(0, 7)
        self.n_markers = n_markers
        self._pending: tuple[dict, np.ndarray | None] | None = None
        self._last_sent = 0.0

    @property
    def port(self) -> int:
        return self.server.port

    def emit(self, records: list[dict], volts, arrival_s: float, device_time_us: int | None = None) -> None:
        now = time.monotonic()
        if now - self._last_sent < 1.0 / SEND_HZ:  # the page draws at most this often: no kinematics for the rest
            return
        self._last_sent = now
        self.server.publish(frame_message(records[0], volts, self.channels, self.kinematics))

    def close(self) -> None:
        self.server.close()
