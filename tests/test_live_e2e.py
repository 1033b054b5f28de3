"""Emulator -> real pseudo-terminal (or localhost socket) -> adapter -> poses, as separate processes."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from maghand.io import recording
from maghand.io.outputs import growing_path
from maghand.live.testing import start_adapter, start_emulator
from tests.conftest import COMMITTED, ROOT
from tests.load import busy_processes

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)


def counters_of(stderr_text):
    line = [ln for ln in stderr_text.splitlines() if "adapter: counters" in ln][-1]
    return json.loads(line.split("counters ", 1)[1])


def wait_until_quiet(out, quiet_s=1.0, limit_s=60.0):
    """Wait until the adapter has written everything it will (its output stopped growing for ``quiet_s``):
    whatever the machine's load, the test then sees every pose the adapter made, not those it had time for."""
    last, last_change, start = -1, time.monotonic(), time.monotonic()
    while time.monotonic() - start < limit_s:
        growing = growing_path(out)  # NAME.partial-PID.jsonl while the adapter runs
        size = growing.stat().st_size if growing.exists() else 0
        if size != last:
            last, last_change = size, time.monotonic()
        elif time.monotonic() - last_change > quiet_s:
            return
        time.sleep(0.1)


def wait_for_lines(path, count, limit_s=60.0):
    """Wait until ``path`` holds ``count`` lines; AssertionError, with the count it holds, after ``limit_s`` (a
    silent return let a starved link show as a short file, and a wait for lines that never come as a slow test)."""
    start, held = time.monotonic(), 0
    while time.monotonic() - start < limit_s:
        try:
            held = growing_path(path).read_text().count("\n")  # the final name once the adapter has ended
        except FileNotFoundError:  # not made yet, or renamed into place between the look and the read
            pass
        if held >= count:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path.name} held {held} of the {count} lines waited for after {limit_s:.0f} s")


def run_link(model_dir, tmp_path, emulator_args, adapter_args=(), frames=90, adapter_models=None, expect_lines=None):
    """The emulator's ``frames`` into the adapter: its poses, counters and stderr. ``expect_lines``: the lines a
    clean link gives, waited for before the output's quiet spell is (a CPU-starved adapter can pause longer
    than the spell while frames still wait on the port)."""
    emulator, port = start_emulator("--frames", str(frames), "--rate", "60", *emulator_args)
    out = tmp_path / "poses.jsonl"
    adapter = start_adapter(port, model_dir, out, "--duration", "20", *adapter_args, models=adapter_models)
    emulator.stdin.write("go\n")
    emulator.stdin.flush()
    emulator.wait(timeout=30)
    if expect_lines is not None:
        wait_for_lines(out, expect_lines)
    wait_until_quiet(out)
    adapter.send_signal(signal.SIGINT)
    _, err = adapter.communicate(timeout=20)
    poses = [json.loads(line) for line in out.read_text().splitlines()]
    return poses, counters_of(err), err


@pytest.fixture(scope="module")
def clean_pty_session(quick_run: dict, tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], dict, str]:
    """90 frames over a clean pty link: the poses, the counters and the lines as written (read by two tests)."""
    folder = tmp_path_factory.mktemp("clean_pty")
    poses, counters, _ = run_link(quick_run["model_dir"], folder, ["--pty"], frames=90, expect_lines=90)
    return poses, counters, (folder / "poses.jsonl").read_text()


@pytest.mark.slow
def test_clean_pty_link_frames_in_equal_poses_out(clean_pty_session):
    poses, counters, _ = clean_pty_session
    assert [p["seq"] for p in poses] == list(range(90))
    assert counters["poses_out"] == 90 and counters["lost_frames"] == 0
    assert counters["decoder_crc_errors"] == 0 and counters["decoder_cobs_errors"] == 0
    assert all(len(p["finger_angles"]) == 25 and p["hand"] == "right" for p in poses)
    assert not poses[0]["full_history"] and poses[-1]["full_history"]


@pytest.mark.slow
def test_raw_frames_over_pty(quick_run, tmp_path):
    poses, counters, _ = run_link(
        quick_run["model_dir"], tmp_path, ["--pty", "--frame-type", "raw"], frames=40, expect_lines=40
    )
    assert counters["poses_out"] == 40 and counters["lost_frames"] == 0, str(counters)


