"""Calibration while tracking (maghand.live.autocal): the adapter on the emulator, playing a planted unit, writes
that unit's profile; a file of another unit is never written over; the correction moves by its time constant."""

import json
import signal

import numpy as np
import pytest

from maghand.forward.device import DeviceProfile
from maghand.io.outputs import OutputError
from maghand.io.recording import Recording, save
from maghand.live.autocal import OnlineCalibration, blend, check_calibration_output
from maghand.sim.units import planted_unit, unit_session
from tests.conftest import COMMITTED, ROOT
from maghand.live.testing import start_adapter, start_emulator
from tests.test_live_e2e import wait_until_quiet

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

GENERAL = COMMITTED / "general"


#: A noise sigma of the paper's tracker, V: the planted units' background is two of it.
SIGMA_V = 8.2e-5


def test_blend_moves_log_gains_and_background_by_the_fraction():
    a, b = planted_unit(1, SIGMA_V), planted_unit(2, SIGMA_V)
    np.testing.assert_allclose(blend(a, b, 0.0).coil_gains, a.coil_gains)
    np.testing.assert_allclose(blend(a, b, 1.0).marker_gains, b.marker_gains)
    half = blend(a, b, 0.5)
    np.testing.assert_allclose(half.coil_gains, np.sqrt(a.coil_gains * b.coil_gains))  # the geometric mean
    np.testing.assert_allclose(half.background_v, (a.background_v + b.background_v) / 2)


def test_the_correction_follows_a_new_fit_with_its_time_constant():
    calibration = OnlineCalibration(
        "unused.json", lambda: None, "u", start=DeviceProfile.nominal(7), adapt=True, time_constant_s=10.0
    )
    target = planted_unit(3, SIGMA_V)
    calibration.target = target
    calibration.poll(0.0)
    applied = calibration.poll(10.0)  # one time constant later: 1 - 1/e of the way, in log gain
    expected = np.log(target.coil_gains) * (1 - np.exp(-1.0))
    np.testing.assert_allclose(np.log(applied.coil_gains), expected, rtol=1e-9)


def test_another_units_profile_is_never_written_over(tmp_path):
    path = tmp_path / "device.json"
    planted_unit(4, SIGMA_V).save(path, {"unit": "unit-A"})
    check_calibration_output(path, "unit-A")  # the same unit: refined further
    with pytest.raises(OutputError, match="unit 'unit-A', not 'unit-B'"):
        check_calibration_output(path, "unit-B")
    other = tmp_path / "notes.json"
    other.write_text('{"hello": 1}')
    with pytest.raises(OutputError, match="not a profile of this adapter's making"):
        check_calibration_output(other, "unit-A")


@pytest.mark.slow
def test_the_adapter_calibrates_the_unit_it_tracks(tmp_path):
    sim, rec = unit_session(5, 1560, seed=6)
    unit = sim.device
    session = tmp_path / "unit.h5"
    save(Recording(rec.time, rec.voltages, rec.pose, rec.valid, attrs=rec.attrs), session)
    profile_path = tmp_path / "device.json"
    # 13 s of device time: 390 frames kept at 30 a second, of which a fit needs 300 (FIRST_FIT_FRAMES) with a low
    # residual
    emulator, port = start_emulator("--session", str(session), "--frames", "1560", "--rate", "120", "--pty")
    out = tmp_path / "poses.jsonl"
    adapter = start_adapter(
        port,
        GENERAL,
        out,
        "--calibrate-out",
        str(profile_path),
        "--unit",
        "bench-unit",
        "--calibrate-every",
        "4",
        "--adapt",
        "--free-gains",
        "--duration",
        "120",
    )
    try:
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        emulator.wait(timeout=90)
        wait_until_quiet(out)
    finally:
        adapter.send_signal(signal.SIGINT)
        _, err = adapter.communicate(timeout=180)
        emulator.kill()
    assert adapter.returncode == 0, err[-2000:]
    assert profile_path.exists(), err[-3000:]
    data = json.loads(profile_path.read_text())
    assert data["fit_report"]["unit"] == "bench-unit" and data["fit_report"]["online_fits"] >= 1
    fitted = DeviceProfile.load(profile_path, n_markers=7)
    product = fitted.marker_gains[:, None] * fitted.coil_gains[None, :]
    truth = unit.marker_gains[:, None] * unit.coil_gains[None, :]
    assert np.median(np.abs(product / truth - 1)) < 0.5 * np.median(np.abs(truth - 1))
    before = profile_path.read_bytes()
    emulator, port = start_emulator("--frames", "30", "--rate", "60", "--pty")
    refused = start_adapter_expecting_exit(port, profile_path)
    emulator.kill()
    assert refused.returncode == 2 and "unit 'bench-unit'" in refused.stderr
    assert profile_path.read_bytes() == before


def start_adapter_expecting_exit(port, profile_path):
    import subprocess
    import sys

    return subprocess.run(
        [
            sys.executable,
            "-m",
            "maghand.cli",
            "live",
            "--port",
            port,
            "--model",
            str(GENERAL),
            "--calibrate-out",
            str(profile_path),
            "--unit",
            "another-unit",
            "--duration",
            "5",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
