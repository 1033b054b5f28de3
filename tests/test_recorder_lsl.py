"""maghand record client --lsl: an LSL stream recorded beside the tracker, aligned to the frames' times.

The stream sent here carries its own send time as a value (``local_clock() - t0``, double precision), so the
value the recording holds at each frame is the time that frame was aligned to: it must equal the frame's
server time, whatever the client's clock offset."""

import threading
import time

import numpy as np
import pytest

from maghand.io import recording
from maghand.record.rig import Rig

pylsl = pytest.importorskip("pylsl")


def test_an_lsl_stream_is_recorded_aligned_to_the_frames(tmp_path):
    name = f"maghand-emg-{time.monotonic_ns()}"
    info = pylsl.StreamInfo(name, "EMG", 2, 500, pylsl.cf_double64, "test-emg")
    channels = info.desc().append_child("channels")
    for label in ("clock", "ramp"):
        channels.append_child("channel").append_child_value("label", label)
    outlet = pylsl.StreamOutlet(info)
    t0 = pylsl.local_clock()
    stop = threading.Event()

    def send():
        while not stop.is_set():
            now = pylsl.local_clock()
            outlet.push_sample([now - t0, 2.0 * (now - t0)], now)
            time.sleep(0.002)

    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    rig = Rig(tmp_path, duration=4.0, lead_s=10.0, client_args=("--lsl", name))
    try:
        rig.launch()
        rig.stop_server_when_done()
    finally:
        rig.kill_all()
        stop.set()
    assert rig.procs["client"].returncode == 0, rig.stderr_of("client").read_text()[-2000:]
    rec = recording.load(rig.out)
    assert rec.attrs["recorder"]["lsl"]["channels"] == ["clock", "ramp"]
    assert rec.attrs["recorder"]["lsl"]["type"] == "EMG"
    values, valid = rec.extras["lsl"], rec.extras["lsl_valid"].astype(bool)
    assert values.shape == (rec.n_frames, 2) and valid.mean() > 0.95
    # the server's clock is this host's monotonic clock, as local_clock() is: the frame time is the sent time
    error = values[valid, 0] + t0 - rec.extras["server_time_s"][valid]
    assert np.all(np.abs(error - np.median(error)) < 2e-3) and abs(np.median(error)) < 2e-3, (error.min(), error.max())
    np.testing.assert_allclose(values[valid, 1], 2 * values[valid, 0], rtol=1e-9, atol=1e-9)
    assert np.all(np.isnan(values[~valid]))
