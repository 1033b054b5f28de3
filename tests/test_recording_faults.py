"""Damaged, forged, truncated and mismatched recordings: each a RecordingError naming the file and the field."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


ROOT = Path(__file__).resolve().parents[1]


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
    ],
)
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


def evaluate(run, data, tmp_path):
    return subprocess.run(
        [
            sys.executable,
            "reproduce/evaluate.py",
            "--run",
            run.name,
            "--models-dir",
            str(run.parent),
            "--results-dir",
            str(tmp_path / "results"),
            "--data",
            str(data),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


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
def test_evaluate_refuses_what_it_cannot_score_before_writing(small_session, tmp_path, kind, words):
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
    done = evaluate(ROOT / "models" / "paper", data, tmp_path)
    assert done.returncode == 2 and words in done.stderr and "modified.h5" in done.stderr, done.stderr[-1500:]
    assert "Traceback" not in done.stderr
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
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    from maghand.io import recording

    rec = recording.load(Path(done.stdout.strip()))
    assert rec.n_frames == 300 and rec.time[-1] == pytest.approx(299 / 30)
    assert "30 frames that only some fields hold are left out (300 complete frames kept)" in caplog.text
