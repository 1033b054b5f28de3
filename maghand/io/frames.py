"""From a decoded frame to the (M, 32) voltages every consumer takes, with the checks they share.

The live adapter, the recorder's IM3D source and the IM3D log importer all
decode the same frames (maghand.io.protocol); this module holds what they do
next: reject a frame with the wrong marker count, a saturated ADC block or
non-finite values (counted, with a warning), and demodulate raw blocks.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from maghand.io import protocol
from maghand.io.demodulate import demodulate_block, is_saturated

log = logging.getLogger(__name__)


@dataclass
class LiveCounters:
    """Everything the adapter counts; ``as_dict`` merges the decoder's counters."""

    frames_in: int = 0
    poses_out: int = 0
    lost_frames: int = 0
    rejected_nonfinite: int = 0
    rejected_saturated: int = 0
    rejected_shape: int = 0
    rejected_header: int = 0
    rejected_range: int = 0
    clock_jumps: int = 0
    clock_stalls: int = 0
    duplicate_frames: int = 0
    sequence_restarts: int = 0
    reconnects: int = 0
    backlog_dropped: int = 0  # frames already waiting when the port opened (sent before anyone read): dropped
    decoder: protocol.DecoderCounters = field(default_factory=protocol.DecoderCounters)

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "decoder"}
        out.update({f"decoder_{k}": v for k, v in self.decoder.as_dict().items()})
        return out


SEQUENCE_MODULUS = 2**32  # the frame header's sequence number is a uint32 (docs/protocol.md)


class FrameAccounting:
    """Counts every frame once, for the adapter and the recorder alike: arrived (``frames_in``), rejected
    (arrived but unreadable: a ``rejected_*`` counter, or the decoder's ``bad_headers``: a valid CRC with a
    header that cannot be used), duplicate (the same sequence number again: skipped), lost (a sequence number
    that never arrived readable: a packet damaged on the line, a COBS or CRC error, cannot be told from line
    noise and is lost as well as counted by the decoder), and the device clock's jumps, reversals and stalls
    (each also a warning).

    Call :meth:`arrived` for each decoded frame (False: skip it), :meth:`rejected` when its voltages are
    refused, :meth:`accepted` when it is used.
    """

    #: A device clock that moves by more than this beyond the host's clock between two frames has jumped, s.
    CLOCK_JUMP_S = 1.0

    def __init__(self, counters: LiveCounters, source: str | None = None):
        self.counters = counters
        self.source = source
        self._last_sequence: int | None = None
        self._last_clock: tuple[int, float] | None = None
        self._unread = 0
        self._packets_at_last_accepted = 0
        self._clock_moving = True

    def _packets_rejected(self) -> int:
        """Packets that were frames of the device but could not be read: a valid CRC with a bad header (a COBS or
        CRC error may be line noise, so those frames stay counted as lost)."""
        return self.counters.decoder.bad_headers

    def arrived(self, frame: protocol.Frame, arrival_s: float) -> bool:
        """Count a decoded frame; False for a duplicate of the last accepted one (warned, to be skipped)."""
        self.counters.frames_in += 1
        last = self._last_sequence
        if last is not None:
            step = (frame.sequence - last) % SEQUENCE_MODULUS
            if step == 0:
                self.counters.duplicate_frames += 1
                if self.counters.duplicate_frames == 1:  # one line, not one per frame: the rest in summarize()
                    warn(
                        f"frame {frame.sequence}: the same sequence number again; duplicate skipped "
                        "(later ones counted, one summary line at the end)",
                        self.source,
                    )
                return False
            if step >= SEQUENCE_MODULUS // 2:
                self.counters.sequence_restarts += 1
                warn(f"frame {frame.sequence}: sequence ran back from {last}: the device restarted", self.source)
        self._check_clock(frame, arrival_s)
        return True

    def _check_clock(self, frame: protocol.Frame, arrival_s: float) -> None:
        """Jumps, reversals and stalls of the device clock against this host's (``arrival_s``, s). Time stamps
        are compared as integers: near 2^64 us a float cannot tell consecutive frames apart."""
        last, self._last_clock = self._last_clock, (frame.device_time_us, arrival_s)
        if last is None:
            return
        if frame.device_time_us == last[0]:
            self.counters.clock_stalls += 1
            if self._clock_moving:  # once per stall, not per frame
                warn(f"frame {frame.sequence}: device clock stuck at {frame.device_time_us} us", self.source)
            self._clock_moving = False
            return
        self._clock_moving = True
        device_step, host_step = (frame.device_time_us - last[0]) * 1e-6, arrival_s - last[1]
        if device_step < 0 or abs(device_step - host_step) > self.CLOCK_JUMP_S:
            self.counters.clock_jumps += 1
            warn(
                f"frame {frame.sequence}: device clock moved {device_step:+.3f} s while {host_step:.3f} s passed "
                f"here ({'backwards' if device_step < 0 else 'a jump'}); re-anchored",
                self.source,
            )

    def summarize(self) -> None:
        """At the end of a stream: one warning with the number of duplicates skipped, if more than the first."""
        if self.counters.duplicate_frames > 1:
            warn(f"{self.counters.duplicate_frames} duplicate frames skipped in all", self.source)

    def rejected(self) -> None:
        """The frame that arrived last was refused (already counted in its ``rejected_*`` counter)."""
        self._unread += 1

    def accepted(self, frame: protocol.Frame) -> int:
        """Count the frames lost before an accepted frame (its sequence gap less what arrived unreadable)."""
        lost = 0
        packets = self._packets_rejected()
        if self._last_sequence is not None:
            gap = (frame.sequence - self._last_sequence - 1) % SEQUENCE_MODULUS
            if gap < SEQUENCE_MODULUS // 2:
                lost = max(gap - self._unread - (packets - self._packets_at_last_accepted), 0)
        self.counters.lost_frames += lost
        self._last_sequence, self._unread, self._packets_at_last_accepted = frame.sequence, 0, packets
        return lost