@pytest.mark.slow
def test_faults_are_counted_and_the_stream_goes_on(quick_run, tmp_path):
    poses, counters, err = run_link(
        quick_run["model_dir"],
        tmp_path,
        [
            "--pty",
            "--fault-seed",
            "3",
            "--lose",
            "0.05",
            "--garbage",
            "0.05",
            "--bit-flip",
            "2e-5",
            "--truncate",
            "0.03",
            "--drop-byte",
            "1e-5",
            "--stall",
            "0.02",
            "--stall-s",
            "0.1",
        ],
        frames=200,
    )
    seqs = [p["seq"] for p in poses]
    assert seqs == sorted(seqs) and len(poses) > 150
    rejected = counters["decoder_cobs_errors"] + counters["decoder_crc_errors"] + counters["decoder_bad_headers"]
    assert rejected > 0 and counters["lost_frames"] > 0
    # each sequence number counted once: a pose, lost, or arrived with a valid CRC but unusable
    assert counters["poses_out"] + counters["lost_frames"] + counters["decoder_bad_headers"] == seqs[-1] - seqs[0] + 1
    assert "Traceback" not in err


@pytest.mark.slow
def test_vanished_socket_device_reconnects(quick_run, tmp_path):
    poses, counters, err = run_link(
        quick_run["model_dir"], tmp_path, ["--socket", "0", "--close-after", "40", "--reopen-after", "1.0"], frames=100
    )
    assert counters["reconnects"] >= 1 and "device vanished" in err and "is back" in err
    assert max(p["seq"] for p in poses) > 60  # poses resumed after the reconnect


@pytest.mark.slow
def test_sigkill_recording_keeps_all_but_the_last_second(quick_run, tmp_path):
    emulator, port = start_emulator("--frames", "2000", "--rate", "60", "--pty")
    out, record = tmp_path / "poses.jsonl", tmp_path / "live.h5"
    adapter = start_adapter(port, quick_run["model_dir"], out, "--record", str(record))
    emulator.stdin.write("go\n")
    emulator.stdin.flush()
    wait_for_lines(out, 150)  # however long a busy machine takes to get there
    time.sleep(1.2)
    killed_at_us = time.monotonic_ns() // 1000
    os.kill(adapter.pid, signal.SIGKILL)
    adapter.wait()
    emulator.kill()
    emulator.wait()
    assert not out.exists() and not record.exists()  # killed: never renamed; the files keep their temporary names
    out, record = growing_path(out), growing_path(record)
    poses = [json.loads(line) for line in out.read_text().splitlines() if line.endswith("}")]
    old = {p["seq"] for p in poses if p["emitted_monotonic_us"] < killed_at_us - 1_000_000}
    rec = recording.load(record)
    assert len(old) >= 150
    stored = set(dataset_sequences(record))
    assert old <= stored
    assert rec.voltages.shape[1:] == (7, 32) and np.all(np.isfinite(rec.voltages))


def dataset_sequences(path):
    import h5py

    with h5py.File(path, "r", libver="latest", swmr=True) as f:
        return f["extras/sequence"][()].astype(int).tolist()


@pytest.mark.slow
def test_two_hands_one_model_per_hand(quick_run, tmp_path):
    model = str(quick_run["model_dir"])
    poses, counters, _ = run_link(
        quick_run["model_dir"],
        tmp_path,
        ["--pty", "--session", "two-hands"],
        adapter_args=(),
        frames=30,
        adapter_models=("--model-right", model, "--model-left", model),
        expect_lines=60,
    )
    assert counters["poses_out"] == 30, counters
    assert [p["hand"] for p in poses[:4]] == ["right", "left", "right", "left"]


@pytest.mark.slow
def test_view_mode_runs_headless(quick_run, tmp_path):
    """Every frame becomes a pose with the view open, on a machine this test keeps busy (it used to stop at its
    20 s deadline with 26-36 of 40 poses when the cores were busy): the session ends on --max-poses, and the
    deadline is only a guard."""
    env = {**os.environ, "MPLBACKEND": "Agg"}
    with busy_processes(2):
        emulator, port = start_emulator("--frames", "40", "--rate", "60", "--pty")
        out = tmp_path / "poses.jsonl"
        adapter = start_adapter(
            port, quick_run["model_dir"], out, "--view", "--max-poses", "40", "--duration", "150", env=env
        )
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        _, err = adapter.communicate(timeout=180)
        emulator.wait(timeout=30)
    assert adapter.returncode == 0, err[-2000:]
    assert counters_of(err)["poses_out"] == 40
    assert [json.loads(line)["seq"] for line in out.read_text().splitlines()] == list(range(40))


