"""A simulated IM3D device on a serial port (``maghand emulate``, maghand.cli.emulate): its pseudo-terminal and
``socket://`` ports, the seeded fault injection, and the player that writes a session's frames in real time.

The session is a simulated one or a recorded HDF5 file. Device timestamps are this host's monotonic clock in
microseconds at each frame's scheduled acquisition (``start + sequence / rate``), as a device stamps the moment it
samples, not the moment its bytes leave: a player that falls behind under load and catches up writes a burst of
frames whose stamps are still evenly spaced (the LSL rate and the device-clock timeline read them), and a reader on
the same machine measures end-to-end latency from acquisition.
"""

from __future__ import annotations

import fcntl
import logging
import os
import select
import socket
import struct
import termios
import time
import tty
from dataclasses import dataclass

import numpy as np

from maghand.io import protocol
from maghand.io.demodulate import synthesize_block

log = logging.getLogger(__name__)


@dataclass
class Faults:
    """Fault-injection rates (per frame unless said otherwise), all drawn from one seeded generator."""

    bit_flip: float = 0.0  # per byte
    drop_byte: float = 0.0  # per byte
    garbage: float = 0.0  # random bytes inserted before a frame
    truncate: float = 0.0  # frame cut short
    lose: float = 0.0  # frame not sent (sequence number still advances)
    stall: float = 0.0  # pause before a frame
    stall_s: float = 0.3
    close_after: int = 0  # close the port after this many frames (0 = never)
    reopen_after_s: float = 1.0

    def corrupt(self, packet: bytes, rng: np.random.Generator) -> bytes | None:
        """The bytes actually sent for one frame's packet (None: the frame is lost)."""
        if self.lose and rng.random() < self.lose:
            return None
        data = np.frombuffer(packet, dtype=np.uint8).copy()
        if self.bit_flip:
            flips = np.flatnonzero(rng.random(data.size) < self.bit_flip)
            data[flips] ^= (1 << rng.integers(0, 8, flips.size)).astype(np.uint8)
        if self.drop_byte:
            data = data[rng.random(data.size) >= self.drop_byte]
        if self.truncate and rng.random() < self.truncate:
            data = data[: rng.integers(1, max(data.size, 2))]
        out = data.tobytes()
        if self.garbage and rng.random() < self.garbage:
            out = rng.integers(0, 256, rng.integers(1, 64), dtype=np.uint8).tobytes() + out
        return out


class PtyPort:
    """The master side of a pseudo-terminal in raw mode; ``path`` is the serial port to open."""

    def __init__(self):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)

    @property
    def url(self) -> str:
        return self.path

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view) :]

    def drain(self, timeout_s: float = 120.0) -> bool:
        """Wait until the reader has taken every byte written (closing a pseudo-terminal discards what is unread:
        on a busy machine the last frames were lost); True if it did within ``timeout_s``."""

        def pending(fd: int, request: int) -> int:
            return struct.unpack("i", fcntl.ioctl(fd, request, b"\0" * 4))[0]

        # Bytes wait in the slave's read buffer (FIONREAD) and, for a long frame, in the master's queue behind it
        # (TIOCOUTQ): the reader has everything once both stay empty for a while.
        deadline, quiet_since = time.monotonic() + timeout_s, None
        while time.monotonic() < deadline:
            if pending(self._slave, termios.FIONREAD) or pending(self.master, termios.TIOCOUTQ):
                quiet_since = None
            elif quiet_since is None:
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since > 0.5:
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def reopen(self) -> None:
        raise RuntimeError("a pseudo-terminal cannot come back under the same path; use --socket to test reconnects")


class SocketPort:
    """A TCP server for pyserial's ``socket://`` URL; one client at a time, accepted lazily."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        self.host = host
        self._server = socket.create_server((host, port))
        self.port = self._server.getsockname()[1]
        self._client: socket.socket | None = None

    @property
    def url(self) -> str:
        return f"socket://{self.host}:{self.port}"

    def _ensure_client(self) -> socket.socket | None:
        """The connected client, accepting one that waits; None while nobody has connected."""
        if self._client is None:
            ready, _, _ = select.select([self._server], [], [], 0)
            if not ready:
                return None
            self._client, _ = self._server.accept()
            self._client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return self._client

    def write(self, data: bytes) -> None:
        client = self._ensure_client()
        if client is None:
            return  # no reader yet: the frame goes nowhere, as on an unplugged cable
        try:
            client.sendall(data)
        except OSError:
            client.close()
            self._client = None

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def reopen(self) -> None:
        """After close(): the next client that connects is served again."""

    def drain(self) -> bool:
        """A socket's shutdown delivers what was sent; a moment for the reader to see it before the end."""
        time.sleep(0.5)
        return True

    def shutdown(self) -> None:
        self.close()
        self._server.close()


