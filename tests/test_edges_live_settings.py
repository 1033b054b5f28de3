"""The live session's settings and the labels of a unit's own recording on the sides the default session does not
take: the field check's settings resolved for a unit with or without a profile keep what was given
(maghand.live.settings); the estimator labelled_windows builds (the recording's hand, the profile, free gains,
the runtime), its refusal of another marker count, and which frames its residual summary reads
(maghand.live.labels). The estimator is stood in: no run is opened, nothing is fitted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from maghand.io.recording import Recording
from maghand.live.labels import labelled_windows
from maghand.live.plausibility import DISTORTION_THRESHOLD, UNCALIBRATED_THRESHOLD
from maghand.live.settings import FieldCheck


def test_a_resolved_field_check_keeps_enabled_and_noise_and_takes_the_threshold_of_its_unit():
    """resolved(): ``enabled`` and ``noise_v`` as given (off stays off, a unit's noise stays its own); the threshold
    the one given, else DISTORTION_THRESHOLD with a profile and UNCALIBRATED_THRESHOLD without."""
    off = FieldCheck(enabled=False, noise_v=1.5e-4)
    assert off.resolved(True) == FieldCheck(False, 1.5e-4, DISTORTION_THRESHOLD)
    assert off.resolved(False) == FieldCheck(False, 1.5e-4, UNCALIBRATED_THRESHOLD)
    assert FieldCheck(True, None, 7.5).resolved(False) == FieldCheck(True, None, 7.5)
    assert DISTORTION_THRESHOLD != UNCALIBRATED_THRESHOLD


# --- labels of a unit's own recording: what the estimator is built with, what it labels ---------------------------

RUN = Path("runs/unit-7")  # a run's folder: the estimator is stood in, nothing is read


class FakeDevice:
    """A unit's profile whose correction doubles the volts (a stand-in, so that corrected windows can be told); in
    float64, as DeviceProfile.correct gives them."""

    def correct(self, volts):
        return 2.0 * np.asarray(volts, dtype=np.float64)


class FakeLive:
    """LiveEstimator stood in: records how labelled_windows built it; ``n_markers`` 7."""

    made: list = []

    def __init__(self, runs, device=None, runtime="auto", free_gains=False, **options):
        FakeLive.made.append({"runs": runs, "device": device, "runtime": runtime, "free_gains": free_gains})
        self.n_markers = 7
        self.device = None if device is None else FakeDevice()


def recording(n: int, attrs: dict, extras: dict | None = None, markers: int = 7) -> Recording:
    """``n`` frames, frame k's volts all k V (1e-3 V scale), a flat hand."""
    volts = 1e-3 * np.arange(n, dtype=float)[:, None, None] * np.ones((n, markers, 32))
    pose = np.tile(np.r_[0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0, np.zeros(25)], (n, 1))
    return Recording(np.arange(n) / 120, volts, pose, np.ones(n, bool), None, attrs, extras or {})


@pytest.fixture
def fake_estimate(monkeypatch):
    """labelled_windows with LiveEstimator and estimate_recording stood in; the fit (residual 1 on every frame,
    each frame valid, frame k's label its finger angles k degrees) and what estimate_recording was given."""
    import maghand.live.estimate
    import maghand.live.offline

    FakeLive.made = []
    monkeypatch.setattr(maghand.live.estimate, "LiveEstimator", FakeLive)
    state: dict = {"given": []}

    def estimate(rec, live):
        state["given"].append((rec, live))
        n = rec.n_frames
        pose = np.tile(rec.pose[0], (n, 1))
        pose[:, 7:] = np.arange(n)[:, None]
        fit = {"residual": np.ones(n), "valid": np.ones(n, bool), "pose": pose, "hand": "right"}
        fit.update(state.get("fit", {}))
        return fit

    monkeypatch.setattr(maghand.live.offline, "estimate_recording", estimate)
    return state


def test_labels_build_the_estimator_for_the_recordings_hand_with_the_profile_and_free_gains(fake_estimate):
    """A recording of the left hand with a profile: the estimator runs the run as the left hand on litert, with
    the profile and free marker gains (the default); the windows are the corrected volts (doubled here), float32
    as the network reads them, of each frame and the ``history`` before it, the recording and that estimator given to the offline estimate."""
    rec = recording(5, {"hand": "left"}, {"sequence": np.arange(5)})
    windows, labels, summary = labelled_windows(rec, RUN, 2.0, history=2, device="unit.json")
    assert FakeLive.made == [{"runs": {"left": RUN}, "device": "unit.json", "runtime": "litert", "free_gains": True}]
    ((given_rec, given_live),) = fake_estimate["given"]
    assert given_rec is rec and isinstance(given_live, FakeLive)
    assert windows.shape == (3, 3, 7, 32) and windows.dtype == np.float32
    np.testing.assert_allclose(windows[:, :, 0, 0], 2e-3 * np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]]), rtol=1e-6)
    np.testing.assert_array_equal(labels[:, 7], [2, 3, 4])
    assert summary["windows"] == 3 and summary["frames"] == 5


