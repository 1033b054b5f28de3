"""maghand.live.scoring's choices on their less-taken sides, against values computed here: which frames are
scored (a truth gap, an invalid estimate, a non-finite one, ``include_invalid``), the full-history frames at
their boundary, the counts, which truth and which estimate a recording gives (every branch), and the refusals."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from maghand.io.recording import HISTORY, Recording
from maghand.live.scoring import ScoreError, recorded_estimate, score, truth_of

N = 10


def identity(n: int = N) -> np.ndarray:
    pose = np.zeros((n, 32))
    pose[:, 6] = 1.0
    return pose


def offsets(values: np.ndarray) -> np.ndarray:
    """Estimates whose palm is ``values`` (m) off the identity truth along x, all else exact."""
    estimate = identity(len(values))
    estimate[:, 0] = values
    return estimate


def test_the_scored_frames_are_those_with_a_valid_truth_and_a_valid_finite_estimate():
    """Errors 1..10 mm; frame 2 has no truth, frame 7 an invalid estimate, frame 9 a NaN one flagged valid."""
    estimate = offsets(0.001 * np.arange(1, N + 1))
    estimate[9, 4] = np.nan
    truth_valid = np.arange(N) != 2
    estimate_valid = np.arange(N) != 7
    report, frames, errors = score(estimate, estimate_valid, identity(), truth_valid)
    assert list(frames) == [0, 1, 3, 4, 5, 6, 8]
    mm = 0.001 * (frames + 1)
    np.testing.assert_allclose(errors["palm_position_m"], mm, atol=1e-15)
    assert report["palm_position_m"]["median"] == pytest.approx(np.median(mm))
    full = frames >= HISTORY  # frame 5 is the first with HISTORY frames before it
    assert report["full_history"]["palm_position_m"]["median"] == pytest.approx(np.median(mm[full]))
    assert report["full_history"]["palm_position_m"]["n"] == 3
    assert report["frames"] == {"total": N, "with_truth": 9, "estimate_valid": 7, "scored": 7}

    report, frames, _ = score(estimate, estimate_valid, identity(), truth_valid, include_invalid=True)
    assert list(frames) == [0, 1, 3, 4, 5, 6, 7, 8]  # the invalid estimate in, the NaN one still out
    assert report["palm_position_m"]["median"] == pytest.approx(np.median(0.001 * (frames + 1)))
    assert report["frames"]["estimate_valid"] == 7 and report["frames"]["scored"] == 8


def test_full_history_starts_at_frame_history_and_is_empty_before_it():
    estimate = offsets(0.001 * np.arange(1, N + 1))
    early = np.arange(N) < HISTORY  # frames 0..4: none saw a full history
    report, _, _ = score(estimate, np.ones(N, bool), identity(), early)
    assert report["full_history"] == {} and report["palm_position_m"]["n"] == HISTORY
    one_more = np.arange(N) <= HISTORY
    report, _, _ = score(estimate, np.ones(N, bool), identity(), one_more)
    assert report["full_history"]["palm_position_m"]["n"] == 1
    assert report["full_history"]["palm_position_m"]["median"] == pytest.approx(0.001 * (HISTORY + 1))


def test_a_single_scored_frame_and_none_at_all():
    estimate = offsets(np.full(N, 0.002))
    lone = np.arange(N) == N - 1  # the last frame alone
    report, frames, _ = score(estimate, lone, identity(), np.ones(N, bool))
    assert list(frames) == [N - 1] and report["palm_position_m"]["median"] == pytest.approx(0.002)
    with pytest.raises(ScoreError, match=r"valid ground truth \(4 frames\) and a valid estimate \(6 frames\)"):
        score(estimate, np.arange(N) >= 4, identity(), np.arange(N) < 4)


def estimate_of(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """The estimate a recording holds and its validity (it must hold one)."""
    out = recorded_estimate(rec)
    assert out is not None
    return out


def rec_of(**change: Any) -> Recording:
    arrays: dict[str, Any] = {
        "time": np.arange(N) / 100.0,
        "voltages": np.zeros((N, 1, 32)),
        "pose": identity(),
        "valid": np.ones(N, bool),
    }
    arrays.update(change)
    return Recording(**arrays)


def test_each_truth_is_the_one_named():
    exact = identity()
    exact[:, 1] = 0.05
    recorded = rec_of(pose_true=exact, valid=np.arange(N) != 3)
    pose, valid, kind = truth_of(recorded)
    assert kind == "exact" and pose[0, 1] == 0.05 and valid.all()
    pose, valid, kind = truth_of(recorded, "recorded")
    assert kind == "recorded" and pose[0, 1] == 0.0 and list(np.flatnonzero(~valid)) == [3]
    with pytest.raises(ScoreError, match="no pose_true .* give --truth recorded"):
        truth_of(rec_of(), "exact")
    with pytest.raises(ScoreError, match="unknown truth 'best'; expected one of auto, exact, recorded$"):
        truth_of(rec_of(), "best")
    with pytest.raises(ScoreError, match="no frame has a valid ground-truth pose"):
        truth_of(rec_of(valid=np.zeros(N, bool)))


def test_maghand_estimates_output_is_scored_against_its_inputs_pose():
    """A file of ``maghand estimate``: the truth is extras/input_pose where input_valid (or where finite when it
    has no input_valid), the estimate its extras/estimate where its own valid and finite."""
    source = identity()
    source[:, 2] = 0.1
    source[6, 0] = np.nan
    input_valid = (np.arange(N) != 1).astype(np.int8)
    estimate = identity()
    estimate[8, 5] = np.nan
    rec = rec_of(
        valid=np.arange(N) != 4,
        extras={"input_pose": source, "input_valid": input_valid, "estimate": estimate},
    )
    pose, valid, kind = truth_of(rec)
    assert kind == "recorded" and pose[0, 2] == 0.1 and list(np.flatnonzero(~valid)) == [1, 6]
    rec.extras.pop("input_valid")
    assert list(np.flatnonzero(~truth_of(rec)[1])) == [6]
    pose, flags = estimate_of(rec)
    assert pose.shape == (N, 32) and list(np.flatnonzero(~flags)) == [4, 8]


def test_a_live_recordings_estimate_is_its_first_hands_with_that_hands_validity():
    estimate = np.concatenate([identity(), identity()], axis=1)
    estimate[:, 0] = 0.01  # the first hand
    estimate[:, 32] = 0.02
    estimate[2, 3] = np.nan
    flags = np.ones((N, 2), np.int8)
    flags[5, 0] = 0  # the first hand invalid at frame 5, the second at frame 6
    flags[6, 1] = 0
    rec = rec_of(extras={"estimate": estimate, "estimate_valid": flags})
    pose, valid = estimate_of(rec)
    assert pose.shape == (N, 32) and np.all(pose[:, 0] == 0.01)
    assert list(np.flatnonzero(~valid)) == [2, 5]
    rec.extras.pop("estimate_valid")
    assert list(np.flatnonzero(~estimate_of(rec)[1])) == [2]
    assert recorded_estimate(rec_of()) is None


def rotated_about_z(degrees: float, n: int = N) -> np.ndarray:
    """Identity poses turned ``degrees`` about z (quaternion xyzw written out: sin and cos of the half angle)."""
    pose = identity(n)
    half = np.radians(degrees) / 2
    pose[:, 5], pose[:, 6] = np.sin(half), np.cos(half)
    return pose


def test_the_score_table_and_line_show_each_statistic_under_its_own_column():
    """Palm errors 1..10 mm, a 10 degree turn, finger errors 0.5 (k + 1) degrees at frame k: the medians 5.5 mm,
    10 degrees and 2.75 degrees; numpy's linear p90 1 + 0.9 x 9 = 9.1 mm and 0.5 x 9.1 = 4.55 degrees; the full
    history (frames 5..9: 6..10 mm, 3..5 degrees) medians 8 mm and 4 degrees; the paper's median beside ours; the line's rotation in degrees."""
    import re

    from maghand.live.scoring import medians_line, tables

    estimate = rotated_about_z(10.0)
    estimate[:, 0] = 0.001 * np.arange(1, N + 1)
    estimate[:, 7:] = 0.5 * np.arange(1, N + 1)[:, None]
    report, _, _ = score(estimate, np.ones(N, bool), identity(), np.ones(N, bool))
    lines = tables(report)
    assert "| palm position (mm) | 5.5 | 9.1 | 8 | 0.4 |" in lines
    assert "| palm rotation (°) | 10 | 10 | 10 |  |" in lines
    assert "| finger angles (°) | 2.75 | 4.55 | 4 | 2.07 |" in lines  # full history: 0.5 x (6..10), median 4
    assert "| thumb | 2.75 | 4.55 |" in lines and "| little | 2.75 | 4.55 |" in lines
    line = medians_line(report)
    assert line.startswith("median errors over 10 frames: palm position 5.5 mm, rotation ")
    assert re.search(r"rotation \S+ \(quaternion distance\) = 10°, finger angles 2.75°$", line)


def test_the_score_tables_name_their_columns_and_stand_apart():
    """The column names a reader (or a script reading the Markdown) goes by, each table's separator row, and one
    blank line between the measures and the fingers."""
    from maghand.live.scoring import tables

    report, _, _ = score(rotated_about_z(10.0), np.ones(N, bool), identity(), np.ones(N, bool))
    lines = tables(report)
    assert lines[:2] == ["| measure | median | p90 | median, full history | paper: median |", "|---|---|---|---|---|"]
    blank = lines.index("")
    assert blank == 2 + 4 and lines[blank + 1 : blank + 3] == ["| finger | median (°) | p90 (°) |", "|---|---|---|"]
    assert len(lines) == blank + 3 + 5  # the five fingers


def test_a_short_scores_table_leaves_the_full_history_column_empty():
    """Only frames before HISTORY have a truth: no frame saw its full history, so that column is empty."""
    from maghand.live.scoring import tables

    report, _, _ = score(rotated_about_z(4.0), np.ones(N, bool), identity(), np.arange(N) < HISTORY)
    assert "| palm rotation (°) | 4 | 4 |  |  |" in tables(report)


def test_validity_given_as_numbers_counts_any_nonzero_as_valid():
    """Flags another tool wrote as numbers (an int8 column: 0, 1, 2): any nonzero value is valid, as bool() reads
    it, for the truth and the estimate alike (a bitwise & of 2 with True would be 0)."""
    truth = identity()
    estimate = identity()
    estimate[:, 0] += 0.002
    flags = np.array([1, 2, 0, 1, 2, 2, 1, 0, 1, 2], np.int8)
    report, frames, _ = score(estimate, flags, truth, flags)
    assert list(frames) == list(np.flatnonzero(flags))
    assert report["frames"]["with_truth"] == report["frames"]["estimate_valid"] == report["frames"]["scored"] == 8
    pose_true, valid, kind = truth_of(rec_of(pose_true=truth))
    assert kind == "exact" and valid.dtype == bool and valid.all() and valid.shape == (N,)


def estimate_source(tmp_path, pose_true: bool = False):
    """A recording of N frames whose pose is finite everywhere but flagged invalid at frame 2, with an old
    adapter estimate and device times in its extras; and what maghand.live.chunked gives for it: the estimate's
    palm x k mm at frame k, invalid at frames 4 and 7."""
    from maghand.io.recording import save

    source = identity()
    source[:, 2] = 0.1
    truth = identity() if pose_true else None
    rec = Recording(
        np.arange(N) / 100.0,
        np.full((N, 1, 32), 1e-3),
        source,
        np.arange(N) != 2,
        truth,
        {
            "marker_frequencies_hz": [1000.0],
            "coil_pitch_m": 0.02,
            "coil_radius_m": 0.005,
            "source": "t",
            "hand": "right",
        },
        {"device_time_s": 5.0 + np.arange(N) / 100.0, "estimate": np.zeros((N, 32))},
    )
    path = save(rec, tmp_path / "in.h5")
    estimate = identity()
    estimate[:, 0] = 0.001 * np.arange(N)
    out = {
        "pose": estimate,
        "valid": ~np.isin(np.arange(N), [4, 7]),
        "residual": np.arange(N) * 1.0,
        "position_std_m": np.arange(N) * 1e-4,
    }
    return path, rec, out


def test_maghand_estimates_output_keeps_the_input_and_writes_the_estimate_where_valid(tmp_path, monkeypatch):
    """Copied in slices of 3 frames (the last one short): the input's time, voltages and other extras kept, its
    pose and flags under extras/input_*, the adapter's old estimate replaced; ``pose`` the estimate where valid and
    NaN where not, extras/estimate the estimate at every frame; the attributes the input's updated with the new
    ones (the estimate's side over the input's)."""
    from maghand.io.recording import load
    from maghand.live import estimate_output

    monkeypatch.setattr(estimate_output, "SLICE_FRAMES", 3)
    path, rec, out = estimate_source(tmp_path)
    estimate_output.write_estimate(path, tmp_path / "out.h5", out, {"estimator": "refined", "hand": "left"})
    written = load(tmp_path / "out.h5")
    np.testing.assert_array_equal(written.time, rec.time)
    np.testing.assert_array_equal(written.voltages, rec.voltages)
    np.testing.assert_array_equal(written.valid, out["valid"])
    assert np.isnan(written.pose[[4, 7]]).all()
    keep = out["valid"]
    np.testing.assert_array_equal(written.pose[keep], out["pose"][keep])
    np.testing.assert_array_equal(written.extras["estimate"], out["pose"])  # every frame's, valid or not
    np.testing.assert_array_equal(written.extras["residual"], out["residual"])
    np.testing.assert_array_equal(written.extras["position_std_m"], out["position_std_m"])
    np.testing.assert_array_equal(written.extras["input_pose"], rec.pose)
    np.testing.assert_array_equal(written.extras["input_valid"], rec.valid)
    np.testing.assert_array_equal(written.extras["device_time_s"], rec.extras["device_time_s"])
    assert written.attrs["estimator"] == "refined" and written.attrs["source"] == "t"
    assert written.attrs["hand"] == "left"  # the estimate's side over the input's
    assert written.pose_true is None


def test_the_estimates_datasets_are_stored_as_recording_save_stores_them_and_a_scalar_extra_as_a_scalar(tmp_path):
    """Compressed (gzip 4) where maghand.io.recording.save compresses (voltages, pose, pose_true, extras), not where
    it does not (time, valid); an extra that is one value (written by another tool) copied as one, uncompressed
    (HDF5 refuses filters on a scalar); the attributes the input's, its format version the current one, a
    dictionary attribute as its JSON."""
    import h5py

    from maghand.io.recording import FORMAT_VERSION
    from maghand.live.estimate_output import write_estimate

    path, rec, out = estimate_source(tmp_path, pose_true=True)
    with h5py.File(path, "a") as f:
        f["extras/offset_s"] = 0.25
        f.attrs["format_version"] = FORMAT_VERSION - 1
    write_estimate(path, tmp_path / "out.h5", out, {"settings": {"lag": 3}})
    with h5py.File(path, "r") as saved, h5py.File(tmp_path / "out.h5", "r") as f:
        for name in ("time", "voltages", "pose", "valid", "pose_true", "extras/device_time_s"):
            assert (f[name].compression, f[name].compression_opts) == (
                saved[name].compression,
                saved[name].compression_opts,
            ), name
        assert saved["voltages"].compression == "gzip" and saved["time"].compression is None
        for name in ("estimate", "residual", "position_std_m", "input_pose", "input_valid"):
            assert (f[f"extras/{name}"].compression, f[f"extras/{name}"].compression_opts) == ("gzip", 4), name
        assert f["extras/offset_s"].shape == () and f["extras/offset_s"][()] == 0.25
        assert f["extras/offset_s"].compression is None
        assert f.attrs["format_version"] == FORMAT_VERSION and f.attrs["source"] == "t"
        assert json.loads(f.attrs["settings"]) == {"lag": 3}


def test_an_input_without_extras_is_estimated_and_viewed_by_its_own_pose(tmp_path):
    """A recording with no extras group at all (another tool's, or trimmed): written with the estimate's extras,
    and its truth view is its own pose and valid (no input_pose to prefer), all its frames."""
    import h5py

    from maghand.live.estimate_output import truth_view, write_estimate

    path, rec, out = estimate_source(tmp_path)
    with h5py.File(path, "a") as f:
        del f["extras"]
    view = truth_view(path)
    assert view.pose_true is None and view.extras == {} and view.n_frames == N
    np.testing.assert_array_equal(view.pose, rec.pose)
    np.testing.assert_array_equal(view.valid, rec.valid)
    write_estimate(path, tmp_path / "out.h5", out, {})
    with h5py.File(tmp_path / "out.h5", "r") as f:
        assert sorted(f["extras"]) == ["estimate", "input_pose", "input_valid", "position_std_m", "residual"]
    view = truth_view(tmp_path / "out.h5")
    assert sorted(view.extras) == ["input_pose", "input_valid"] and view.n_frames == N
    np.testing.assert_array_equal(view.extras["input_pose"], rec.pose)
    estimated = out["pose"].copy()
    estimated[~out["valid"]] = np.nan
    np.testing.assert_array_equal(view.pose, estimated)
    np.testing.assert_array_equal(view.valid, out["valid"])


def test_the_truth_view_of_a_simulated_recording_is_its_exact_pose_and_nothing_else(tmp_path):
    from maghand.live.estimate_output import truth_view

    path, rec, _ = estimate_source(tmp_path, pose_true=True)
    view = truth_view(path)
    assert view.extras == {} and view.n_frames == N and not hasattr(view, "pose")
    np.testing.assert_array_equal(view.pose_true, rec.pose_true)


@pytest.mark.parametrize("pose_true", [False, True])
def test_the_truth_view_of_an_estimates_output_is_its_inputs(tmp_path, pose_true):
    """maghand estimate's score of its own output: the input's pose where the input flagged it valid (frame 2 is
    finite but not valid: out), or the simulated exact pose at every frame where there is one."""
    from maghand.live.estimate_output import truth_view, write_estimate

    path, rec, out = estimate_source(tmp_path, pose_true)
    write_estimate(path, tmp_path / "out.h5", out, {})
    pose, valid, kind = truth_of(truth_view(tmp_path / "out.h5"))
    if pose_true:
        assert kind == "exact" and valid.all()
        np.testing.assert_array_equal(pose, identity())
    else:
        assert kind == "recorded" and list(np.flatnonzero(~valid)) == [2]
        np.testing.assert_array_equal(pose, rec.pose)
