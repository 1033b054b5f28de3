"""A recording's field checks (maghand.io.recording.validate) at each boundary, from both sides: the value just
inside accepted, the value just outside refused, naming the field. In memory (a Recording validates itself), so
each case costs microseconds."""

from __future__ import annotations

from typing import Any

import h5py
import numpy as np
import pytest

from maghand.io.recording import (
    MAX_FRAME_RATE_HZ,
    MAX_TIME_S,
    MIN_TIME_STEP_S,
    WORKING_VOLUME_M,
    Recording,
    RecordingError,
)

N = 6


def recording(**change: Any) -> Recording:
    """A small valid recording (N frames of one marker at 100 Hz, every pose valid at the origin) with the
    named arrays replaced."""
    pose = np.zeros((N, 32))
    pose[:, 6] = 1.0
    arrays: dict[str, Any] = {
        "time": np.arange(N) / 100.0,
        "voltages": np.zeros((N, 1, 32)),
        "pose": pose,
        "valid": np.ones(N, bool),
    }
    arrays.update(change)
    return Recording(**arrays)


def with_pose(column: int, value: float, frame: int = 2, valid: bool = True, name: str = "pose") -> dict:
    pose = np.zeros((N, 32))
    pose[:, 6] = 1.0
    pose[frame, column] = value
    flags = np.ones(N, bool)
    flags[frame] = valid
    return {name: pose} if name == "pose_true" else {"pose": pose, "valid": flags}


