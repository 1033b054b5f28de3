"""Damaged, forged, truncated and mismatched recordings: each a RecordingError naming the file and the field."""

import os
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import fresh_python

from tests.conftest import COMMITTED, ROOT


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


@pytest.mark.parametrize(
    "change, field, words",
    [
        (_voltages_as_group, "voltages", "expected a dataset"),
        (_extras_as_dataset, "extras", "expected a group"),
        (_huge, "voltages", "GiB"),
        (_bad_json, "simulator_config", "not valid JSON"),
        (lambda f: f.attrs.__setitem__("coil_pitch_m", "40 mm"), "coil_pitch_m", "positive length"),
        (_forged, "voltages", "declare .* MiB .* but the file stores"),
        (
            lambda f: f.attrs.__setitem__("simulator_config", '{"a": ' + "[" * 50_000 + "]" * 50_000 + "}"),
            "simulator_config",
            "nested deeper than",
        ),
        (
            lambda f: f.attrs.__setitem__("marker_frequencies_hz", -np.arange(1.0, 8.0)),
            "marker_frequencies_hz",
            "positive frequencies",
        ),
        (
            lambda f: f.attrs.__setitem__("marker_frequencies_hz", np.full(7, np.inf)),
            "marker_frequencies_hz",
            "positive frequencies",
        ),
        (lambda f: f.attrs.__setitem__("rate_hz", np.nan), "rate_hz", "frame rate"),
        (lambda f: f.attrs.__setitem__("rate_hz", 0.0), "rate_hz", "frame rate"),
        (lambda f: f.attrs.__setitem__("rate_hz", 2e6), "rate_hz", "frame rate"),
    ],
)
def test_damaged_recordings_name_file_and_field(small_session, tmp_path, change, field, words):
    from maghand.io.recording import RecordingError, load

    path = damaged_copy(small_session, tmp_path, change)
    with pytest.raises(RecordingError, match=f"damaged.h5: field '{field}'.*{words}"):
        load(path)


@pytest.mark.parametrize("rate", [1e-3, 120, 1e6])
def test_a_plausible_rate_attribute_is_read(small_session, tmp_path, rate):
    from maghand.io.recording import load

    path = damaged_copy(small_session, tmp_path, lambda f: f.attrs.__setitem__("rate_hz", rate))
    assert load(path).attrs["rate_hz"] == rate


def test_a_corrupt_chunk_names_the_field(small_session, tmp_path):
    import shutil

    import h5py

    from maghand.io.recording import RecordingError, load

    path = tmp_path / "corrupt.h5"
    shutil.copy(small_session, path)
    with h5py.File(path, "r") as f:
        offset = f["voltages"].id.get_chunk_info(0).byte_offset
    data = bytearray(path.read_bytes())
    data[offset : offset + 64] = bytes(64)  # zero the start of the first gzip chunk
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


