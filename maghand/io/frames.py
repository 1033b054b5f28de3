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
    reconnects: int = 0
    decoder: protocol.DecoderCounters = field(default_factory=protocol.DecoderCounters)

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "decoder"}
        out.update({f"decoder_{k}": v for k, v in self.decoder.as_dict().items()})
        return out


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


def frame_voltages(frame: protocol.Frame, n_markers: int, frequencies, counters: LiveCounters,
                   saturation_v: float | None = None, source: str | None = None) -> np.ndarray | None:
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
        if is_saturated(frame.samples):
            counters.rejected_saturated += 1
            warn(f"frame {frame.sequence}: ADC saturated, frame rejected", source)
            return None
        v = demodulate_block(frame.samples, frequencies, frame.sample_rate_hz, frame.volts_per_lsb)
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
        warn(f"frame {frame.sequence}: voltages up to {np.abs(v).max():.3g} V, beyond any marker signal "
             f"({MAX_PLAUSIBLE_V} V), frame rejected", source)
        return None
    return v


def warn(message: str, source: str | None = None) -> None:
    """A rejected frame is logged as a warning (``source``: which stream or file, when the program reads several)."""
    log.warning(f"{source}: {message}" if source else message)