@pytest.mark.slow
def test_sigkill_after_an_idle_spell_loses_no_recorded_frame(quick_run, tmp_path):
    """Frames that arrived before 3 s without frames are on disk when the adapter is killed (it used to flush
    only when a frame arrived)."""
    emulator, port = start_emulator("--frames", "60", "--rate", "60", "--pty")
    rec_path = tmp_path / "live.h5"
    adapter = start_adapter(port, quick_run["model_dir"], tmp_path / "poses.jsonl", "--record", str(rec_path))
    emulator.stdin.write("go\n")
    emulator.stdin.flush()
    emulator.wait(timeout=30)
    wait_for_lines(tmp_path / "poses.jsonl", 60)  # every frame estimated, however busy the machine is
    time.sleep(3.0)  # idle: no frames arrive
    adapter.send_signal(signal.SIGKILL)
    adapter.wait(timeout=10)
    assert not rec_path.exists()  # killed: never renamed into place; the frames are in its temporary file
    rec = recording.load(growing_path(rec_path))
    assert rec.n_frames == 60
    np.testing.assert_array_equal(rec.extras["sequence"], np.arange(60))


@pytest.mark.slow
def test_records_are_strict_json_with_validity(clean_pty_session):
    poses, _, raw = clean_pty_session
    assert all(isinstance(p["valid"], bool) and isinstance(p["warnings"], list) for p in poses)
    assert "NaN" not in raw and "Infinity" not in raw


@pytest.mark.slow
def test_a_missing_port_is_an_error_not_a_silent_exit(quick_run):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "maghand.cli.live",
            "--port",
            "/dev/ttyNOPE9",
            "--model",
            str(quick_run["model_dir"]),
            "--duration",
            "3",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and "no such port" in done.stderr


@pytest.mark.slow
def test_start_up_drops_what_queued_while_loading_and_warns_of_no_clock_jump(tmp_path):
    """The README demo: a tracker that streams before the adapter reads. The frames it sent meanwhile were
    queued behind the loading adapter: the first pose 14 s late, a clock jump warned, latency high for 25 s."""
    emulator, port = start_emulator("--frames", "60", "--loop", "--rate", "60", "--pty")
    emulator.stdin.write("go\n")  # streaming at once, before the adapter is even started
    emulator.stdin.flush()
    time.sleep(0.5)
    out = tmp_path / "poses.jsonl"
    model = ["--model", str(COMMITTED / "paper")]
    adapter = start_adapter(port, None, out, "--max-poses", "60", "--duration", "60", "--status", "0.001", models=model)
    try:
        _, err = adapter.communicate(timeout=90)
    finally:
        emulator.kill()
        emulator.wait()
    counters = counters_of(err)
    poses = [json.loads(line) for line in out.read_text().splitlines()]
    # what waited was dropped (by pyserial's flush at the open, or counted in backlog_dropped: a race)
    assert poses[0]["seq"] > 0 and "backlog_dropped" in counters
    # at most the packet the open cut (pyserial flushes the port's input as it opens it, mid-packet)
    assert counters["decoder_cobs_errors"] + counters["decoder_crc_errors"] <= 1
    assert counters["clock_jumps"] == 0 and "device clock moved" not in err
    assert len(poses) == counters["poses_out"] >= 60 and counters["lost_frames"] == 0
    assert max(p["latency_ms"] for p in poses[:10]) < 1000  # milliseconds, not the seconds of a queue
    # the session's summary, in words
    assert "poses in " in err and "% valid" in err and "latency p50" in err and f"wrote {out}" in err
    status = [line for line in err.splitlines() if " poses out; lost " in line]  # --status: readable lines
    assert status and not any("{" in line for line in status)


@pytest.mark.slow
def test_two_hands_on_the_default_run_are_served_as_two_hands(tmp_path):
    """``emulate --session two-hands`` into ``live`` with the generalist: every frame was rejected, one warning each."""
    poses, counters, err = run_link(
        COMMITTED / "general", tmp_path, ["--pty", "--session", "two-hands"], frames=20, expect_lines=40
    )
    assert counters["poses_out"] == 20 and counters["rejected_shape"] == 0
    assert [p["hand"] for p in poses[:4]] == ["right", "left", "right", "left"]
    assert "markers, expected" not in err
