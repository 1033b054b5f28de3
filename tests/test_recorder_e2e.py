"""The two-PC recorder end to end on loopback: three emulators, server and client as separate processes."""

import json
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from maghand.io import recording
from maghand.io.outputs import growing_path
from maghand.record import wire
from maghand.record.rig import NO_DEVICES, TOKEN, Rig, client_command, read_port, score, server_command, start
from tests.conftest import ROOT
from tests.load import busy_processes

pytestmark = pytest.mark.slow  # every test runs the recorder chain for seconds

GAP_S = 0.030  # the client's default --optitrack-gap and --leap-gap


def record_session(tmp_path_factory: pytest.TempPathFactory, lead_s: float = Rig.lead_s) -> dict:
    """One session recorded while two busy processes compete for the cores (a recording PC is rarely idle):
    the assertions below on alignment must hold whatever else the machine does. A Lab Streaming Layer stream is
    recorded beside it (``--lsl``): its values are its own send times (``local_clock() - t0``, double precision),
    so the value recorded at each frame is the time that frame was aligned to. ``lead_s``: the rig's set-up
    time before the emulators start (Rig.lead_s)."""
    import threading

    pylsl = pytest.importorskip("pylsl")
    name = f"maghand-emg-{time.monotonic_ns()}"
    info = pylsl.StreamInfo(name, "EMG", 2, 500, pylsl.cf_double64, "test-emg")
    channels = info.desc().append_child("channels")
    for label in ("clock", "ramp"):
        channels.append_child("channel").append_child_value("label", label)
    outlet, t0, stop = pylsl.StreamOutlet(info), pylsl.local_clock(), threading.Event()

    def send():
        while not stop.is_set():
            now = pylsl.local_clock()
            outlet.push_sample([now - t0, 2.0 * (now - t0)], now)
            time.sleep(0.002)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    # The client's defaults (--stale 0.25 s) under this load: its Leap reader once decoded each LeapC frame alone
    # (3.6 ms: 40 % of a core at 110 Hz), fell seconds behind on a busy machine and wrote runs of frames without
    # their Leap samples; frames are decoded in batches now (maghand.record.leap.decode_frames)
    client_args = ("--lsl", name)
    rig = Rig(tmp_path_factory.mktemp("recorded"), duration=10.0, client_args=client_args, lead_s=lead_s)
    with busy_processes(2):
        try:
            rig.launch()
            rig.stop_server_when_done()
        finally:
            rig.kill_all()
            stop.set()
    assert rig.procs["client"].returncode == 0, rig.stderr_of("client").read_text()[-2000:]
    return {"rig": rig, "lsl_t0": t0, **score(rig, GAP_S)}


def alignment_held(session: dict) -> bool:
    """What the alignment tests below require of a session's timing: > 500 frames with truth, and each source's
    invalid flags off only where a sample lies within 1 ms of a frame (at most 3 frames)."""
    return session["rec"].valid.sum() > 500 and all(
        session[s]["mismatch"].sum() <= 3 and np.all(session[s]["nearest_s"][session[s]["mismatch"]] < 1e-3)
        for s in ("optitrack", "leap")
    )


def timing_lost(session: dict) -> str:
    """Where a session's timing was lost: its frames with truth, and each source's frames flagged other than its
    own log says (first and last of each run of them)."""
    parts = [f"{int(session['rec'].valid.sum())} frames with truth"]
    for source in ("optitrack", "leap"):
        wrong = np.flatnonzero(session[source]["mismatch"])
        runs = np.split(wrong, np.flatnonzero(np.diff(wrong) > 1) + 1) if len(wrong) else []
        parts.append(f"{source} flags off at frames " + (", ".join(f"{r[0]}-{r[-1]}" for r in runs[:6]) or "none"))
    return "; ".join(parts)


@pytest.fixture(scope="module")
def rig_session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The session the tests below score. Under the whole suite's load a 10 s session with two busy processes
    beside it has lost its timing in 2 of 4 runs on a 2-core machine (462 frames with truth; 12 Leap flags off
    by one bracket), and the set-up of its five processes once outlasted the rig's then fixed 15 s lead (the 7
    tests errored): such a session is recorded once more, with a warning (and twice the lead after a set-up
    that outlasted it), and the tests judge the next; a third session that fails as well fails them. Both causes
    were found: the client's Leap reader fell behind (record_session's comment), and the session now starts when
    its processes are up (Rig.lead_s is only the longest set-up waited for); the retries stay for a machine
    busier than the test's own load."""
    import warnings

    try:
        session = record_session(tmp_path_factory)
    except RuntimeError as err:  # its five processes took longer to start than the rig's lead (a busy machine)
        if "set-up outlasted" not in str(err):
            raise
        warnings.warn(f"{err}; recording the session once more with twice the lead")
        return record_session(tmp_path_factory, lead_s=2 * Rig.lead_s)
    for attempt in (2, 3):  # a CI run under the suite's load lost the timing of two sessions in a row once
        if alignment_held(session):
            return session
        warnings.warn(
            f"the recorder rig's session lost its timing under load ({timing_lost(session)}); recording it once "
            f"more ({attempt})"
        )
        session = record_session(tmp_path_factory)
    return session


