"""The read and decode stages of the frame path: the tracker's bytes from its serial port, decoded into frames.

:class:`FrameSource` opens the port (a device path or any pyserial URL, maghand.io.serial_link), drops what the
device sent before anyone read it (maghand.live.startup.drop_backlog), reads what arrives and decodes it
(COBS, CRC: maghand.io.protocol), and reopens a device that vanished once it comes back. It never stops on bad
bytes: the decoder counts and skips them. What a frame holds is read by the estimate stage
(maghand.live.estimate: demodulation, the checks).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator

from maghand.io import protocol
from maghand.io.frames import LiveCounters
from maghand.io.serial_link import SerialLink
from maghand.live.settings import AdapterSettings

log = logging.getLogger(__name__)


class FrameSource:
    """The tracker's port and its frame decoder, counting into ``counters`` (the session's)."""

    def __init__(self, settings: AdapterSettings, counters: LiveCounters) -> None:
        self.port, self.baud = settings.port, settings.baud
        self.counters = counters
        self.decoder = protocol.CobsFrameDecoder(counters=counters.decoder)
        self.link = SerialLink(settings.port, baudrate=settings.baud, wait=settings.wait)

    def open(self, done: Callable[[], bool]) -> int | None:
        """Open the port (with ``wait``, trying until ``done()``) and drop its backlog; None when it is ready to
        read, else the session's exit code: 2 when it could not be opened (a user error, logged), 0 when the
        session was stopped while waiting for it."""
        from maghand.live.startup import drop_backlog

        log.info(f"opening {self.port} at {self.baud} baud")
        if not self.link.open(done):
            if self.link.last_error is not None:
                log.error(f"{self.port}: {self.link.last_error}")
                return 2
            return 0
        self.link.wait = True  # once it has been open, a vanished device is waited for and reopened
        self.counters.backlog_dropped += drop_backlog(self.link, self.decoder)
        if self.counters.backlog_dropped:
            log.info(f"dropped {self.counters.backlog_dropped} frames the device sent before the port was read")
        log.info(f"reading {self.port}: ready")
        return None

    def frames(
        self, done: Callable[[], bool], vanished: Callable[[], None], read: Callable[[], None]
    ) -> Iterator[tuple[list[protocol.Frame], float]]:
        """Until ``done()``: the frames decoded from each read that brought bytes, with its arrival
        (time.monotonic, s). ``read()`` is called after every read (bytes or none), ``vanished()`` when the device
        disappeared (before waiting for it: a recording flushes, the windows restart); ends when it does not come
        back before ``done()``."""
        import serial

        while not done():
            try:
                chunk = self.link.read()
            except (serial.SerialException, OSError) as err:
                log.info(f"device vanished ({err}); waiting for it to come back")
                self.link.close()
                vanished()
                if not self.link.open(done):
                    return
                self.counters.reconnects += 1
                log.info(f"{self.port} is back")
                continue
            read()
            if chunk:
                arrival = time.monotonic()
                yield self.decoder.feed(chunk), arrival

    def close(self) -> None:
        self.link.close()