def evaluate(run: Path, data: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> tuple[int, str]:
    """``reproduce/evaluate.py`` on ``data``, in this process (its refusals are its error boundary's, as in a
    process of its own; TensorFlow is imported once for the suite): the exit code and what it wrote on stderr."""
    from tests.docs_examples import script

    capsys.readouterr()
    argv = ["--run", run.name, "--models-dir", str(run.parent), "--results-dir", str(tmp_path / "results")]
    code = script(ROOT / "reproduce" / "evaluate.py").main([*argv, "--data", str(data)])
    return code, capsys.readouterr().err


def modified_session(small_session, tmp_path, **changes):
    from maghand.io.recording import Recording, load, save

    rec = load(small_session)
    fields = {
        "time": rec.time,
        "voltages": rec.voltages,
        "pose": rec.pose,
        "valid": rec.valid,
        "pose_true": rec.pose_true,
        "attrs": dict(rec.attrs),
        "extras": {},
    }
    attrs = changes.pop("attrs", {})
    fields["attrs"].update(attrs)
    fields.update(changes)
    return save(Recording(**fields), tmp_path / "modified.h5")


@pytest.mark.parametrize(
    "kind, words",
    [
        ("all_invalid", "no frame has valid ground truth"),
        ("pitch", "coil_pitch_m': 0.08 m, the model was trained for 0.04"),
        ("five_markers", "5 marker channels, the model expects 7"),
    ],
)
def test_evaluate_refuses_what_it_cannot_score_before_writing(small_session, tmp_path, capsys, kind, words):
    from maghand.io.recording import load

    rec = load(small_session)
    if kind == "all_invalid":
        pose = np.full_like(rec.pose, np.nan)
        data = modified_session(small_session, tmp_path, valid=np.zeros(rec.n_frames, bool), pose=pose)
    elif kind == "pitch":
        data = modified_session(small_session, tmp_path, attrs={"coil_pitch_m": 0.08})
    else:
        data = modified_session(
            small_session,
            tmp_path,
            voltages=rec.voltages[:, :5],
            attrs={"marker_frequencies_hz": rec.attrs["marker_frequencies_hz"][:5]},
        )
    code, stderr = evaluate(COMMITTED / "paper", data, tmp_path, capsys)
    assert code == 2 and words in stderr and "modified.h5" in stderr, stderr[-1500:]
    assert not (tmp_path / "results" / "paper" / "metrics.json").exists()


def test_a_recording_whose_writer_died_during_a_flush_keeps_its_complete_frames(tmp_path, caplog):
    """A flush writes one field after the other; killed between two, the file holds more frames in some fields.
    The frames every field holds are read (a SIGKILL loses at most the last flush), the others named."""
    script = f"""
import os, sys
import numpy as np
from maghand.io.streaming import StreamingRecordingWriter
w = StreamingRecordingWriter({str(tmp_path / "s.h5")!r}, 7, {{"marker_frequencies_hz": [1e5] * 7, "coil_pitch_m": 0.04,
    "coil_radius_m": 0.015, "source": "test", "hand": "right"}})
for k in range(300):
    w.append(time=k / 30, voltages=np.full((7, 32), 1e-3), pose=np.r_[np.zeros(6), 1.0, np.zeros(25)], valid=True)
w.flush()
ds = w._datasets["time"]                       # the next flush reached the time stamps only
ds.resize(330, axis=0); ds[300:] = np.arange(300, 330) / 30; ds.flush()
print(w.partial_path, flush=True)
os._exit(0)                                    # no close: as if killed
"""
    done = fresh_python(script)
    assert done.returncode == 0, done.stderr[-2000:]
    from maghand.io import recording

    rec = recording.load(Path(done.stdout.strip()))
    assert rec.n_frames == 300 and rec.time[-1] == pytest.approx(299 / 30)
    assert "30 frames that only some fields hold are left out (300 complete frames kept)" in caplog.text


# -- one way to read: nothing outside the file, every field checked (issue 35) -------------------------------------


@pytest.fixture(scope="module")
def free_session(tmp_path_factory):
    """R: the 60-frame free-protocol session of seed 3 (what ``maghand simulate --protocol free --seed 3
    --frames 60`` writes)."""
    from maghand.io.recording import save
    from maghand.sim.simulator import Simulator

    path = tmp_path_factory.mktemp("free") / "free_3.h5"
    save(Simulator().session("free", 60, seed=3), path)
    return path


def _secret(tmp_path):
    import h5py

    secret = tmp_path / "secret.h5"
    with h5py.File(secret, "w") as f:
        f["data"] = np.full(60, 42.0)
    return secret


def _linked(kind, tmp_path):
    """A change adding ``extras/leak`` (or replacing ``pose``) that reads something outside the file."""
    import h5py

    def change(f):
        if kind == "external":
            f["extras/leak"] = h5py.ExternalLink(str(_secret(tmp_path)), "data")
        elif kind == "fifo":
            fifo = tmp_path / "fifo"
            os.mkfifo(fifo)
            f["extras/leak"] = h5py.ExternalLink(str(fifo), "data")
        elif kind == "soft loop":
            f["extras/leak"] = h5py.SoftLink("/extras/leak")
        elif kind == "soft":
            f["extras/leak"] = h5py.SoftLink("/time")
        elif kind == "virtual":
            layout = h5py.VirtualLayout(shape=(60,), dtype="f8")
            layout[:] = h5py.VirtualSource(str(_secret(tmp_path)), "data", shape=(60,))
            f.create_virtual_dataset("extras/leak", layout)
        elif kind == "external storage":
            (tmp_path / "raw.bin").write_bytes(np.full(60, 42.0).tobytes())
            f.create_dataset("extras/leak", shape=(60,), dtype="f8", external=[(str(tmp_path / "raw.bin"), 0, 480)])

    return change


LINKS = {
    "external": "external link",
    "fifo": "external link",
    "soft loop": "soft link",
    "soft": "soft link",
    "virtual": "virtual dataset",
    "external storage": "external file",
}


@pytest.mark.parametrize("kind", LINKS)
def test_nothing_outside_the_file_is_read(free_session, tmp_path, kind):
    from maghand.io.recording import RecordingError, load

    path = damaged_copy(free_session, tmp_path, _linked(kind, tmp_path))
    with pytest.raises(RecordingError) as err:
        load(path)
    assert str(path) in str(err.value) and "extras/leak" in str(err.value) and LINKS[kind] in str(err.value)


@pytest.mark.parametrize("command", ["estimate", "export", "calibrate"])
def test_commands_refuse_a_linked_recording_and_do_not_hang(free_session, tmp_path, command, capsys):
    """With a link to a FIFO, reading would block for ever; the commands refuse before any read (exit 2)."""
    import importlib

    path = damaged_copy(free_session, tmp_path, _linked("fifo", tmp_path))
    out = tmp_path / "out"
    argv = {
        "estimate": ["--recording", str(path), "--out", f"{out}.h5"],
        "export": [str(path), "--csv", f"{out}.csv"],
        "calibrate": ["--apply", str(tmp_path / "device.json"), "--recording", str(path), "--out", f"{out}.h5"],
    }[command]
    assert importlib.import_module(f"maghand.cli.{command}").main(argv) == 2
    assert "extras/leak" in capsys.readouterr().err
    assert not list(tmp_path.glob("out*"))


def test_the_recording_itself_must_be_a_regular_file(tmp_path):
    from maghand.io.recording import RecordingError, load

    os.mkfifo(tmp_path / "fifo.h5")
    for path, words in ((tmp_path / "fifo.h5", "a FIFO"), (tmp_path, "a directory"), (tmp_path / "no.h5", "no such")):
        with pytest.raises(RecordingError, match=words):
            load(path)


def _replaced(name, values):
    def change(f):
        if name in f:
            del f[name]
        f[name] = values

    return change


def _attr(key, value):
    def change(f):
        f.attrs[key] = value

    return change


def _time(values):
    return _replaced("time", np.asarray(values, dtype=np.float64))


@pytest.mark.parametrize(
    "change, field, words",
    [
        (_time(np.r_[np.arange(59) / 120, np.nan]), "time", "non-finite time at frame 59"),
        (_time(np.r_[np.nan, np.arange(59) / 120]), "time", "non-finite"),
        (_time(np.arange(60) * 1e-300), "time", "below the"),
        (_time(np.r_[np.arange(30) / 120, 29 / 120 + 1e-9 * np.arange(1, 31)]), "time", "below the"),
        (_time(np.arange(60) * 1e-5), "time", "frames/s"),
        (_time(1e12 + np.arange(60) / 120), "time", "beyond"),
        (_time(np.r_[np.arange(30), np.arange(30)] / 120.0), "time", "increase strictly"),
        (_attr("format_version", "1"), "format_version", "expected the integer 1, got '1'"),
        (_attr("format_version", 2), "format_version", "expected the integer 1, got 2"),
        (_attr("hand", 3), "hand", "expected a text attribute"),
        (_replaced("extras/estimate", np.zeros((60, 5))), "extras/estimate", "pose vectors"),
        (_replaced("extras/estimate", np.zeros(60)), "extras/estimate", "pose vectors"),
        (_replaced("extras/estimate", np.array([b"x"] * 60)), "extras/estimate", "numeric"),
        (_replaced("extras/other", np.array([b"x"] * 60)), "extras/other", "numeric"),
    ],
)
def test_every_field_is_checked(free_session, tmp_path, change, field, words):
    from maghand.io.recording import RecordingError, load

    path = damaged_copy(free_session, tmp_path, change)
    with pytest.raises(RecordingError) as err:
        load(path)
    assert f"{path}: field '{field}'" in str(err.value) and words in str(err.value), str(err.value)


def test_a_palm_far_outside_the_working_volume_flagged_valid_is_refused(free_session, tmp_path):
    """Refused, not marked invalid: a valid flag on an impossible value means a damaged or forged file."""
    from maghand.io.recording import WORKING_VOLUME_M, RecordingError, load

    def palm(x, valid):
        def change(f):
            pose, flags = f["pose"][()], f["valid"][()]
            pose[10, 0], flags[10] = x, valid
            pose[10, 3:7] = [0, 0, 0, 1]
            f["pose"][...], f["valid"][...] = pose, flags

        return change

    for x in (1e300, WORKING_VOLUME_M * 1.01):
        with pytest.raises(RecordingError, match="outside the"):
            load(damaged_copy(free_session, tmp_path, palm(x, True)))
    assert load(damaged_copy(free_session, tmp_path, palm(1e300, False))).valid[10] == np.False_
    assert load(damaged_copy(free_session, tmp_path, palm(0.3, True))).pose[10, 0] == 0.3


def test_an_estimate_far_outside_the_working_volume_is_refused(free_session, tmp_path):
    from maghand.io.recording import RecordingError, load

    estimate = np.zeros((60, 32))
    estimate[:, 6] = 1.0
    good = load(damaged_copy(free_session, tmp_path, _replaced("extras/estimate", estimate)))
    assert good.extras["estimate"].shape == (60, 32)
    estimate[5, 1] = 1e300
    with pytest.raises(RecordingError, match="extras/estimate.*outside the"):
        load(damaged_copy(free_session, tmp_path, _replaced("extras/estimate", estimate)))


def test_export_of_a_wrong_estimate_is_a_message_not_a_traceback(free_session, tmp_path, capsys):
    from maghand.cli.export import main

    path = damaged_copy(free_session, tmp_path, _replaced("extras/estimate", np.zeros((60, 5), dtype=np.int8)))
    assert main([str(path), "--source", "estimate", "--csv", str(tmp_path / "o.csv")]) == 2
    assert "field 'extras/estimate'" in capsys.readouterr().err


def _flipped_copies(source, tmp_path, count=30, seed=0):
    data = bytearray(source.read_bytes())
    rng = np.random.default_rng(seed)
    for k in range(count):
        mutated = bytearray(data)
        for offset in rng.integers(0, len(data), int(rng.integers(1, 9))):
            mutated[offset] ^= 1 << int(rng.integers(0, 8))
        path = tmp_path / f"flipped_{k}.h5"
        path.write_bytes(bytes(mutated))
        yield path


def test_thirty_byte_flipped_files_load_or_name_the_file(free_session, tmp_path):
    from maghand.io.recording import Recording, RecordingError, load

    outcomes = []
    for path in _flipped_copies(free_session, tmp_path):
        try:
            outcomes.append(isinstance(load(path), Recording))
        except RecordingError as err:
            assert str(path) in str(err)
            outcomes.append(False)
    assert len(outcomes) == 30


def test_a_writer_out_of_disk_space_leaves_its_complete_frames(tmp_path, caplog):
    """The full-disk case of ``record client``: the file closed, one field 15 frames short of the others."""
    import h5py

    from maghand.io.recording import load
    from maghand.io.streaming import StreamingRecordingWriter

    attrs = {"marker_frequencies_hz": [1e5] * 7, "coil_pitch_m": 0.04, "coil_radius_m": 0.015, "source": "t"}
    writer = StreamingRecordingWriter(tmp_path / "s.h5", 7, {**attrs, "hand": "right"})
    for k in range(772):
        writer.append(time=k / 120, voltages=np.full((7, 32), 1e-3), pose=np.r_[np.zeros(6), 1, np.zeros(25)], valid=1)
    writer.close()
    with h5py.File(tmp_path / "s.h5", "a") as f:
        f["pose"].resize(757, axis=0)  # the disk filled while pose was written
    rec = load(tmp_path / "s.h5")
    assert rec.n_frames == 757 and rec.time[-1] == pytest.approx(756 / 120)
    assert "15 frames that only some fields hold are left out (757 complete frames kept)" in caplog.text


def test_a_saved_file_with_fields_of_different_lengths_is_still_refused(free_session, tmp_path):
    """Only a file written frame by frame (resizable fields) is cut to its complete frames."""
    from maghand.io.recording import RecordingError, load

    path = damaged_copy(free_session, tmp_path, lambda f: f["time"].id)  # unchanged copy first
    import h5py

    with h5py.File(path, "a") as f:
        pose = f["pose"][:-3]
        del f["pose"]
        f["pose"] = pose
    with pytest.raises(RecordingError, match="field 'pose': expected shape"):
        load(path)


# -- the streaming writer's close (maghand.io.streaming) -------------------------------------------------------

STREAM_ATTRS = {
    "marker_frequencies_hz": [1e5],
    "coil_pitch_m": 0.04,
    "coil_radius_m": 0.015,
    "source": "test",
    "hand": "right",
}


def test_a_streaming_session_is_kept_when_asked_or_when_it_wrote_frames(tmp_path):
    """close() keeps the file by default even with no frame (an empty session is still the session asked for);
    keep=False removes it only if nothing was written: frames written are never thrown away; extras of width 0
    are one value per frame, of width 3 three."""
    from maghand.io import recording
    from maghand.io.streaming import StreamingRecordingWriter

    empty = tmp_path / "empty.h5"
    StreamingRecordingWriter(empty, 1, STREAM_ATTRS).close()
    assert recording.load(empty).n_frames == 0 and list(tmp_path.iterdir()) == [empty]

    kept = tmp_path / "kept.h5"
    writer = StreamingRecordingWriter(kept, 1, STREAM_ATTRS, extra={"device_time_s": 0, "lsl": 3})
    for k in range(3):
        pose = np.r_[np.zeros(6), 1.0, np.zeros(25)]
        writer.append(time=k / 10, voltages=np.zeros((1, 32)), pose=pose, valid=True, device_time_s=5 + k, lsl=[k] * 3)
    assert writer.frames_pending == 3
    writer.flush()
    assert writer.frames_written == 3 and writer.frames_pending == 0
    writer.close(keep=False)
    rec = recording.load(kept)
    assert rec.n_frames == 3 and not writer.partial_path.exists()
    np.testing.assert_array_equal(rec.extras["device_time_s"], [5.0, 6.0, 7.0])
    np.testing.assert_array_equal(rec.extras["lsl"], [[0.0] * 3, [1.0] * 3, [2.0] * 3])


def test_a_streaming_writer_flushes_when_its_interval_has_passed_and_not_before(tmp_path):
    """With a 60 s interval three frames wait in memory (the file on disk holds none); flush() writes them; with
    a 0 s interval each frame is written as it comes. The attributes known at the end (a mapping) are in the
    closed file."""
    from maghand.io import recording
    from maghand.io.streaming import StreamingRecordingWriter

    pose = np.r_[np.zeros(6), 1.0, np.zeros(25)]
    with StreamingRecordingWriter(tmp_path / "slow.h5", 1, STREAM_ATTRS, flush_interval_s=60.0) as slow:
        for k in range(3):
            slow.append(time=k / 10, voltages=np.zeros((1, 32)), pose=pose, valid=True)
        assert slow.frames_pending == 3 and recording.load(slow.partial_path).n_frames == 0
        slow.flush()
        assert slow.frames_pending == 0 and recording.load(slow.partial_path).n_frames == 3
    assert recording.load(tmp_path / "slow.h5").n_frames == 3
    fast = StreamingRecordingWriter(tmp_path / "fast.h5", 1, STREAM_ATTRS, flush_interval_s=0.0)
    fast.append(time=0.0, voltages=np.zeros((1, 32)), pose=pose, valid=True)
    assert fast.frames_pending == 0 and fast.frames_written == 1
    fast.close(attrs={"clock_uncertainty_s": {"im3d": {"max": 1e-4, "last": 1e-5}}, "frames_lost": 2})
    rec = recording.load(tmp_path / "fast.h5")
    assert rec.attrs["clock_uncertainty_s"] == {"im3d": {"max": 1e-4, "last": 1e-5}} and rec.attrs["frames_lost"] == 2
