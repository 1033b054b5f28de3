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
    for off in (1e-4, 3e-6):  # 3e-6: beyond 1e-6, within numpy's default rtol of 1e-5
        with pytest.raises(RecordingError, match=r"r.h5: field 'marker_frequencies_hz'.*another device"):
            check_compatible(rec, {**meta, "marker_frequencies_hz": [1000.0 * (1 + off)]}, "r.h5")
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


# issue 39, mutmut io/recording (mrec)


def _broken(**change: Any) -> Recording:
    """A valid recording whose arrays are then replaced, unchecked (to call ``validate`` on it)."""
    rec = recording()
    for name, value in change.items():
        setattr(rec, name, value)
    return rec


def _pose_at(column: int, value: float) -> np.ndarray:
    pose = np.zeros((N, 32))
    pose[:, 6] = 1.0
    pose[2, column] = value
    return pose


def _short_step_at_3() -> np.ndarray:
    time = np.arange(N) / 100.0
    time[3] = time[2] + 1e-7
    return time


@pytest.mark.parametrize(
    "change, field, words",
    [
        ({"time": np.zeros((N, 1))}, "time", r"expected shape \(N,\), got \(6, 1\)"),
        ({"voltages": np.zeros((N, 32), np.float32)}, "voltages", r"expected shape \(6, M, 32\), got \(6, 32\)"),
        ({"voltages": np.zeros((N + 1, 1, 32), np.float32)}, "voltages", r"expected shape \(6, M, 32\), got \(7, 1"),
        ({"voltages": np.full((N, 1, 32), np.inf, np.float32)}, "voltages", "non-finite value at frame 0"),
        ({"pose": np.zeros((N, 31))}, "pose", r"expected shape \(6, 32\), got \(6, 31\)"),
        ({"valid": np.ones(N - 1, bool)}, "valid", r"expected shape \(6,\), got \(5,\)"),
        ({"pose": _pose_at(9, np.nan)}, "pose", "non-finite value in a frame flagged valid"),
        ({"pose": _pose_at(1, 3.0)}, "pose", r"a palm coordinate of 3 m in a frame flagged valid: outside the \+-2"),
        ({"pose": _pose_at(6, 0.5)}, "pose", r"palm quaternions \(columns 3-6\) must have unit norm"),
        ({"pose": _pose_at(8, -180.0)}, "pose", r"finger angles \(columns 7-31\) must lie in \(-180, 180\]"),
        ({"pose_true": np.zeros((N, 31))}, "pose_true", r"expected shape \(6, 32\), got \(6, 31\)"),
        ({"pose_true": _pose_at(9, np.nan)}, "pose_true", "non-finite value"),
        ({"pose_true": _pose_at(0, -3.0)}, "pose_true", r"a palm coordinate of 3 m: outside the \+-2"),
        ({"time": _short_step_at_3()}, "time", r"a step of 1e-07 s at frame 3, below the 5e-07 s minimum"),
    ],
)
def test_validate_names_the_source_the_field_and_what_is_wrong(change, field, words):
    """Every refusal of ``validate`` starts with the source given and the field, then says what was found: a
    voltages array of the wrong rank or frame count, each shape, a NaN, a palm 3 m out (in ``pose``, where the
    frame is flagged valid, and in ``pose_true``), a quaternion of norm 0.5, a finger at -180 degrees, and the
    shortest step where it is (frame 3, not the first)."""
    from maghand.io.recording import validate

    with pytest.raises(RecordingError, match=rf"^take\.h5: field '{field}': {words}"):
        validate(_broken(**change), source="take.h5")


def test_the_finger_tolerance_and_the_frame_rate_bound_are_inclusive():
    """A finger at 180 + 1e-9 degrees (the rounding allowance) is accepted; a mean step of exactly
    1 / MAX_FRAME_RATE_HZ (1e-4 s, two frames) is accepted, half of it refused quoting 5e-05 s and 2e+04 frames/s."""
    assert recording(**with_pose(7, 180.0 + 1e-9)).pose[2, 7] == 180.0 + 1e-9
    pose = np.zeros((2, 32))
    pose[:, 6] = 1.0
    two = {"voltages": np.zeros((2, 1, 32)), "pose": pose, "valid": np.ones(2, bool)}
    assert Recording(time=[0.0, 1.0 / MAX_FRAME_RATE_HZ], **two).n_frames == 2
    with pytest.raises(RecordingError, match=r"a mean step of 5e-05 s \(2e\+04 frames/s\): above the 10000"):
        Recording(time=[0.0, 0.5 / MAX_FRAME_RATE_HZ], **two)


