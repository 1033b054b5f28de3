"""Loading a run from elsewhere: nothing runs but arithmetic unless trusted; every file and field is checked."""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from maghand.net.estimator import load
from maghand.net.run import ModelError
from tests.conftest import COMMITTED, ROOT

pytestmark = pytest.mark.usefixtures("derived_runs")  # serves a committed run (tests/conftest.py)

PAPER = COMMITTED / "paper"


def hostile_savedmodel(path: Path, marker: Path) -> None:
    """A SavedModel whose serve writes a file: what a downloaded model could do when its graph runs."""
    import tensorflow as tf

    class Hostile(tf.Module):
        @tf.function(input_signature=[tf.TensorSpec((None, 6, 7, 32), tf.float32, name="voltages")])
        def serve(self, voltages):
            tf.io.write_file(str(marker), "written by the model")
            n = tf.shape(voltages)[0]
            return {
                "palm_position": tf.zeros((n, 3)),
                "palm_quaternion": tf.tile([[0.0, 0, 0, 1]], [n, 1]),
                "finger_angles": tf.zeros((n, 25)),
            }

    module = Hostile()
    tf.saved_model.save(module, str(path), signatures={"serving_default": module.serve})


def run_copy(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(PAPER, run)
    return run


def savedmodel_run(tmp_path: Path) -> Path:
    """A run whose only weights are its SavedModel (as runs were before weights.h5), every file's hash listed."""
    from maghand.net.export import rehash_run

    run = run_copy(tmp_path)
    (run / "weights.h5").unlink()
    (run / "derived.json").unlink()
    rehash_run(run)
    return run


def test_a_hostile_savedmodel_does_not_run_unless_trusted(tmp_path):
    from maghand.net.export import rehash_run

    run = savedmodel_run(tmp_path)
    shutil.rmtree(run / "savedmodel")
    marker = tmp_path / "pwned.txt"
    hostile_savedmodel(run / "savedmodel", marker)
    rehash_run(run)  # even with matching hashes (the attacker wrote metadata.json too)
    with pytest.raises(ModelError, match="no weight for"):
        load(run)
    assert not marker.exists(), "the safe load never ran the graph"
    load(run, trust_model=True)
    assert marker.exists(), "trusted, the graph runs (the warm-up call): this is why trust is opt-in"


def test_the_adapter_refuses_an_untrusted_hostile_model_before_any_frame(tmp_path):
    from maghand.net.export import rehash_run

    run = savedmodel_run(tmp_path)
    shutil.rmtree(run / "savedmodel")
    marker = tmp_path / "pwned.txt"
    hostile_savedmodel(run / "savedmodel", marker)
    rehash_run(run)
    command = [
        sys.executable,
        "-m",
        "maghand.cli.live",
        "--port",
        "loop://",
        "--model",
        str(run),
        "--duration",
        "1",
    ]
    done = subprocess.run(command + ["--runtime", "tf"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "no weight for" in done.stderr
    assert not marker.exists()
    # The portable files (LiteRT, ONNX; verified by hash) are served instead: the SavedModel graph never runs.
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-1500:]
    assert not marker.exists()


def test_safe_load_equals_the_savedmodel_on_the_shipped_run():
    rng = np.random.default_rng(0)
    windows = rng.normal(0, 2e-3, (32, 6, 7, 32)).astype(np.float32)
    np.testing.assert_array_equal(load(PAPER).predict(windows), load(PAPER, trust_model=True).predict(windows))


def test_changed_weights_are_refused(tmp_path):
    run = run_copy(tmp_path)
    data = bytearray((run / "weights.h5").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (run / "weights.h5").write_bytes(bytes(data))
    with pytest.raises(ModelError, match="weights.h5: SHA-256 .* differs from metadata.json"):
        load(run)
    run = savedmodel_run(tmp_path / "exported")
    variables = run / "savedmodel" / "variables" / "variables.data-00000-of-00001"
    data = bytearray(variables.read_bytes())
    data[1000] ^= 0xFF
    variables.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="differs from metadata.json"):
        load(run)
    with pytest.raises(ModelError, match="differs from metadata.json"):
        load(run, trust_model=True)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("marker_frequencies_hz", [100e3, 115e3, 130e3, 145e3, 160e3], "5 frequencies for a model of 7 markers"),
        ("input_shape", [6, 7, 16], "input_shape"),
        ("pose_names", ["x"] * 17, "pose_names"),
    ],
)
def test_metadata_that_contradicts_the_model_is_refused(tmp_path, field, value, message):
    run = run_copy(tmp_path)
    meta = json.loads((run / "metadata.json").read_text())
    meta[field] = value
    (run / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match=message):
        load(run)


