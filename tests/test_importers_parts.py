"""The importers of sessions recorded elsewhere (maghand.record.importers) in their parts, on small files written
here: an IM3D log with a raw frame and a rejected one, Leap logs whose tracked flags and empty cells disagree, a
Motive CSV that lacks a row, a capture from the tracker alone, and what an imported recording says of its sources.
The merge onto the frames is tested on a whole session in tests/test_recorder_parts.py."""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
import pytest

from maghand.forward.hand import HandModel
from maghand.forward.physics import MarkerSet
from maghand.io import protocol
from maghand.io.recording import RecordingError
from maghand.live.emulator import packets
from maghand.pose import FINGER_NAMES, FINGERS
from maghand.record import importers, leap

FREQUENCIES = list(MarkerSet().frequencies_hz)


def frame_volts(k: int) -> np.ndarray:
    rng = np.random.default_rng(k)
    return rng.uniform(-2e-3, 2e-3, (7, 32))


def im3d_log(path, kinds):
    """A byte log of frames 0.. of the given kinds ("demod", "raw", "nan"), 1/60 s apart from 5 s of device time."""
    out = b""
    for k, kind in enumerate(kinds):
        volts = frame_volts(k)
        if kind == "nan":
            volts = volts.copy()
            volts[0, 0] = np.nan
        frame_type = protocol.FRAME_RAW if kind == "raw" else protocol.FRAME_DEMODULATED
        out += packets(volts, FREQUENCIES, frame_type, k, 5_000_000 + round(k * 1e6 / 60))
    path.write_bytes(out)
    return path


def test_an_im3d_log_demodulates_raw_frames_and_skips_rejected_ones_naming_the_file(tmp_path, caplog):
    path = im3d_log(tmp_path / "capture.bin", ["demod", "raw", "nan", "demod"])
    with caplog.at_level(logging.WARNING):
        times, seqs, volts = importers.read_im3d_log(path, FREQUENCIES)
    assert list(seqs) == [0, 1, 3] and volts.dtype == np.float32 and volts.shape == (3, 7, 32)
    np.testing.assert_allclose(times, 5.0 + np.array([0, 1, 3]) / 60, atol=1e-6)
    np.testing.assert_allclose(volts[0], frame_volts(0), rtol=1e-6)
    np.testing.assert_allclose(volts[1], frame_volts(1), atol=4 * protocol.RAW_VOLTS_PER_LSB)  # demodulated
    assert any("capture.bin" in r.getMessage() and "frame 2" in r.getMessage() for r in caplog.records)


def test_a_capture_from_the_tracker_alone_has_its_frames_no_truth_and_says_where_it_came_from(tmp_path, caplog):
    path = im3d_log(tmp_path / "alone.bin", ["demod", "demod", "demod"])
    with caplog.at_level(logging.WARNING):
        rec = importers.import_session(path, None, None, hand="left")
    assert rec.n_frames == 3 and np.all(np.isnan(rec.pose)) and rec.valid.dtype == bool and not rec.valid.any()
    np.testing.assert_allclose(rec.time, np.arange(3) / 60, atol=1e-6)
    assert rec.attrs["source"] == "maghand.record.importers" and rec.attrs["hand"] == "left"
    assert rec.attrs["imported_from"] == {"im3d": str(path)}
    assert set(rec.extras) == {"sequence", "device_time_s"}
    np.testing.assert_array_equal(rec.extras["sequence"], [0.0, 1.0, 2.0])
    assert rec.extras["sequence"].dtype == float
    np.testing.assert_allclose(rec.extras["device_time_s"], 5.0 + np.arange(3) / 60, atol=1e-6)
    assert [r.getMessage() for r in caplog.records if r.name == "maghand.record.importers"] == [
        f"{path}: no Motive CSV or Leap log: the recording holds the tracker's frames without ground truth "
        "(pose NaN, valid false); 'maghand estimate --recording' gives their poses"
    ]


def test_the_marker_frequencies_given_are_the_recordings(tmp_path):
    path = im3d_log(tmp_path / "alone.bin", ["demod", "demod"])
    custom = [f + 1000.0 for f in FREQUENCIES]
    assert importers.import_session(path, None, None, frequencies_hz=custom).attrs["marker_frequencies_hz"] == custom
    assert importers.import_session(path, None, None).attrs["marker_frequencies_hz"] == FREQUENCIES