@pytest.mark.parametrize("column", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_palm_coordinate_of_two_metres_is_accepted_and_one_beyond_it_refused(column, sign):
    """Each of x, y and z, on either side of the array: +-2 m inside (the bound is inclusive), 1 um beyond it
    refused; in ``pose`` where the frame is flagged valid, in ``pose_true`` always."""
    edge = sign * WORKING_VOLUME_M
    assert recording(**with_pose(column, edge)).pose[2, column] == edge
    assert recording(**with_pose(column, edge, name="pose_true")).pose_true is not None
    beyond = sign * (WORKING_VOLUME_M + 1e-6)
    with pytest.raises(RecordingError, match=r"field 'pose'.*outside the \+-2.0 m volume"):
        recording(**with_pose(column, beyond))
    with pytest.raises(RecordingError, match=r"field 'pose_true'.*outside the"):
        recording(**with_pose(column, beyond, name="pose_true"))
    assert not recording(**with_pose(column, 1e300, valid=False)).valid[2]  # invalid: its value is not checked


def test_palm_orientations_and_finger_angles_at_their_bounds():
    """A quaternion norm within 1e-3 of one, finger angles in (-180, 180]: both sides of each bound."""
    for norm, ok in ((1 + 0.9e-3, True), (1 - 0.9e-3, True), (1 + 1.1e-3, False), (1 - 1.1e-3, False)):
        change = with_pose(6, norm)
        if ok:
            recording(**change)
        else:
            with pytest.raises(RecordingError, match="unit norm"):
                recording(**change)
    recording(**with_pose(7, 180.0))
    recording(**with_pose(31, -179.999))
    for angle in (-180.0, 180.001):
        with pytest.raises(RecordingError, match=r"finger angles .* \(-180, 180\]"):
            recording(**with_pose(7, angle))


def test_the_time_step_bounds_accept_their_own_value_and_refuse_just_below():
    """The shortest step (MIN_TIME_STEP_S) is allowed, a step just under it refused; a mean step of exactly one
    frame at MAX_FRAME_RATE_HZ allowed, a shorter one refused; |time| up to MAX_TIME_S allowed either sign."""
    short = np.r_[0.0, MIN_TIME_STEP_S, np.arange(2, N) / 100.0]
    assert recording(time=short).time[1] == MIN_TIME_STEP_S
    with pytest.raises(RecordingError, match=r"field 'time'.*a step of .* at frame 1, below"):
        recording(time=np.r_[0.0, MIN_TIME_STEP_S * 0.99, np.arange(2, N) / 100.0])
    period = 1.0 / MAX_FRAME_RATE_HZ
    recording(time=np.arange(N) * period * (1 + 1e-9))
    with pytest.raises(RecordingError, match="frames/s"):
        recording(time=np.arange(N) * period * 0.999)
    bursts = np.r_[0.0, 1e-6, 2e-6, 0.03, 0.03 + 1e-6, 0.03 + 2e-6]  # host arrivals read 3 at a time: the mean counts
    assert recording(time=bursts).n_frames == N
    for start in (MAX_TIME_S - 1.0, -MAX_TIME_S):  # the whole recording within the bound
        recording(time=start + np.arange(N) / 100.0)
    with pytest.raises(RecordingError, match=r"beyond 1e\+09 s"):
        recording(time=-MAX_TIME_S - 1.0 + np.arange(N) / 100.0)
    with pytest.raises(RecordingError, match=r"beyond 1e\+09 s"):
        recording(time=MAX_TIME_S + np.arange(N) / 100.0)


def test_the_first_and_the_last_step_are_checked_like_the_others():
    times = np.arange(N) / 100.0
    for k in (1, N - 1):
        repeated = times.copy()
        repeated[k] = repeated[k - 1]
        with pytest.raises(RecordingError, match=f"increase strictly \\(frame {k}\\)"):
            recording(time=repeated)


def test_an_estimate_is_checked_per_hand_and_only_where_finite():
    """extras/estimate of two hands: each hand's palm within +-2 m where its row is finite; a NaN row (no
    estimate) passes, a second hand's palm beyond the volume is refused."""
    estimate = np.full((N, 64), np.nan)
    estimate[:3, :32] = 0.0
    estimate[:3, 6] = 1.0
    estimate[3:, 32:] = 0.0
    estimate[3:, 38] = 1.0
    estimate[4, 32 + 2] = -WORKING_VOLUME_M
    assert recording(extras={"estimate": estimate}).extras["estimate"].shape == (N, 64)
    estimate[4, 32 + 2] = -WORKING_VOLUME_M - 1e-6
    with pytest.raises(RecordingError, match=r"field 'extras/estimate'.*outside the"):
        recording(extras={"estimate": estimate})


ATTRS = {
    "marker_frequencies_hz": [1000.0],
    "coil_pitch_m": 0.02,
    "coil_radius_m": 0.005,
    "source": "t",
    "hand": "right",
}


def test_the_load_bound_counts_the_datasets_bytes(tmp_path, monkeypatch):
    """N frames of one marker: time 8 N, voltages 4 * 32 N, pose 8 * 32 N and valid N bytes (2358 for N = 6, though
    only 396 values): a bound of exactly that loads, one byte less refuses before any read."""
    from maghand.io import recording as module

    path = module.save(recording(attrs=dict(ATTRS)), tmp_path / "r.h5")
    nbytes = 8 * N + 4 * 32 * N + 8 * 32 * N + N
    monkeypatch.setattr(module, "MAX_LOAD_BYTES", nbytes)
    assert module.load(path).n_frames == N
    monkeypatch.setattr(module, "MAX_LOAD_BYTES", nbytes - 1)
    with pytest.raises(RecordingError, match=r"r.h5: field 'voltages'.*refusing to load more than"):
        module.load(path)


def test_a_recording_that_compresses_a_hundredfold_loads(tmp_path):
    """A still hand with no noise (zero voltages, one pose): 2 MB of values stored in a few kB. The bound on
    declared over stored bytes allows 64x plus 64 MiB, so only a header declaring far more than a real file
    could compress to is refused."""
    from maghand.io.recording import load, save

    n = 2000
    pose = np.zeros((n, 32))
    pose[:, 6] = 1.0
    rec = Recording(
        np.arange(n) / 100.0,
        np.zeros((n, 7, 32)),
        pose,
        np.ones(n, bool),
        attrs={**ATTRS, "marker_frequencies_hz": [1000.0 + k for k in range(7)]},
    )
    path = save(rec, tmp_path / "still.h5")
    with h5py.File(path, "r") as f:
        stored = sum(f[name].id.get_storage_size() for name in ("time", "voltages", "pose", "valid"))
    declared = (8 + 4 * 7 * 32 + 8 * 32 + 1) * n
    assert declared > 64 * stored + (64 << 10)  # beyond the ratio alone (and a slack of a mere 64 kiB)
    assert load(path).n_frames == n


def test_a_recording_and_a_model_match_within_1e6_of_frequency_and_1_um_of_pitch():
    from maghand.io.recording import check_compatible

    rec = recording()
    rec.attrs.update(ATTRS)
    meta = {"input_shape": [6, 1, 32], "marker_frequencies_hz": [1000.0 * (1 + 0.9e-6)], "coil_layout": {}}
    check_compatible(rec, meta, "r.h5")
    with pytest.raises(RecordingError, match=r"r.h5: field 'marker_frequencies_hz'.*another device"):
        check_compatible(rec, {**meta, "marker_frequencies_hz": [1000.0 * (1 + 1e-4)]}, "r.h5")
    with pytest.raises(RecordingError, match=r"field 'marker_frequencies_hz'"):
        check_compatible(rec, {**meta, "marker_frequencies_hz": [1000.0, 2000.0]}, "r.h5")
    check_compatible(rec, {**meta, "coil_layout": {"pitch_m": 0.02 + 0.9e-6, "radius_m": 0.005 - 0.9e-6}}, "r.h5")
    for key, value in (("pitch_m", 0.02 + 1.1e-6), ("radius_m", 0.005 - 1.1e-6)):
        with pytest.raises(RecordingError, match=f"field 'coil_{key}'"):
            check_compatible(rec, {**meta, "coil_layout": {key: value}}, "r.h5")
    with pytest.raises(RecordingError, match="1 marker channels, the model expects 7"):
        check_compatible(rec, {**meta, "input_shape": [6, 7, 32]}, "r.h5")


def test_which_hand_of_a_two_hand_recording_is_meant():
    from maghand.io.recording import hand_index

    rec = recording()
    assert hand_index(rec, "left") == 0 and hand_index(rec, None) == 0  # one hand: its only block
    rec.attrs["hands"] = ["right", "left"]
    assert hand_index(rec, "right") == 0 and hand_index(rec, "left") == 1 and hand_index(rec, None) == 0
    rec.attrs["hands"] = ["right", "right"]
    with pytest.raises(RecordingError, match="r.h5: field 'hands': two right hands"):
        hand_index(rec, "right", "r.h5")
    rec.attrs["hands"] = ["right"]
    with pytest.raises(RecordingError, match="its hands are right; no left hand"):
        hand_index(rec, "left")


def test_history_windows_pad_only_the_frames_before_the_session():
    """Frames 1, 2, 3, 4 with two frames of history: the first window is (pad, pad, 1), the second (pad, 1, 2);
    the pad is the first frame ("edge") or 0 ("zeros"), never a frame of the session itself zeroed."""
    from maghand.io.recording import history_windows

    frames = np.arange(1.0, 5.0)[:, None]
    np.testing.assert_array_equal(
        history_windows(frames, 2, "zeros")[:, :, 0], [[0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4]]
    )
    np.testing.assert_array_equal(
        history_windows(frames, 2, "edge")[:, :, 0], [[1, 1, 1], [1, 1, 2], [1, 2, 3], [2, 3, 4]]
    )
    np.testing.assert_array_equal(history_windows(frames, 0, "zeros")[:, :, 0], frames)
    with pytest.raises(ValueError, match="unknown history padding 'mean'"):
        history_windows(frames, 2, "mean")


@pytest.mark.parametrize("key", ["coil_pitch_m", "coil_radius_m"])
def test_a_coil_length_is_positive_and_below_ten_metres(key):
    """Any length in (0, 10) m is a coil's; 0, a negative one, 10 m, a bool or a text is refused, naming it."""
    from maghand.io.recording import validate

    for value, ok in ((1e-9, True), (9.99, True), (1, True), (0, False), (0.0, False), (-0.01, False), (10.0, False)):
        rec = recording()
        rec.attrs[key] = value
        if ok:
            validate(rec, "r.h5")
        else:
            with pytest.raises(RecordingError, match=f"r.h5: field '{key}': expected a positive length"):
                validate(rec, "r.h5")
    for value in (True, "0.04"):
        rec = recording()
        rec.attrs[key] = value
        with pytest.raises(RecordingError, match=f"field '{key}'"):
            validate(rec, "r.h5")


def test_a_subset_takes_the_same_frames_of_every_per_frame_field():
    """Frames 1, 3 and 4 of a recording with a simulator's exact pose and an extra column: each field's rows 1, 3
    and 4, the attributes copied (a change to the subset's leaves the original's)."""
    pose_true = np.zeros((N, 32))
    pose_true[:, 6] = 1.0
    pose_true[:, 0] = np.arange(N) / 100.0
    rec = recording(pose_true=pose_true, extras={"sequence": 10.0 + np.arange(N)}, attrs={"hand": "right"})
    part = rec.subset(np.array([1, 3, 4]))
    np.testing.assert_array_equal(part.time, np.array([1, 3, 4]) / 100.0)
    np.testing.assert_array_equal(part.pose_true[:, 0], np.array([1, 3, 4]) / 100.0)
    np.testing.assert_array_equal(part.extras["sequence"], [11.0, 13.0, 14.0])
    part.attrs["hand"] = "left"
    assert rec.attrs["hand"] == "right" and rec.subset(slice(2, None)).n_frames == N - 2


def _inf_voltage() -> dict:
    volts = np.zeros((N, 1, 32))
    volts[3, 0, 5] = np.inf
    return {"voltages": volts}


def _nan_pose(valid: bool) -> dict:
    change = with_pose(10, np.nan, frame=4, valid=valid)
    return change


@pytest.mark.parametrize(
    "change, words",
    [
        (_inf_voltage(), r"field 'voltages': non-finite value at frame 3, marker 0, coil 5"),
        (_nan_pose(True), r"field 'pose': non-finite value in a frame flagged valid"),
        ({"pose_true": np.full((N, 32), np.nan)}, r"field 'pose_true': non-finite"),
        ({"extras": {"sequence": np.arange(N - 1)}}, rf"field 'extras/sequence': expected {N} frames"),
        ({"attrs": {"marker_frequencies_hz": [1000.0, 2000.0]}}, "2 frequencies for 1 marker channels"),
        ({"attrs": {"rate_hz": True}}, "field 'rate_hz'"),
        ({"attrs": {"marker_frequencies_hz": [True]}}, "field 'marker_frequencies_hz'"),
    ],
)
def test_each_per_frame_field_and_attribute_is_refused_naming_where(change, words):
    with pytest.raises(RecordingError, match=words):
        recording(**change)


def test_what_an_invalid_frame_holds_is_not_checked():
    """A NaN or a non-unit quaternion in a frame flagged invalid is allowed (the tracker lost the hand there)."""
    recording(**_nan_pose(False))
    recording(**with_pose(6, 0.5, frame=1, valid=False))
    recording(attrs={"marker_frequencies_hz": [1000.0], "rate_hz": 1e6})


@pytest.mark.parametrize(
    "missing", ["format_version", "marker_frequencies_hz", "coil_pitch_m", "coil_radius_m", "source", "hand"]
)
def test_a_file_lacking_one_of_its_required_attributes_is_refused_naming_it(tmp_path, missing):
    """The six attributes every recording carries (docs/recording-format.md): a file without one names it."""
    import h5py

    from maghand.io.recording import load, save

    path = save(recording(attrs=dict(ATTRS)), tmp_path / "r.h5")
    assert load(path).attrs["hand"] == "right"
    with h5py.File(path, "a") as f:
        del f.attrs[missing]
    with pytest.raises(RecordingError, match=f"r.h5: field '{missing}': missing attribute"):
        load(path)


# -- one way to open an HDF5 file (maghand.io.hdf5) ------------------------------------------------------------


def _member(kind: str, folder):
    """A change that adds ``g/leak``: something that reads outside the file (or, for ``hard``, a second name for
    a dataset of the file itself)."""

    def change(f):
        secret = folder / "secret.h5"
        with h5py.File(secret, "w") as s:
            s["data"] = np.full(4, 42.0)
        if kind == "external link":
            f["g/leak"] = h5py.ExternalLink(str(secret), "data")
        elif kind == "soft link":
            f["g/leak"] = h5py.SoftLink("/data")
        elif kind == "virtual dataset":
            layout = h5py.VirtualLayout(shape=(4,), dtype="f8")
            layout[:] = h5py.VirtualSource(str(secret), "data", shape=(4,))
            f.create_virtual_dataset("g/leak", layout)
        elif kind == "external file":
            (folder / "raw.bin").write_bytes(np.full(4, 42.0).tobytes())
            f.create_dataset("g/leak", shape=(4,), dtype="f8", external=[(str(folder / "raw.bin"), 0, 32)])
        elif kind == "hard":
            f["g/leak"] = f["data"]

    return change


@pytest.mark.parametrize("kind", ["external link", "soft link", "virtual dataset", "external file", "hard"])
def test_an_hdf5_file_is_read_only_for_what_it_holds_itself(tmp_path, kind):
    """A link, a virtual dataset or raw data in another file is refused naming the member; a second hard link to
    one of the file's own datasets is its own data, read."""
    from maghand.io.hdf5 import HDF5Error, open_contained

    path = tmp_path / "f.h5"
    with h5py.File(path, "w") as f:
        f["data"] = np.arange(4.0)
        _member(kind, tmp_path)(f)
    if kind == "hard":
        with open_contained(path) as (f, datasets):
            assert sorted(datasets) == ["data", "g/leak"] and not f.swmr_mode
            np.testing.assert_array_equal(datasets["g/leak"][()], np.arange(4.0))
        return
    with pytest.raises(HDF5Error, match=f"f.h5: field 'g/leak': .*{kind}"):
        with open_contained(path):
            pass


def test_only_a_regular_readable_hdf5_file_is_opened(tmp_path):
    import os

    from maghand.io.hdf5 import HDF5Error, open_contained

    os.mkfifo(tmp_path / "fifo.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    for name, words in (("fifo.h5", "a FIFO"), ("none.h5", "no such HDF5 file"), ("text.h5", "not a readable HDF5")):
        with pytest.raises(HDF5Error, match=f"{name}: {words}"):
            with open_contained(tmp_path / name):
                pass
    with pytest.raises(RecordingError, match="a directory, not a recording file"):
        with open_contained(tmp_path, RecordingError, "recording file"):
            pass
    with h5py.File(tmp_path / "ok.h5", "w") as f:
        f["x"] = np.zeros(2)
    with pytest.raises(RecordingError, match=r"ok.h5: the recording file is damaged \(KeyError"):
        with open_contained(tmp_path / "ok.h5", RecordingError, "recording file") as (f, _):
            f["missing"]


def test_a_saved_recording_reads_back_its_attributes_as_python_values_and_its_extras(tmp_path):
    """A mapping attribute is stored as JSON and read back as a mapping; a text starting otherwise stays text; a
    list of numbers is a list, a number a Python number; extras come back per frame."""
    from maghand.io.recording import load, save

    attrs = {**ATTRS, "recorder": {"server": {"port": 9876}}, "note": "[not json]", "rate_hz": 100}
    extras = {"sequence": 7.0 + np.arange(N), "lsl": np.arange(2.0 * N).reshape(N, 2)}
    rec = load(save(recording(attrs=attrs, extras=extras), tmp_path / "r.h5"))
    assert rec.attrs["recorder"] == {"server": {"port": 9876}} and rec.attrs["note"] == "[not json]"
    assert rec.attrs["marker_frequencies_hz"] == [1000.0] and type(rec.attrs["marker_frequencies_hz"]) is list
    assert rec.attrs["rate_hz"] == 100 and type(rec.attrs["rate_hz"]) is int and rec.attrs["format_version"] == 1
    assert rec.attrs["hand"] == "right" and type(rec.attrs["hand"]) is str
    np.testing.assert_array_equal(rec.extras["sequence"], extras["sequence"])
    np.testing.assert_array_equal(rec.extras["lsl"], extras["lsl"])