def test_an_lsl_stream_is_recorded_aligned_to_the_frames(rig_session):
    """maghand record client --lsl: the stream interpolated at every frame; the server's clock is this host's
    monotonic clock, as local_clock() is, so the value at each frame is the frame's server time."""
    rec = recording.load(rig_session["rig"].out)
    assert rec.attrs["recorder"]["lsl"]["channels"] == ["clock", "ramp"]
    assert rec.attrs["recorder"]["lsl"]["type"] == "EMG"
    values, valid = rec.extras["lsl"], rec.extras["lsl_valid"].astype(bool)
    assert values.shape == (rec.n_frames, 2) and valid.mean() > 0.95
    error = values[valid, 0] + rig_session["lsl_t0"] - rec.extras["server_time_s"][valid]
    assert np.all(np.abs(error - np.median(error)) < 2e-3) and abs(np.median(error)) < 2e-3, (error.min(), error.max())
    np.testing.assert_allclose(values[valid, 1], 2 * values[valid, 0], rtol=1e-9, atol=1e-9)
    assert np.all(np.isnan(values[~valid]))


def test_every_im3d_frame_is_recorded_once_in_order(rig_session):
    rec = rig_session["rec"]
    np.testing.assert_array_equal(rec.extras["sequence"], np.arange(600))
    assert rec.attrs["source"] == "maghand.record" and rec.attrs["hand"] == "right"
    # Session time follows the IM3D device clock (40 ppm fast, offset 7 s) to within the clock mapping's jitter,
    # from the first frame on (the first 0.15 s are mapped in hindsight).
    assert np.max(np.abs(np.diff(rec.time) - 1 / 60)) < 0.001


def test_the_status_counts_every_sample_lost_on_the_links(rig_session):
    summary = json.loads(rig_session["rig"].stderr_of("client").read_text().split("done ", 1)[1])
    assert summary["im3d_lost"] == 0
    for source in ("optitrack", "leap"):
        sent = rig_session[source]["log"]["sent"]
        first, last = np.flatnonzero(sent)[[0, -1]]
        assert summary[f"{source}_lost"] == (~sent[first : last + 1]).sum() > 5
        assert summary[f"{source}_samples"] == sent.sum()
    opti = rig_session["optitrack"]["log"]
    assert summary["optitrack_invalid"] == (~opti["valid"][opti["sent"]]).sum()


def test_merged_truth_matches_the_simulation_despite_offsets_jitter_and_drops(rig_session):
    """Clock offsets of 7, 123.4 and 55.5 s between devices and 37.25 s between the two hosts, drifts of
    40-80 ppm, exponential latency jitter, 3 % packet loss and occlusion dropouts: the merged pose (noise off
    in the emulators) matches the world's pose within what linear interpolation between samples leaves.
    The Leap emulator sends LeapC bone quaternions here, so the bone-to-angle conversion runs end to end."""
    assert rig_session["rec"].valid.sum() > 500
    position_mm = 1e3 * rig_session["position_error_m"]
    rotation_deg, finger_deg = rig_session["rotation_error_deg"], rig_session["finger_error_deg"]
    assert np.max(position_mm) < 0.1 and np.max(rotation_deg) < 0.05 and np.max(finger_deg) < 1.0
    assert np.median(finger_deg) < 0.2
    # The clock chain itself: the time shift that best explains each source's recorded values. The devices'
    # 0.5 ms minimum transport delay is invisible to the running-minimum mapping, so about that much remains.
    for source in ("optitrack", "leap"):
        assert abs(rig_session[source]["time_error_s"]) < 1e-3
    # The recording states how far each mapping may be off at the end of the session (the envelope's own
    # estimate; start-up is larger), and it is below what the recording's alignment needs.
    uncertainty = rig_session["rec"].attrs["clock_uncertainty_s"]
    assert set(uncertainty) == {"im3d", "optitrack", "leap", "host_offset"}
    assert all(0 <= u["last"] <= u["max"] for u in uncertainty.values())
    assert all(u["last"] < 1e-3 for u in uncertainty.values())


@pytest.mark.parametrize("source", ["optitrack", "leap"])
def test_invalid_flags_exactly_where_a_source_was_missing(rig_session, source):
    """Against the emulator's own log of what it sent and flagged, in true session time."""
    scored = rig_session[source]
    log = scored["log"]
    assert (~log["valid"]).sum() > 5 and (~log["sent"]).sum() > 5  # the emulator did drop and lose samples
    assert (~scored["expected"]).sum() > 3
    mismatch, nearest = scored["mismatch"], scored["nearest_s"]
    # Only where a sample lies within the clock mapping's error (< 1 ms) of the frame can the bracket differ.
    assert np.all(nearest[mismatch] < 1e-3), (np.flatnonzero(mismatch), nearest[mismatch])
    assert mismatch.sum() <= 3
    rec = rig_session["rec"]
    np.testing.assert_array_equal(
        rec.valid, rec.extras["optitrack_valid"].astype(bool) & rec.extras["leap_valid"].astype(bool)
    )


