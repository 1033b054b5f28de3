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
        frames += decoder.feed(stream[i:i + 7])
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
        samples, clipped = synthesize_block(v, FREQS, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_BLOCK_SAMPLES,
                                            protocol.RAW_VOLTS_PER_LSB)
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
    window, lost = w.push(11, np.full((7, 32), 11.0))   # 5 lost: every old frame but the last is gone
    assert lost == 5 and list(window[:, 0, 0]) == [5, 5, 5, 5, 5, 11]
    assert window.dtype == np.float32 and window is w.push(12, np.zeros((7, 32)))[0]   # one buffer, reused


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
    samples, clipped = synthesize_block(v, FREQS, protocol.RAW_SAMPLE_RATE_HZ, protocol.RAW_BLOCK_SAMPLES,
                                        protocol.RAW_VOLTS_PER_LSB)
    from maghand.io.demodulate import is_saturated

    assert clipped and is_saturated(samples)
    assert not is_saturated(synthesize_block(v * 0.1, FREQS, protocol.RAW_SAMPLE_RATE_HZ,
                                             protocol.RAW_BLOCK_SAMPLES, protocol.RAW_VOLTS_PER_LSB)[0])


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
    return protocol._packet(header, np.zeros((7, 32), "<f4").tobytes())


def test_a_valid_crc_frame_with_a_bad_header_arrived_and_is_not_also_lost():
    counters, accepted = _accounted([_frame(0), _frame(1), _valid_crc_bad_header(2), _frame(3), _frame(4)])
    assert accepted == [0, 1, 3, 4]
    assert counters.decoder.bad_headers == 1 and counters.lost_frames == 0


def test_a_frame_rejected_after_decoding_is_not_lost_but_a_missing_one_is():
    counters, accepted = _accounted([_frame(k) for k in (0, 1, 2, 3, 6, 7)], rejected_seqs={2})
    assert accepted == [0, 1, 3, 6, 7]
    assert counters.lost_frames == 2 and counters.frames_in == 6   # 4 and 5 never came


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
