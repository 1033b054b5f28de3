"""Raw ADC blocks <-> per-marker amplitudes: the paper's FFT step, and its inverse for the emulator."""

from __future__ import annotations

import numpy as np

INT16_MAX = 32767


def synthesize_block(
    voltages: np.ndarray, frequencies_hz, sample_rate_hz: int, n_samples: int, volts_per_lsb: float
) -> tuple[np.ndarray, bool]:
    """ADC samples (32, n) int16 of the coil EMFs: sum over markers of V_ij cos(2 pi f_i t).

    Args:
        voltages: (M, 32) signed in-phase amplitudes, V.
    Returns:
        samples and whether any sample clipped at full scale.
    """
    t = np.arange(n_samples) / sample_rate_hz  # s, float whatever the caller's types: so is all that follows
    carriers = np.cos(2 * np.pi * np.outer(frequencies_hz, t))  # (M, n)
    signal = np.asarray(voltages).T @ carriers / volts_per_lsb  # (32, n) in LSB
    clipped = bool(np.any(np.abs(signal) > INT16_MAX))
    return np.clip(np.rint(signal), -INT16_MAX, INT16_MAX).astype(np.int16), clipped


def demodulate_block(samples: np.ndarray, frequencies_hz, sample_rate_hz: int, volts_per_lsb: float) -> np.ndarray:
    """Signed in-phase amplitudes (M, 32) V at each marker frequency, by FFT (numpy.fft.rfft).

    The in-phase amplitude of A cos(2 pi f t) is 2 Re(X_k) / n at bin k = f n / fs;
    frequencies must fall on bins (the protocol's defaults ensure it). Nyquist (bin n/2 of an even block)
    is refused: its bin holds A cos(phi) n, not half of it. numpy's FFT computes in float64 from int16 and
    works along the last axis, each channel's time.
    """
    n = samples.shape[1]
    spectrum = np.fft.rfft(samples)
    bins = np.rint(np.multiply(frequencies_hz, n / sample_rate_hz)).astype(int)
    if np.any(bins <= 0) or np.any(2 * bins >= n):
        raise ValueError(f"marker frequencies {frequencies_hz} Hz are not below Nyquist of {sample_rate_hz} Hz")
    return (2.0 / n) * spectrum[:, bins].real.T * volts_per_lsb


def is_saturated(samples: np.ndarray) -> bool:
    """True if any ADC sample sits at full scale, either sign (-32768 included, whose abs() overflows int16)."""
    return bool(np.any((samples >= INT16_MAX) | (samples <= -INT16_MAX)))
