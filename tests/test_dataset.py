import h5py
import numpy as np
import pytest

from maghand.angles import angle_difference_deg, to_leap_degrees, wrap_degrees
from maghand.io.recording import RecordingError, history_windows, load, save
from maghand.sim.simulator import Simulator


@pytest.fixture(scope="module")
def recording():
    return Simulator().session("paper", 400, seed=3)


def test_session_fields(recording):
    assert recording.voltages.shape == (400, 7, 32) and recording.voltages.dtype == np.float32
    assert recording.pose.shape == (400, 32) and recording.pose_true.shape == (400, 32)
    assert np.all(np.isnan(recording.pose[~recording.valid]))
    assert np.all(np.isfinite(recording.pose[recording.valid]))
    assert recording.attrs["source"] == "simulator" and recording.attrs["hand"] == "right"


def test_round_trip(tmp_path, recording):
    path = save(recording, tmp_path / "s.h5")
    back = load(path)
    np.testing.assert_array_equal(back.voltages, recording.voltages)
    np.testing.assert_array_equal(back.pose, recording.pose)
    np.testing.assert_array_equal(back.valid, recording.valid)
    assert back.attrs["simulator_config"]["snr_db"] == 40.0
    assert back.attrs["marker_frequencies_hz"] == recording.attrs["marker_frequencies_hz"]
    assert back.fingerprint() == recording.fingerprint()


def test_errors_name_file_and_field(tmp_path, recording):
    path = save(recording, tmp_path / "bad.h5")
    with h5py.File(path, "a") as f:
        v = f["voltages"][()]
        v[5, 2, 3] = np.nan
        del f["voltages"]
        f["voltages"] = v
    with pytest.raises(RecordingError, match=r"bad\.h5.*'voltages'.*frame 5, marker 2, coil 3"):
        load(path)
    with h5py.File(path, "a") as f:
        del f["voltages"]
        f["voltages"] = np.zeros((400, 7, 31), np.float32)
    with pytest.raises(RecordingError, match=r"bad\.h5.*'voltages'.*\(400, M, 32\)"):
        load(path)
    with h5py.File(path, "a") as f:
        del f["pose"]
    with pytest.raises(RecordingError, match=r"'pose': missing dataset"):
        load(path)
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    with pytest.raises(RecordingError, match="junk.h5: not a readable HDF5"):
        load(junk)
    with pytest.raises(RecordingError, match="no such recording"):
        load(tmp_path / "missing.h5")


def test_history_windows_oldest_first_with_padding():
    v = np.arange(8, dtype=float)[:, None] * np.ones((1, 3))
    w = history_windows(v, 5, "edge")
    assert w.shape == (8, 6, 3)
    np.testing.assert_array_equal(w[7, :, 0], [2, 3, 4, 5, 6, 7])
    np.testing.assert_array_equal(w[1, :, 0], [0, 0, 0, 0, 0, 1])
    z = history_windows(v + 1, 5, "zeros")
    np.testing.assert_array_equal(z[1, :, 0], [0, 0, 0, 0, 1, 2])


def test_leap_wrap_and_unwrap():
    angles = np.array([-179.5, -90.0, -0.1, 0.0, 45.0, 180.0])
    leap = to_leap_degrees(angles)
    assert np.all((leap >= 0) & (leap < 360))
    assert leap[2] == pytest.approx(359.9)
    np.testing.assert_allclose(wrap_degrees(leap), angles)
    assert angle_difference_deg(179.0, -179.0) == pytest.approx(2.0)


def test_ground_truth_noise_and_dropouts():
    sim = Simulator()
    rec = sim.session("paper", 6000, seed=11)
    gt = sim.config.ground_truth
    assert abs((~rec.valid).mean() - gt.dropout_fraction) < 0.02
    runs = np.diff(np.flatnonzero(np.diff(np.r_[1, rec.valid.astype(int), 1]) != 0))[::2]
    assert runs.mean() > 2  # dropouts come in bursts
    ok = rec.valid
    pos_err = rec.pose[ok, :3] - rec.pose_true[ok, :3]
    assert np.isclose(pos_err.std(), gt.position_std_m, rtol=0.1)
    finger_err = angle_difference_deg(rec.pose[ok, 7:], rec.pose_true[ok, 7:])
    assert 0.5 * gt.finger_std_deg < np.sqrt((finger_err**2).mean()) < 1.5 * gt.finger_std_deg


