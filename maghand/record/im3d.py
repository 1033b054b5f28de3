"""The IM3D tracker as a recorder source: the live adapter's serial link, decoder and frame checks.

Nothing here parses bytes: :class:`maghand.io.serial_link.SerialLink` reads
the port (reopening a vanished device), :class:`maghand.io.protocol.CobsFrameDecoder`
decodes frames and :func:`maghand.io.frames.frame_voltages` demodulates raw
blocks and rejects bad frames, all with the adapter's counters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from maghand.io import protocol
from maghand.io.frames import FrameAccounting, LiveCounters, frame_voltages
from maghand.io.serial_link import SerialLink


@dataclass
class IM3DSample:
    """One accepted IM3D frame: device time (s), sequence number, voltages (M, 32) V and arrival (host clock, s)."""

    device_time_s: float
    sequence: int
    voltages: np.ndarray
    arrival_s: float


class IM3DSource:
    """Frames from a serial port or pyserial URL; ``read()`` blocks up to the port timeout (50 ms)."""

    def __init__(self, url: str, frequencies_hz, saturation_v: float | None = None, clock=time.monotonic):
        self.url = url
        self.clock = clock  # stamps arrival as the bytes come in, before decoding and demodulation
        self.frequencies = list(frequencies_hz)
        self.saturation_v = saturation_v
        self.counters = LiveCounters()
        self._decoder = protocol.CobsFrameDecoder(counters=self.counters.decoder)
        self._link = SerialLink(url)
        self.accounting = FrameAccounting(self.counters, source=url)

    def open(self, stop) -> bool:
        """Open the port, retrying until it exists or ``stop()`` is true."""
        return self._link.open(stop)

    def read(self, stop) -> list[IM3DSample]:
        """Frames that arrived; on a vanished device, waits (until ``stop()``) for it to come back."""
        import serial

        try:
            chunk = self._link.read()
        except (serial.SerialException, OSError):
            self._link.close()
            if self._link.open(stop):
                self.counters.reconnects += 1
            return []
        arrival = self.clock()
        out = []
        for frame in self._decoder.feed(chunk):
            if not self.accounting.arrived(frame, arrival):
                continue
            volts = frame_voltages(frame, len(self.frequencies), self.frequencies, self.counters, self.saturation_v)
            if volts is None:
                self.accounting.rejected()
                continue
            self.accounting.accepted(frame)
            out.append(IM3DSample(frame.device_time_us * 1e-6, frame.sequence, volts.astype(np.float32), arrival))
        return out

    def close(self) -> None:
        self.accounting.summarize()
        self._link.close()