def test_a_recorded_session_is_a_drop_in_training_set(rig_session):
    """What ``reproduce/train.py --data REC.h5`` does with a recording before it trains, on the rig's: the
    configuration's check accepts it and the split gives windows of the simulated sessions' shape with finite
    inputs and labels (a NaN of a frame without truth in a label would poison the loss). The training on such
    windows is the quick run's (tests/test_evaluate.py); a whole run on a recording is in
    benchmarks/bench_recorded_training.py."""
    from maghand.config import load_config
    from maghand.net import training
    from maghand.sim.simulator import Simulator

    config = load_config()
    rec = recording.load(rig_session["rig"].out)
    training.check_recording(rec, config, str(rig_session["rig"].out))
    split = training.split_sessions([rec], config)
    simulated = training.split_sessions([Simulator().session("paper", 300, seed=1)], config)
    for name in ("x_train", "y_train", "x_test", "y_test"):
        ours, theirs = getattr(split, name), getattr(simulated, name)
        assert len(ours) > 0 and ours.shape[1:] == theirs.shape[1:] and np.all(np.isfinite(ours)), name
    assert rec.attrs["marker_frequencies_hz"] == rig_session["rec"].attrs["marker_frequencies_hz"]


def test_the_server_refuses_a_wrong_token(tmp_path):
    server = start(
        server_command(*NO_DEVICES, 0),
        stderr=subprocess.PIPE,
    )
    try:
        port = int(read_port(server))
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            conn = wire.Connection(sock)
            conn.send({"type": "hello", "version": wire.VERSION, "token": "not-the-token"})
            assert conn.receive() == {"type": "refused", "reason": "bad token"}
            assert conn.receive() is None  # and closed, with no data sent
            conn.close()
        client = subprocess.run(
            [sys.executable, *client_command(f"127.0.0.1:{port}", "wrong", "emulated:0", tmp_path / "x.h5")],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert client.returncode == 3 and "refused the connection: bad token" in client.stderr
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:  # the right token is welcome
            conn = wire.Connection(sock)
            conn.send({"type": "hello", "version": wire.VERSION, "token": TOKEN})
            assert conn.receive()["type"] == "welcome"
            conn.close()
    finally:
        server.send_signal(signal.SIGTERM)
        _, err = server.communicate(timeout=20)
    assert err.count("bad token") == 2 and '"refused": 2' in err
    assert "listening on 127.0.0.1:" in err  # localhost unless --bind says otherwise


def received_so_far(err_path):
    """Frames the client has received, from its latest status line (0 before the first)."""
    text = err_path.read_text() if err_path.exists() else ""
    found = re.findall(r"received (\d+)", text)
    return int(found[-1]) if found else 0


def record_then_kill(tmp_path, victim: str, **rig_options):
    rig = Rig(tmp_path, duration=8.0, **rig_options)
    history = []
    try:
        rig.launch()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            history.append((time.monotonic(), received_so_far(rig.stderr_of("client"))))
            if history[-1][1] > 150:
                break
            time.sleep(0.05)
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            history.append((time.monotonic(), received_so_far(rig.stderr_of("client"))))
            time.sleep(0.05)
        killed_at = time.monotonic()
        rig.procs[victim].send_signal(signal.SIGKILL)
        if victim == "server":
            rig.procs["client"].wait(timeout=20)
    finally:
        rig.kill_all()
    earlier = max(n for t, n in history if t <= killed_at - 1.0)
    return rig, earlier


def test_sigkill_of_the_client_loses_at_most_the_last_second(tmp_path):
    # Raw ADC blocks (demodulated by the server) and the Unity angle format, for variety.
    rig, received_a_second_before = record_then_kill(tmp_path, "client", im3d_frame_type="raw", leap_format="unity")
    assert not rig.out.exists()  # killed before its end: the recording was never renamed into place
    partial = growing_path(rig.out)
    assert partial.name.startswith(f"{rig.out.stem}.partial-")
    rec = recording.load(partial)  # readable although its writer died without closing it
    assert received_a_second_before > 100
    assert rec.n_frames >= received_a_second_before
    np.testing.assert_array_equal(rec.extras["sequence"], np.arange(rec.n_frames))


def test_sigkill_of_the_server_leaves_a_complete_closed_recording(tmp_path):
    rig, received_a_second_before = record_then_kill(tmp_path, "server")
    assert rig.procs["client"].returncode == 0
    err = rig.stderr_of("client").read_text()
    assert "connection" in err.split("done", 1)[1]  # it noticed the server vanish and closed the file
    rec = recording.load(rig.out)
    total = int(re.search(r'"frames": (\d+)', err.split("done", 1)[1]).group(1))
    assert rec.n_frames == total >= received_a_second_before > 100
