"""The live adapter on bad frames, clock jumps and its outputs and exit codes (maghand.live: settings, source, estimate, outputs, session)."""

import io
import json
import time
import subprocess
import sys

import numpy as np
import pytest

from maghand.io import protocol

from tests.conftest import COMMITTED, ROOT

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)


def test_the_adapter_counts_and_warns_on_device_clock_jumps_and_resets(caplog):
    """A device clock that jumps +1000 s or runs backwards was passed on without a word."""
    from maghand.live.estimate import LiveEstimator
    from maghand.sim.simulator import Simulator

    live = LiveEstimator({"auto": COMMITTED / "paper"})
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
    from maghand.live.estimate import LiveEstimator
    from maghand.sim.simulator import Simulator

    live = LiveEstimator({"auto": COMMITTED / "paper"}, saturation_v=0.5, runtime="litert")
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

    from maghand.live.outputs import PoseSinks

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
            ["--port", "loop://", "--model", str(COMMITTED / "paper"), "--device", "no/such/device.json"],
            2,
            "error:",
        ),
        (["--port", "/dev/no-such-tty", "--model", str(COMMITTED / "paper")], 2, "no such port"),
    ],
)
def test_adapter_exit_codes(argv, code, words):
    done = subprocess.run(
        [sys.executable, "-m", "maghand.cli.live", *argv], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert done.returncode == code and words in done.stderr.lower(), done.stderr[-1500:]


def test_frames_waiting_at_the_port_when_it_opens_are_dropped_and_counted():
    """Frames sent while the adapter was loading queued behind it: the first pose came seconds late."""
    import serial

    from maghand.io.serial_link import SerialLink
    from maghand.live.startup import drop_backlog

    volts = np.full((7, 32), 1e-3)
    packets = [protocol.encode_demodulated(k, k * 10_000, volts) for k in range(5)]
    link = SerialLink("loop://")
    link.port = serial.serial_for_url("loop://", timeout=0.05)
    link.port.write(packets[0][5:] + b"".join(packets[1:3]) + packets[3][:20])  # cut at the open, 2, a start
    decoder = protocol.CobsFrameDecoder()
    assert drop_backlog(link, decoder) == 2
    assert decoder.counters.cobs_errors + decoder.counters.crc_errors == 0  # the packet the open cut: no fault
    assert decoder.counters.bytes_in > 0
    assert link.port.timeout == 0.05  # the port's timeout is restored for the reads that follow
    link.port.write(packets[3][20:] + packets[4])
    frames = decoder.feed(link.read())
    assert [f.sequence for f in frames] == [3, 4]  # the frame arriving as the backlog was read is whole
    assert decoder.counters.crc_errors == 0 and decoder.counters.cobs_errors == 0
    assert drop_backlog(link, decoder) == 0  # nothing waiting: nothing dropped
    link.close()


def test_the_warm_up_leaves_no_trace_in_the_session(caplog):
    """The warm-up runs the whole path before the port opens and then resets it: the poses of a session are
    those of an estimator that never saw the synthetic frames, and no counter moved."""
    import logging

    from maghand.live.estimate import LiveEstimator
    from maghand.live.startup import warm_up, warm_up_volts

    def poses(live):
        out = []
        for k, v in enumerate(volts):
            records, _, _ = live.process(
                protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=v), k / 30
            )
            out.append([records[0]["palm_position"], records[0]["full_history"], records[0]["residual"]])
        return out

    warmed = LiveEstimator({"auto": COMMITTED / "paper"}, runtime="litert")
    volts = [warm_up_volts(warmed)[0] * (1 + 0.01 * k) for k in range(4)]
    with caplog.at_level(logging.INFO, logger="maghand"):
        warm_up(warmed)
    assert "estimator ready in" in caplog.text
    assert all(v == 0 for k, v in warmed.counters.as_dict().items())
    fresh = LiveEstimator({"auto": COMMITTED / "paper"}, runtime="litert")
    assert poses(warmed) == poses(fresh)


def test_two_hands_frames_on_a_one_hand_model_are_said_once_with_what_to_give(caplog):
    """``emulate --session two-hands`` into ``live`` with the default model: one warning per frame (1200 in
    20 s), none saying that --model-right and --model-left serve them."""
    from maghand.live.estimate import LiveEstimator

    run = COMMITTED / "paper"
    live = LiveEstimator({"auto": run}, runtime="litert")
    frames = [
        protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 14, voltages=np.full((14, 32), 1e-3))
        for k in range(20)
    ]
    assert all(live.process(f, k / 30) is None for k, f in enumerate(frames))
    assert live.counters.rejected_shape == 20 and live.counters.poses_out == 0
    assert caplog.text.count("markers, expected 7") == 1
    assert f"--model-right {run} --model-left {run}" in caplog.text
    three = protocol.Frame(20, 20 * 33_333, protocol.FRAME_DEMODULATED, 3, voltages=np.full((3, 32), 1e-3))
    assert live.process(three, 1.0) is None and caplog.text.count("3 markers, expected 7") == 1  # another count