def test_metadata_input_shape_that_differs_from_the_network_is_refused(tmp_path):
    run = run_copy(tmp_path)
    meta = json.loads((run / "metadata.json").read_text())
    meta["input_shape"] = [6, 5, 32]
    meta["marker_frequencies_hz"] = meta["marker_frequencies_hz"][:5]
    (run / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="shape"):
        load(run)


def _metadata_only(tmp_path: Path, change) -> Path:
    """A folder holding only the shipped run's metadata.json, changed: read_metadata needs nothing else."""
    run = tmp_path / "meta_run"
    run.mkdir()
    meta = json.loads((PAPER / "metadata.json").read_text())
    meta = change(meta)
    (run / "metadata.json").write_text(json.dumps(meta))
    return run


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda m: [m], "expected a JSON object of fields, got <a list of 1 item>"),
        (lambda m: {**m, "pose_names": 32}, "'pose_names' must name the 32 values"),
        (lambda m: {**m, "pose_names": list(range(32))}, "'pose_names' must name the 32 values"),
        (lambda m: {**m, "marker_frequencies_hz": ["100k"] * 7}, "must hold positive frequencies"),
        (lambda m: {**m, "marker_frequencies_hz": [-100e3] * 7}, "must hold positive frequencies"),
        (lambda m: {**m, "marker_frequencies_hz": [0.0] * 7}, "must hold positive frequencies"),
        (lambda m: {**m, "input_shape": [6, True, 32]}, "'input_shape' must be [frames, markers, 32]"),
        (lambda m: {**m, "input_shape": [6, 7, 32, 1]}, "'input_shape' must be [frames, markers, 32]"),
        (lambda m: {**m, "input_shape": [6, 7, 32.0]}, "'input_shape' must be [frames, markers, 32]"),
        (lambda m: {**m, "coil_layout": {"pitch_m": -0.04, "radius_m": 0.015}}, "'coil_layout' must give pitch_m"),
        (lambda m: {**m, "coil_layout": "40 mm"}, "'coil_layout' must give pitch_m"),
    ],
)
def test_malformed_metadata_is_a_model_error_naming_the_field(tmp_path, change, words):
    """Each of these ended in an AttributeError, TypeError or a noise sigma of nan V."""
    from maghand.net.run import read_metadata

    run = _metadata_only(tmp_path, change)
    with pytest.raises(ModelError) as err:
        read_metadata(run)
    assert words in str(err.value) and "metadata.json" in str(err.value)