#: Largest plausible demodulated amplitude, V: far above anything a marker induces (a fingertip on the
#: cover gives about 0.6 V summed over the coils) and below any real front end's rails.
MAX_PLAUSIBLE_V = 10.0
#: Shortest raw block that resolves the marker frequencies (bins 1 kHz apart at the defaults need 512).
MIN_RAW_SAMPLES = 16
#: Range of a plausible ADC scale, V per LSB.
VOLTS_PER_LSB_RANGE = (1e-12, 1.0)


def raw_block_problem(frame: protocol.Frame, frequencies) -> str | None:
    """Why a raw block's header cannot be demodulated for ``frequencies`` (Hz), or None if it can.

    The header is checked before any arithmetic: a valid CRC says the bytes
    arrived as sent, not that the device sent a sensible sample rate, block
    length or scale.
    """
    if frame.samples is None:
        return "raw frame without samples"
    n, rate, lsb = frame.samples.shape[-1], frame.sample_rate_hz, frame.volts_per_lsb
    if n < MIN_RAW_SAMPLES:
        return f"raw block of {n} samples (at least {MIN_RAW_SAMPLES} needed)"
    if not np.isfinite(lsb) or not VOLTS_PER_LSB_RANGE[0] <= lsb <= VOLTS_PER_LSB_RANGE[1]:
        return f"implausible ADC scale {lsb!r} V/LSB"
    freqs = np.asarray(frequencies, dtype=float)
    if rate <= 2 * freqs.max():
        return f"sample rate {rate} Hz puts the markers ({freqs.max():.0f} Hz) at or above Nyquist"
    bins = freqs * n / rate
    if np.any(np.abs(bins - np.rint(bins)) > 1e-6) or np.any(np.rint(bins) < 1):
        return f"marker frequencies do not fall on FFT bins of a {n}-sample block at {rate} Hz"
    return None


def frame_voltages(
    frame: protocol.Frame,
    n_markers: int,
    frequencies,
    counters: LiveCounters,
    saturation_v: float | None = None,
    source: str | None = None,
) -> np.ndarray | None:
    """Demodulated (M, 32) V of a decoded frame, or None (counted, with a warning) if it must be rejected:
    wrong marker count, a raw header that cannot be demodulated, saturated ADC block, NaN/inf values,
    values at the saturation level or beyond any plausible amplitude (``MAX_PLAUSIBLE_V``)."""
    if frame.n_markers != n_markers:
        counters.rejected_shape += 1
        warn(f"frame {frame.sequence}: {frame.n_markers} markers, expected {n_markers}", source)
        return None
    if frame.frame_type == protocol.FRAME_RAW:
        problem = raw_block_problem(frame, frequencies)
        if problem is not None:
            counters.rejected_header += 1
            warn(f"frame {frame.sequence}: {problem}, frame rejected", source)
            return None
        assert frame.samples is not None  # raw_block_problem refuses a raw frame without samples
        if is_saturated(frame.samples):
            counters.rejected_saturated += 1
            warn(f"frame {frame.sequence}: ADC saturated, frame rejected", source)
            return None
        v = demodulate_block(frame.samples, frequencies, frame.sample_rate_hz, frame.volts_per_lsb)
    elif frame.voltages is None:
        counters.rejected_shape += 1
        warn(f"frame {frame.sequence}: a demodulated frame without voltages, frame rejected", source)
        return None
    else:
        v = frame.voltages
    if not np.all(np.isfinite(v)):
        counters.rejected_nonfinite += 1
        warn(f"frame {frame.sequence}: NaN or infinite voltages, frame rejected", source)
        return None
    if saturation_v is not None and np.any(np.abs(v) >= saturation_v):
        counters.rejected_saturated += 1
        warn(f"frame {frame.sequence}: voltage at the saturation level, frame rejected", source)
        return None
    if np.any(np.abs(v) > MAX_PLAUSIBLE_V):
        counters.rejected_range += 1
        warn(
            f"frame {frame.sequence}: voltages up to {np.abs(v).max():.3g} V, beyond any marker signal "
            f"({MAX_PLAUSIBLE_V} V), frame rejected",
            source,
        )
        return None
    return v


def warn(message: str, source: str | None = None) -> None:
    """A rejected frame is logged as a warning (``source``: which stream or file, when the program reads several)."""
    log.warning(f"{source}: {message}" if source else message)
