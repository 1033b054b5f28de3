"""The portable exports (LiteRT, ONNX) of the committed runs against their SavedModels, and the runtime choice."""

import shutil

import numpy as np
import pytest

from maghand.net.estimator import PoseEstimator
from maghand.net.portable_runtimes import OUTPUTS
from maghand.net.run import ModelError
from maghand.net.runtimes import open_runtime

from tests.conftest import COMMITTED

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)
RUNS = [COMMITTED / "paper", COMMITTED / "general"]


@pytest.fixture(scope="module")
def windows():
    from maghand.io.recording import history_windows
    from maghand.sim.simulator import Simulator

    rec = Simulator().session("free", 80, seed=21)
    return history_windows(rec.voltages, 5)[8:72].astype(np.float32)


@pytest.mark.parametrize("run", RUNS, ids=lambda p: p.name)
@pytest.mark.parametrize("kind", ["litert", "onnx"])
def test_portable_files_compute_what_the_savedmodel_computes(run, kind, windows):
    reference = {k: v.numpy() for k, v in PoseEstimator(run, trust_model=True).serve(windows).items()}
    runtime = open_runtime(run, kind)
    out = runtime.serve(windows)
    for name in OUTPUTS:
        half_range = (reference[name].max() - reference[name].min()) / 2  # of the output as a whole
        assert np.abs(out[name] - reference[name]).max() <= 1e-4 * half_range, name
    single = runtime.pose(windows[5])
    np.testing.assert_allclose(single[:3], reference["palm_position"][5], atol=1e-6)
    np.testing.assert_allclose(single[7:], reference["finger_angles"][5], atol=1e-3)


def test_each_runtime_named_serves_in_that_runtime_and_agrees_with_the_others(windows):
    """``--runtime litert|onnx|tf`` gives that runtime (by name and by class), each the same poses as the
    TensorFlow one within the portable files' tolerance."""
    from maghand.net import runtimes

    served = {kind: open_runtime(RUNS[1], kind) for kind in ("litert", "onnx", "tf")}
    assert {kind: r.name for kind, r in served.items()} == {"litert": "litert", "onnx": "onnx", "tf": "tf"}
    assert isinstance(served["tf"], runtimes.TensorFlowRuntime)
    assert type(served["litert"]) is not type(served["onnx"])
    reference = served["tf"].serve(windows[:8])["palm_position"]
    for kind in ("litert", "onnx"):
        np.testing.assert_allclose(served[kind].serve(windows[:8])["palm_position"], reference, atol=1e-5)


@pytest.mark.slow
def test_auto_picks_a_portable_runtime_and_an_exported_file_changed_is_refused(quick_run, tmp_path):
    assert open_runtime(RUNS[1], "auto").name in ("litert", "onnx")
    copy = tmp_path / "run"
    shutil.copytree(quick_run["model_dir"], copy)  # a run as training exported it: every file's hash listed
    data = bytearray((copy / "model.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / "model.onnx").write_bytes(bytes(data))
    with pytest.raises(ModelError, match="model.onnx"):
        open_runtime(copy, "onnx")
    with pytest.raises(ModelError, match="unknown runtime"):
        open_runtime(copy, "tpu")


def test_a_derived_file_changed_or_removed_is_derived_again_from_the_weights(tmp_path, caplog):
    """A committed run keeps weights.h5 only; its portable files are derived here and verified by derived.json."""
    import hashlib
    import json

    copy = tmp_path / "run"
    shutil.copytree(RUNS[1], copy)
    derived = json.loads((copy / "derived.json").read_text())
    data = bytearray((copy / "model.tflite").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / "model.tflite").write_bytes(bytes(data))
    assert open_runtime(copy, "litert").pose(np.full((6, 7, 32), 1e-3, np.float32)).shape == (32,)
    assert "model.tflite: not the file derived" in caplog.text
    assert hashlib.sha256((copy / "model.tflite").read_bytes()).hexdigest() == derived["files"]["model.tflite"]
    (copy / "model.onnx").unlink()
    open_runtime(copy, "onnx")
    assert (copy / "model.onnx").exists() and json.loads((copy / "derived.json").read_text())[
        "files"
    ].keys() == derived["files"].keys()


def test_the_live_path_gives_the_offline_model_s_poses_frame_by_frame():
    """The adapter's window (oldest first, edge padding at the start, held frames over a short gap) and runtime
    reproduce the offline model on the windows a recording defines."""
    from maghand.io import protocol
    from maghand.io.recording import history_windows
    from maghand.live.estimate import LiveEstimator
    from maghand.net.estimator import load
    from maghand.sim.simulator import Simulator

    rec = Simulator().session("paper", 30, seed=4)
    live = LiveEstimator({"auto": RUNS[0]}, estimator="net")  # the network path itself
    sequences = [k for k in range(30) if k not in (12, 13)]  # two frames lost on the link
    volts = rec.voltages.copy()
    volts[12:14] = volts[11]  # what the window holds over the gap
    offline = load(RUNS[0]).predict(history_windows(volts, 5))
    for k in sequences:
        records, _, pose = live.process(
            protocol.Frame(k, k * 33_333, protocol.FRAME_DEMODULATED, 7, voltages=rec.voltages[k]), k / 30
        )
        np.testing.assert_allclose(pose[:3], offline[k, :3], atol=2e-6)
        np.testing.assert_allclose(pose[7:], offline[k, 7:], atol=2e-3)
    assert live.counters.lost_frames == 2