def test_a_recording_built_from_lists_holds_float_times_and_poses_and_boolean_flags():
    """Python lists of integers become float64 time, pose and pose_true and a boolean ``valid`` (0/1 flags select
    frames, never index them)."""
    pose = [[0] * 6 + [1] + [0] * 25 for _ in range(3)]
    rec = Recording(time=[0, 1, 2], voltages=np.zeros((3, 1, 32)), pose=pose, valid=[1, 0, 1], pose_true=pose)
    assert rec.time.dtype == np.float64 and rec.pose.dtype == np.float64 and rec.pose_true.dtype == np.float64
    assert rec.valid.dtype == bool and rec.valid.tolist() == [True, False, True]


def test_the_fingerprint_is_the_sha256_of_voltages_pose_and_flags():
    """SHA-256 over the float32 voltages, the pose with NaN as -9999 and the flags, worked out here by hand; a
    subset of a recording without ``pose_true`` has none either."""
    import hashlib

    volts = np.arange(N * 32, dtype=np.float32).reshape(N, 1, 32)
    pose = _pose_at(9, np.nan)
    flags = np.ones(N, bool)
    flags[2] = False
    rec = recording(voltages=volts, pose=pose, valid=flags)
    filled = pose.copy()
    filled[2, 9] = -9999.0
    expected = hashlib.sha256(volts.tobytes() + filled.tobytes() + flags.tobytes()).hexdigest()
    assert rec.fingerprint() == expected
    assert rec.subset(slice(1, 4)).pose_true is None and rec.subset(slice(1, 4)).n_frames == 3


def _write(path, *, incremental=False, **change):
    """A recording file written with h5py: N frames (``pose_true`` too) and ATTRS; ``change`` maps a member to
    an array, a callable ``f -> None`` or None (left out); ``incremental``: resizable datasets, as the
    streaming writer makes."""
    rec = recording()
    members = {"time": rec.time, "voltages": rec.voltages, "pose": rec.pose, "valid": rec.valid, "pose_true": rec.pose}
    members.update({k: v for k, v in change.items() if not callable(v)})
    with h5py.File(path, "w") as f:
        for name, values in members.items():
            if values is not None:
                values = np.asarray(values)
                maxshape = (None, *values.shape[1:]) if incremental and values.ndim else None
                f.create_dataset(name, data=values, maxshape=maxshape, chunks=True if maxshape else None)
        for key, value in {"format_version": 1, **ATTRS}.items():
            f.attrs[key] = value
        for value in change.values():
            if callable(value):
                value(f)
    return path


def _group(name):
    def change(f):
        if name in f:
            del f[name]
        f.create_group(name)

    return change


def _attr(key, value):
    return lambda f: f.attrs.__setitem__(key, value)


