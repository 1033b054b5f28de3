"""Wire protocol, demodulation and window logic of the live path (no model needed)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maghand.io import protocol
from maghand.io.demodulate import demodulate_block, synthesize_block
from maghand.live.window import FrameWindow
from maghand.sim.simulator import Simulator

FREQS = Simulator().tracker.markers.frequencies_hz


def demod_packet(seq=5, rng=np.random.default_rng(0)):
    v = rng.normal(size=(7, 32)) * 1e-3
    return v, protocol.encode_demodulated(seq, 123456789, v)


def test_demodulated_round_trip():
    v, packet = demod_packet()
    assert packet.count(0) == 1 and packet.endswith(b"\x00")
    (frame,) = protocol.CobsFrameDecoder().feed(packet)
    assert (frame.sequence, frame.device_time_us, frame.n_markers) == (5, 123456789, 7)
    np.testing.assert_allclose(frame.voltages, v.astype(np.float32))


def test_raw_round_trip():
    samples = np.random.default_rng(1).integers(-32767, 32767, (32, 512)).astype(np.int16)
    (frame,) = protocol.CobsFrameDecoder().feed(protocol.encode_raw(7, 42, samples, 7))
    assert frame.frame_type == protocol.FRAME_RAW and frame.sample_rate_hz == protocol.RAW_SAMPLE_RATE_HZ
    np.testing.assert_array_equal(frame.samples, samples)


def test_every_single_bit_flip_is_rejected():
    _, packet = demod_packet()
    body = bytearray(packet[:-1])
    rng = np.random.default_rng(2)
    for position in rng.choice(len(body), 200, replace=False):
        corrupted = bytearray(body)
        corrupted[position] ^= 1 << int(rng.integers(8))
        decoder = protocol.CobsFrameDecoder()
        assert decoder.feed(bytes(corrupted) + b"\x00") == []
        c = decoder.counters
        assert c.cobs_errors + c.crc_errors + c.bad_headers >= 1


def test_resync_after_garbage_and_split_reads():
    v1, p1 = demod_packet(1)
    v2, p2 = demod_packet(2)
    _, p3 = demod_packet(3)
    # garbage glued to the front of frame 3 costs that frame only; the stream resyncs at the next zero
    stream = b"\x13\x37garbage\x00\xff\xfe\x00" + p1 + b"noise without delimiter" + b"\x00" + p2 + b"\xaa" + p3 + p1
    decoder = protocol.CobsFrameDecoder()
    frames = []
    for i in range(0, len(stream), 7):  # arrives in small pieces
        frames += decoder.feed(stream[i : i + 7])
    assert [f.sequence for f in frames] == [1, 2, 1]
    assert decoder.counters.cobs_errors + decoder.counters.crc_errors + decoder.counters.bad_headers >= 3


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=4000))
def test_random_bytes_never_raise(data):
    decoder = protocol.CobsFrameDecoder()
    for frame in decoder.feed(data):
        assert frame.voltages is not None or frame.samples is not None


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2000), st.integers(0, 255)), max_size=20), st.integers(0, 3))
def test_mutated_streams_never_raise(mutations, cut):
    stream = bytearray(b"".join(demod_packet(k)[1] for k in range(3)))
    for position, value in mutations:
        stream[position % len(stream)] = value
    decoder = protocol.CobsFrameDecoder()
    decoder.feed(bytes(stream[: len(stream) - cut * 50]))
    assert decoder.counters.frames <= 3


def test_fft_demodulation_recovers_simulator_amplitudes():
    sim = Simulator()
    rec = sim.session("paper", 20, seed=4)
    sigma = sim.noise_std[0, 0]
    for v in rec.voltages[::5].astype(np.float64):
        samples, clipped = synthesize_block(
            v, FREQS, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_BLOCK_SAMPLES, protocol.RAW_VOLTS_PER_LSB
        )
        assert not clipped
        back = demodulate_block(samples, FREQS, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_VOLTS_PER_LSB)
        assert np.abs(back - v).max() < 0.05 * sigma  # quantization error far below the noise


def test_bandwidth_figures():
    demod30 = protocol.link_bandwidth_bytes_per_s(protocol.FRAME_DEMODULATED, 30)
    raw120 = protocol.link_bandwidth_bytes_per_s(protocol.FRAME_RAW, 120)
    assert 25_000 < demod30 < 30_000
    assert 3.9e6 < raw120 < 4.0e6


def test_window_fills_at_start_holds_short_gaps_and_resets_after_long_ones():
    w = FrameWindow(history=5, max_fill=2)
    f = [np.full((7, 32), float(k)) for k in range(20)]
    window, lost = w.push(0, f[0])
    assert lost == 0 and np.all(window[:, 0, 0] == 0) and not w.full_history
    w.push(1, f[1])
    window, lost = w.push(4, f[4])  # frames 2 and 3 lost: hold frame 1
    assert lost == 2 and list(window[:, 0, 0]) == [0, 0, 1, 1, 1, 4]
    window, lost = w.push(10, f[10])  # 5 lost > max_fill: restart
    assert lost == 5 and np.all(window[:, 0, 0] == 10) and not w.full_history
    for k in range(11, 16):
        window, _ = w.push(k, f[k])
    assert w.full_history and list(window[:, 0, 0]) == [10, 11, 12, 13, 14, 15]
    window, lost = w.push(17, f[17])  # one lost: hold 15
    assert lost == 1 and list(window[:, 0, 0]) == [12, 13, 14, 15, 15, 17]


def test_a_gap_as_long_as_the_window_is_held_not_reset():
    w = FrameWindow(history=5, max_fill=5)
    for k in range(6):
        w.push(k, np.full((7, 32), float(k)))
    window, lost = w.push(11, np.full((7, 32), 11.0))  # 5 lost: every old frame but the last is gone
    assert lost == 5 and list(window[:, 0, 0]) == [5, 5, 5, 5, 5, 11]
    assert window.dtype == np.float32 and window is w.push(12, np.zeros((7, 32)))[0]  # one buffer, reused


def test_frames_held_over_a_gap_count_toward_a_full_history():
    """The history is full once the window's oldest slot is no longer start padding: after frames 0 and 1, a gap
    of two (held), and frames 4 and 5, the window is [0, 1, 1, 1, 4, 5]: frame 0 itself, no padding left."""
    w = FrameWindow(history=5, max_fill=5)
    w.push(0, np.zeros((7, 32)))
    w.push(1, np.ones((7, 32)))
    window, lost = w.push(4, np.full((7, 32), 4.0))
    assert lost == 2 and list(window[:, 0, 0]) == [0, 0, 1, 1, 1, 4] and not w.full_history  # one copy of 0 pads
    window, _ = w.push(5, np.full((7, 32), 5.0))
    assert list(window[:, 0, 0]) == [0, 1, 1, 1, 4, 5] and w.full_history


def test_a_frame_of_another_marker_count_restarts_the_window_in_its_own_shape():
    """A device that comes back with another marker count (a reconfigured unit): the window restarts, filled with
    the new frame in the new shape, as at the start."""
    w = FrameWindow()
    for k in range(3):
        w.push(k, np.full((7, 32), float(k)))
    window, lost = w.push(3, np.full((5, 32), 9.0))
    assert lost == 0 and window.shape == (6, 5, 32) and np.all(window == 9.0) and not w.full_history


def test_sequence_wraps():
    w = FrameWindow()
    w.push(2**32 - 1, np.zeros((7, 32)))
    _, lost = w.push(1, np.zeros((7, 32)))
    assert lost == 1


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_encoded_nonfinite_values_survive_the_wire(bad):
    v = np.zeros((7, 32))
    v[3, 4] = bad
    (frame,) = protocol.CobsFrameDecoder().feed(protocol.encode_demodulated(0, 0, v))
    assert not np.isfinite(frame.voltages[3, 4])  # the adapter, not the decoder, rejects them


def test_clipping_is_detected():
    v = np.zeros((7, 32))
    v[0, 0] = 2.0  # volts: beyond the +-1.31 V full scale
    samples, clipped = synthesize_block(
        v, FREQS, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_BLOCK_SAMPLES, protocol.RAW_VOLTS_PER_LSB
    )
    from maghand.io.demodulate import is_saturated

    assert clipped and is_saturated(samples)
    assert samples.dtype == np.int16 and samples.shape == (32, protocol.RAW_BLOCK_SAMPLES), "ADC counts, as sent"
    assert samples.max() == 32767 and samples.min() == -32767
    assert not is_saturated(
        synthesize_block(
            v * 0.1, FREQS, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_BLOCK_SAMPLES, protocol.RAW_VOLTS_PER_LSB
        )[0]
    )


# -- counting each frame once (maghand.io.frames.FrameAccounting) ---------------------------------------------


def _accounted(packets, arrival_step_s=1 / 60, rejected_seqs=()):
    """Feed packets through a decoder and FrameAccounting as the adapter does; returns counters and the
    accepted sequence numbers."""
    from maghand.io.frames import FrameAccounting, LiveCounters

    counters = LiveCounters()
    decoder = protocol.CobsFrameDecoder(counters=counters.decoder)
    accounting = FrameAccounting(counters)
    accepted = []
    for k, packet in enumerate(packets):
        for frame in decoder.feed(packet):
            if not accounting.arrived(frame, k * arrival_step_s):
                continue
            if frame.sequence in rejected_seqs:
                accounting.rejected()
                continue
            accounting.accepted(frame)
            accepted.append(frame.sequence)
    return counters, accepted


def _frame(seq, t_us=None):
    return protocol.encode_demodulated(seq, seq * 16_667 if t_us is None else t_us, np.full((7, 32), 1e-3))


def _valid_crc_bad_header(seq):
    """A packet the device sent (its CRC holds) whose header the decoder cannot use (another version)."""
    header = protocol.HEADER.pack(protocol.VERSION + 1, protocol.FRAME_DEMODULATED, seq, seq * 16_667, 7, 32, 0, 0, 0)
    return protocol.encode_packet(header, np.zeros((7, 32), "<f4").tobytes())


def test_a_valid_crc_frame_with_a_bad_header_arrived_and_is_not_also_lost():
    counters, accepted = _accounted([_frame(0), _frame(1), _valid_crc_bad_header(2), _frame(3), _frame(4)])
    assert accepted == [0, 1, 3, 4]
    assert counters.decoder.bad_headers == 1 and counters.lost_frames == 0


def test_a_frame_rejected_after_decoding_is_not_lost_but_a_missing_one_is():
    counters, accepted = _accounted([_frame(k) for k in (0, 1, 2, 3, 6, 7)], rejected_seqs={2})
    assert accepted == [0, 1, 3, 6, 7]
    assert counters.lost_frames == 2 and counters.frames_in == 6  # 4 and 5 never came


def test_a_damaged_packet_cannot_be_told_from_noise_and_counts_as_lost_and_as_a_crc_error():
    damaged = bytearray(_frame(2))
    damaged[20] = damaged[20] ^ 0x01 or 0x02  # never a zero: that would split the packet in two
    counters, accepted = _accounted([_frame(0), _frame(1), bytes(damaged), _frame(3)])
    assert accepted == [0, 1, 3] and counters.decoder.crc_errors == 1 and counters.lost_frames == 1


def test_a_repeated_sequence_number_is_a_counted_duplicate_not_a_restart(caplog):
    counters, accepted = _accounted([_frame(0), _frame(1), _frame(1), _frame(2)])
    assert accepted == [0, 1, 2]
    assert counters.duplicate_frames == 1 and counters.sequence_restarts == 0 and counters.lost_frames == 0
    assert "duplicate skipped" in caplog.text


def test_a_sequence_that_runs_back_is_a_counted_restart(caplog):
    counters, accepted = _accounted([_frame(k) for k in (10, 11, 12, 0, 1)])
    assert accepted == [10, 11, 12, 0, 1]
    assert counters.sequence_restarts == 1 and counters.lost_frames == 0 and "device restarted" in caplog.text


def test_sequence_wrap_at_two_to_the_32_is_neither_a_restart_nor_a_loss():
    top = 2**32 - 2
    counters, accepted = _accounted([_frame(top), _frame(top + 1), _frame(0), _frame(1)])
    assert accepted == [top, top + 1, 0, 1]
    assert counters.sequence_restarts == 0 and counters.lost_frames == 0 and counters.duplicate_frames == 0


def test_a_device_clock_stuck_near_two_to_the_64_counts_as_stalls_with_one_warning(caplog):
    """Near 2^64 us a float64 cannot tell consecutive 16.7 ms stamps apart (its spacing there is 4 ms... 2 s in
    seconds): the stall is found by comparing the integers."""
    stuck = 2**64 - 1000
    packets = [_frame(0, stuck - 16_667), _frame(1, stuck)] + [_frame(k, stuck) for k in range(2, 8)]
    counters, accepted = _accounted(packets)
    assert accepted == list(range(8))
    assert counters.clock_stalls == 6 and counters.clock_jumps == 0
    assert caplog.text.count("device clock stuck") == 1


def test_a_clock_that_moves_one_microsecond_is_not_stalled_and_a_jump_just_over_the_limit_counts():
    from maghand.io.frames import FrameAccounting

    limit_us = int(FrameAccounting.CLOCK_JUMP_S * 1e6)
    counters, _ = _accounted([_frame(0, 10**12), _frame(1, 10**12 + 1)], arrival_step_s=0.0)
    assert counters.clock_stalls == 0 and counters.clock_jumps == 0
    counters, _ = _accounted([_frame(0, 10**12), _frame(1, 10**12 + limit_us - 10)], arrival_step_s=0.0)
    assert counters.clock_jumps == 0
    counters, _ = _accounted([_frame(0, 10**12), _frame(1, 10**12 + limit_us + 10)], arrival_step_s=0.0)
    assert counters.clock_jumps == 1


# -- frame checks at their documented limits, each counted per frame and named with its source ---------------


def _raw(n, rate, lsb=4e-5, seq=1, samples=None):
    samples = np.zeros((32, n), dtype=np.int16) if samples is None else samples
    return protocol.Frame(seq, 0, protocol.FRAME_RAW, 2, samples=samples, sample_rate_hz=rate, volts_per_lsb=lsb)


TWO_FREQS = [100e3, 150e3]  # bins 2 and 3 of a 16-sample block at 800 kHz


@pytest.mark.parametrize(
    "n, rate, lsb, freqs, problem",
    [
        (16, 800_000, 4e-5, TWO_FREQS, None),  # the fewest samples accepted
        (15, 750_000, 4e-5, TWO_FREQS, "raw block of 15 samples"),
        (16, 800_000, 1e-12, TWO_FREQS, None),
        (16, 800_000, 1.0, TWO_FREQS, None),  # the ADC scale's ends
        (16, 800_000, 0.99e-12, TWO_FREQS, "implausible ADC scale"),
        (16, 800_000, 1.01, TWO_FREQS, "implausible ADC"),
        (16, 300_000, 4e-5, [150e3], "at or above Nyquist"),  # exactly twice the marker frequency
        (16, 320_000, 4e-5, [20e3], None),  # bin 1 is a bin
        (16, 320_000, 4e-5, [30e3], "do not fall on FFT bins"),
    ],
)
def test_raw_block_header_limits(n, rate, lsb, freqs, problem):
    from maghand.io.frames import raw_block_problem

    found = raw_block_problem(_raw(n, rate, lsb), freqs)
    assert (found is None) if problem is None else (problem in found), found


@pytest.mark.parametrize(
    "volts, saturation_v, counter",
    [
        (np.full((2, 32), 10.0), None, None),  # MAX_PLAUSIBLE_V itself is plausible
        (np.full((2, 32), 10.0 + 1e-9), None, "rejected_range"),
        (np.full((2, 32), -2.0), 2.0, "rejected_saturated"),  # at the saturation level, either sign
        (np.full((2, 32), 1.999), 2.0, None),
        (np.full((2, 32), np.nan), None, "rejected_nonfinite"),
    ],
)
def test_demodulated_value_limits_count_every_frame_and_name_the_source(volts, saturation_v, counter, caplog):
    from maghand.io.frames import LiveCounters, frame_voltages

    counters = LiveCounters()
    frames = [protocol.Frame(k, 0, protocol.FRAME_DEMODULATED, 2, voltages=volts) for k in (7, 8)]
    out = [frame_voltages(f, 2, TWO_FREQS, counters, saturation_v, source="dev0") for f in frames]
    if counter is None:
        assert all(o is not None for o in out) and caplog.text == ""
        return
    assert out == [None, None] and getattr(counters, counter) == 2
    assert "dev0: frame 7:" in caplog.text and "dev0: frame 8:" in caplog.text


def test_every_rejection_of_a_raw_or_misshaped_frame_counts_each_frame(caplog):
    from maghand.io.frames import LiveCounters, frame_voltages

    counters = LiveCounters()
    full_scale = np.full((32, 16), 32767, dtype=np.int16)
    for k in range(3):
        assert frame_voltages(_raw(16, 800_000, samples=full_scale, seq=k), 2, TWO_FREQS, counters, source="s") is None
        assert frame_voltages(_raw(15, 750_000, seq=10 + k), 2, TWO_FREQS, counters, source="s") is None
        wrong = protocol.Frame(20 + k, 0, protocol.FRAME_DEMODULATED, 3, voltages=np.zeros((3, 32)))
        assert frame_voltages(wrong, 2, TWO_FREQS, counters, source="s") is None
    assert (counters.rejected_saturated, counters.rejected_header, counters.rejected_shape) == (3, 3, 3)
    assert "s: frame 0: ADC saturated" in caplog.text and "s: frame 12: raw block of 15 samples" in caplog.text
    assert "s: frame 22: 3 markers, expected 2" in caplog.text
    sensible = frame_voltages(_raw(16, 800_000, samples=np.full((32, 16), 100, np.int16)), 2, TWO_FREQS, counters)
    assert sensible.shape == (2, 32)


def test_accounting_counts_every_duplicate_and_restart_and_names_its_source(caplog):
    from maghand.io.frames import FrameAccounting, LiveCounters

    counters = LiveCounters()
    decoder = protocol.CobsFrameDecoder(counters=counters.decoder)
    accounting = FrameAccounting(counters, source="im3d0")
    sequence = [0, 1, 1, 1, 2, 0, 1, 1, 0]
    arrived = [
        accounting.arrived(f, k / 60) and (accounting.accepted(f), True)[1]
        for k, s in enumerate(sequence)
        for f in decoder.feed(_frame(s))
    ]
    assert arrived == [True, True, False, False, True, True, True, False, True]
    assert (counters.duplicate_frames, counters.sequence_restarts, counters.lost_frames) == (3, 2, 0)
    assert "im3d0: frame 1: the same sequence number again" in caplog.text
    assert "im3d0: frame 0: sequence ran back from 2" in caplog.text


def test_clock_jumps_compare_the_device_step_with_the_hosts_own_step(caplog):
    """A device clock that keeps pace with a host whose frames arrive 0.5 s apart has not jumped; one that
    moves 0.5 s while the host moved 2 s has (by 1.5 s); one that moves 1 s further than the host, exactly the
    limit, has not; one tick backwards has."""
    from maghand.io.frames import FrameAccounting, LiveCounters

    counters = LiveCounters()
    accounting = FrameAccounting(counters, source="dev")
    steps = [(0, 0.0), (500_000, 0.5), (1_000_000, 2.5), (3_000_000, 3.5), (2_999_999, 3.6)]
    for k, (device_us, host_s) in enumerate(steps):
        accounting.arrived(
            protocol.Frame(k, 10**9 + device_us, protocol.FRAME_DEMODULATED, 7, voltages=np.zeros((7, 32))),
            100.0 + host_s,
        )
    assert counters.clock_jumps == 2
    assert "dev: frame 2: device clock moved +0.500 s while 2.000 s passed here (a jump)" in caplog.text
    assert "dev: frame 4: device clock moved -0.000 s" in caplog.text and "(backwards)" in caplog.text


# -- the decoder's limits and counters -------------------------------------------------------------------------


def _packet_with(header_fields, payload: bytes) -> bytes:
    return protocol.encode_packet(protocol.HEADER.pack(*header_fields), payload)


@pytest.mark.parametrize(
    "fields, payload_len",
    [
        ((protocol.VERSION, protocol.FRAME_DEMODULATED, 1, 0, 0, 32, 0, 0, 0.0), 0),  # no markers
        ((protocol.VERSION, protocol.FRAME_DEMODULATED, 1, 0, 7, 31, 0, 0, 0.0), 7 * 31 * 4),  # 31 coils
        ((protocol.VERSION, protocol.FRAME_DEMODULATED, 1, 0, 7, 32, 0, 0, 0.0), 7 * 32 * 4 - 4),  # short payload
        ((protocol.VERSION, protocol.FRAME_RAW, 1, 0, 7, 32, 512_000, 16, 0.0), 32 * 16 * 2),  # no ADC scale
        ((protocol.VERSION, protocol.FRAME_RAW, 1, 0, 7, 32, 0, 16, 4e-5), 32 * 16 * 2),  # no sample rate
        ((protocol.VERSION, protocol.FRAME_RAW, 1, 0, 7, 32, 512_000, 0, 4e-5), 0),  # no samples
        ((protocol.VERSION, protocol.FRAME_RAW, 1, 0, 7, 32, 512_000, 16, 4e-5), 32 * 16 * 2 + 2),
        ((protocol.VERSION, 9, 1, 0, 7, 32, 0, 0, 0.0), 7 * 32 * 4),  # unknown kind
    ],
)
def test_a_valid_crc_with_an_unusable_header_is_a_bad_header_each_time(fields, payload_len):
    decoder = protocol.CobsFrameDecoder()
    packet = _packet_with(fields, bytes(range(1, 256)) * (payload_len // 255) + bytes(range(1, payload_len % 255 + 1)))
    assert decoder.feed(packet * 3) == []
    c = decoder.counters
    assert (c.bad_headers, c.crc_errors, c.cobs_errors, c.frames) == (3, 0, 0, 0)


def test_decoded_fields_types_and_the_demodulated_headers_zero_raw_fields():
    v = np.arange(7 * 32, dtype=float).reshape(7, 32) * 1e-4
    packet = protocol.encode_demodulated(2**32 + 5, 99, v)
    (frame,) = protocol.CobsFrameDecoder().feed(packet)
    assert frame.sequence == 5 and frame.frame_type == protocol.FRAME_DEMODULATED and frame.voltages.dtype == np.float64
    from cobs import cobs

    body = cobs.decode(packet[:-1])
    fields = protocol.HEADER.unpack(body[: protocol.HEADER.size])
    assert fields[6:] == (0, 0, 0.0)  # rate, samples and scale are zero in a demodulated frame
    wide = np.arange(32 * 16, dtype=np.int64).reshape(32, 16) - 200  # any integer dtype is sent as int16
    (raw,) = protocol.CobsFrameDecoder().feed(protocol.encode_raw(2**32 + 7, 1, wide, 7, 800_000, 1e-4))
    assert raw.sequence == 7 and raw.frame_type == protocol.FRAME_RAW
    np.testing.assert_array_equal(raw.samples, wide)


def test_decoder_counters_accumulate_over_packets_and_feeds():
    decoder = protocol.CobsFrameDecoder()
    good = protocol.encode_demodulated(1, 0, np.zeros((7, 32)))
    short = protocol.encode_packet(b"\x01\x02", b"")[:-1] + b"\x00"  # a body too short for a header: a CRC error
    chunks = [good[:10], good[10:] + short + short, b"\x05\x00" * 3]
    for chunk in chunks:
        decoder.feed(chunk)
    c = decoder.counters
    assert c.bytes_in == sum(len(x) for x in chunks)
    assert (c.frames, c.crc_errors, c.cobs_errors) == (1, 2, 3)  # two short bodies; three bytes COBS cannot decode


def test_the_largest_raw_frame_is_decoded_and_a_longer_run_is_oversized_each_time():
    rng = np.random.default_rng(5)
    samples = rng.integers(257, 32000, size=(32, 4096)).astype(np.int16)  # no zero byte: the longest encoding
    samples[samples % 256 == 0] += 1
    biggest = protocol.encode_raw(1, 0, samples, 7)
    decoder = protocol.CobsFrameDecoder()
    (frame,) = decoder.feed(biggest)
    np.testing.assert_array_equal(frame.samples, samples)
    assert decoder.counters.oversized == 0
    junk = b"\x01" * (protocol.MAX_PACKET + protocol.MAX_PACKET // 254 + 3) + b"\x00"
    decoder.feed(junk * 2)
    assert decoder.counters.oversized == 2 and decoder.counters.frames == 1


def test_demodulation_accepts_bin_one_and_refuses_dc_and_nyquist():
    n, rate = 32, 32_000  # bins 1 kHz apart; Nyquist at bin 16
    samples, _ = synthesize_block(np.full((1, 32), 1e-3), [1000.0], rate, n, 1e-6)
    np.testing.assert_allclose(demodulate_block(samples, [1000.0], rate, 1e-6), 1e-3, rtol=1e-3)
    for f in (0.0, 16_000.0, 17_000.0):
        with pytest.raises(ValueError, match="not below Nyquist"):
            demodulate_block(samples, [1000.0, f], rate, 1e-6)


def test_an_odd_block_keeps_its_last_bin_below_nyquist():
    """n = 33 at 33 kHz: bin 16 (16 kHz) is below Nyquist (16.5 kHz) and reads its amplitude; bin 17 is beyond."""
    n, rate = 33, 33_000
    volts = np.full((2, 32), 1e-3)
    volts[1] *= -2  # a second tone of the other sign, on the last bin
    samples, _ = synthesize_block(volts, [1000, 16_000], rate, n, 1e-6)
    np.testing.assert_allclose(demodulate_block(samples, [1000, 16_000], rate, 1e-6), volts, rtol=2e-3)
    with pytest.raises(ValueError, match="not below Nyquist"):
        demodulate_block(samples, [1000, 17_000], rate, 1e-6)


def test_synthesis_clips_both_signs_and_flags_only_beyond_full_scale():
    n, rate, lsb = 32, 32_000, 1e-6
    at_full_scale = np.zeros((1, 32))
    at_full_scale[0, 0] = 32767 * lsb  # cos(0) = 1: the first sample reaches full scale exactly
    samples, clipped = synthesize_block(at_full_scale, [1000.0], rate, n, lsb)
    assert not clipped and samples[0].max() == 32767
    over = at_full_scale * 2
    over[0, 1] = -2 * 32767 * lsb
    samples, clipped = synthesize_block(over, [1000.0], rate, n, lsb)
    assert clipped and samples[0].max() == 32767 and samples[1].min() == -32767


def test_saturation_sees_the_most_negative_sample():
    from maghand.io.demodulate import is_saturated

    samples = np.zeros((32, 16), np.int16)
    assert not is_saturated(samples)
    samples[5, 3] = -32768  # abs() of it overflows in int16
    assert is_saturated(samples)
    samples[5, 3] = -32767  # full scale of the negative side, as the synthesis clips
    assert is_saturated(samples)
    samples[5, 3] = -32766
    assert not is_saturated(samples)
    samples[5, 3] = 32767
    assert is_saturated(samples)


def test_long_runs_without_a_delimiter_are_dropped_each_time_and_the_stream_resyncs():
    limit = 2 * protocol.MAX_PACKET
    good = [protocol.encode_demodulated(k, k, np.full((7, 32), 1e-3)) for k in range(3)]
    decoder = protocol.CobsFrameDecoder()
    assert decoder.feed(b"\x01" * limit) == [] and decoder.counters.oversized == 0  # at the limit: kept
    assert decoder.feed(b"\x01") == [] and decoder.counters.oversized == 1  # one beyond: dropped
    # a run that ends a chunk holding a delimiter (the split path), twice
    frames = decoder.feed(good[0] + b"\x01" * (limit + 1))
    frames += decoder.feed(good[1] + b"\x01" * (limit + 1))
    frames += decoder.feed(good[2])
    assert [f.sequence for f in frames] == [0, 1, 2]
    assert decoder.counters.oversized == 3 and decoder.counters.frames == 3


def test_frames_and_crc_errors_are_counted_per_packet():
    decoder = protocol.CobsFrameDecoder()
    frames = [protocol.encode_demodulated(k, 1000 + k, np.full((7, 32), 1e-3)) for k in range(3)]
    damaged = bytearray(frames[1])
    damaged[30] = damaged[30] ^ 0x04 or 0x08
    raw = protocol.encode_raw(9, 123_456, np.ones((32, 16), np.int16), 7, 800_000, 1e-4)
    out = decoder.feed(frames[0] + bytes(damaged) + bytes(damaged) + frames[2] + frames[1] + raw)
    assert [f.sequence for f in out] == [0, 2, 1, 9] and out[-1].device_time_us == 123_456
    assert decoder.counters.frames == 4 and decoder.counters.crc_errors == 2


def test_link_bandwidth_is_what_the_encoder_sends_per_frame():
    """Against the encoder itself, for a body whose COBS encoding is the longest (no zero bytes)."""
    from cobs import cobs

    packet = protocol.encode_demodulated(1, 1, np.random.default_rng(11).uniform(0.001, 0.002, size=(7, 32)))

    body = len(cobs.decode(packet[:-1]))
    assert body == protocol.HEADER.size + 7 * 32 * 4 + protocol.CRC.size
    worst = body + -(-body // 254) + 1  # COBS: one code byte per 254 bytes; the delimiter
    bandwidth = protocol.link_bandwidth_bytes_per_s(protocol.FRAME_DEMODULATED, 120.0)
    assert body % 254 and len(packet) <= worst == bandwidth / 120.0
    raw_body = protocol.HEADER.size + 32 * 512 * 2 + protocol.CRC.size
    raw_worst = raw_body + -(-raw_body // 254) + 1
    assert (
        raw_body % 254
        and protocol.link_bandwidth_bytes_per_s(protocol.FRAME_RAW, 60.0, block_samples=512) == 60.0 * raw_worst
    )


def test_a_clock_that_stalls_from_its_first_frames_is_warned_once(caplog):
    counters, _ = _accounted([_frame(k, 5_000_000) for k in range(4)])
    assert counters.clock_stalls == 3 and caplog.text.count("device clock stuck") == 1


def test_what_arrived_unreadable_is_taken_off_each_gap_by_itself():
    """Two gaps, each with one frame that arrived unreadable and one that never came: one lost per gap, and a
    bad header counted in an earlier gap is not taken off a later one."""
    counters, accepted = _accounted(
        [_frame(0), _valid_crc_bad_header(1), _frame(3), _valid_crc_bad_header(4), _frame(6)]
    )
    assert accepted == [0, 3, 6] and counters.lost_frames == 2 and counters.decoder.bad_headers == 2
    counters, accepted = _accounted([_frame(k) for k in (0, 1, 4, 5)], rejected_seqs={1, 5})
    assert accepted == [0, 4] and counters.lost_frames == 2  # 2 and 3 never came; 1 arrived
    counters, accepted = _accounted([_frame(k) for k in (0, 1, 3)], rejected_seqs={1})
    assert accepted == [0, 3] and counters.lost_frames == 1


def test_a_marker_at_dc_is_not_on_a_usable_bin_and_warnings_without_a_source_have_no_prefix(caplog):
    from maghand.io.frames import LiveCounters, frame_voltages, raw_block_problem

    assert "do not fall on FFT bins" in raw_block_problem(_raw(16, 800_000), [0.0, 100e3])
    frame_voltages(
        protocol.Frame(3, 0, protocol.FRAME_DEMODULATED, 2, voltages=np.full((2, 32), np.nan)),
        2,
        TWO_FREQS,
        LiveCounters(),
    )
    assert "frame 3: NaN or infinite voltages" in caplog.text and "None:" not in caplog.text


def test_every_overflow_without_a_delimiter_is_counted_and_a_run_at_the_limit_is_kept():
    limit = 2 * protocol.MAX_PACKET
    decoder = protocol.CobsFrameDecoder()
    for _ in range(2):
        decoder.feed(b"\x01" * (limit + 1))
    assert decoder.counters.oversized == 2
    decoder = protocol.CobsFrameDecoder()
    decoder.feed(protocol.encode_demodulated(0, 0, np.full((7, 32), 1e-3)) + b"\x01" * limit)
    assert decoder.counters.oversized == 0 and len(decoder.buffer) == limit


def test_a_rejected_first_frame_neither_breaks_the_count_nor_is_lost():
    counters, accepted = _accounted([_frame(k) for k in range(4)], rejected_seqs={0})
    assert accepted == [1, 2, 3] and counters.lost_frames == 0 and counters.frames_in == 4


# --- the window's defaults and its limits on both sides (issue 39: mutmut of maghand.live.window) ----------------


def test_the_default_window_holds_a_gap_of_five_frames_and_restarts_after_six():
    """FrameWindow(): 5 frames of history (a window of 6) and max_fill 5: 5 lost frames are held, 6 restart it."""
    held = FrameWindow()
    for k in range(6):
        held.push(k, np.full((2, 3), float(k)))
    window, lost = held.push(11, np.full((2, 3), 11.0))  # 6..10 lost: 5
    assert lost == 5 and list(window[:, 0, 0]) == [5, 5, 5, 5, 5, 11] and held.full_history
    restarted = FrameWindow()
    for k in range(6):
        restarted.push(k, np.full((2, 3), float(k)))
    window, lost = restarted.push(12, np.full((2, 3), 12.0))  # 6..11 lost: 6
    assert lost == 6 and list(window[:, 0, 0]) == [12] * 6 and not restarted.full_history


def test_a_sequence_half_the_counter_ahead_is_a_restart_and_one_less_a_long_gap():
    """The uint32 counter: a step of 2**31 or more (an old or repeated frame, read modulo 2**32) restarts the
    window and counts nothing lost; a step of 2**31 (2**31 - 1 lost) is a long gap, reported as lost."""
    half = 2**31
    gap = FrameWindow()
    gap.push(0, np.zeros((2, 3)))
    window, lost = gap.push(half, np.ones((2, 3)))
    assert lost == half - 1 and np.all(window == 1.0)
    restart = FrameWindow()
    restart.push(0, np.zeros((2, 3)))
    window, lost = restart.push(half + 1, np.ones((2, 3)))  # 2**31 "lost": half the counter, a restart
    assert lost == 0 and np.all(window == 1.0) and not restart.full_history


def test_a_repeated_or_older_frame_restarts_the_window_with_nothing_lost():
    """The same sequence again, or an older one (a device that restarted its counter): the window restarts on that
    frame, 0 lost, and the history counts from it."""
    for again in (4, 2):
        w = FrameWindow(history=2)
        for k in range(5):
            w.push(k, np.full((2, 3), float(k)))
        assert w.full_history
        window, lost = w.push(again, np.full((2, 3), 9.0))
        assert lost == 0 and list(window[:, 0, 0]) == [9, 9, 9] and not w.full_history
        w.push(again + 1, np.full((2, 3), 10.0))
        window, lost = w.push(again + 2, np.full((2, 3), 11.0))
        assert lost == 0 and list(window[:, 0, 0]) == [9, 10, 11] and w.full_history


def test_a_new_or_reset_window_has_no_full_history_even_of_one_frame():
    """Before its first frame, and after reset(), a window holds no real frames: not full, for any history (0
    too: a window of one frame is full only once it has it)."""
    for history in (0, 5):
        w = FrameWindow(history=history)
        assert w.full_history is False
        _, lost = w.push(0, np.zeros((2, 3)))
        assert lost == 0 and w.full_history is (history == 0)  # the first frame: nothing lost before it
        w.reset()
        assert w.full_history is False