def test_leap_raw_export_unwraps_to_the_recorded_angles(tmp_path, recording):
    from maghand.net.preprocess import unwrap_leap_angles

    raw = recording.extras["finger_angles_leap_raw_deg"]
    ok = recording.valid
    assert np.all((raw[ok] >= 0) & (raw[ok] < 360)) and (raw[ok] > 180).any()  # negative angles really wrap
    np.testing.assert_allclose(unwrap_leap_angles(raw[ok]), recording.pose[ok, 7:], atol=1e-9)
    back = load(save(recording, tmp_path / "x.h5"))
    np.testing.assert_array_equal(back.extras["finger_angles_leap_raw_deg"], raw)


def _break(rec, field, value):
    import copy

    bad = copy.deepcopy(rec)
    if field.startswith("attrs."):
        bad.attrs[field[6:]] = value
    else:
        setattr(bad, field, value(getattr(bad, field)) if callable(value) else value)
    return bad


def _set(index, value):
    def change(array):
        array = np.array(array, copy=True)
        array[index] = value
        return array

    return change


@pytest.mark.parametrize(
    "field, change, words",
    [
        ("time", lambda t: t[:, None], "shape \\(N,\\)"),
        ("time", _set(10, 0.0), "increase strictly"),  # time going back
        ("time", lambda t: np.r_[t[:10], t[9], t[11:]], "increase strictly"),  # a repeated time
        ("voltages", lambda v: v[:, :, :31], "\\(\\d+, M, 32\\)"),
        ("voltages", _set((3, 1, 2), np.inf), "non-finite value at frame 3, marker 1, coil 2"),
        ("pose", lambda p: p[:, :31], "\\(\\d+, 32\\)"),
        ("valid", lambda v: v[:-1], "shape"),
        ("pose", _set((0, 20), np.nan), "non-finite value in a frame flagged valid"),
        ("pose", _set((0, 6), 0.995), "unit norm"),  # |q| off by a few 1e-3
        ("pose", _set((0, 20), 180.5), "\\(-180, 180\\]"),
        ("pose", _set((0, 20), -180.0), "\\(-180, 180\\]"),
        ("pose_true", lambda p: p[:-1], "expected shape"),
        ("extras", {"finger_angles_leap_raw_deg": np.zeros((3, 25))}, "frames"),
        ("attrs.coil_pitch_m", -0.04, "positive length"),
        ("attrs.coil_radius_m", True, "positive length"),
        ("attrs.marker_frequencies_hz", [100e3] * 6 + [-1.0], "positive frequencies"),
        ("attrs.marker_frequencies_hz", [100e3] * 6, "6 frequencies for 7 marker channels"),
    ],
)
def test_every_rule_of_the_recording_format_is_enforced(recording, field, change, words):
    """One broken rule at a time (docs/recording-format.md), in memory: the error names the source and field."""
    from maghand.io.recording import validate

    bad = _break(recording, field, change)
    name = field[6:] if field.startswith("attrs.") else field
    with pytest.raises(RecordingError, match=f"src: field '{name}.*{words}"):
        validate(bad, "src")
    validate(recording, "src")  # the unbroken one passes


def test_dropouts_have_the_stated_long_run_fraction_and_burst_length():
    """The two-state chain's stationary loss fraction is p_lose / (p_lose + p_recover) and its mean burst length
    1 / p_recover: both must come out as configured over a long run."""
    from maghand.sim.groundtruth import GroundTruthModel

    model = GroundTruthModel(dropout_fraction=0.1, dropout_mean_frames=5.0)
    valid = model.dropouts(300_000, np.random.default_rng(2))
    lost = ~valid
    starts = np.flatnonzero(lost[1:] & ~lost[:-1])
    assert abs(lost.mean() - 0.1) < 0.005
    assert abs(lost.sum() / max(len(starts), 1) - 5.0) < 0.25
