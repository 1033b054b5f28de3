"""A unit's profile in the refined fit (issue 37): ``maghand estimate --device`` fits the frames with their
background removed on a forward model told the unit's gains, quality factor and coupling, while the network reads
them corrected; on a simulated unit (``maghand simulate`` with the unit as its ``device_profile``) the told fit
beats the untold one and comes near the nominal unit's error."""

import numpy as np
import pytest

from maghand.forward.device import DeviceProfile
from maghand.io import recording
from maghand.metrics import per_frame_errors
from maghand.sim.units import planted_unit
from tests.conftest import COMMITTED

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

GENERAL = COMMITTED / "general"
#: Frames of each simulated session; the first SKIP are the track's start (not scored).
FRAMES, SKIP = 150, 20


def simulate(config, out, seed=77):
    from maghand.cli.simulate import main

    argv = ["--protocol", "free", "--frames", str(FRAMES), "--seed", str(seed), "--config", str(config)]
    assert main(argv + ["--out", str(out), "--quiet"]) == 0
    (path,) = out.glob("*.h5")
    return path


def estimate(source, out, *options):
    from maghand.cli.estimate import main

    argv = ["--recording", source, "--out", out, "--model", GENERAL, "--runtime", "onnx", "--hand", "right"]
    assert main([str(a) for a in [*argv, "--hand-scale", "1", "--quiet", *options]]) == 0
    return recording.load(out).extras["estimate"]


def palm_mm(pose, truth):
    """Median palm position error (mm) after the start, computed here from the poses and the exact truth."""
    return float(np.median(np.linalg.norm(pose[SKIP:, :3] - truth[SKIP:, :3], axis=1)) * 1e3)


@pytest.fixture(scope="module")
def unit_sessions(tmp_path_factory):
    """A Q = 100 unit with first-order coupling, the documented gain spread and a 2-sigma background, and the
    nominal unit, each recording the same free motion (same seed) through ``maghand simulate``."""
    from maghand.sim.simulator import Simulator

    base = tmp_path_factory.mktemp("unit")
    sigma = float(Simulator().noise_std[0, 0])
    unit = planted_unit(5, sigma, 2.0, quality_factor=100.0, mutual_coupling=True)
    unit.save(base / "unit.json")
    config = base / "unit.yaml"
    config.write_text(f"base: paper\nsimulator:\n  device_profile: {base / 'unit.json'}\n")
    nominal_config = base / "nominal.yaml"
    nominal_config.write_text("base: paper\n")
    unit_rec = simulate(config, base / "unit_rec")
    nominal_rec = simulate(nominal_config, base / "nominal_rec")
    return base, unit_rec, nominal_rec


def test_the_told_fit_beats_the_untold_and_nears_the_nominal_unit(unit_sessions, tmp_path):
    base, unit_rec, nominal_rec = unit_sessions
    truth = recording.load(unit_rec).pose_true
    np.testing.assert_array_equal(truth, recording.load(nominal_rec).pose_true)  # the same motion
    assert recording.load(unit_rec).voltages.std() != recording.load(nominal_rec).voltages.std()  # another unit
    told = palm_mm(estimate(unit_rec, tmp_path / "told.h5", "--device", base / "unit.json"), truth)
    untold = palm_mm(estimate(unit_rec, tmp_path / "untold.h5"), truth)
    nominal = palm_mm(estimate(nominal_rec, tmp_path / "nominal.h5"), truth)
    # measured: told 1.74-1.98, untold 5.60-6.16, nominal 1.36-1.87 mm (150 frames, 40 dB; the spread is the
    # start's basin on so short a session, moved by the last bits of the derived runtime's output)
    assert told < 0.7 * untold
    assert told < 1.5 * nominal  # the bound for its worst unit


def test_a_nominal_profile_changes_no_pose(unit_sessions, tmp_path):
    """The plain path is the told path with the nominal unit: every estimated pose the same, bit for bit."""
    base, _, nominal_rec = unit_sessions
    DeviceProfile.nominal(7).save(tmp_path / "nominal.json")
    plain = estimate(nominal_rec, tmp_path / "plain.h5")
    told = estimate(nominal_rec, tmp_path / "told.h5", "--device", tmp_path / "nominal.json")
    np.testing.assert_array_equal(plain, told)
    errors = per_frame_errors(plain[SKIP:], recording.load(nominal_rec).pose_true[SKIP:])["palm_position_m"]
    assert np.median(errors) < 5e-3  # and it tracks


