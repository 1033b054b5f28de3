"""Faults a review found, each reproduced: hostile but well-formed frames, absurd values, a quadratic decoder,
a default command that overwrote the shipped run."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maghand.io import protocol
from maghand.io.frames import LiveCounters, frame_voltages
from maghand.live.plausibility import input_warnings, output_warnings

ROOT = Path(__file__).resolve().parents[1]
FREQS = [100e3, 115e3, 130e3, 145e3, 160e3, 175e3, 190e3]


def decoded(packet: bytes) -> protocol.Frame:
    frames = protocol.CobsFrameDecoder().feed(packet)
    assert len(frames) == 1, "the frame must pass the CRC: the fault is in what a valid frame says"
    return frames[0]


@pytest.mark.parametrize("rate, n, lsb, why", [
    (256_000, 512, 4e-5, "Nyquist"), (1, 512, 4e-5, "Nyquist"), (2**32 - 1, 512, 4e-5, "FFT bins"),
    (512_000, 1, 4e-5, "samples"), (512_000, 2, 4e-5, "samples"), (512_000, 512, float("inf"), "ADC scale"),
    (512_000, 512, 1e6, "ADC scale"), (512_000, 500, 4e-5, "FFT bins"),
])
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


def test_all_coils_at_50_volts_is_out_of_range():
    frame = decoded(protocol.encode_demodulated(3, 0, np.full((7, 32), 50.0)))
    counters = LiveCounters()
    assert frame_voltages(frame, 7, FREQS, counters) is None and counters.rejected_range == 1


def test_no_signal_and_implausible_poses_are_flagged():
    assert input_warnings(np.zeros((7, 32))) == ["no signal"]
    assert input_warnings(np.full((7, 32), 1e-2)) == []
    good = np.r_[0.0, 0.0, 0.12, 0, 0, 0, 1, np.zeros(25)]
    assert output_warnings(good) == []
    far = good.copy()
    far[0] = 1e8
    assert "outside working volume" in output_warnings(far)
    bad_q = good.copy()
    bad_q[3:7] = 0
    assert "non-unit quaternion" in output_warnings(bad_q)
    nan = good.copy()
    nan[5] = np.nan
    assert output_warnings(nan) == ["non-finite output"]


def test_decoder_appends_in_place_in_a_long_run_without_delimiter():
    """600 kB in 64-byte reads must not copy the buffer on every read (it did: about 1 s of CPU, quadratic).

    Checked without a clock: the buffer object is the same after every read that ends no frame, so
    each read costs only its own bytes.
    """
    junk = bytes(np.random.default_rng(0).integers(1, 256, 600_000, dtype=np.uint8))
    decoder = protocol.CobsFrameDecoder()
    decoder.feed(b"\x00")
    buffer = decoder._buffer
    for k in range(0, len(junk), 64):
        decoder.feed(junk[k:k + 64])
        if len(decoder._buffer):
            assert decoder._buffer is buffer, f"buffer replaced at byte {k}"
    assert decoder.counters.oversized >= 1
    frames = protocol.encode_demodulated(9, 0, np.ones((7, 32))) + protocol.encode_demodulated(10, 0, np.ones((7, 32)))
    assert 10 in [f.sequence for f in decoder.feed(frames)], "the decoder resynchronises after the junk"


def tree_digest(path: Path) -> str:
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(file.relative_to(path).as_posix().encode() + file.read_bytes())
    return digest.hexdigest()


def test_the_main_job_never_changes_a_finished_run(tmp_path):
    """`train.py` on a finished run (such as the committed models/paper) says so and changes nothing."""
    import shutil

    models, results = tmp_path / "models", tmp_path / "results"
    shutil.copytree(ROOT / "models" / "paper", models / "paper")
    shutil.copytree(ROOT / "results" / "paper", results / "paper")
    before = tree_digest(models), tree_digest(results)
    done = subprocess.run([sys.executable, "reproduce/train.py", "--models-dir", str(models),
                           "--results-dir", str(results)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "already holds a finished run" in done.stderr
    assert (tree_digest(models), tree_digest(results)) == before


def test_strict_json_records():
    from maghand.live.plausibility import finite_list

    record = {"palm_position": finite_list(np.array([np.nan, 1.0, np.inf]), 6)}
    assert json.loads(json.dumps(record, allow_nan=False)) == {"palm_position": [None, 1.0, None]}
