"""maghand live --lsl: a pylsl inlet receives the adapter's poses from the emulator, equal to its JSON lines, with
time stamps that are the frames' device times; the stream description follows the XDF MoCap conventions."""

import json
import signal
import time

import numpy as np
import pytest

from maghand.pose import POSE_NAMES
from tests.conftest import COMMITTED
from maghand.live.testing import start_adapter, start_emulator
from tests.test_live_e2e import counters_of, wait_until_quiet

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

pylsl = pytest.importorskip("pylsl")

GENERAL = COMMITTED / "general"


def channel_metadata(info) -> list[dict]:
    channels, out = info.desc().child("channels").child("channel"), []
    while not channels.empty():
        out.append({key: channels.child_value(key) for key in ("label", "marker", "type", "unit")})
        channels = channels.next_sibling()
    return out


@pytest.mark.slow
def test_lsl_stream_equals_the_json_lines_and_carries_device_times(tmp_path):
    name = f"maghand-test-{time.monotonic_ns()}"
    rate, frames = 240, 1200
    emulator, port = start_emulator("--frames", str(frames), "--rate", str(rate), "--pty", "--session", "free")
    out = tmp_path / "poses.jsonl"
    adapter = start_adapter(
        port, GENERAL, out, "--estimator", "net", "--runtime", "litert", "--lsl", name, "--duration", "60"
    )
    try:
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        streams = pylsl.resolve_byprop("name", name, timeout=20)
        assert streams, "the adapter's LSL outlet was not found"
        inlet = pylsl.StreamInlet(streams[0], max_buflen=360, processing_flags=0)
        info = inlet.info(timeout=10)
        samples, stamps = [], []
        while emulator.poll() is None or len(samples) < 10:
            chunk, times = inlet.pull_chunk(timeout=0.5, max_samples=1024)
            samples += chunk
            stamps += times
            if emulator.poll() is not None and not chunk and len(samples) >= 10:
                break
        emulator.wait(timeout=30)
        wait_until_quiet(out)
        for _ in range(6):  # what is still in flight
            chunk, times = inlet.pull_chunk(timeout=0.5, max_samples=4096)
            samples += chunk
            stamps += times
    finally:
        adapter.send_signal(signal.SIGINT)
        _, err = adapter.communicate(timeout=30)
        emulator.kill()
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert counters_of(err)["poses_out"] == len(records) > frames * 0.9

    # the nominal rate is measured from the first frames' device times, which the emulator stamps on its schedule
    # (as a device's crystal does), however late a busy machine let it write them: the whole rate exactly
    assert info.type() == "MoCap" and info.channel_count() == 34 and info.nominal_srate() == rate
    meta = channel_metadata(info)
    assert [m["label"] for m in meta] == list(POSE_NAMES) + ["valid", "residual"]
    assert [m["type"] for m in meta[:7]] == [
        "PositionX",
        "PositionY",
        "PositionZ",
        "OrientationA",
        "OrientationB",
        "OrientationC",
        "OrientationD",
    ]
    assert meta[0]["unit"] == "meters" and meta[7]["unit"] == "degrees"

    device_s = np.array([r["device_time_us"] for r in records]) * 1e-6
    expected = np.array(
        [
            r["palm_position"]
            + r["palm_quaternion"]
            + r["finger_angles"]
            + [1.0 if r["valid"] else 0.0, np.nan if r["residual"] is None else r["residual"]]
            for r in records
        ],
        dtype=float,
    ).astype(np.float32)
    samples, stamps = np.array(samples, dtype=np.float32), np.array(stamps)
    # each sample is the record with the same 32 pose values (float32), the nearest in time if several are equal:
    # device times alone cannot tell frames apart that a busy emulator wrote back to back
    by_pose: dict[bytes, list[int]] = {}
    for j, row in enumerate(expected):
        by_pose.setdefault(row[:32].tobytes(), []).append(j)
    nearest = np.array(
        [
            min(by_pose.get(row[:32].tobytes(), [-1]), key=lambda j: abs(stamps[k] - device_s[j]))
            for k, row in enumerate(samples)
        ]
    )
    assert np.all(nearest >= 0), "a sample whose pose no JSON line has"
    np.testing.assert_allclose(samples, expected[nearest], rtol=1e-6, atol=1e-6)  # valid and residual too
    lag = stamps - device_s[nearest]
    # the mapped stamps are the device times plus the link's smallest delay: no jump, all within 50 ms of their
    # median here. How close they come once settled (1 ms idle) depends on whether the adapter keeps up with the
    # emulator on the same cores, a timing: benchmarks/bench_lsl.py measures it; a test does not decide on speed
    assert np.all(np.abs(lag - np.median(lag)) <= 0.05) and abs(np.median(lag)) < 0.05, (lag.min(), lag.max())
    assert len(set(nearest.tolist())) == len(nearest) and np.all(np.diff(nearest) > 0)  # each frame once, in order
    # every pose after the inlet connected arrived: >= 99.9 %
    span = nearest.max() - nearest.min() + 1
    assert len(nearest) / span >= 0.999 and span > frames * 0.8, (len(nearest), span)