def test_the_session_summary_and_the_status_line_read_as_sentences():
    from maghand.io.frames import LiveCounters
    from maghand.live.summary import PoseTally, live_counts, status_line

    tally = PoseTally()
    for k in range(121):  # 1 s of device time at 120 frames/s, every tenth pose invalid
        tally.add(
            {
                "device_time_us": 5_000_000 + round(k * 1e6 / 120),
                "valid": k % 10 != 0,
                "latency_ms": 2.0 + (k == 7) * 98,
                "residual": 1.5,
            }
        )
    counters = LiveCounters(frames_in=124, poses_out=121, lost_frames=2, rejected_shape=3, backlog_dropped=5)
    lines = tally.lines(124, live_counts(counters.as_dict()), ["poses.jsonl", "live.h5"])
    assert lines[0] == "124 frames; 121 poses in 1.0 s (120.0 poses/s), 89.3 % valid"
    assert lines[1] == "latency p50 2.0 ms, p99 2.0 ms; residual median 1.50"
    assert lines[2].startswith("lost 2, rejected 3 (shape 3), corrupt packets 0") and "dropped at start 5" in lines[2]
    assert lines[3] == "wrote poses.jsonl, live.h5"
    status = status_line(counters.as_dict())
    assert status.startswith("124 frames in, 121 poses out; lost 2, rejected 3 (shape 3)") and "{" not in status
    assert PoseTally().lines(0, {"lost": 0}) == ["0 frames; 0 poses, - valid", "lost 0"]  # nothing came


@pytest.mark.parametrize("allowed", [True, False])
def test_a_both_hands_run_serves_a_two_hands_device_as_two_hands(allowed, caplog):
    """The default run (the generalist, either hand) on 14-marker frames: each hand on its 7 channels, as
    --model-right and --model-left would; where an output is already shaped for one hand, the hint, once."""
    import logging

    from maghand.live.estimate import LiveEstimator
    from maghand.sim.twohands import simulate_two_hands

    run = COMMITTED / "general"
    live = LiveEstimator({"auto": run}, runtime="litert")
    live.may_add_hand = allowed
    volts, _ = simulate_two_hands(3, 4)
    with caplog.at_level(logging.INFO, logger="maghand"):
        out = [
            live.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 14, voltages=v), k / 30)
            for k, v in enumerate(volts)
        ]
    if allowed:
        assert all(o is not None for o in out) and live.counters.rejected_shape == 0
        assert [r["hand"] for r in out[0][0]] == ["right", "left"] and live.n_markers == 14
        assert caplog.text.count("two hands; serving both") == 1
        given = LiveEstimator({"right": run, "left": run}, runtime="litert")
        for k, v in enumerate(volts):  # the same poses as the two runs given by hand
            records = given.process(protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 14, voltages=v), k / 30)[
                0
            ]
            assert [r["palm_position"] for r in records] == [r["palm_position"] for r in out[k][0]]
    else:
        assert out == [None] * 3 and live.counters.rejected_shape == 3
        assert caplog.text.count(f"--model-right {run} --model-left {run}") == 1


def test_the_emulator_names_a_session_it_cannot_read_and_exits_2(tmp_path, capsys):
    from maghand.cli.emulate import main

    assert main(["--pty", "--session", str(tmp_path / "nope.h5")]) == 2
    assert "nope.h5: no such recording file" in capsys.readouterr().err


def test_an_emulator_nobody_reads_does_not_burst_what_it_missed():
    """A pseudo-terminal the adapter has not opened yet blocks the emulator's write; it then sent every frame it
    had missed at once, and the adapter worked through a queue of them."""
    from maghand.live.emulator import MAX_BLOCKED_S, Faults, play

    decoder, stamps = protocol.CobsFrameDecoder(), []

    class Port:  # the third write blocks as on a full pseudo-terminal that nobody reads
        def write(self, data):
            if len(stamps) == 2:
                time.sleep(MAX_BLOCKED_S + 0.1)
            stamps.extend(f.device_time_us for f in decoder.feed(data))

    rate = 50.0
    play(Port(), np.full((8, 7, 32), 1e-3), [1e3] * 7, rate, protocol.FRAME_DEMODULATED, Faults(), max_frames=8)
    # after the block, the four frames take their four periods again (a burst: all at once); a frame is stamped
    # at its time or later (a sleep only overruns), so only the first one's overrun shortens the span
    assert len(stamps) == 8 and (stamps[7] - stamps[3]) * 1e-6 >= 2 / rate
