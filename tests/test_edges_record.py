"""The recorder's alignment (maghand.record.align) at its edges, against values computed here: the gap limit
inclusive on both sides of it, a frame exactly at the first or the last sample, a sample flagged valid with a
missing value, one valid sample alone, and the two sources' validity kept apart in the merged pose."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.record.align import Columns, align, merge_pose

LINEAR = Columns(linear=(0,))


def test_the_gap_limit_is_inclusive():
    times, values, valid = np.array([0.0, 0.25, 0.5]), np.array([[0.0], [1.0], [3.0]]), np.ones(3, bool)
    frames = np.array([0.125, 0.375])
    out = align(frames, times, values, valid, LINEAR, max_gap_s=0.25)
    assert out.valid.all()
    np.testing.assert_allclose(out.values[:, 0], [0.5, 2.0])
    assert not align(frames, times, values, valid, LINEAR, max_gap_s=0.25 * (1 - 1e-9)).valid.any()


def test_frames_exactly_at_the_first_and_last_sample_take_them_as_they_are():
    times, values = np.array([1.0, 2.0, 3.0]), np.array([[10.0], [20.0], [30.0]])
    out = align(np.array([1.0, 3.0, 3.0 + 1e-9, 1.0 - 1e-9]), times, values, np.ones(3, bool), LINEAR, 1.5)
    np.testing.assert_array_equal(out.valid, [True, True, False, False])
    np.testing.assert_array_equal(out.values[:2, 0], [10.0, 30.0])
    np.testing.assert_allclose(out.gap_s, [0.0, 0.0, 1e-9, 1e-9], atol=1e-15)


def test_a_sample_flagged_valid_with_a_missing_value_invalidates_its_brackets_only():
    times = np.arange(5) * 0.1
    values = np.array([[0.0], [1.0], [np.nan], [3.0], [4.0]])
    frames = np.array([0.05, 0.15, 0.25, 0.35])
    out = align(frames, times, values, np.ones(5, bool), LINEAR, 0.2)
    np.testing.assert_array_equal(out.valid, [True, False, False, True])
    np.testing.assert_allclose(out.values[[0, 3], 0], [0.5, 3.5])
    assert np.isnan(out.values[1:3]).all()


def test_one_valid_sample_alone_gives_its_own_frame_only():
    out = align(
        np.array([0.1, 0.2, 0.3]),
        np.array([0.2]),
        np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0]]),
        np.ones(1, bool),
        Columns(linear=(0, 1, 2), quaternion=3),
        1.0,
    )
    np.testing.assert_array_equal(out.valid, [False, True, False])
    np.testing.assert_array_equal(out.values[1], [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("palm_ok, fingers_ok", [(True, False), (False, True)])
def test_a_merged_frame_is_valid_only_where_both_sources_are_and_keeps_each_ones_values(palm_ok, fingers_ok):
    frames = np.array([0.5])
    times = np.array([0.0, 1.0])
    palm = (
        times,
        np.array([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0], [0.2, 0.0, 0.1, 0.0, 0.0, 0.0, -1.0]]),
        np.full(2, palm_ok),
    )
    fingers = (times, np.array([np.full(25, 10.0), np.full(25, 30.0)]), np.full(2, fingers_ok))
    pose, valid, opti, leap = merge_pose(frames, palm, fingers, 2.0, 2.0)
    assert not valid.any() and opti.valid[0] == palm_ok and leap.valid[0] == fingers_ok
    if palm_ok:
        np.testing.assert_allclose(pose[0, :7], [0.1, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0], atol=1e-12)  # w >= 0
        assert np.isnan(pose[0, 7:]).all()
    else:
        np.testing.assert_allclose(pose[0, 7:], 20.0)
        assert np.isnan(pose[0, :7]).all()