@pytest.mark.parametrize("given", ["motive", "leap"])
def test_one_optical_log_without_the_other_is_refused_saying_both_or_neither(tmp_path, given):
    path = im3d_log(tmp_path / "frames.bin", ["demod"])
    motive = tmp_path / "take.csv" if given == "motive" else None
    leap_log = tmp_path / "leap.csv" if given == "leap" else None
    with pytest.raises(ValueError) as err:
        importers.import_session(path, motive, leap_log)
    assert str(err.value) == (
        "give the Motive CSV and the Leap log together (the ground truth needs the palm and the fingers), "
        "or neither (a capture from the tracker alone)"
    )


def unity_table(n: int, tracked=None) -> pd.DataFrame:
    table = {"timestamp_us": (1_000_000 + np.arange(n) * 9091).astype(np.int64)}
    if tracked is not None:
        table["tracked"] = np.asarray(tracked, int)
    table.update({name: np.full(n, 10.0) for name in FINGER_NAMES})
    return pd.DataFrame(table)


def test_a_leap_frame_is_tracked_only_where_it_says_so_and_every_angle_is_there(tmp_path):
    table = unity_table(4, tracked=[1, 1, 0, 1])
    table.loc[1, FINGER_NAMES[3]] = np.nan  # tracked=1, but a cell empty
    table.to_csv(tmp_path / "leap.csv", index=False)
    times, angles, tracked = importers.read_leap_log(tmp_path / "leap.csv", HandModel())
    assert list(tracked) == [True, False, False, True]
    np.testing.assert_allclose(times, 1.0 + np.arange(4) * 9091e-6)
    np.testing.assert_allclose(angles[0], 10.0)


def test_a_bone_log_row_with_its_palm_but_no_bones_is_not_tracked(tmp_path):
    from maghand.classical.ik import default_start

    hand = HandModel()
    pose = np.repeat(default_start(hand)[None], 3, axis=0)
    palm, bones = leap.bones_from_pose(pose, hand)
    columns = {f"palm_q{c}": palm[:, i] for i, c in enumerate("xyzw")}
    for f, finger in enumerate(FINGERS):
        for b, bone in enumerate(leap.BONES):
            columns.update({f"{finger}_{bone}_q{c}": bones[:, f, b, i] for i, c in enumerate("xyzw")})
    table = pd.DataFrame({"time_s": [0.0, 0.01, 0.02], **columns})
    table.loc[1, [c for c in columns if not c.startswith("palm_")]] = np.nan  # the palm seen, the fingers not
    table.to_csv(tmp_path / "bones.csv", index=False)
    _, angles, tracked = importers.read_leap_log(tmp_path / "bones.csv", hand)
    assert list(tracked) == [True, False, True] and np.all(np.isnan(angles[1]))


def test_a_leap_json_list_may_start_after_white_space(tmp_path):
    entries = [
        leap.encode_frame(k, 1_000_000 + k * 9091, "right", True, "unity", angles_deg=np.full(25, 5.0))
        for k in range(2)
    ]
    (tmp_path / "leap.json").write_text("\n  [" + ",".join(e.decode() for e in entries) + "]\n")
    times, _, tracked = importers.read_leap_log(tmp_path / "leap.json", HandModel())
    assert len(times) == 2 and tracked.all()


def motive_lines(name_row: bool = True) -> list[str]:
    lines = [
        "Format Version,1.23,Take Name,take,Rotation Type,Quaternion,Length Units,Meters",
        "",
        ",Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body",
    ]
    if name_row:
        lines.append(",Name,palm,palm,palm,palm,palm,palm,palm")
    lines += [
        ",ID,1,1,1,1,1,1,1",
        ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position",
        "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z",
        "0,0.0,0,0,0,1,0.01,0.12,0.02",
        "1,0.01,0,0,0,1,0.01,0.12,0.02",
    ]
    return lines


def test_a_motive_csv_without_its_name_row_is_refused_saying_which_rows_it_needs(tmp_path):
    path = tmp_path / "take.csv"
    path.write_text("\n".join(motive_lines()) + "\n")
    times, values, valid = importers.read_motive_csv(path)
    assert list(times) == [0.0, 0.01] and valid.all()
    path.write_text("\n".join(motive_lines(name_row=False)) + "\n")
    with pytest.raises(RecordingError) as err:
        importers.read_motive_csv(path)
    assert str(err.value) == f"{path}: field 'header': missing the Type, Name or 'Frame, Time' rows"