@pytest.mark.parametrize(
    "change, field, words",
    [
        ({"valid": None}, "valid", "missing dataset$"),
        ({"pose": _group("pose")}, "pose", "expected a dataset, found a Group"),
        ({"pose_true": _group("pose_true")}, "pose_true", "expected a dataset, found a Group"),
        ({"x": _group("extras/seq")}, "extras/seq", "expected a dataset, found a Group"),
        ({"extras": np.zeros(N)}, "extras", "expected a group of datasets, found a Dataset"),
        ({"time": np.arange(N)}, "time", "expected a floating dataset, got dtype int64"),
        ({"time": np.float64(1.0)}, "time", r"expected shape \(N,\), got \(\)$"),  # a scalar dataset
        ({"valid": np.bool_(True)}, "valid", rf"expected shape \({N},\), got \(\)$"),
        ({"voltages": np.float64(1.0)}, "voltages", rf"expected shape \({N}, M, 32\), got \(\)$"),
        ({"pose_true": np.zeros((N, 32), int)}, "pose_true", "expected a floating dataset, got dtype int64"),
        ({"valid": None, "x": lambda f: f.create_dataset("valid", data=h5py.Empty("?"))}, "valid", "an empty dataset"),
        ({"x": lambda f: f.create_dataset("extras/seq", data=h5py.Empty("f8"))}, "extras/seq", "an empty dataset"),
        ({"x": _attr("hand", 3)}, "hand", "expected a text attribute, got 3"),
        ({"x": _attr("format_version", 1.0)}, "format_version", "expected the integer 1, got 1.0"),
        ({"x": _attr("format_version", True)}, "format_version", "expected the integer 1, got True"),
        ({"x": _attr("note", np.bytes_(b"\xff\xfe"))}, "note", "attribute is not UTF-8 text"),
    ],
)
def test_a_malformed_file_is_refused_naming_the_file_the_field_and_what_it_holds(tmp_path, change, field, words):
    """Each member of the wrong kind (a group for a dataset, a dataset for ``extras``), a missing field, an integer
    dtype, a null-dataspace dataset, a number for a text attribute, a version 1.0 or True for the integer 1, an
    attribute of bytes that are not UTF-8: a RecordingError naming the file and the field, then what it found."""
    from maghand.io.recording import load

    path = _write(tmp_path / "bad.h5", **change)
    with pytest.raises(RecordingError, match=rf"bad\.h5: field '{field}': {words}"):
        load(path)


def test_a_file_reads_back_pose_true_utf8_bytes_and_a_null_member_outside_the_fields(tmp_path):
    """``pose_true`` is saved and loaded back; a text attribute stored as bytes is read as text; a null-dataspace
    dataset that is not one of the fields (a writer's note) is allowed; the saved arrays are gzip level 4."""
    from maghand.io.recording import load, save

    pose_true = _pose_at(0, 0.25)
    rec = load(save(recording(pose_true=pose_true, attrs=dict(ATTRS), extras={"s": np.arange(N)}), tmp_path / "r.h5"))
    np.testing.assert_array_equal(rec.pose_true, pose_true)
    with h5py.File(tmp_path / "r.h5") as f:
        assert [f[n].compression_opts for n in ("voltages", "pose", "pose_true", "extras/s")] == [4, 4, 4, 4]
    path = _write(
        tmp_path / "b.h5",
        x=_attr("hand", np.bytes_(b"left")),
        y=lambda f: f.create_dataset("note", data=h5py.Empty("f")),
    )
    assert load(path).attrs["hand"] == "left"


def test_a_directory_is_not_a_recording_file(tmp_path):
    from maghand.io.recording import load

    with pytest.raises(RecordingError, match="a directory, not a recording file"):
        load(tmp_path)


def test_an_unreadable_attribute_names_its_key(tmp_path, monkeypatch):
    """An attribute h5py cannot read (a damaged file; stood in for by making the read raise as h5py does) is a
    RecordingError naming the file, the key and the error."""
    from maghand.io.recording import load

    path = _write(tmp_path / "a.h5")
    real = h5py.AttributeManager.__getitem__

    def damaged(self, key):
        if key == "source":
            raise OSError("Unable to read attribute (wrong B-tree signature)")
        return real(self, key)

    monkeypatch.setattr(h5py.AttributeManager, "__getitem__", damaged)
    with pytest.raises(RecordingError, match=r"a\.h5: field 'source': attribute cannot be read: .*\(OSError: Unable"):
        load(path)


