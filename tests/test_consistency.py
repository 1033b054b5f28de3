"""The field-consistency score (maghand.live.consistency) and the adapter's "field distortion" warning."""

import numpy as np
import pytest

from maghand.io import protocol
from maghand.live.consistency import DISTORTION_THRESHOLD, UNCALIBRATED_THRESHOLD, FieldConsistency
from maghand.sim.objects import Sphere
from maghand.sim.simulator import Simulator, SimulatorConfig

from tests.conftest import COMMITTED

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)
MUG = Sphere(0.025, "steel", (0.0, 0.05, -0.04), "palm")


def scores(rec, starts, **kwargs):
    check = FieldConsistency(**kwargs)
    return np.array([check.check(v, p).score for v, p in zip(rec.voltages, starts)])


def test_clean_frames_score_as_the_noise_alone():
    """At the fitted pose a clean frame's residual is the noise: 32 - 5 degrees of freedom per marker, so the
    reduced chi-square has mean 1 and a frame's (the mean of 7 markers) a spread of sqrt(2 / 27 / 7) = 0.10."""
    rec = Simulator().session("general", 200, seed=21)
    rng = np.random.default_rng(0)
    start = rec.pose_true.copy()
    start[:, :3] += 0.004 * rng.standard_normal((rec.n_frames, 3))  # a network's few millimetres
    s = scores(rec, start)
    assert 0.9 < np.median(s) < 1.12
    assert np.mean(s > DISTORTION_THRESHOLD) <= 0.01
    # Stated in a noise twice as large, the same residual reads a quarter (chi-square goes as 1 / sigma^2).
    sigma = Simulator().noise_std[0, 0]
    np.testing.assert_allclose(np.median(scores(rec, start, noise_v=2 * sigma)), np.median(s) / 4, rtol=0.05)


def test_a_steel_mug_in_the_hand_is_inconsistent_with_any_marker_pose():
    clean = Simulator().session("paper", 60, seed=22)
    held = Simulator(SimulatorConfig(objects=(MUG,))).session("paper", 60, seed=22)
    assert np.mean(scores(held, held.pose_true) > DISTORTION_THRESHOLD) > 0.9
    assert np.mean(scores(clean, clean.pose_true) > DISTORTION_THRESHOLD) < 0.05


@pytest.mark.parametrize("estimator", ["refined", "net"])
def test_the_adapter_flags_distorted_frames_and_can_be_told_not_to_check(estimator):
    """Both estimators report one residual: the refined fit's chi-square, or the network's field check's."""
    from maghand.live.settings import FieldCheck
    from maghand.live.estimate import LiveEstimator

    held = Simulator(SimulatorConfig(objects=(MUG,))).session("paper", 30, seed=23)
    clean = Simulator().session("paper", 30, seed=23)

    def records(rec, **kwargs):
        live = LiveEstimator({"auto": COMMITTED / "paper"}, runtime="litert", estimator=estimator, **kwargs)
        out = []
        for k, v in enumerate(rec.voltages):
            frame = protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=v)
            out.extend(live.process(frame, arrival_s=k / 30)[0])
        return out

    calibrated = FieldCheck(threshold=DISTORTION_THRESHOLD)  # the nominal simulated unit is a calibrated one
    distorted = records(held, field_check=calibrated)
    flagged = [r for r in distorted if "field distortion" in r["warnings"]]
    assert len(flagged) > 0.8 * len(distorted)
    assert all(not r["valid"] and r["residual"] > DISTORTION_THRESHOLD for r in flagged)
    fine = records(clean, field_check=calibrated)
    assert all(r["residual"] is not None for r in fine)
    assert sum("field distortion" in r["warnings"] for r in fine) <= 1
    if estimator == "refined":
        assert all(r["position_std_m"] > 0 for r in fine)
        return
    unchecked = records(held, field_check=FieldCheck(enabled=False))
    assert all(r["residual"] is None and "field distortion" not in r["warnings"] for r in unchecked)
    # Without a device profile the default threshold is the uncalibrated one; with one, the calibrated one.
    assert FieldCheck().resolved(calibrated=False).threshold == UNCALIBRATED_THRESHOLD
    assert FieldCheck().resolved(calibrated=True).threshold == DISTORTION_THRESHOLD