def test_an_empty_or_foreign_csv_is_not_a_motive_export(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(RecordingError) as err:
        importers.read_motive_csv(empty)
    assert str(err.value) == f"{empty}: field 'Format Version': not a Motive CSV export (first row [])"
    foreign = tmp_path / "foreign.csv"
    foreign.write_text("a,b,c,d,e\n1,2,3,4,5\n")
    with pytest.raises(RecordingError) as err:
        importers.read_motive_csv(foreign)
    assert str(err.value) == (
        f"{foreign}: field 'Format Version': not a Motive CSV export (first row ['a', 'b', 'c', 'd'])"
    )


def test_a_rigid_body_without_a_rotation_column_is_refused_naming_the_column(tmp_path):
    lines = motive_lines()
    lines[5] = ",,Rotation,Rotation,Rotation,Marker,Position,Position,Position"  # W is not the palm's rotation
    path = tmp_path / "take.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError) as err:
        importers.read_motive_csv(path)
    assert str(err.value) == f"{path}: field 'Rotation W': no such column for rigid body 'palm'"


def test_an_imported_session_names_its_files_and_offsets_and_keeps_each_frames_counters(tmp_path):
    """The three logs given: the attributes name each file and both offsets; the extras carry each frame's
    sequence number and device time and each device's validity and gap."""
    frames = im3d_log(tmp_path / "frames.bin", ["demod"] * 6)
    motive = tmp_path / "take.csv"
    lines = motive_lines()[:-2] + [f"{k},{4.95 + k / 120:.6f},0,0,0,1,0.01,0.12,0.02" for k in range(24)]
    motive.write_text("\n".join(lines) + "\n")
    table = unity_table(20)
    table["timestamp_us"] = (4_950_000 + np.arange(20) * 9091).astype(np.int64)
    table.to_csv(tmp_path / "leap.csv", index=False)
    rec = importers.import_session(frames, motive, tmp_path / "leap.csv", motive_offset_s=0.0, leap_offset_s=0.0)
    assert rec.attrs["imported_from"] == {
        "im3d": str(frames),
        "motive": str(motive),
        "leap": str(tmp_path / "leap.csv"),
        "motive_offset_s": 0.0,
        "leap_offset_s": 0.0,
    }
    assert set(rec.extras) == {
        "sequence",
        "device_time_s",
        "optitrack_valid",
        "leap_valid",
        "optitrack_gap_s",
        "leap_gap_s",
    }
    np.testing.assert_array_equal(rec.extras["sequence"], np.arange(6.0))
    np.testing.assert_allclose(rec.extras["device_time_s"], 5.0 + np.arange(6) / 60, atol=1e-6)
    for key in ("optitrack_valid", "leap_valid"):
        assert rec.extras[key].dtype == float and set(np.unique(rec.extras[key])) <= {0.0, 1.0}
    assert rec.extras["optitrack_valid"].all() and rec.extras["leap_valid"].all() and rec.valid.all()
    shifted = importers.import_session(frames, motive, tmp_path / "leap.csv", motive_offset_s=0.5)
    assert shifted.attrs["imported_from"]["motive_offset_s"] == 0.5 and not shifted.valid.any()


def test_by_default_the_clocks_are_aligned_and_a_gap_over_30_ms_leaves_its_frames_without_truth(tmp_path):
    """Offsets default to none (the same recording as offsets of 0 given); a Leap log and a Motive CSV each with a
    60 ms hole: the IM3D frames inside either have no truth at the default largest gaps (30 ms), and do at 100 ms."""
    frames = im3d_log(tmp_path / "frames.bin", ["demod"] * 12)
    motive = tmp_path / "take.csv"
    motive_t = 4.95 + np.arange(40) / 120
    motive_t[25:] += 0.06  # and a 60 ms hole in the palm's samples after 5.158 s
    lines = motive_lines()[:-2] + [f"{k},{t:.6f},0,0,0,1,0.01,0.12,0.02" for k, t in enumerate(motive_t)]
    motive.write_text("\n".join(lines) + "\n")
    table = unity_table(40)
    stamps = 4_950_000 + np.arange(40) * 9091
    stamps[12:] += 60_000  # a 60 ms hole after 5.05 s
    table["timestamp_us"] = stamps.astype(np.int64)
    table.to_csv(tmp_path / "leap.csv", index=False)
    default = importers.import_session(frames, motive, tmp_path / "leap.csv")
    told = importers.import_session(frames, motive, tmp_path / "leap.csv", motive_offset_s=0.0, leap_offset_s=0.0)
    np.testing.assert_array_equal(default.valid, told.valid)
    assert default.attrs["imported_from"]["leap_offset_s"] == 0.0
    t = default.extras["device_time_s"]
    inside = (t > 5.0501) & (t < 5.119)  # between the Leap samples at 5.050 and 5.119 s
    palm_hole = (t > motive_t[24] + 1e-4) & (t < motive_t[25])
    assert inside.any() and palm_hole.any()
    np.testing.assert_array_equal(default.valid, ~inside & ~palm_hole)
    wide = importers.import_session(frames, motive, tmp_path / "leap.csv", leap_gap_s=0.1, optitrack_gap_s=0.1)
    assert wide.valid.all()
