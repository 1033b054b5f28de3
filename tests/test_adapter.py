"""The live adapter on bad frames, clock jumps and its outputs and exit codes (maghand.live.adapter)."""

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maghand.io import protocol

ROOT = Path(__file__).resolve().parents[1]


def test_the_adapter_counts_and_warns_on_device_clock_jumps_and_resets(caplog):
    """A device clock that jumps +1000 s or runs backwards was passed on without a word."""
    from maghand.live.adapter import LiveEstimator
    from maghand.sim.simulator import Simulator

    live = LiveEstimator({"auto": ROOT / "models" / "paper"})
    sim = Simulator()
    pose = sim.session("paper", 8, seed=3).pose_true
    volts = sim.voltages(pose, noise=False).astype(np.float32)
    period_us = 33_333
    device_us = [k * period_us for k in range(4)] + [1000_000_000 + k * period_us for k in range(2)] + [0, period_us]
    records = []
    for k, (us, v) in enumerate(zip(device_us, volts)):
        out = live.process(protocol.Frame(k, us, protocol.FRAME_DEMODULATED, 7, voltages=v), arrival_s=k / 30)
        records.extend(out[0])
    assert live.counters.clock_jumps == 2  # the jump, and the reset back to 0
    assert "a jump" in caplog.text and "backwards" in caplog.text
    assert [r["device_time_us"] for r in records] == device_us  # the device's values are passed on as they are
    assert all(r["valid"] for r in records[5:])  # the poses themselves are unaffected


def test_the_adapter_rejects_nan_and_saturated_frames_and_goes_on():
    from maghand.live.adapter import LiveEstimator
    from maghand.sim.simulator import Simulator

    live = LiveEstimator({"auto": ROOT / "models" / "paper"}, saturation_v=0.5, runtime="litert")
    volts = Simulator().session("paper", 4, seed=5).voltages
    nan_frame, hot_frame = volts[1].copy(), volts[2].copy()
    nan_frame[3, 7] = np.nan
    hot_frame[0, 0] = 0.6
    frames = [volts[0], nan_frame, hot_frame, volts[3]]
    results = [
        live.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=v), k / 30)
        for k, v in enumerate(frames)
    ]
    assert results[1] is None and results[2] is None
    assert live.counters.rejected_nonfinite == 1 and live.counters.rejected_saturated == 1
    assert live.counters.poses_out == 2 and live.counters.lost_frames == 0  # rejected frames arrived: not lost
    assert results[3][0][0]["gap_before"] == 2 and "gap bridged" in results[3][0][0]["warnings"]


def test_udp_output_is_the_same_record_as_the_line():
    import socket

    from maghand.live.adapter import PoseSinks

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5)
    stream = io.StringIO()
    sinks = PoseSinks(stream, ("127.0.0.1", receiver.getsockname()[1]))
    record = {"seq": 7, "valid": True, "palm_position": [0.1, -0.2, 0.15]}
    sinks.emit(record)
    sinks.close()
    datagram, _ = receiver.recvfrom(65536)
    receiver.close()
    assert json.loads(datagram) == json.loads(stream.getvalue()) == record


@pytest.mark.parametrize(
    "argv, code, words",
    [
        (["--port", "loop://", "--model", "no/such/run"], 2, "error:"),
        (
            ["--port", "loop://", "--model", str(ROOT / "models" / "paper"), "--device", "no/such/device.json"],
            2,
            "error:",
        ),
        (["--port", "/dev/no-such-tty", "--model", str(ROOT / "models" / "paper")], 1, "no such port"),
    ],
)
def test_adapter_exit_codes(argv, code, words):
    done = subprocess.run(
        [sys.executable, "-m", "maghand.live.adapter", *argv], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert done.returncode == code and words in done.stderr.lower(), done.stderr[-1500:]
