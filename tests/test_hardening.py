"""Faults a review found, each reproduced: hostile but well-formed frames, absurd values, a quadratic decoder,
a default command that overwrote the shipped run."""

import hashlib
import io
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


def test_the_no_signal_threshold_is_strict_at_its_boundary():
    """A frame whose peak equals MIN_SIGNAL_V carries a signal (the check is <, documented as the smallest peak
    that counts); one a hair below does not; the sign of the peak does not matter."""
    from maghand.live.plausibility import MIN_SIGNAL_V

    volts = np.zeros((7, 32))
    volts[3, 17] = -MIN_SIGNAL_V
    assert input_warnings(volts) == []
    volts[3, 17] = -MIN_SIGNAL_V * (1 - 1e-9)
    assert input_warnings(volts) == ["no signal"]
    assert input_warnings(volts, min_signal_v=MIN_SIGNAL_V / 2) == []


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("end", [0, 1])
def test_the_working_volume_is_inclusive_at_each_of_its_six_faces(axis, end):
    from maghand.live.plausibility import WORKING_VOLUME_M

    pose = np.r_[0.0, 0.0, 0.12, 0, 0, 0, 1, np.zeros(25)]
    bound = WORKING_VOLUME_M[axis][end]
    pose[axis] = bound
    assert output_warnings(pose) == []
    pose[axis] = bound + (1e-9 if end else -1e-9)
    assert output_warnings(pose) == ["outside working volume"]


def test_the_quaternion_norm_tolerance_at_its_boundary():
    from maghand.live.plausibility import QUATERNION_NORM_TOLERANCE

    pose = np.r_[0.0, 0.0, 0.12, 0, 0, 0, 1, np.zeros(25)]
    for factor, warned in ((1 + 0.99 * QUATERNION_NORM_TOLERANCE, False), (1 - 0.99 * QUATERNION_NORM_TOLERANCE, False),
                           (1 + 1.01 * QUATERNION_NORM_TOLERANCE, True), (1 - 1.01 * QUATERNION_NORM_TOLERANCE, True)):
        scaled = pose.copy()
        scaled[3:7] *= factor
        assert ("non-unit quaternion" in output_warnings(scaled)) is warned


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


def test_the_adapter_counts_and_warns_on_device_clock_jumps_and_resets(caplog):
    """A device clock that jumps +1000 s or runs backwards was passed on without a word."""
    from maghand.live.adapter import LiveEstimator
    from maghand.sim.simulator import Simulator

    live = LiveEstimator({"auto": ROOT / "models" / "paper"})
    sim = Simulator()
    pose = sim.session("paper", 8, seed=3).pose_true
    volts = sim.voltages(pose, noise=False).astype(np.float32)
    period_us = 33_333
    device_us = [k * period_us for k in range(4)] + [1000_000_000 + k * period_us for k in range(2)] + [0, period_us]
    records = []
    for k, (us, v) in enumerate(zip(device_us, volts)):
        out = live.process(protocol.Frame(k, us, protocol.FRAME_DEMODULATED, 7, voltages=v), arrival_s=k / 30)
        records.extend(out[0])
    assert live.counters.clock_jumps == 2            # the jump, and the reset back to 0
    assert "a jump" in caplog.text and "backwards" in caplog.text
    assert [r["device_time_us"] for r in records] == device_us   # the device's values are passed on as they are
    assert all(r["valid"] for r in records[5:])       # the poses themselves are unaffected


def test_strict_json_records():
    from maghand.live.plausibility import finite_list

    record = {"palm_position": finite_list(np.array([np.nan, 1.0, np.inf]), 6)}
    assert json.loads(json.dumps(record, allow_nan=False)) == {"palm_position": [None, 1.0, None]}


# -- damaged and mismatched recordings ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    from maghand.io.recording import save
    from maghand.sim.simulator import Simulator

    path = tmp_path_factory.mktemp("rec") / "small.h5"
    save(Simulator().session("paper", 60, seed=11), path)
    return path


