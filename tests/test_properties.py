"""Property-based tests (hypothesis) of the readers of untrusted bytes: the HDF5 recording loader on byte-flipped
and truncated copies of a real recording, the frame decoder (and the frame check after it) on random and
mutated wire bytes, the configuration reader on random and mutated YAML. Each may accept its input or refuse
it with its documented error; nothing else may escape. Few examples each (fast), no deadline (shared CPUs)."""

import tempfile
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from maghand.config import ConfigError, load_config
from maghand.io import protocol
from maghand.io.frames import LiveCounters, frame_voltages
from maghand.io.recording import Recording, RecordingError, load

FEW = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SCRATCH = Path(tempfile.mkdtemp(prefix="maghand-properties-"))
FREQUENCIES = [100e3 + 15e3 * k for k in range(7)]


@cache
def recording_bytes() -> bytes:
    """R: the 60-frame free-protocol session of seed 3 (``maghand simulate --protocol free --seed 3 --frames 60``)."""
    from maghand.io.recording import save
    from maghand.sim.simulator import Simulator

    return save(Simulator().session("free", 60, seed=3), SCRATCH / "free_3.h5").read_bytes()


def load_or_refuse(data: bytes) -> Recording | None:
    path = SCRATCH / "mutated.h5"
    path.write_bytes(data)
    try:
        rec = load(path)
    except RecordingError as err:
        assert str(path) in str(err)  # the message names the file
        return None
    assert isinstance(rec, Recording) and rec.n_frames == len(rec.time)
    return rec


flips = st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=16)


@FEW
@given(flips)
@example(changes=[(0.8315683686431666, 128)])  # a member's name no longer UTF-8: h5py's walk raised SystemError
def test_a_byte_flipped_recording_loads_valid_or_is_a_recording_error(changes):
    data = bytearray(recording_bytes())
    for where, mask in changes:
        data[int(where * len(data))] ^= mask
    rec = load_or_refuse(bytes(data))
    if rec is not None:  # what loads is a valid recording (validate ran)
        assert np.all(np.isfinite(rec.time)) and np.all(np.diff(rec.time) > 0)


@FEW
@given(st.floats(0, 1, exclude_max=True), st.binary(max_size=64))
def test_a_truncated_or_extended_recording_loads_or_is_a_recording_error(keep, tail):
    data = recording_bytes()
    load_or_refuse(data[: int(keep * len(data))] + tail)


@FEW
@given(st.binary(max_size=2048))
def test_random_bytes_are_a_recording_error(data):
    assert load_or_refuse(data) is None


# -- the frame decoder --------------------------------------------------------------------------------------------


def check_frames(frames) -> None:
    counters = LiveCounters()
    for frame in frames:
        assert isinstance(frame, protocol.Frame)
        volts = frame_voltages(frame, 7, FREQUENCIES, counters, saturation_v=1.0)  # the documented rejection: None
        assert volts is None or (volts.shape == (7, 32) and np.all(np.isfinite(volts)))


@FEW
@given(st.lists(st.binary(max_size=600), max_size=8))
def test_random_bytes_never_raise_in_the_decoder(chunks):
    decoder = protocol.CobsFrameDecoder()
    for chunk in chunks:
        check_frames(decoder.feed(chunk))
    assert decoder.counters.bytes_in == sum(map(len, chunks))


def _good_stream() -> bytes:
    rng = np.random.default_rng(0)
    demodulated = protocol.encode_demodulated(1, 1000, rng.normal(0, 1e-3, (7, 32)))
    raw = protocol.encode_raw(2, 2000, rng.integers(-100, 100, (32, 512)).astype(np.int16), 7)
    return demodulated + raw


@FEW
@given(flips, st.integers(0, 64))
def test_a_mutated_stream_never_raises_and_intact_frames_still_decode(changes, cut):
    data = bytearray(_good_stream())
    for where, mask in changes:
        data[int(where * len(data))] ^= mask
    decoder = protocol.CobsFrameDecoder()
    frames = decoder.feed(bytes(data[cut:])) + decoder.feed(protocol.DELIMITER + _good_stream())
    check_frames(frames)
    assert decoder.counters.frames >= 2  # resynced at the next delimiter: both clean frames after it arrive


headers = st.tuples(
    st.integers(0, 255),  # version
    st.integers(0, 255),  # frame type
    st.integers(0, 2**32 - 1),
    st.integers(0, 2**64 - 1),
    st.integers(0, 255),  # markers
    st.sampled_from([32, 0, 31, 255]),  # coils
    st.integers(0, 2**32 - 1),  # sample rate
    st.integers(0, 1024),  # samples
    st.floats(width=32, allow_nan=True, allow_infinity=True),  # volts per LSB
)


@FEW
@given(headers, st.booleans(), st.binary(max_size=4096))
def test_a_packet_with_a_good_crc_and_any_header_is_a_frame_or_counted(header, sized, payload):
    """A valid CRC says the bytes arrived as sent, not that the header makes sense: any header is decoded or
    counted as a bad header, and the frame check rejects what cannot be demodulated, never raising."""
    version, kind, seq, t_us, markers, coils, rate, n, lsb = header
    if sized:  # a payload of exactly the size the header announces
        size = markers * coils * 4 if kind == protocol.FRAME_DEMODULATED else coils * n * 2
        payload = (payload * (size // max(len(payload), 1) + 1))[:size] if payload else bytes(size)
    packet = protocol.encode_packet(
        protocol.HEADER.pack(version, kind, seq, t_us, markers, coils, rate, n, lsb), payload
    )
    decoder = protocol.CobsFrameDecoder()
    frames = decoder.feed(packet)
    assert len(frames) + decoder.counters.bad_headers + decoder.counters.oversized == 1
    check_frames(frames)


# -- the configuration reader -------------------------------------------------------------------------------------

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)
values = st.recursive(
    scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
)


def config_or_refuse(text: str) -> dict | None:
    path = SCRATCH / "config.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    try:
        config = load_config(path)
    except ConfigError as err:
        assert str(path) in str(err) or "config" in str(err).lower()
        return None
    assert isinstance(config, dict)
    return config


@FEW
@given(st.text(max_size=300))
@example("\x1f")  # a control character: a yaml ReaderError escaped the reader once
def test_random_text_is_a_config_or_a_config_error(text):
    config_or_refuse(text)


@FEW
@given(values)
def test_random_yaml_is_a_config_or_a_config_error(value):
    config_or_refuse(yaml.safe_dump(value))


@cache
def shipped() -> dict:
    return yaml.safe_load((Path(__file__).resolve().parents[1] / "maghand" / "configs" / "paper.yaml").read_text())


def _paths(tree, prefix=()):
    for key, value in tree.items():
        yield (*prefix, key)
        if isinstance(value, dict):
            yield from _paths(value, (*prefix, key))


@FEW
@given(st.data(), values)
def test_the_shipped_config_with_one_value_changed_is_a_config_or_a_config_error(data, value):
    import copy

    config = copy.deepcopy(shipped())
    where = data.draw(st.sampled_from(sorted(_paths(config))))
    node = config
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = value
    config_or_refuse(yaml.safe_dump(config))


def test_the_shipped_config_itself_loads():
    assert config_or_refuse(yaml.safe_dump(shipped())) is not None


@pytest.fixture(scope="module", autouse=True)
def _scratch_removed():
    yield
    import shutil

    shutil.rmtree(SCRATCH, ignore_errors=True)
