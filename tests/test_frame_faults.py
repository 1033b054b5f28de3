"""Frames a device may send that are valid on the wire but wrong in what they say, and the decoder on long junk."""

import numpy as np
import pytest

from maghand.io import protocol
from maghand.io.frames import LiveCounters, frame_voltages

FREQS = [100e3, 115e3, 130e3, 145e3, 160e3, 175e3, 190e3]


def decoded(packet: bytes) -> protocol.Frame:
    frames = protocol.CobsFrameDecoder().feed(packet)
    assert len(frames) == 1, "the frame must pass the CRC: the fault is in what a valid frame says"
    return frames[0]


@pytest.mark.parametrize(
    "rate, n, lsb, why",
    [
        (256_000, 512, 4e-5, "Nyquist"),
        (1, 512, 4e-5, "Nyquist"),
        (2**32 - 1, 512, 4e-5, "FFT bins"),
        (512_000, 1, 4e-5, "samples"),
        (512_000, 2, 4e-5, "samples"),
        (512_000, 512, float("inf"), "ADC scale"),
        (512_000, 512, 1e6, "ADC scale"),
        (512_000, 500, 4e-5, "FFT bins"),
    ],
)
def test_raw_frame_with_a_valid_crc_but_an_impossible_header_is_rejected_not_raised(rate, n, lsb, why, caplog):
    samples = np.zeros((32, n), dtype=np.int16)
    frame = decoded(protocol.encode_raw(7, 0, samples, 7, sample_rate_hz=rate, volts_per_lsb=lsb))
    counters = LiveCounters()
    assert frame_voltages(frame, 7, FREQS, counters) is None
    assert counters.rejected_header == 1
    assert why in caplog.text and "frame 7" in caplog.text


def test_a_sensible_raw_frame_still_demodulates():
    samples = np.zeros((32, 512), dtype=np.int16)
    frame = decoded(protocol.encode_raw(1, 0, samples, 7))
    assert frame_voltages(frame, 7, FREQS, LiveCounters()).shape == (7, 32)


def test_decoder_appends_in_place_in_a_long_run_without_delimiter():
    """600 kB in 64-byte reads must not copy the buffer on every read (it did: about 1 s of CPU, quadratic).

    Checked without a clock: the buffer object is the same after every read that ends no frame, so
    each read costs only its own bytes.
    """
    junk = bytes(np.random.default_rng(0).integers(1, 256, 600_000, dtype=np.uint8))
    decoder = protocol.CobsFrameDecoder()
    decoder.feed(b"\x00")
    buffer = decoder.buffer
    for k in range(0, len(junk), 64):
        decoder.feed(junk[k : k + 64])
        if len(decoder.buffer):
            assert decoder.buffer is buffer, f"buffer replaced at byte {k}"
    assert decoder.counters.oversized >= 1
    frames = protocol.encode_demodulated(9, 0, np.ones((7, 32))) + protocol.encode_demodulated(10, 0, np.ones((7, 32)))
    assert 10 in [f.sequence for f in decoder.feed(frames)], "the decoder resynchronises after the junk"


def test_all_coils_at_50_volts_is_out_of_range():
    frame = decoded(protocol.encode_demodulated(3, 0, np.full((7, 32), 50.0)))
    counters = LiveCounters()
    assert frame_voltages(frame, 7, FREQS, counters) is None and counters.rejected_range == 1


def test_a_demodulated_frame_without_voltages_is_rejected_counted_once_and_named(caplog):
    """A frame the decoder could not fill (demodulated, no voltages): refused, one rejected_shape, a warning naming
    the frame and its stream."""
    frame = protocol.Frame(sequence=12, device_time_us=0, frame_type=protocol.FRAME_DEMODULATED, n_markers=7)
    counters = LiveCounters()
    assert frame_voltages(frame, 7, FREQS, counters, source="/dev/ttyACM0") is None
    assert counters.rejected_shape == 1 and counters.rejected_nonfinite == 0
    assert frame_voltages(frame, 7, FREQS, counters) is None
    assert counters.rejected_shape == 2
    assert caplog.messages == [
        "/dev/ttyACM0: frame 12: a demodulated frame without voltages, frame rejected",
        "frame 12: a demodulated frame without voltages, frame rejected",
    ]


@pytest.mark.parametrize("duplicates, warned", [(0, False), (1, False), (2, True), (5, True)])
def test_the_streams_end_warns_of_duplicates_only_beyond_the_first(duplicates, warned, caplog):
    """FrameAccounting.summarize: the first duplicate was warned of as it came; at the end one warning counts them
    all, if there was more than one."""
    from maghand.io.frames import FrameAccounting

    counters = LiveCounters()
    counters.duplicate_frames = duplicates
    FrameAccounting(counters, source="rec.h5").summarize()
    assert caplog.messages == ([f"rec.h5: {duplicates} duplicate frames skipped in all"] if warned else [])
