"""The maghand IM3D wire protocol: COBS-framed binary frames with a CRC-32 (see docs/protocol.md).

On the wire each frame is ``cobs(header + payload + crc32) + b"\\x00"``. COBS
removes every zero byte from the packet, so the zero delimiter is
unambiguous for any payload and a reader resynchronises at the next zero
after any corruption. The CRC-32 (zlib, little-endian) covers header and
payload.

Decoding sits behind :class:`FrameDecoder`: a device that speaks another
format needs only a new decoder class with the same ``feed`` method.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from cobs import cobs

VERSION = 1
FRAME_DEMODULATED = 1
FRAME_RAW = 2
DELIMITER = b"\x00"

# version, type, sequence, device time (us), markers, coils, sample rate (Hz), samples, volts per LSB
HEADER = struct.Struct("<BBIQBBIHf")
CRC = struct.Struct("<I")
#: Largest packet a decoder accepts (a raw block of 32 x 4096 samples); longer runs are garbage.
MAX_PACKET = HEADER.size + 32 * 4096 * 2 + CRC.size

#: Raw ADC defaults: 512 kS/s per channel, 512-sample blocks (1 ms), so FFT bins are 1 kHz apart
#: and the default marker frequencies (100-190 kHz in 15 kHz steps) fall on bins.
RAW_SAMPLE_RATE_HZ = 512_000
RAW_BLOCK_SAMPLES = 512
RAW_VOLTS_PER_LSB = (
    4e-5  # +-1.31 V full scale: paper-session coil sums reach about 0.6 V (fingertips 17 mm above a coil)
)


@dataclass
class Frame:
    """One decoded frame.

    Attributes:
        sequence: device frame counter (wraps at 2**32).
        device_time_us: device clock, microseconds.
        frame_type: FRAME_DEMODULATED or FRAME_RAW.
        voltages: (M, 32) demodulated amplitudes, V (demodulated frames).
        samples: (32, n) int16 ADC samples (raw frames).
        sample_rate_hz, volts_per_lsb: raw-block parameters.
        n_markers: markers the device tracks (raw frames carry it too).
    """

    sequence: int
    device_time_us: int
    frame_type: int
    n_markers: int
    voltages: np.ndarray | None = None
    samples: np.ndarray | None = None
    sample_rate_hz: int = 0
    volts_per_lsb: float = 0.0


def encode_packet(header: bytes, payload: bytes) -> bytes:
    """One packet on the wire: header and payload with their CRC-32, COBS-encoded and delimited."""
    body = header + payload
    return cobs.encode(body + CRC.pack(zlib.crc32(body))) + DELIMITER


def encode_demodulated(sequence: int, device_time_us: int, voltages: np.ndarray) -> bytes:
    """Wire bytes of a demodulated frame; ``voltages`` (M, 32) V."""
    v = np.ascontiguousarray(voltages, dtype="<f4")
    m, coils = v.shape
    header = HEADER.pack(VERSION, FRAME_DEMODULATED, sequence % 2**32, device_time_us, m, coils, 0, 0, 0.0)
    return encode_packet(header, v.tobytes())


def encode_raw(
    sequence: int,
    device_time_us: int,
    samples: np.ndarray,
    n_markers: int,
    sample_rate_hz: int = RAW_SAMPLE_RATE_HZ,
    volts_per_lsb: float = RAW_VOLTS_PER_LSB,
) -> bytes:
    """Wire bytes of a raw ADC block; ``samples`` (32, n) int16."""
    s = np.ascontiguousarray(samples, dtype="<i2")
    coils, n = s.shape
    header = HEADER.pack(
        VERSION, FRAME_RAW, sequence % 2**32, device_time_us, n_markers, coils, sample_rate_hz, n, volts_per_lsb
    )
    return encode_packet(header, s.tobytes())


@dataclass
class DecoderCounters:
    """What a decoder has seen: good frames and each kind of rejected packet. ``bad_headers`` are packets with a
    valid CRC (so frames the device sent) whose header or length cannot be used; a COBS or CRC error cannot be
    told from line noise."""

    frames: int = 0
    cobs_errors: int = 0
    crc_errors: int = 0
    bad_headers: int = 0
    oversized: int = 0
    bytes_in: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class FrameDecoder(Protocol):
    """Bytes in, frames out; never raises on any byte stream."""

    counters: DecoderCounters

    def feed(self, data: bytes) -> list[Frame]: ...


@dataclass
class CobsFrameDecoder:
    """Decoder of the maghand protocol: split at zeros, COBS-decode, check CRC and header.

    Attributes:
        counters: what the decoder has seen.
        buffer: the bytes received since the last delimiter (the packet in progress), grown in place.
    """

    counters: DecoderCounters = field(default_factory=DecoderCounters)
    buffer: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Frame]:
        self.counters.bytes_in += len(data)
        if DELIMITER not in data:
            # No frame ends in this chunk: append in place (amortised O(len(data)); the buffer is not copied).
            self.buffer += data
            if len(self.buffer) > 2 * MAX_PACKET:  # a long run without delimiter is garbage: drop it, resync
                self.counters.oversized += 1
                self.buffer.clear()
            return []
        self.buffer += data
        *packets, rest = bytes(self.buffer).split(DELIMITER)
        if len(rest) > 2 * MAX_PACKET:
            self.counters.oversized += 1
            rest = b""
        self.buffer = bytearray(rest)
        frames = []
        for packet in packets:
            if packet:
                frame = self._decode(packet)
                if frame is not None:
                    frames.append(frame)
        return frames

    def _decode(self, packet: bytes) -> Frame | None:
        if len(packet) > MAX_PACKET + MAX_PACKET // 254 + 2:
            self.counters.oversized += 1
            return None
        try:
            body = cobs.decode(packet)
        except cobs.DecodeError:
            self.counters.cobs_errors += 1
            return None
        if len(body) < HEADER.size + CRC.size:  # too short to hold a CRC: counted as failing it, like line noise
            self.counters.crc_errors += 1
            return None
        content, (crc,) = body[: -CRC.size], CRC.unpack(body[-CRC.size :])
        if zlib.crc32(content) != crc:
            self.counters.crc_errors += 1
            return None
        version, kind, seq, t_us, markers, coils, rate, n, lsb = HEADER.unpack(content[: HEADER.size])
        payload = content[HEADER.size :]
        if version != VERSION or coils != 32 or markers == 0:
            self.counters.bad_headers += 1
            return None
        if kind == FRAME_DEMODULATED and len(payload) == markers * coils * 4:
            volts = np.frombuffer(payload, dtype="<f4").reshape(markers, coils).astype(np.float64)
            frame = Frame(seq, t_us, kind, markers, voltages=volts)
        elif kind == FRAME_RAW and len(payload) == coils * n * 2 and n > 0 and rate > 0 and lsb > 0:
            samples = np.frombuffer(payload, dtype="<i2").reshape(coils, n)
            frame = Frame(seq, t_us, kind, markers, samples=samples, sample_rate_hz=rate, volts_per_lsb=lsb)
        else:
            self.counters.bad_headers += 1
            return None
        self.counters.frames += 1
        return frame


def link_bandwidth_bytes_per_s(
    frame_type: int, rate_hz: float, n_markers: int = 7, block_samples: int = RAW_BLOCK_SAMPLES
) -> float:
    """Bytes per second a link must carry (header, payload, CRC, COBS overhead, delimiter)."""
    payload = n_markers * 32 * 4 if frame_type == FRAME_DEMODULATED else 32 * block_samples * 2
    body = HEADER.size + payload + CRC.size
    return rate_hz * (body + body // 254 + 2)