def test_a_streamed_file_keeps_the_frames_every_field_holds_and_warns_only_then(tmp_path, caplog):
    """A resizable (streamed) file whose ``pose_true`` and ``extras`` hold one frame more than the rest is read as
    the N - 1 complete frames, ``pose_true`` kept, with a warning naming the file and 1 frame left out; a whole
    one loads with no warning; one whose fields are scalars is refused naming ``time``."""
    import logging

    from maghand.io.recording import load

    rec = recording()
    cut = {k: getattr(rec, k)[: N - 1] for k in ("time", "voltages", "pose", "valid")}
    path = _write(tmp_path / "s.h5", incremental=True, **{"extras/seq": np.arange(N)}, **cut)
    with caplog.at_level(logging.WARNING, logger="maghand.io.recording"):
        part = load(path)
    assert (
        part.n_frames == N - 1
        and part.pose_true.shape == (N - 1, 32)
        and part.extras["seq"].tolist() == [0, 1, 2, 3, 4]
    )
    assert "s.h5: its writer stopped during a flush" in caplog.text and "1 frames that only some" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="maghand.io.recording"):
        whole = load(_write(tmp_path / "w.h5", incremental=True))
    assert whole.n_frames == N and whole.pose_true.shape == (N, 32) and not caplog.text
    scalars = {"time": 0.0, "voltages": 0.0, "pose": 0.0, "valid": True, "pose_true": None}
    with pytest.raises(RecordingError, match=r"sc\.h5: field 'time': expected shape \(N,\)"):
        load(_write(tmp_path / "sc.h5", **scalars))


