"""``maghand emulate --session FILE`` plays a recording at its own frame rate unless ``--rate`` says otherwise."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from maghand.io import recording
from maghand.live.emulator import load_session
from maghand.sim.simulator import Simulator, SimulatorConfig
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def session_60hz(tmp_path_factory) -> tuple:
    rec = Simulator(SimulatorConfig(rate_hz=60.0)).session("free", 24, seed=5)
    path = tmp_path_factory.mktemp("rate") / "rec.h5"
    recording.save(rec, path)
    return path, rec


def test_a_recording_carries_its_own_rate_and_a_simulated_session_none(session_60hz):
    path, rec = session_60hz
    voltages, frequencies, rate = load_session(str(path), 0, 0)
    assert rate == pytest.approx(1 / np.median(np.diff(rec.time)), rel=1e-9) == pytest.approx(60.0)
    assert voltages.shape == rec.voltages.shape and len(frequencies) == 7
    assert load_session("paper", 6, 0)[2] is None


def test_the_calibration_protocol_is_a_session_the_emulator_plays():
    from maghand.sim.simulator import Simulator

    voltages, frequencies, rate = load_session("calibration", 6, 0)
    np.testing.assert_array_equal(voltages, Simulator().session("calibration", 6, 0).voltages)
    assert voltages.shape == (6, 7, 32) and rate is None
    assert not np.array_equal(voltages, load_session("free", 6, 0)[0])


def emulate(*args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "maghand.cli", "emulate", "--socket", "0", "--max-frames", "3", *args]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("told", [False, True])
def test_emulate_plays_a_recording_at_its_rate_unless_told(session_60hz, told):
    path, _ = session_60hz
    out = emulate("--session", str(path), *(["--rate", "45"] if told else []))
    assert out.returncode == 0, out.stderr
    assert ("played at its own 60 frames/s" in out.stderr) == (not told), out.stderr