def test_each_hand_is_told_its_own_markers_and_a_new_profile_while_tracking(tmp_path):
    """A two-hands unit (14 markers): each hand's fit is told its 7 markers' gains (the right hand channels 0-6,
    the left 7-13) and every coil's; a profile set while tracking (an online calibration) reaches both fits, and
    None restores the nominal unit."""
    from maghand.live.estimate import LiveEstimator

    rng = np.random.default_rng(3)
    profile = DeviceProfile(
        coil_gains=1 + 0.03 * rng.standard_normal(32),
        marker_gains=1 + 0.1 * rng.standard_normal(14),
        background_v=np.zeros((14, 32)),
        background_quadrature_v=np.zeros((14, 32)),
        quality_factor=80.0,
        mutual_coupling=True,
    )
    profile.save(tmp_path / "unit.json")
    live = LiveEstimator({"right": GENERAL, "left": GENERAL}, runtime="onnx", device=tmp_path / "unit.json")
    for hand, first in zip(live.hands, (0, 7)):
        told = hand.refined.model.device
        np.testing.assert_array_equal(told.marker_gains, profile.marker_gains[first : first + 7])
        np.testing.assert_array_equal(told.coil_gains, profile.coil_gains)
        assert told.quality_factor == 80.0 and told.mutual_coupling
        assert hand.refined.model.gain_arrays.coupling.shape == (7, 7)
    changed = DeviceProfile(
        coil_gains=np.ones(32),
        marker_gains=np.linspace(0.9, 1.1, 14),
        background_v=np.zeros((14, 32)),
        background_quadrature_v=np.zeros((14, 32)),
    )
    live.device = changed
    for hand, first in zip(live.hands, (0, 7)):
        models = [hand.refined.base, *(h.model for h in hand.refined.hypotheses.values())]
        for model in models:  # the size is chosen: every hypothesis and the base its next ones come from
            np.testing.assert_array_equal(model.device.marker_gains, np.linspace(0.9, 1.1, 14)[first : first + 7])
            assert model.device.quality_factor == 0.0
    live.device = None
    assert all(np.all(h.refined.base.device.marker_gains == 1) for h in live.hands)


def test_a_model_told_another_unit_is_the_model_built_for_it():
    """ForwardModel.with_device (what a profile set while tracking uses): the voltages and Jacobian of a model
    built with the unit, the hand's and tracker's arrays carried over."""
    from maghand.forward.model import ForwardModel
    from maghand.sim.simulator import Simulator

    unit = planted_unit(2, 1e-4, 0.0, quality_factor=60.0, mutual_coupling=True)
    pose = Simulator().session("free", 2, seed=4).pose_true
    nominal = ForwardModel()
    nominal.voltages(pose)
    told = nominal.with_device(unit)
    assert told.hand_arrays is nominal.hand_arrays and told.loop_arrays is nominal.loop_arrays
    np.testing.assert_array_equal(told.voltages(pose), ForwardModel(device=unit).voltages(pose))
    np.testing.assert_array_equal(told.jacobian(pose[0])[1], ForwardModel(device=unit).jacobian(pose[0])[1])
    assert not np.allclose(told.voltages(pose), nominal.voltages(pose), rtol=1e-3)
    np.testing.assert_array_equal(told.with_device(None).voltages(pose), nominal.voltages(pose))


def test_the_fit_reads_the_frames_less_the_background_with_the_gains_kept():
    """DeviceProfile.without_background against the arithmetic: V - (b cos phi + b_q sin phi), no gain divided."""
    rng = np.random.default_rng(8)
    profile = DeviceProfile(
        coil_gains=1 + 0.03 * rng.standard_normal(32),
        marker_gains=1 + 0.1 * rng.standard_normal(7),
        background_v=rng.standard_normal((7, 32)),
        background_quadrature_v=rng.standard_normal((7, 32)),
        phase_error_rad=0.2,
    )
    volts = rng.standard_normal((3, 7, 32))
    expected = volts - (profile.background_v * np.cos(0.2) + profile.background_quadrature_v * np.sin(0.2))
    np.testing.assert_allclose(profile.without_background(volts), expected, rtol=1e-14)
    gains = profile.marker_gains[:, None] * profile.coil_gains
    np.testing.assert_allclose(profile.correct(volts), expected / gains, rtol=1e-14)
    sub = profile.of_markers(slice(2, 5))
    np.testing.assert_array_equal(sub.marker_gains, profile.marker_gains[2:5])
    np.testing.assert_array_equal(sub.background_v, profile.background_v[2:5])
    assert sub.phase_error_rad == 0.2 and sub.uncertainty == {}