def test_the_nominal_rate_is_the_devices_despite_a_late_first_frame_and_bursts():
    from maghand.live.lsl import nominal_rate_hz

    times = np.arange(32) / 60.0
    late = times.copy()
    late[0] += 0.008  # the first frame written late, the next ones on time (a mean rate reads 61 Hz)
    assert round(31 / (late[-1] - late[0])) == 61
    assert nominal_rate_hz(list(late)) == 60.0
    bursty = times + np.where(np.arange(32) % 4 == 0, 0.004, 0.0)
    assert nominal_rate_hz(list(np.sort(bursty))) == 60.0
    behind = np.maximum(np.arange(32) / 240.0, np.r_[np.full(8, 0.02), np.zeros(24)])  # late, then caught up
    behind[:8] += np.arange(8) * 1e-5  # the late frames written in a burst, 10 us apart
    assert nominal_rate_hz(list(behind)) == 240.0
    assert nominal_rate_hz([1.0]) == 0.0 and nominal_rate_hz([1.0, 1.0]) == 0.0
    assert nominal_rate_hz(list(np.arange(32) / 7.5)) == 7.5


def test_a_second_outlet_of_a_name_already_on_the_network_is_warned_of_and_another_name_is_not(caplog):
    """Two adapters with one --lsl NAME: a consumer choosing by name may read either, so the second says so
    before its port opens; a name of its own gives no warning."""
    import logging
    import uuid

    from maghand.live.lsl import PoseOutlet

    name = f"maghand-test-{uuid.uuid4().hex[:8]}"
    first = PoseOutlet(name, ["right"])
    first.open(120.0)
    try:
        with caplog.at_level(logging.WARNING, logger="maghand"):
            PoseOutlet(f"{name}-other", ["right"])
            assert "already open" not in caplog.text
            PoseOutlet(name, ["right"], source_id="second")
        assert f"an LSL stream named {name!r} is already open" in caplog.text
    finally:
        first.outlet = None  # pylsl closes the outlet when it is collected


@pytest.mark.parametrize("user_config", [False, True])
def test_the_liblsl_configuration_is_removed_when_the_process_ends_and_a_users_own_is_kept(tmp_path, user_config):
    import os
    import subprocess
    import sys

    own = tmp_path / "own.cfg"
    own.write_text("[log]\nlevel = -2\n")
    env = {k: v for k, v in os.environ.items() if k != "LSLAPICFG"}
    env["TMPDIR"] = str(tmp_path / "tmp")
    (tmp_path / "tmp").mkdir()
    if user_config:
        env["LSLAPICFG"] = str(own)
    code = (
        "import os; from maghand.live.lsl import configure_liblsl; configure_liblsl('machine'); "
        "path = os.environ['LSLAPICFG']; print(path); print(open(path).read().count('ResolveScope = machine'))"
    )
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    path, scoped = done.stdout.split()
    if user_config:
        assert path == str(own) and scoped == "0" and own.exists()  # the user's file, read and left alone
    else:
        assert path.startswith(str(tmp_path / "tmp")) and scoped == "1"  # written while the process ran
        assert not os.path.exists(path) and not list((tmp_path / "tmp").iterdir())
