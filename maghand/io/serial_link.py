"""A pyserial port that reopens itself when the device vanishes (shared by the adapter and the recorder)."""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Callable
from typing import Protocol

log = logging.getLogger(__name__)


def describe_open_error(err: Exception) -> str:
    """A short reason for a failed open: the three a user can act on, else pyserial's own words."""
    number = getattr(err, "errno", None)
    text = str(err)
    if number == errno.ENOENT or "No such file" in text or "could not open port" in text and "[Errno 2]" in text:
        return "no such port (is the device plugged in? check the path)"
    if number == errno.EACCES or "Permission denied" in text or "[Errno 13]" in text:
        return "permission denied (add your user to the 'dialout' group, or fix the device's permissions)"
    if number == errno.EBUSY or "busy" in text.lower() or "[Errno 16]" in text:
        return "the port is busy (another program has it open)"
    return text


class SerialPort(Protocol):
    """What the link uses of a pyserial port (pyserial ships no annotations); ``timeout`` in s."""

    timeout: float | None

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def close(self) -> None: ...


class SerialLink:
    """A pyserial port that reopens itself when the device vanishes and returns."""

    def __init__(self, url: str, baudrate: int = 3_000_000, retry_s: float = 0.5, wait: bool = True) -> None:
        self.url, self.baudrate, self.retry_s, self.wait = url, baudrate, retry_s, wait
        self.port: SerialPort | None = None
        self.last_error: str | None = None

    def open(self, stop: Callable[[], bool]) -> bool:
        """Open the port; with ``wait``, retry until it appears or ``stop()``; without, give up at once.

        ``last_error`` says why the last attempt failed (no such port, permission, busy, ...).
        """
        import serial

        while not stop():
            try:
                self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.05)
                self.last_error = None
                return True
            except (serial.SerialException, OSError, ValueError) as err:
                reason = describe_open_error(err)
                if reason != self.last_error:
                    log.warning(f"cannot open {self.url}: {reason}" + ("; waiting for it" if self.wait else ""))
                self.last_error = reason
                if not self.wait:
                    return False
                time.sleep(self.retry_s)
        return False

    def read(self) -> bytes:
        """Block for the first byte (up to the timeout), then drain what is waiting."""
        port = self.port
        if port is None:
            raise RuntimeError(f"{self.url}: read before the port was opened (call open() first)")
        first = port.read(1)
        if not first:
            return b""
        if "://" in self.url:
            # pyserial's URL handlers (socket://, rfc2217://) report in_waiting as 0 or 1, not a byte count,
            # so draining by in_waiting would read one byte per call (~2.5 ms per 1 kB frame, measured);
            # a zero-timeout read returns everything already received instead.
            port.timeout = 0
            try:
                return first + port.read(1 << 16)
            finally:
                port.timeout = 0.05
        waiting = port.in_waiting
        return first + (port.read(waiting) if waiting else b"")

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except Exception:  # noqa: BLE001 - a vanished device may fail to close; nothing to keep
                pass
            self.port = None
