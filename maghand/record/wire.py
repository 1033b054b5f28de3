"""The recorder's TCP stream between server and client: length-prefixed JSON messages.

Each message is a 4-byte little-endian length and that many bytes of UTF-8
JSON with a ``type``. Voltages travel as base64 of little-endian float32
(7 x 32 values: 1.2 kB per frame, 0.6 Mbit/s at 60 frames/s). The client
opens with ``hello`` carrying the shared token; the server answers
``welcome`` (with the session's attributes) or ``refused`` and closes.

client -> server: ``hello`` {token, version}, ``ping`` {t0}
server -> client: ``welcome`` {session}, ``refused`` {reason}, ``pong`` {t0, ts},
``im3d`` {t, device_t, seq, v}, ``optitrack`` {t, device_t, frame, valid, p, q}, ``end``
"""

from __future__ import annotations

from maghand.errors import MaghandError
import base64
import hmac
import json
import socket
import struct
import threading

import numpy as np

#: A client that has not taken a message for this long is disconnected, s (a stalled reader must not hold the seat).
SEND_TIMEOUT_S = 10.0

VERSION = 1
MAX_MESSAGE = 1 << 20
_LENGTH = struct.Struct("<I")


class WireError(MaghandError, ConnectionError):
    """The peer sent something that is not a recorder message (wrong length, not JSON, no type)."""


def encode(message: dict) -> bytes:
    body = json.dumps(message, separators=(",", ":")).encode()
    return _LENGTH.pack(len(body)) + body


def _read_exact(stream, n: int) -> bytes | None:
    data = stream.read(n)
    if not data:
        return None
    if len(data) < n:
        raise WireError(f"connection closed inside a message ({len(data)} of {n} bytes)")
    return data


#: Largest hello a client may send before it has authenticated, bytes.
MAX_HELLO = 4096


def read_message(stream, limit: int = MAX_MESSAGE) -> dict | None:
    """The next message from a buffered socket file, or None at a clean end of stream (at most ``limit`` bytes)."""
    head = _read_exact(stream, _LENGTH.size)
    if head is None:
        return None
    (length,) = _LENGTH.unpack(head)
    if length > limit:
        raise WireError(f"message of {length} bytes announced (limit {limit}): not a maghand recorder stream")
    body = _read_exact(stream, length)
    if body is None:
        raise WireError("connection closed after a message header")
    try:
        message = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise WireError(f"message is not JSON ({err})") from None
    except RecursionError:
        raise WireError("message nested too deeply") from None
    if not isinstance(message, dict) or "type" not in message:
        raise WireError("message without a 'type'")
    return message


def pack_voltages(volts: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(volts, dtype="<f4").tobytes()).decode()


def unpack_voltages(text: str, n_markers: int, n_coils: int = 32) -> np.ndarray:
    raw = base64.b64decode(text)
    if len(raw) != n_markers * n_coils * 4:
        raise WireError(f"voltages of {len(raw)} bytes, expected {n_markers} x {n_coils} float32")
    return np.frombuffer(raw, dtype="<f4").reshape(n_markers, n_coils)


def token_matches(given, expected: str) -> bool:
    """Constant-time comparison of the presented token (any type) with the shared one; a token that is not a
    string, or not encodable as UTF-8 (a lone surrogate such as ``"\\ud800"`` that JSON can carry), never matches."""
    if not isinstance(given, str):
        return False
    try:
        presented = given.encode()
    except UnicodeEncodeError:
        return False
    return hmac.compare_digest(presented, expected.encode())


class Connection:
    """A socket with a send lock (several threads send) and a buffered reader."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        if sock.family in (socket.AF_INET, socket.AF_INET6):
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small messages go out at once
        self.reader = sock.makefile("rb")
        self._lock = threading.Lock()

    def send(self, message: dict) -> None:
        data = encode(message)
        with self._lock:
            self.sock.sendall(data)

    def receive(self, limit: int = MAX_MESSAGE) -> dict | None:
        return read_message(self.reader, limit)

    def close(self) -> None:
        """Shut the socket down first: that wakes a thread blocked in receive(), which holds the reader's lock."""
        for step in (lambda: self.sock.shutdown(socket.SHUT_RDWR), self.sock.close, self.reader.close):
            try:
                step()
            except OSError:
                pass