def test_metadata_nested_too_deep_or_with_huge_integers_is_refused(tmp_path):
    from maghand.net.run import read_metadata

    run = tmp_path / "r"
    run.mkdir()
    (run / "metadata.json").write_text('{"x": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ModelError, match="nested deeper than"):
        read_metadata(run)
    (run / "metadata.json").write_text('{"epoch": 1' + "0" * 400 + "}")
    with pytest.raises(ModelError, match="an integer of 401 digits"):
        read_metadata(run)


@pytest.mark.parametrize(
    "key", ["savedmodel/../../outside.txt", "../outside.txt", "/etc/hostname", "", "savedmodel/../../../../etc/passwd"]
)
def test_a_hash_list_that_points_out_of_the_run_is_refused_before_any_file_is_read(tmp_path, monkeypatch, key):
    """The outside file's hash is listed correctly, so a check that read it would pass: the refusal must come
    from the path alone, and nothing may be read (every read_bytes is watched)."""
    import hashlib

    from maghand.net.run import Run

    run = tmp_path / "run"
    (run / "savedmodel").mkdir(parents=True)
    outside = tmp_path / "outside.txt"
    outside.write_text("not the model's")
    (run / "savedmodel" / "saved_model.pb").write_text("pb")
    listed = {
        "savedmodel/saved_model.pb": hashlib.sha256(b"pb").hexdigest(),
        key: hashlib.sha256(outside.read_bytes()).hexdigest(),
    }
    reads = []
    monkeypatch.setattr(Path, "read_bytes", lambda self: reads.append(self) or b"")
    with pytest.raises(ModelError, match="not a path inside the run|leads out of the run"):
        Run(run, {"files_sha256": listed}).verify_files(["savedmodel"])
    assert reads == []


def test_a_listed_link_that_leads_out_of_the_run_is_refused(tmp_path):
    import hashlib

    from maghand.net.run import Run

    run = tmp_path / "run"
    run.mkdir()
    outside = tmp_path / "secret.txt"
    outside.write_text("secret")
    (run / "palm.keras").symlink_to(outside)
    with pytest.raises(ModelError, match="leads out of the run"):
        Run(run, {"files_sha256": {"palm.keras": hashlib.sha256(b"secret").hexdigest()}}).verify_files(["palm.keras"])


# -- trust on every load, whatever the runtime; a recording of another device refused (issue 35) -------------------

GENERAL = COMMITTED / "general"


def general_copy(tmp_path: Path) -> Path:
    """models/general with its derived files (derived.json, LiteRT, ONNX, SavedModel)."""
    run = tmp_path / "general"
    shutil.copytree(GENERAL, run)
    return run


@pytest.mark.parametrize(
    "change, words",
    [
        (lambda m: {**m, "format": "maghand-run/2"}, "field 'format' is 'maghand-run/2'"),
        (lambda m: {**m, "hand": "foot"}, "field 'hand' must be one of right, left, both, got 'foot'"),
        (lambda m: {**m, "hand": ["right"]}, "field 'hand' must be a JSON str"),
        (lambda m: {**m, "marker_frequencies_hz": [1.0 + k for k in range(7)]}, "from 1000 Hz to below 256000 Hz"),
        (lambda m: {**m, "marker_frequencies_hz": [200e3 + 15e3 * k for k in range(7)]}, "to below 256000 Hz"),
        (lambda m: {**m, "marker_frequencies_hz": [100e3] * 7}, "distinct frequencies"),
        (lambda m: {**m, "history_padding": "mirror"}, "'history_padding' must be edge or zeros"),
        (lambda m: {**m, "git_revision": 5}, "field 'git_revision' must be a JSON str or NoneType"),
        (lambda m: {**m, "config": "paper"}, "field 'config' must be a JSON dict"),
        (lambda m: {k: v for k, v in m.items() if k != "hand"}, "field 'hand' is missing"),
        (lambda m: {**m, "files_sha256": {"weights.h5": 12}}, "'files_sha256' must map each file to its SHA-256"),
    ],
)
def test_metadata_is_checked_against_its_schema(tmp_path, change, words):
    from maghand.net.run import read_metadata

    (tmp_path / "good").mkdir()
    read_metadata(_metadata_only(tmp_path / "good", lambda m: m))  # the shipped run's own passes
    with pytest.raises(ModelError) as err:
        read_metadata(_metadata_only(tmp_path, change))
    assert words in str(err.value) and "metadata.json" in str(err.value), str(err.value)


def _flip_weights(run: Path) -> None:
    data = bytearray((run / "weights.h5").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (run / "weights.h5").write_bytes(bytes(data))


def _link_weights(run: Path) -> None:
    (run / "weights.h5").unlink()
    (run / "weights.h5").symlink_to(PAPER / "weights.h5")  # another run's


@pytest.mark.parametrize("kind", ["litert", "onnx"])
def test_the_weights_are_verified_whatever_the_runtime(tmp_path, kind):
    """The portable files are trusted by the weights' hash in derived.json: the weights themselves are checked."""
    from maghand.net.runtimes import open_runtime

    run = general_copy(tmp_path)
    assert open_runtime(run, kind).pose(np.full((6, 7, 32), 1e-3, np.float32)).shape == (32,)
    for change, words in ((_flip_weights, "differs from metadata.json"), (_link_weights, "leads out of the run")):
        change(run)
        with pytest.raises(ModelError, match=words):
            open_runtime(run, kind)
        (run / "weights.h5").unlink()
        shutil.copy(GENERAL / "weights.h5", run / "weights.h5")


def test_the_weights_are_verified_for_a_trusted_savedmodel(tmp_path):
    from maghand.net.runtimes import open_runtime

    run = general_copy(tmp_path)
    _flip_weights(run)
    with pytest.raises(ModelError, match="weights.h5: SHA-256 .* differs from metadata.json"):
        open_runtime(run, "tf", trust_model=True)


def _recording(tmp_path: Path, **attrs) -> Path:
    from maghand.io.recording import save
    from maghand.sim.simulator import Simulator

    rec = Simulator().session("free", 60, seed=3)
    rec.attrs.update(attrs)
    return save(rec, tmp_path / "rec.h5")


OTHER_DEVICE = [
    ({"marker_frequencies_hz": [200e3 + 15e3 * k for k in range(7)]}, "field 'marker_frequencies_hz'"),
    ({"coil_pitch_m": 0.05}, "field 'coil_pitch_m': 0.05 m, the model was trained for 0.04 m"),
]


@pytest.mark.parametrize("attrs, words", OTHER_DEVICE)
def test_estimate_refuses_a_recording_of_another_device(tmp_path, attrs, words, capsys):
    from maghand.cli.estimate import main

    args = ["--model", str(GENERAL), "--estimator", "net", "--out", str(tmp_path / "out.h5")]
    assert main(["--recording", str(_recording(tmp_path)), *args]) == 0  # the model's own device: estimated
    (tmp_path / "out.h5").unlink()
    capsys.readouterr()
    assert main(["--recording", str(_recording(tmp_path, **attrs)), *args]) == 2
    assert words in capsys.readouterr().err and not (tmp_path / "out.h5").exists()


@pytest.mark.parametrize("attrs, words", OTHER_DEVICE)
def test_calibration_without_truth_refuses_a_recording_of_another_device(tmp_path, attrs, words, capsys):
    from maghand.cli.calibrate import main

    path = _recording(tmp_path, **attrs)
    assert (
        main(["--recording", str(path), "--no-truth", "--model", str(GENERAL), "--out", str(tmp_path / "d.json")]) == 2
    )
    assert words in capsys.readouterr().err and not (tmp_path / "d.json").exists()


def test_live_refuses_two_runs_of_different_coil_arrays(tmp_path):
    from maghand.live.estimate import LiveEstimator

    run = tmp_path / "other"
    run.mkdir()
    for name in ("weights.h5", "model.tflite", "derived.json"):
        shutil.copy(GENERAL / name, run / name)
    meta = json.loads((GENERAL / "metadata.json").read_text())
    meta["coil_layout"]["pitch_m"] = 0.05
    (run / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="different coil arrays"):
        LiveEstimator({"right": GENERAL, "left": run}, runtime="litert", estimator="net")


@pytest.mark.parametrize("attrs, words", OTHER_DEVICE)
def test_calibration_with_truth_refuses_a_recording_of_another_device(tmp_path, attrs, words):
    from maghand.classical.calibrate import CalibrationError, calibrate
    from maghand.io.recording import load as load_recording

    rec = load_recording(_recording(tmp_path, **attrs))
    with pytest.raises(CalibrationError) as err:
        calibrate(rec, source="rec.h5")
    assert words.replace("the model", "the nominal tracker") in str(err.value)


def small_run(tmp_path: Path) -> tuple[Path, dict]:
    """A run of three files and a folder, and its correct hash list (the files' own SHA-256, by hashlib)."""
    import hashlib

    run = tmp_path / "run"
    (run / "savedmodel" / "variables").mkdir(parents=True)
    contents = {
        "weights.h5": b"weights",
        "savedmodel/saved_model.pb": b"graph",
        "savedmodel/variables/variables.index": b"index",
        "palm.keras": b"palm",
    }
    for rel, data in contents.items():
        (run / rel).write_bytes(data)
    return run, {rel: hashlib.sha256(data).hexdigest() for rel, data in contents.items()}


def test_verification_accepts_exactly_the_listed_hashes_and_refuses_each_other_case(tmp_path):
    """Accepted: every file of a name (a file or a folder) present with its listed hash. Refused, each naming the
    file: a file absent from the hash list, present with a wrong hash, a hash list naming a file that is absent,
    and a run with no hash list at all."""
    from maghand.net.run import Run

    run, listed = small_run(tmp_path)
    Run(run, {"files_sha256": listed}).verify_files(["weights.h5", "savedmodel", "palm.keras"])
    unlisted = {k: v for k, v in listed.items() if k != "palm.keras"}
    Run(run, {"files_sha256": unlisted}).verify_files(["weights.h5", "savedmodel"])
    with pytest.raises(ModelError, match="no hash listed for palm.keras"):
        Run(run, {"files_sha256": unlisted}).verify_files(["weights.h5", "palm.keras"])
    wrong = {**listed, "savedmodel/variables/variables.index": "0" * 64}
    with pytest.raises(ModelError, match=r"variables\.index: SHA-256 .* differs from metadata.json's 0000"):
        Run(run, {"files_sha256": wrong}).verify_files(["savedmodel"])
    (run / "savedmodel" / "saved_model.pb").unlink()
    with pytest.raises(ModelError, match=r"saved_model\.pb: listed in metadata.json but missing"):
        Run(run, {"files_sha256": listed}).verify_files(["savedmodel"])
    with pytest.raises(ModelError, match="lists no file hashes"):
        Run(run, {}).verify_files(["weights.h5"])


def test_an_unlisted_file_passes_only_as_the_recorded_derivative_of_the_listed_weights(tmp_path):
    """model.onnx, not in the hash list, is accepted where derived.json records its digest and the weights hash
    metadata.json lists; refused where either differs or derived.json is absent."""
    from maghand.net.run import Run, derived_record, file_digest

    run, listed = small_run(tmp_path)
    (run / "model.onnx").write_bytes(b"onnx")
    meta = {"files_sha256": listed}

    def record(weights: str, onnx: str) -> None:
        (run / "derived.json").write_text(json.dumps({"weights_sha256": weights, "files": {"model.onnx": onnx}}))

    with pytest.raises(ModelError, match="no hash listed for model.onnx"):
        Run(run, meta, derived_record(run)).verify_files(["model.onnx"])
    record(listed["weights.h5"], file_digest(run / "model.onnx"))
    Run(run, meta, derived_record(run)).verify_files(["model.onnx"])
    record("1" * 64, file_digest(run / "model.onnx"))  # derived from other weights
    with pytest.raises(ModelError, match="no hash listed for model.onnx"):
        Run(run, meta, derived_record(run)).verify_files(["model.onnx"])
    record(listed["weights.h5"], "2" * 64)  # the file changed after it was derived
    with pytest.raises(ModelError, match="no hash listed for model.onnx"):
        Run(run, meta, derived_record(run)).verify_files(["model.onnx"])


def test_the_shipped_weights_absent_from_the_hash_list_are_refused_by_load(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(PAPER / "weights.h5", run)
    meta = json.loads((PAPER / "metadata.json").read_text())
    meta["files_sha256"] = {}
    (run / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="no hash listed for weights.h5"):
        load(run)


def test_a_model_whose_outputs_break_the_contract_is_refused_at_load(monkeypatch):
    """Whatever the weights source, the served function's outputs are checked once on a zero window: names and
    sizes as the contract's (position 3, quaternion 4, angles 25). Served here by stand-ins, one giving 24 angles."""
    from maghand.net.estimator import PoseEstimator
    from maghand.net.run import open_run

    def serving(angles: int):
        def serve(x):
            n = len(x)
            return {
                "palm_position": np.zeros((n, 3)),
                "palm_quaternion": np.zeros((n, 4)),
                "finger_angles": np.zeros((n, angles)),
            }

        return lambda self, source: serve

    monkeypatch.setattr(PoseEstimator, "_safe_serve", serving(24))
    with pytest.raises(ModelError, match=r"the model's outputs are .*'finger_angles': \(1, 24\)"):
        PoseEstimator.from_verified(open_run(PAPER), False, "weights.h5")
    monkeypatch.setattr(PoseEstimator, "_safe_serve", serving(25))
    estimator = PoseEstimator.from_verified(open_run(PAPER), False, "weights.h5")
    assert estimator.predict(np.zeros((2, 6, 7, 32))).shape == (2, 32)


def test_a_verified_source_is_loaded_the_way_its_trust_decision_says_and_a_broken_one_is_named(monkeypatch):
    """from_verified loads what the trust decision verified: with trust the SavedModel folder given (its graph's
    serve; the weights are not read), without it the weights from the source given (as data); the first call is
    on a float32 zero window; a contract broken either way is refused naming the run's folder. Stand-ins for
    TensorFlow's loader and the safe path: no model is built."""
    import tensorflow as tf

    from maghand.net.estimator import PoseEstimator
    from maghand.net.run import open_run

    calls = []

    def serve(x):
        calls.append(("serve", x.dtype, x.shape))
        n = len(x)
        return {
            "palm_position": np.zeros((n, 3)),
            "palm_quaternion": np.zeros((n, 4)),
            "finger_angles": np.zeros((n, 25)),
        }

    def saved_model_load(path):
        calls.append(("graph", path))

        class Loaded:
            pass

        loaded = Loaded()
        loaded.serve = serve
        return loaded

    def safe_serve(self, source):
        calls.append(("weights", source))
        return serve

    monkeypatch.setattr(tf.saved_model, "load", saved_model_load)
    monkeypatch.setattr(PoseEstimator, "_safe_serve", safe_serve)
    run = open_run(PAPER)
    trusted = PoseEstimator.from_verified(run, True, "/somewhere/savedmodel")
    assert trusted.trust_model is True and calls == [
        ("graph", "/somewhere/savedmodel"),
        ("serve", np.float32, (1, 6, 7, 32)),
    ]
    calls.clear()
    safe = PoseEstimator.from_verified(run, False, "weights.h5")
    assert safe.trust_model is False and calls == [("weights", "weights.h5"), ("serve", np.float32, (1, 6, 7, 32))]
    calls.clear()
    safe.predict_parts(np.zeros((3, 6, 7, 32)))  # float64 in: the model is given float32
    assert calls == [("serve", np.float32, (3, 6, 7, 32))]

    def broken(x):
        return {"palm_position": np.zeros((1, 3)), "palm_quaternion": np.zeros((1, 4))}

    monkeypatch.setattr(PoseEstimator, "_safe_serve", lambda self, source: broken)
    with pytest.raises(ModelError, match=rf"^{re.escape(str(run.folder))}: the model's outputs are"):
        PoseEstimator.from_verified(run, False, "weights.h5")
    with pytest.raises(ValueError, match="^voltage windows contain NaN or infinite values$"):
        safe.predict_parts(np.full((1, 6, 7, 32), np.nan))