@pytest.mark.parametrize("hand", [None, "both", "Right"])
def test_labels_of_a_recording_of_no_single_named_hand_let_the_estimator_choose(fake_estimate, hand):
    """No ``hand`` attribute, or one that is not right/left: the run as ``auto``; free_gains=False is passed on;
    without a profile the windows are the recorded volts; without a ``sequence`` the frames are consecutive."""
    rec = recording(4, {} if hand is None else {"hand": hand})
    windows, _, _ = labelled_windows(rec, RUN, 2.0, history=1, free_gains=False)
    assert FakeLive.made == [{"runs": {"auto": RUN}, "device": None, "runtime": "litert", "free_gains": False}]
    np.testing.assert_allclose(windows[:, -1, 0, 0], 1e-3 * np.array([1, 2, 3]), rtol=1e-6)


def test_labels_of_the_right_hand_run_it_as_the_right_hand(fake_estimate):
    labelled_windows(recording(3, {"hand": "right"}), RUN, 2.0, history=1)
    assert FakeLive.made[0]["runs"] == {"right": RUN}


def test_labels_refuse_a_recording_of_another_marker_count_naming_it_and_both_counts(fake_estimate):
    """5 marker channels against a run of 7: ValueError naming the recording (its ``source``, else
    "recording") and both counts."""
    with pytest.raises(ValueError, match="^unit7.h5: 5 marker channels, the run reads 7$"):
        labelled_windows(recording(3, {"source": "unit7.h5"}, markers=5), RUN, 2.0, history=1)
    with pytest.raises(ValueError, match="^recording: 5 marker channels, the run reads 7$"):
        labelled_windows(recording(3, {}, markers=5), RUN, 2.0, history=1)


def test_the_residual_summary_and_quantile_read_valid_fitted_frames_only(fake_estimate):
    """Residuals 1, 2, 3, 4 on valid frames, 100 on an invalid one and NaN on a valid one: the median 2.5 and the
    90th percentile 3.7 are of 1-4 only (by hand: 1 + 0.9 * 3 = 3.7), and so is the quantile limit (0.5: 2.5);
    the frames kept are the valid ones within it from the history on."""
    fake_estimate["fit"] = {
        "residual": np.array([1.0, 2.0, 100.0, 3.0, np.nan, 4.0]),
        "valid": np.array([True, True, False, True, True, True]),
    }
    windows, labels, summary = labelled_windows(recording(6, {}), RUN, 0.5, history=1, residual_quantile=0.5)
    assert summary["residual_median"] == pytest.approx(2.5) and summary["residual_p90"] == pytest.approx(3.7)
    assert summary["residual_limit"] == pytest.approx(2.5) and summary["frames_fitted"] == 5
    np.testing.assert_array_equal(labels[:, 7], [1])  # frame 0 has no history; 2 invalid, 3 above the limit


def test_a_recording_with_no_valid_fit_gives_no_windows_and_a_summary_without_residuals(fake_estimate):
    """Every frame invalid: no window; the summary's keys all there, its residuals None, the limit max_residual
    (no quantile of nothing), the hand the fit's."""
    fake_estimate["fit"] = {"valid": np.zeros(4, bool), "hand": "left"}
    windows, labels, summary = labelled_windows(recording(4, {}), RUN, 3.0, history=1, residual_quantile=0.5)
    assert windows.shape == (0, 2, 7, 32) and labels.shape == (0, 32)
    assert summary == {
        "frames": 4,
        "frames_fitted": 0,
        "windows": 0,
        "residual_limit": 3.0,
        "hand": "left",
        "residual_median": None,
        "residual_p90": None,
    }


def test_estimate_settings_of_keywords_keep_the_field_check_on_unless_told_and_pass_the_rest():
    """EstimateSettings.of without ``field_check``: the check runs (the default); the other keywords reach the
    settings; a FieldCheck gives its noise and threshold."""
    from maghand.live.settings import EstimateSettings

    settings = EstimateSettings.of(max_fill=3, lag=2)
    assert settings.field_check is True and settings.max_fill == 3 and settings.lag == 2
    checked = EstimateSettings.of(field_check=FieldCheck(True, 2e-6, 6.0), max_fill=4)
    assert (checked.field_check, checked.noise_v, checked.residual_threshold, checked.max_fill) == (True, 2e-6, 6.0, 4)