def load_session(spec: str, frames: int, seed: int) -> tuple[np.ndarray, list[float], float | None]:
    """Voltages (N, M, 32) V and marker frequencies (Hz) of a simulated protocol or an HDF5 recording, and the
    recording's own frame rate (1/s, by its device clock: maghand.io.timeline; None for a simulated one)."""
    if spec == "two-hands":
        from maghand.sim.twohands import simulate_two_hands

        voltages, recs = simulate_two_hands(frames, seed)
        frequencies = recs["right"].attrs["marker_frequencies_hz"] + recs["left"].attrs["marker_frequencies_hz"]
        return voltages, frequencies, None
    if spec in ("paper", "free", "calibration"):
        from maghand.sim.simulator import Simulator

        rec = Simulator().session(spec, frames, seed)
        return rec.voltages, list(rec.attrs["marker_frequencies_hz"]), None
    from maghand.io import recording
    from maghand.io.timeline import TimelineError, timeline

    rec = recording.load(spec)
    try:
        rate: float | None = timeline(rec, spec).rate_hz
    except TimelineError:  # a single frame: no rate of its own
        rate = None
    return rec.voltages, list(rec.attrs["marker_frequencies_hz"]), rate


def packets(voltages: np.ndarray, frequencies, frame_type: int, sequence: int, time_us: int) -> bytes:
    """The wire bytes of one frame of either type."""
    if frame_type == protocol.FRAME_DEMODULATED:
        return protocol.encode_demodulated(sequence, time_us, voltages)
    samples, _ = synthesize_block(
        voltages, frequencies, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_BLOCK_SAMPLES, protocol.RAW_VOLTS_PER_LSB
    )
    return protocol.encode_raw(sequence, time_us, samples, len(frequencies))


#: A write that blocks this long had no reader: the schedule starts afresh after it, s.
MAX_BLOCKED_S = 1.0


def play(
    port,
    voltages: np.ndarray,
    frequencies,
    rate_hz: float,
    frame_type: int,
    faults: Faults,
    seed: int = 0,
    loop: bool = False,
    max_frames: int | None = None,
    start: float | None = None,
    stamp_us=None,
    record: dict | None = None,
) -> int:
    """Stream frames in real time (absolute schedule, no drift); returns frames played.

    ``start`` is the monotonic time (s) of frame 0 (default: now). Each frame
    carries ``stamp_us(scheduled_monotonic_s)`` as its device time (default:
    that scheduled monotonic time in microseconds). ``record``, if
    given, is filled with the emulator's log: the count of every fault kind
    and the sequence numbers a receiver of exactly the written bytes can
    decode (``decodable``), against which a reader's counters are checked.
    """
    reference = protocol.CobsFrameDecoder()  # a receiver of exactly the written bytes (read only for ``record``)
    if record is not None:
        record.update(scheduled=0, written=0, lost=0, altered=0, stalls=0, port_closes=0, decodable=[])
    rng = np.random.default_rng(seed)
    period = 1.0 / rate_hz
    start = time.monotonic() if start is None else start
    sequence = 0
    while True:
        for frame in voltages:
            if max_frames is not None and sequence >= max_frames:
                return sequence
            if faults.stall and rng.random() < faults.stall:
                time.sleep(faults.stall_s)
                start += faults.stall_s
                if record is not None:
                    record["stalls"] += 1
            delay = start + sequence * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            scheduled = start + sequence * period  # s, monotonic: the frame's acquisition on the device's clock
            stamp = round(scheduled * 1e6) if stamp_us is None else stamp_us(scheduled)
            packet = packets(frame, frequencies, frame_type, sequence, stamp)
            sent = faults.corrupt(packet, rng)
            if sent is not None:
                written = time.monotonic()
                port.write(sent)
                if stamp_us is None and time.monotonic() - written > MAX_BLOCKED_S:
                    # nobody read the port (a pseudo-terminal before the adapter opened it): a device streaming
                    # into a cable nobody reads does not send what it missed in a burst afterwards; a slow
                    # reader's short blocks are caught up, so that the device's rate stays its own
                    start = time.monotonic() - sequence * period
            if record is not None:
                record["scheduled"] += 1
                record["written"] += sent is not None
                record["lost"] += sent is None
                record["altered"] += sent is not None and sent != packet
                if sent is not None:
                    record["decodable"].extend(f.sequence for f in reference.feed(sent))
            sequence += 1
            if faults.close_after and sequence % faults.close_after == 0:
                log.info(f"closing the port after frame {sequence}")
                if record is not None:
                    record["port_closes"] += 1
                    reference = protocol.CobsFrameDecoder()  # bytes in flight at the close are gone
                port.close()
                time.sleep(faults.reopen_after_s)
                start += faults.reopen_after_s
                port.reopen()
        if not loop:
            return sequence