def damaged_copy(small_session, tmp_path, change):
    import shutil

    import h5py

    path = tmp_path / "damaged.h5"
    shutil.copy(small_session, path)
    with h5py.File(path, "a") as f:
        change(f)
    return path


def _voltages_as_group(f):
    del f["voltages"]
    f.create_group("voltages")


def _extras_as_dataset(f):
    del f["extras"]
    f["extras"] = np.zeros(60)


def _huge(f):
    del f["voltages"]
    f.create_dataset("voltages", shape=(10**12, 7, 32), dtype="f4", chunks=(1, 7, 32))


def _forged(f):
    """A header that asks for 5.8 GiB of chunks the file never stored (a 7 kB file)."""
    for name in ("voltages", "pose", "time", "valid"):
        del f[name]
    n = 6_000_000
    f.create_dataset("time", shape=(n,), dtype="f8", chunks=(4096,))
    f.create_dataset("voltages", shape=(n, 7, 32), dtype="f4", chunks=(64, 7, 32))
    f.create_dataset("pose", shape=(n, 32), dtype="f8", chunks=(1024, 32))
    f.create_dataset("valid", shape=(n,), dtype="?", chunks=(4096,))


def _bad_json(f):
    f.attrs["simulator_config"] = "{not json"


@pytest.mark.parametrize("change, field, words", [
    (_voltages_as_group, "voltages", "expected a dataset"),
    (_extras_as_dataset, "extras", "expected a group"),
    (_huge, "voltages", "GiB"),
    (_bad_json, "simulator_config", "not valid JSON"),
    (lambda f: f.attrs.__setitem__("coil_pitch_m", "40 mm"), "coil_pitch_m", "positive length"),
    (_forged, "voltages", "declare .* MiB .* but the file stores"),
    (lambda f: f.attrs.__setitem__("simulator_config", '{"a": ' + "[" * 50_000 + "]" * 50_000 + "}"),
     "simulator_config", "nested deeper than"),
    (lambda f: f.attrs.__setitem__("marker_frequencies_hz", -np.arange(1.0, 8.0)), "marker_frequencies_hz",
     "positive frequencies"),
    (lambda f: f.attrs.__setitem__("marker_frequencies_hz", np.full(7, np.inf)), "marker_frequencies_hz",
     "positive frequencies"),
])
def test_damaged_recordings_name_file_and_field(small_session, tmp_path, change, field, words):
    from maghand.io.recording import RecordingError, load

    path = damaged_copy(small_session, tmp_path, change)
    with pytest.raises(RecordingError, match=f"damaged.h5: field '{field}'.*{words}"):
        load(path)


def test_a_corrupt_chunk_names_the_field(small_session, tmp_path):
    import shutil

    import h5py

    from maghand.io.recording import RecordingError, load

    path = tmp_path / "corrupt.h5"
    shutil.copy(small_session, path)
    with h5py.File(path, "r") as f:
        offset = f["voltages"].id.get_chunk_info(0).byte_offset
    data = bytearray(path.read_bytes())
    data[offset:offset + 64] = bytes(64)  # zero the start of the first gzip chunk
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="corrupt.h5: field 'voltages'.*damaged"):
        load(path)


@pytest.mark.parametrize("keep_fraction", [0.0, 0.1, 0.5, 0.9])
def test_a_truncated_recording_is_a_recording_error_not_a_traceback(small_session, tmp_path, keep_fraction):
    """What a write killed in place used to leave: the loader's SWMR retry raised RuntimeError uncaught."""
    from maghand.io.recording import RecordingError, load

    data = small_session.read_bytes()
    path = tmp_path / "cut.h5"
    path.write_bytes(data[: int(len(data) * keep_fraction)])
    with pytest.raises(RecordingError, match="cut.h5"):
        load(path)


