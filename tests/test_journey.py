"""A user's journey through the commands, as separate processes: ``maghand emulate`` -> ``maghand live --record``
-> ``maghand estimate`` -> ``maghand export`` (BVH, C3D, CSV) -> ``maghand view`` (the page served, fetched over
HTTP, a frame read from its WebSocket); frame counts, durations and rates checked against the device's."""

import json
import signal
import warnings
import subprocess
import sys
import time
import urllib.request
from types import SimpleNamespace

import numpy as np
import pytest

from maghand.io import recording
from tests.conftest import COMMITTED, ROOT
from maghand.live.testing import start_adapter, start_emulator
from tests.test_live_e2e import wait_for_lines, wait_until_quiet

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

GENERAL = COMMITTED / "general"
RATE_HZ = 60.0
FRAMES = 120  # 2 s of streaming
LAG = 2


def maghand(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "maghand.cli", *map(str, args)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def check_device_timing(frames: int, period_s: float, device_times_s: np.ndarray) -> None:
    """``frames`` frames of ``period_s`` last the device's session within one frame, at the emulator's rate (it
    stamps a frame when it writes it, a few ms late on a busy machine: its mean rate is within 1 %)."""
    device_duration = device_times_s[-1] - device_times_s[0] + np.median(np.diff(device_times_s))
    assert abs(frames * period_s - device_duration) < period_s
    assert 1 / period_s == pytest.approx(RATE_HZ, rel=0.01)


@pytest.mark.slow
def test_emulate_record_estimate_export_view(tmp_path):
    from bvh import Bvh
    import ezc3d
    import pandas as pd

    # maghand emulate -> maghand live --record
    emulator, port = start_emulator("--socket", "0", "--session", "paper", "--frames", str(FRAMES), "--rate", "60")
    lines, live = tmp_path / "poses.jsonl", tmp_path / "live.h5"
    adapter = start_adapter(
        port, GENERAL, lines, "--runtime", "litert", "--record", str(live), "--lag", str(LAG), "--duration", "60"
    )
    emulator.stdin.write("go\n")
    emulator.stdin.flush()
    emulator.wait(timeout=60)
    # every frame's line but the lag's last, then the quiet spell (a starved adapter can pause); the lag's last
    # LAG frames are written when the stream ends (the SIGINT below)
    wait_for_lines(lines, FRAMES - LAG)
    wait_until_quiet(lines)
    adapter.send_signal(signal.SIGINT)
    adapter.communicate(timeout=30)
    records = [json.loads(line) for line in lines.read_text().splitlines()]
    rec = recording.load(live)
    assert rec.n_frames == len(records) == FRAMES
    assert rec.attrs["hand"] == records[-1]["hand"] and rec.attrs["hand"] in ("right", "left")
    device = rec.extras["device_time_s"]
    check_device_timing(FRAMES, (device[-1] - device[0]) / (FRAMES - 1), device)

    # maghand export of the recording itself (its pose is empty: the estimate, by default), then maghand estimate
    result = maghand("export", live, "--bvh", tmp_path / "live.bvh")
    assert result.returncode == 0, result.stderr
    mocap = Bvh((tmp_path / "live.bvh").read_text())
    assert mocap.nframes == FRAMES
    check_device_timing(mocap.nframes, mocap.frame_time, device)
    estimated = tmp_path / "estimated.h5"
    result = maghand(
        "estimate", "--recording", live, "--out", estimated, "--model", GENERAL, "--runtime", "litert", "--lag", LAG,
        "--as-live",  # the adapter's poses (the default, in hindsight, gives better ones where it can)
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    est = recording.load(estimated)
    assert est.n_frames == FRAMES and est.attrs["hand"] == rec.attrs["hand"]
    streamed = np.array([r["palm_position"] + r["palm_quaternion"] + r["finger_angles"] for r in records])
    good = est.valid & np.array([r["valid"] for r in records])
    assert good.sum() > FRAMES // 2  # live and offline, both lagged: the same poses
    np.testing.assert_allclose(est.pose[good, :3], streamed[good, :3], atol=2e-6)

    # maghand export: BVH, C3D and CSV at the device's rate and duration
    files = {kind: tmp_path / f"hand.{kind}" for kind in ("bvh", "c3d", "csv")}
    result = maghand("export", estimated, *[a for kind, path in files.items() for a in (f"--{kind}", path)])
    assert result.returncode == 0, result.stderr
    mocap = Bvh(files["bvh"].read_text())
    assert mocap.nframes == FRAMES
    check_device_timing(mocap.nframes, mocap.frame_time, device)
    c3d = ezc3d.c3d(str(files["c3d"]))
    rate = c3d["parameters"]["POINT"]["RATE"]["value"][0]
    assert c3d["data"]["points"].shape[2] == FRAMES
    check_device_timing(FRAMES, 1 / rate, device)
    table = pd.read_csv(files["csv"])
    assert len(table) == FRAMES
    np.testing.assert_allclose(np.diff(table["time_s"]), np.diff(device), atol=1e-6)

    # maghand view: the page, and one frame of the replay with its side and colour bar
    view = subprocess.Popen(
        [sys.executable, "-m", "maghand.cli", "view", str(estimated), "--port", "0", "--duration", "60"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        banner = view.stdout.readline()
        assert f"{FRAMES} frames at" in banner
        assert float(banner.split(" frames at ")[1].split()[0]) == pytest.approx(RATE_HZ, rel=0.01)
        url = banner.split("view: ")[1].split()[0]
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert 'id="heat-scale"' in page and 'id="heat-rows"' in page
        message = first_message(url.replace("http://", "ws://") + "ws")
        assert message["hand_label"] == f"{rec.attrs['hand']} hand"
        assert message["coil_range_v"][1] == pytest.approx(1000 * message["coil_range_v"][0])
    finally:
        view.send_signal(signal.SIGINT)
        view.communicate(timeout=30)
    assert view.returncode == 0


def first_message(url: str, limit_s: float = 20.0) -> dict:
    """The first frame message (one with coils) of the view's WebSocket."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + limit_s
    origin = "http://" + url.split("://")[1].split("/")[0]  # the page's own (the view refuses any other)
    with connect(url, open_timeout=10, origin=origin) as socket:
        while time.monotonic() < deadline:
            message = json.loads(socket.recv(timeout=10))
            if "coils" in message:
                return message
    raise AssertionError("the view sent no frame")


def test_recordings_name_the_sides_the_adapter_resolved(tmp_path):
    """One hand: ``hand`` is the side the fit chose (the run's ``both`` at the start); two hands: ``hand`` is the
    first's and ``hands`` every side, read back by the loader."""
    from maghand.io.streaming import StreamingRecordingWriter
    from maghand.live.outputs import recorded_sides

    one = SimpleNamespace(hands=[SimpleNamespace(hand="both", side="left")])
    assert recorded_sides(one, settled=False) == {"hand": "both", "live_hand": "auto"}
    assert recorded_sides(one) == {"hand": "left", "live_hand": "auto"}
    two = SimpleNamespace(
        hands=[SimpleNamespace(hand="right", side="right"), SimpleNamespace(hand="left", side="left")]
    )
    attrs = {"marker_frequencies_hz": [1.0] * 14, "coil_pitch_m": 0.04, "coil_radius_m": 0.015, "source": "test"}
    writer = StreamingRecordingWriter(tmp_path / "two.h5", 14, {**attrs, **recorded_sides(two, settled=False)})
    writer.append(time=0.0, voltages=np.zeros((14, 32)), pose=np.full(32, np.nan), valid=False)
    writer.close(attrs=recorded_sides(two))
    rec = recording.load(tmp_path / "two.h5")
    assert rec.attrs["hand"] == "right" and list(rec.attrs["hands"]) == ["right", "left"]


def test_the_page_names_the_side_and_gives_the_heat_maps_range():
    from maghand.live.webview import Kinematics, frame_message, side_label

    assert [side_label(s) for s in ("right", "left", "both", None)] == [
        "right hand",
        "left hand",
        "hand (side not known)",
        "hand (side not known)",
    ]
    record = {"seq": 3, "hand": "left", "valid": True, "palm_position": None}
    volts = np.zeros((7, 32))
    volts[2, 5] = -0.25
    message = frame_message(record, volts, slice(0, 7), Kinematics())
    assert message["hand_label"] == "left hand" and message["coil_range_v"] == pytest.approx([2.5e-4, 0.25])
    assert "calibration" not in message  # a guided calibration's prompt only where the record has one
    prompted = frame_message({**record, "calibration": "2 undetermined"}, volts, slice(0, 7), Kinematics())
    assert prompted["calibration"] == "2 undetermined"


def test_the_page_gets_float32_voltages_near_their_limit_without_an_overflow():
    # a recording's float32 voltages near 3e38 overflowed numpy's rounding (its warning on the command's stderr)
    from maghand.live.webview import Kinematics, frame_message

    volts = np.full((7, 32), 3e38, dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        message = frame_message({"seq": 0, "hand": "right"}, volts, slice(0, 7), Kinematics())
    assert np.allclose(message["coils"], np.float64(np.float32(3e38)), rtol=1e-7)


def test_view_of_a_live_recording_plays_the_estimate_at_the_devices_rate(tmp_path, capsys):
    from maghand.cli.view import main
    from tests.test_exports import live_recording

    source, _, _ = live_recording(tmp_path / "live.h5", n=60)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert main([str(source), "--port", "0", "--duration", "0.2"]) == 0
    finally:  # the command takes Ctrl-C for itself; give it back to pytest
        for number, handler in handlers.items():
            signal.signal(number, handler)
    assert "(60 frames at 120.0 frames/s)" in capsys.readouterr().out
    assert main([str(source), "--source", "pose", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "no frame has a valid pose to show" in err and "--source estimate" in err
