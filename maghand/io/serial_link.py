"""A pyserial port that reopens itself when the device vanishes (shared by the adapter and the recorder)."""

from __future__ import annotations

import time


class SerialLink:
    """A pyserial port that reopens itself when the device vanishes and returns."""

    def __init__(self, url: str, baudrate: int = 3_000_000, retry_s: float = 0.5):
        self.url, self.baudrate, self.retry_s = url, baudrate, retry_s
        self.port = None

    def open(self, stop) -> bool:
        import serial

        while not stop():
            try:
                self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.05)
                return True
            except (serial.SerialException, OSError, ValueError):
                time.sleep(self.retry_s)
        return False

    def read(self) -> bytes:
        """Block for the first byte (up to the timeout), then drain what is waiting."""
        first = self.port.read(1)
        if not first:
            return b""
        if "://" in self.url:
            # pyserial's URL handlers (socket://, rfc2217://) report in_waiting as 0 or 1, not a byte count,
            # so draining by in_waiting would read one byte per call (~2.5 ms per 1 kB frame, measured);
            # a zero-timeout read returns everything already received instead.
            self.port.timeout = 0
            try:
                return first + self.port.read(1 << 16)
            finally:
                self.port.timeout = 0.05
        waiting = self.port.in_waiting
        return first + (self.port.read(waiting) if waiting else b"")

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except Exception:  # noqa: BLE001 - a vanished device may fail to close; nothing to keep
                pass
            self.port = None