def test_the_declared_size_bounds_count_bytes_exactly(tmp_path):
    """Nothing stored but 128 bytes of time: the datasets may declare 64 * 128 B + 64 MiB and no more (empty
    datasets declare 0 bytes); 80 MiB is refused quoting 80 MiB and 0.125 kiB stored; 12 GiB is refused
    quoting 12 GiB and the 8 GiB bound. No attributes: a file that passes the bound stops at them, unread."""
    from maghand.io.recording import load

    def declaring(name, voltage_frames):
        with h5py.File(tmp_path / name, "w") as f:
            f["time"] = np.arange(16.0)  # contiguous and written: 128 bytes stored
            f.create_dataset("voltages", shape=(voltage_frames, 1, 32), dtype="f4", chunks=(4096, 1, 32))
            f.create_dataset("pose", shape=(0, 32), dtype="f8")
            f.create_dataset("valid", shape=(0,), dtype="?")
        return tmp_path / name

    bound = 64 * 128 + (64 << 20)
    with pytest.raises(RecordingError, match="field 'format_version': missing attribute"):
        load(declaring("edge.h5", (bound - 128) // 128))
    with pytest.raises(RecordingError, match=r"declare 64 MiB .*stores 0.125 kiB of them: a damaged or forged header"):
        load(declaring("over.h5", (bound - 128) // 128 + 1))
    with pytest.raises(
        RecordingError, match=r"declare 80 MiB \(shape \(655360, 1, 32\)\) but the file stores 0.125 kiB"
    ):
        load(declaring("big.h5", 655360))
    with pytest.raises(RecordingError, match=r"declare 12 GiB .*refusing to load more than 8 GiB"):
        load(declaring("huge.h5", 3 << 25))


def test_which_hand_names_the_sides_and_the_default_source():
    """A side the recording lacks, or holds twice, is refused listing its hands comma-separated, from
    "recording" when no source is named."""
    from maghand.io.recording import hand_index

    rec = recording(attrs={"hands": ["right", "right"]})
    with pytest.raises(RecordingError, match=r"^recording: field 'hands': its hands are right, right; no left hand"):
        hand_index(rec, "left")
    with pytest.raises(RecordingError, match=r"^recording: field 'hands': two right hands \(right, right\)"):
        hand_index(rec, "right")


def _two_hand_estimate() -> np.ndarray:
    estimate = np.zeros((N, 64))
    estimate[:, 6] = 1.0
    estimate[2, 1] = 3.0  # the first hand's palm 3 m out, where the second hand is lost (NaN)
    estimate[:, 32:] = np.nan
    return estimate


@pytest.mark.parametrize(
    "change, field, words",
    [
        ({"extras": {"seq": np.arange(N - 1)}}, "extras/seq", r"expected 6 frames, got shape \(5,\)"),
        ({"extras": {"name": np.array(["a"] * N)}}, "extras/name", "expected numbers, got dtype <U1"),
        ({"extras": {"estimate": np.zeros((N, 0))}}, "extras/estimate", r"expected \(6, 32 per hand\) pose vectors"),
        ({"extras": {"estimate": _two_hand_estimate()}}, "extras/estimate", "a palm coordinate of 3 m in a finite est"),
        ({"attrs": {"coil_pitch_m": -0.02}}, "coil_pitch_m", "expected a positive length in m, got -0.02"),
        ({"attrs": {"rate_hz": 1e6 + 0.5}}, "rate_hz", r"expected a frame rate in 1/s \(0 to 1e6\], got 1000000.5"),
        (
            {"attrs": {"marker_frequencies_hz": [0.0]}},
            "marker_frequencies_hz",
            r"expected positive frequencies in Hz, got \[0.0",
        ),
        (
            {"attrs": {"marker_frequencies_hz": [1e9]}},
            "marker_frequencies_hz",
            r"expected positive frequencies in Hz, got \[1",
        ),
        ({"attrs": {"marker_frequencies_hz": [1e3, 2e3]}}, "marker_frequencies_hz", "2 frequencies for 1 marker"),
    ],
)
def test_validate_names_the_extra_or_attribute_and_its_value(change, field, words):
    """An extra of the wrong length or of text, an estimate of no columns, a first hand's palm 3 m out where the
    second is NaN (each hand's frames are judged alone), a negative coil pitch, a rate just over 1e6 /s, a marker
    frequency of 0 or 1e9 Hz (the open bounds), two frequencies for one marker: named with the source."""
    from maghand.io.recording import validate

    with pytest.raises(RecordingError, match=rf"^take\.h5: field '{field}': {words}"):
        validate(_broken(**change), source="take.h5")


@pytest.mark.parametrize("field", ["pose_true", "extras/seq"])
def test_a_damaged_chunk_of_pose_true_or_an_extra_names_the_file_and_the_field(tmp_path, field):
    """The first gzip chunk of ``pose_true`` or of an extra zeroed (a damaged disk): a RecordingError naming the
    file and the field by its full name (``extras/seq``, not ``seq``)."""
    from maghand.io.recording import load, save

    seq = np.random.default_rng(1).normal(size=N)
    path = save(recording(pose_true=_pose_at(0, 0.1), attrs=dict(ATTRS), extras={"seq": seq}), tmp_path / "d.h5")
    with h5py.File(path, "r") as f:
        info = f[field].id.get_chunk_info(0)
    data = bytearray(path.read_bytes())
    data[info.byte_offset : info.byte_offset + info.size] = bytes(info.size)
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"d\.h5: field '{field}': cannot be read: the file is damaged"):
        load(path)


def test_a_streamed_file_whose_pose_true_is_shortest_keeps_only_its_frames(tmp_path):
    """``pose_true`` counts among the fields a flush may have left short: N - 1 of its frames, N of the rest,
    load as N - 1 frames."""
    from maghand.io.recording import load

    rec = load(_write(tmp_path / "p.h5", incremental=True, pose_true=recording().pose[: N - 1]))
    assert rec.n_frames == N - 1 and rec.pose_true.shape == (N - 1, 32)


# issue 39, mutmut io/hdf5 (lead): the regular-file check called alone, with its defaults


def test_the_regular_file_check_names_what_the_path_is_with_its_defaults(tmp_path):
    """check_regular_file with its default error and noun (HDF5Error, "HDF5 file"): a missing file, a path through
    a file (the OS's own reason), a directory, a FIFO and a character device (/dev/null) each refused by name;
    a regular file passes."""
    import os

    from maghand.io.hdf5 import HDF5Error, check_regular_file

    (tmp_path / "plain.h5").write_bytes(b"x")
    os.mkfifo(tmp_path / "fifo.h5")
    check_regular_file(tmp_path / "plain.h5")  # a regular file: no error
    cases = (
        (tmp_path / "none.h5", "none.h5: no such HDF5 file$"),
        (tmp_path / "plain.h5" / "inner.h5", r"inner.h5: cannot be read \(Not a directory\)$"),
        (tmp_path, "a directory, not a HDF5 file$"),
        (tmp_path / "fifo.h5", "fifo.h5: a FIFO, not a HDF5 file$"),
        (os.devnull, "null: not a regular file, not a HDF5 file$"),
    )
    for path, words in cases:
        with pytest.raises(HDF5Error, match=words):
            check_regular_file(path)