def evaluate(run, data, tmp_path):
    return subprocess.run([sys.executable, "reproduce/evaluate.py", "--run", run.name, "--models-dir", str(run.parent),
                           "--results-dir", str(tmp_path / "results"), "--data", str(data)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)


def modified_session(small_session, tmp_path, **changes):
    from maghand.io.recording import Recording, load, save

    rec = load(small_session)
    fields = {"time": rec.time, "voltages": rec.voltages, "pose": rec.pose, "valid": rec.valid,
              "pose_true": rec.pose_true, "attrs": dict(rec.attrs), "extras": {}}
    attrs = changes.pop("attrs", {})
    fields["attrs"].update(attrs)
    fields.update(changes)
    return save(Recording(**fields), tmp_path / "modified.h5")


@pytest.mark.parametrize("kind, words", [
    ("all_invalid", "no frame has valid ground truth"),
    ("pitch", "coil_pitch_m': 0.08 m, the model was trained for 0.04"),
    ("five_markers", "5 marker channels, the model expects 7"),
])
def test_evaluate_refuses_what_it_cannot_score_before_writing(small_session, tmp_path, kind, words):
    from maghand.io.recording import load

    rec = load(small_session)
    if kind == "all_invalid":
        pose = np.full_like(rec.pose, np.nan)
        data = modified_session(small_session, tmp_path, valid=np.zeros(rec.n_frames, bool), pose=pose)
    elif kind == "pitch":
        data = modified_session(small_session, tmp_path, attrs={"coil_pitch_m": 0.08})
    else:
        data = modified_session(small_session, tmp_path, voltages=rec.voltages[:, :5],
                                attrs={"marker_frequencies_hz": rec.attrs["marker_frequencies_hz"][:5]})
    done = evaluate(ROOT / "models" / "paper", data, tmp_path)
    assert done.returncode == 2 and words in done.stderr and "modified.h5" in done.stderr, done.stderr[-1500:]
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "results" / "paper" / "metrics.json").exists()


def test_the_adapter_rejects_nan_and_saturated_frames_and_goes_on():
    from maghand.live.adapter import LiveEstimator
    from maghand.sim.simulator import Simulator

    live = LiveEstimator({"auto": ROOT / "models" / "paper"}, saturation_v=0.5, runtime="litert")
    volts = Simulator().session("paper", 4, seed=5).voltages
    nan_frame, hot_frame = volts[1].copy(), volts[2].copy()
    nan_frame[3, 7] = np.nan
    hot_frame[0, 0] = 0.6
    frames = [volts[0], nan_frame, hot_frame, volts[3]]
    results = [live.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=v), k / 30)
               for k, v in enumerate(frames)]
    assert results[1] is None and results[2] is None
    assert live.counters.rejected_nonfinite == 1 and live.counters.rejected_saturated == 1
    assert live.counters.poses_out == 2 and live.counters.lost_frames == 0  # rejected frames arrived: not lost
    assert results[3][0][0]["gap_before"] == 2 and "gap bridged" in results[3][0][0]["warnings"]


def test_udp_output_is_the_same_record_as_the_line():
    import socket

    from maghand.live.adapter import PoseSinks

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5)
    stream = io.StringIO()
    sinks = PoseSinks(stream, ("127.0.0.1", receiver.getsockname()[1]))
    record = {"seq": 7, "valid": True, "palm_position": [0.1, -0.2, 0.15]}
    sinks.emit(record)
    sinks.close()
    datagram, _ = receiver.recvfrom(65536)
    receiver.close()
    assert json.loads(datagram) == json.loads(stream.getvalue()) == record


@pytest.mark.parametrize("argv, code, words", [
    (["--port", "loop://", "--model", "no/such/run"], 2, "error:"),
    (["--port", "loop://", "--model", str(ROOT / "models" / "paper"), "--device", "no/such/device.json"], 2,
     "error:"),
    (["--port", "/dev/no-such-tty", "--model", str(ROOT / "models" / "paper")], 1, "no such port"),
])
def test_adapter_exit_codes(argv, code, words):
    done = subprocess.run([sys.executable, "-m", "maghand.live.adapter", *argv], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert done.returncode == code and words in done.stderr.lower(), done.stderr[-1500:]
