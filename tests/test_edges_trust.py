"""The exported run's trust decisions (maghand.net.run) against hashes computed here with hashlib: a folder's
digest, the hash list an export writes, which listed keys belong to a name, which derivable files are missing,
and which file each way of loading reads after checking it. Small stand-in runs of a few bytes a file."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest

from maghand.net import run as runs
from maghand.net.run import ModelError


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def make_run(tmp_path: Path, files: dict[str, bytes]) -> Path:
    run = tmp_path / "run"
    for rel, data in files.items():
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_bytes(data)
    return run


SAVED = {"savedmodel/saved_model.pb": b"graph", "savedmodel/variables/variables.index": b"index"}


def test_a_folders_digest_is_its_sorted_relative_names_and_contents(tmp_path):
    run = make_run(tmp_path, {**SAVED, "savedmodel/variables/variables.data": b"data"})
    by_hand = hashlib.sha256()
    for rel, data in (
        ("saved_model.pb", b"graph"),
        ("variables/variables.data", b"data"),
        ("variables/variables.index", b"index"),
    ):
        by_hand.update(rel.encode() + b"\0" + data)
    assert runs.file_digest(run / "savedmodel") == by_hand.hexdigest()
    assert runs.file_digest(run / "savedmodel" / "saved_model.pb") == sha(b"graph")
    before = runs.file_digest(run / "savedmodel")
    (run / "savedmodel" / "variables" / "variables.data").rename(run / "savedmodel" / "variables" / "other.data")
    assert runs.file_digest(run / "savedmodel") != before  # a renamed file is another folder


def test_the_hash_list_names_every_file_but_the_metadata_and_the_backups(tmp_path):
    run = make_run(tmp_path, {**SAVED, "weights.h5": b"w", "metadata.json": b"{}", "backup/weights.h5": b"old"})
    assert runs.file_hashes(run) == {
        "savedmodel/saved_model.pb": sha(b"graph"),
        "savedmodel/variables/variables.index": sha(b"index"),
        "weights.h5": sha(b"w"),
    }


def test_a_name_owns_itself_and_the_files_under_it_not_a_longer_name():
    listed = {"savedmodel/a.pb": "", "savedmodel2/b.pb": "", "savedmodel.pb": "", "palm.keras": "", "palm": ""}
    assert runs.listed_under(listed, "savedmodel") == ["savedmodel/a.pb"]
    assert runs.listed_under(listed, "savedmodel/") == ["savedmodel/a.pb"]
    assert runs.listed_under(listed, "palm") == ["palm"]
    assert runs.listed_under(listed, "fingers.keras") == []


def test_a_link_inside_the_run_is_hashed_through_to_its_target(tmp_path):
    """A listed file that is a link to another file of the run: its target's bytes are what is checked (the
    link itself passes, a changed target does not)."""
    run = make_run(tmp_path, {"weights.h5": b"w"})
    (run / "palm.keras").symlink_to(run / "weights.h5")
    opened = runs.Run(run, {"files_sha256": {"weights.h5": sha(b"w"), "palm.keras": sha(b"w")}})
    opened.verify_files(["palm.keras"])
    (run / "weights.h5").write_bytes(b"changed")
    with pytest.raises(ModelError, match=r"palm\.keras: SHA-256 .* differs"):
        opened.verify_files(["palm.keras"])


def derived_run(tmp_path: Path) -> runs.Run:
    run = make_run(tmp_path, {"weights.h5": b"w", "model.onnx": b"onnx"})
    meta = {"files_sha256": {"weights.h5": sha(b"w")}}
    (run / "derived.json").write_text(json.dumps({"weights_sha256": sha(b"w"), "files": {"model.onnx": sha(b"onnx")}}))
    return runs.Run(run, meta, runs.derived_record(run))


def test_a_derived_file_counts_only_while_it_is_there(tmp_path):
    """model.onnx recorded in derived.json: accepted and not missing while present; once deleted, refused (no
    hash listed) and missing again; model.tflite, never derived, missing."""
    opened = derived_run(tmp_path)
    opened.verify_files(["model.onnx"])
    assert opened.missing(["model.onnx", "model.tflite"]) == ["model.tflite"]
    (opened.folder / "model.onnx").unlink()
    assert opened.missing(["model.onnx"]) == ["model.onnx"]
    with pytest.raises(ModelError, match="no hash listed for model.onnx"):
        opened.verify_files(["model.onnx"])


def test_an_exported_file_is_missing_only_where_absent_or_unlisted(tmp_path):
    run = make_run(tmp_path, {"weights.h5": b"w", "model.tflite": b"lite"})
    listed = {"weights.h5": sha(b"w"), "model.tflite": sha(b"lite"), "model.onnx": sha(b"onnx")}
    assert runs.Run(run, {"files_sha256": listed}).missing(["model.tflite", "model.onnx"]) == ["model.onnx"]
    assert runs.Run(run, {"files_sha256": {"weights.h5": sha(b"w")}}).missing(["model.tflite"]) == ["model.tflite"]


def test_a_listed_portable_file_is_checked_and_an_unlisted_one_left_to_derived_json(tmp_path):
    run = make_run(tmp_path, {"weights.h5": b"w", "model.tflite": b"lite"})
    assert runs.Run(run, {"files_sha256": {"model.tflite": sha(b"lite")}}).portable_file("model.tflite") == (
        run / "model.tflite"
    )
    with pytest.raises(ModelError, match=r"model\.tflite: SHA-256"):
        runs.Run(run, {"files_sha256": {"model.tflite": sha(b"other")}}).portable_file("model.tflite")
    assert runs.Run(run, {"files_sha256": {}}).portable_file("model.tflite") == run / "model.tflite"
    with pytest.raises(ModelError, match="lists no file hashes"):
        runs.Run(run, {}).portable_file("model.tflite")


def test_the_weights_are_read_from_the_source_the_run_has_each_after_its_check(tmp_path):
    """weights.h5 where the run has it (listed or not: an unlisted one is refused, not skipped), else the
    SavedModel's variables where there is no palm.keras, else the two .keras files; each verified first."""
    run = make_run(tmp_path, {"weights.h5": b"w", **SAVED, "palm.keras": b"p", "fingers.keras": b"f"})
    everything = {"files_sha256": runs.file_hashes(run)}
    assert runs.Run(run, everything).weights_source() == "weights.h5"
    unlisted = {"files_sha256": {k: v for k, v in everything["files_sha256"].items() if k != "weights.h5"}}
    with pytest.raises(ModelError, match="no hash listed for weights.h5"):
        runs.Run(run, unlisted).weights_source()
    (run / "weights.h5").unlink()
    assert runs.Run(run, unlisted).weights_source() == "keras"
    (run / "fingers.keras").write_bytes(b"changed")
    with pytest.raises(ModelError, match=r"fingers\.keras: SHA-256"):
        runs.Run(run, unlisted).weights_source()
    (run / "palm.keras").unlink()
    assert runs.Run(run, unlisted).weights_source() == "savedmodel"
    (run / "savedmodel" / "variables" / "variables.index").write_bytes(b"changed")
    with pytest.raises(ModelError, match=r"variables\.index: SHA-256"):
        runs.Run(run, unlisted).weights_source()


def test_a_trusted_savedmodel_is_still_checked_for_corruption_where_hashes_are_listed(tmp_path):
    run = make_run(tmp_path, {"weights.h5": b"w", **SAVED})
    meta = {"files_sha256": runs.file_hashes(run)}
    assert runs.Run(run, meta).trusted_savedmodel() == run / "savedmodel"
    (run / "weights.h5").write_bytes(b"changed")
    with pytest.raises(ModelError, match=r"weights\.h5: SHA-256"):
        runs.Run(run, meta).trusted_savedmodel()
    assert runs.Run(run, {}).trusted_savedmodel() == run / "savedmodel"  # no hash list: trusted as it is
    bare = make_run(tmp_path / "bare", {"weights.h5": b"w"})
    words = (
        f"{bare / 'savedmodel'}: no SavedModel; a committed run derives it on first use (python -m "
        f"maghand.net.derived {bare}), another is trained first (reproduce/train.py)"
    )
    with pytest.raises(ModelError, match=f"^{re.escape(words)}$"):
        runs.Run(bare, meta).trusted_savedmodel()


def test_a_trusted_savedmodel_with_a_file_its_export_did_not_write_is_refused(tmp_path):
    """Every listed file checked is not enough for a graph folder: an added file (here an asset the graph
    could read) makes it another SavedModel. Its weights read as data (the variables file only) and the
    portable files (single files) are not concerned by it."""
    run = make_run(tmp_path, {"weights.h5": b"w", **SAVED, "model.tflite": b"lite"})
    opened = runs.Run(run, {"files_sha256": runs.file_hashes(run)})
    assert opened.trusted_savedmodel() == run / "savedmodel"
    (run / "savedmodel" / "assets").mkdir()
    (run / "savedmodel" / "assets" / "extra.txt").write_bytes(b"added")
    with pytest.raises(
        ModelError,
        match=r"savedmodel/assets/extra\.txt: not listed in metadata\.json; a savedmodel folder with files its "
        r"export did not write is not the exported one \(remove the file or re-export the run\)$",
    ):
        opened.trusted_savedmodel()
    opened.verify_files(["savedmodel"])  # the listed files themselves are unchanged
    assert opened.portable_file("model.tflite") == run / "model.tflite"
    (run / "weights.h5").unlink()  # the weights read from the SavedModel's variables: the extra file not read
    unlisted = {k: v for k, v in opened.metadata["files_sha256"].items() if k != "weights.h5"}
    assert runs.Run(run, {"files_sha256": unlisted}).weights_source() == "savedmodel"
    (run / "savedmodel" / "assets" / "extra.txt").unlink()
    assert runs.Run(run, {"files_sha256": unlisted}).trusted_savedmodel() == run / "savedmodel"


def test_a_derived_savedmodel_with_an_added_file_is_no_longer_the_derived_one(tmp_path):
    """Derived here, the SavedModel is trusted by derived.json's digest of the whole folder: an added file
    changes it, so the folder is to derive again (and refused as it is)."""
    run = make_run(tmp_path, {"weights.h5": b"w", **SAVED})
    record = {"weights_sha256": sha(b"w"), "files": {"savedmodel": runs.file_digest(run / "savedmodel")}}
    opened = runs.Run(run, {"files_sha256": {"weights.h5": sha(b"w")}}, record)
    assert opened.missing(["savedmodel"]) == [] and opened.trusted_savedmodel() == run / "savedmodel"
    (run / "savedmodel" / "extra.txt").write_bytes(b"added")
    assert opened.missing(["savedmodel"]) == ["savedmodel"]
    with pytest.raises(ModelError, match="no hash listed for savedmodel"):
        opened.trusted_savedmodel()


# -- each trust decision against hashes computed here, on both sides ---------------------------------------------


def test_verification_accepts_only_every_listed_file_with_its_full_hash(tmp_path):
    """Accepted: each file of a name (a file, or every file under a folder) present with the SHA-256 computed here.
    Refused, each a ModelError naming the file: a hash that differs only in its last digit, the second file of a
    folder changed, a name with no hash listed, and a listed file that is absent."""
    files = {"weights.h5": b"w", **SAVED}
    run = make_run(tmp_path, files)
    listed = {rel: sha(data) for rel, data in files.items()}
    runs.Run(run, {"files_sha256": listed}).verify_files(["weights.h5", "savedmodel"])
    last = listed["weights.h5"]
    near = {**listed, "weights.h5": last[:-1] + ("0" if last[-1] != "0" else "1")}
    with pytest.raises(ModelError, match=r"weights\.h5: SHA-256 .* differs"):
        runs.Run(run, {"files_sha256": near}).verify_files(["weights.h5"])
    second = sorted(SAVED)[1]  # savedmodel/variables/variables.index, after saved_model.pb
    (run / second).write_bytes(b"changed")
    with pytest.raises(ModelError, match=r"variables\.index: SHA-256 .* differs"):
        runs.Run(run, {"files_sha256": listed}).verify_files(["savedmodel"])
    (run / second).write_bytes(SAVED[second])
    (run / "palm.keras").write_bytes(b"p")  # present, but its export listed no hash for it
    with pytest.raises(ModelError, match=r"no hash listed for palm\.keras"):
        runs.Run(run, {"files_sha256": listed}).verify_files(["weights.h5", "palm.keras"])
    (run / "weights.h5").unlink()
    with pytest.raises(ModelError, match=r"weights\.h5: listed in metadata\.json but missing"):
        runs.Run(run, {"files_sha256": listed}).verify_files(["weights.h5"])


def shipped_metadata() -> dict:
    return json.loads((Path(__file__).resolve().parents[1] / "models" / "general" / "metadata.json").read_text())


def metadata_run(tmp_path: Path, meta: dict) -> Path:
    run = tmp_path / "meta"
    run.mkdir(exist_ok=True)
    (run / "metadata.json").write_text(json.dumps(meta))
    return run


@pytest.mark.parametrize(
    "change, accepted",
    [
        (lambda m: m["input_shape"].__setitem__(0, 4096), True),  # the largest dimension read
        (lambda m: m["input_shape"].__setitem__(0, 4097), False),
        (lambda m: m["input_shape"].__setitem__(0, True), False),  # a boolean is no frame count
        (lambda m: m["marker_frequencies_hz"].__setitem__(0, 1000.0), True),  # the band's lower edge, 1 kHz
        (lambda m: m["marker_frequencies_hz"].__setitem__(0, 999.9), False),
        (lambda m: m["marker_frequencies_hz"].__setitem__(0, 255_999.0), True),  # below Nyquist, 256 kHz
        (lambda m: m["marker_frequencies_hz"].__setitem__(0, 256_000.0), False),
        (lambda m: m["marker_frequencies_hz"].__setitem__(1, m["marker_frequencies_hz"][0]), False),  # two alike
    ],
)
def test_metadata_boundaries_accept_just_inside_and_refuse_just_outside(tmp_path, change, accepted):
    """input_shape's frames 1 to 4096 (an integer, not a boolean); marker frequencies distinct, from 1 kHz (a bin
    of the 1 ms block) to below half the 512 kS/s ADC rate."""
    meta = shipped_metadata()
    change(meta)
    run = metadata_run(tmp_path, meta)
    if accepted:
        assert runs.read_metadata(run)["input_shape"] == meta["input_shape"]
    else:
        with pytest.raises(ModelError, match="input_shape|marker_frequencies_hz"):
            runs.read_metadata(run)


def test_a_run_from_before_weights_h5_is_finished_by_every_file_it_lists(tmp_path):
    """No weights.h5 listed: every file the export listed is checked (the two .keras files here), so the run is
    finished while they match and a ModelError naming the changed one after."""
    meta = shipped_metadata()
    run = metadata_run(tmp_path, meta)
    (run / "palm.keras").write_bytes(b"p")
    (run / "fingers.keras").write_bytes(b"f")
    meta["files_sha256"] = {"palm.keras": sha(b"p"), "fingers.keras": sha(b"f")}
    (run / "metadata.json").write_text(json.dumps(meta))
    assert runs.finished(run)
    (run / "fingers.keras").write_bytes(b"changed")
    with pytest.raises(ModelError, match=r"fingers\.keras: SHA-256"):
        runs.finished(run)
    assert not runs.finished(tmp_path / "nothing-here")


def test_newest_is_the_last_finished_run_the_references_and_broken_runs_passed_over(tmp_path):
    import os

    models = tmp_path / "models"
    times = {"older": 1_000, "newer": 2_000, "general": 3_000, "broken": 4_000}  # metadata.json mtimes, s
    for name, mtime in times.items():
        run = models / name
        run.mkdir(parents=True)
        (run / "weights.h5").write_bytes(name.encode())
        meta = shipped_metadata()
        meta["files_sha256"] = {"weights.h5": sha(b"other" if name == "broken" else name.encode())}
        (run / "metadata.json").write_text(json.dumps(meta))
        os.utime(run / "metadata.json", (mtime, mtime))
    assert runs.newest(models) == "newer"
    assert runs.newest(tmp_path / "empty", fallback="paper") == "paper"


def test_each_runtime_may_serve_its_own_portable_file_and_auto_either():
    assert runs.portable_files_for("auto") == ["model.tflite", "model.onnx"]
    assert runs.portable_files_for("litert") == ["model.tflite"]
    assert runs.portable_files_for("onnx") == ["model.onnx"]
    assert runs.portable_files_for("tf") == []


# -- the derived files' check and what is derived ----------------------------------------------------------------


class FixedOutputs:
    """A portable runtime whose serve gives fixed outputs (the derived file's, for _parity)."""

    outputs: dict = {}

    def __init__(self, run) -> None:
        pass

    def serve(self, windows):
        return self.outputs


def reference_outputs(n: int = 8) -> dict:
    rng = np.random.default_rng(4)
    return {key: rng.normal(0.0, 1.0, (n, size)) for key, size in runs.OUTPUT_SIZES.items()}


@pytest.mark.parametrize("key", list(runs.OUTPUT_SIZES))
def test_a_derived_file_passes_its_check_within_the_tolerance_and_fails_by_one_value_beyond_it(
    tmp_path, monkeypatch, key
):
    """Every output within TOLERANCE of the weights' models passes; one value of one window twice the tolerance
    off (the mean difference far below it) or NaN fails, naming that output."""
    from maghand.net import derived, portable_runtimes

    monkeypatch.setitem(portable_runtimes.PORTABLE, "onnx", FixedOutputs)
    reference = reference_outputs()
    scratch = runs.Run(tmp_path, {})
    windows = np.zeros((8, 6, 7, 32), np.float32)
    tol = derived.TOLERANCE[key]
    close = {k: v + 0.5 * derived.TOLERANCE[k] for k, v in reference.items()}
    monkeypatch.setattr(FixedOutputs, "outputs", close)
    assert derived._parity(scratch, "model.onnx", windows, reference) is None
    for bad in (2 * tol, np.nan):
        off = {k: v.copy() for k, v in reference.items()}
        off[key][3, 1] += bad
        monkeypatch.setattr(FixedOutputs, "outputs", off)
        assert derived._parity(scratch, "model.onnx", windows, reference) == key


def test_ensure_derives_only_the_files_asked_for(tmp_path):
    """A run exported with model.onnx (listed and present) and no weights: asked for model.onnx there is nothing
    to derive (the run comes back as it was, no TensorFlow); asked for model.tflite it must be derived, and the
    run lists no weights.h5 to derive it from."""
    from maghand.net.derived import ensure

    run = make_run(tmp_path, {"model.onnx": b"onnx"})
    opened = runs.Run(run, {"files_sha256": {"model.onnx": sha(b"onnx")}})
    assert ensure(opened, ["model.onnx"]) is opened
    with pytest.raises(ModelError, match=r"model\.tflite missing, and the run lists no weights\.h5"):
        ensure(opened, ["model.tflite"])


# -- the TensorFlow estimator's input checks and batching (its serving function stood in) ------------------------


def estimator_serving_by_hand():
    """A PoseEstimator whose serving function is arithmetic on each window: position its first three values, the
    quaternion the next four, the angles the 25 after (so each output row names its window)."""
    from maghand.net.estimator import PoseEstimator

    estimator = PoseEstimator.__new__(PoseEstimator)
    estimator.window_shape = (6, 7, 32)

    def serve(x):
        flat = np.asarray(x).reshape(len(x), -1)
        return {"palm_position": flat[:, :3], "palm_quaternion": flat[:, 3:7], "finger_angles": flat[:, 7:32]}

    estimator._serve = serve
    return estimator


def test_the_estimator_serves_every_window_once_in_batches_and_refuses_nan_or_another_shape():
    """predict_parts in batches of 2 over 5 windows (2 + 2 + 1): each window's outputs once, in order (each row
    is its own window's first 32 values, read here with numpy); one NaN anywhere, or windows of another shape,
    a ValueError before anything is served."""
    estimator = estimator_serving_by_hand()
    x = np.random.default_rng(2).normal(0, 1e-3, (5, 6, 7, 32)).astype(np.float32)
    pose = runs.pose_vector(estimator.predict_parts(x, batch_size=2))
    np.testing.assert_array_equal(pose, x.reshape(5, -1)[:, :32].astype(np.float64))  # 2 + 2 + 1 windows
    np.testing.assert_array_equal(estimator.predict(x), x.reshape(5, -1)[:, :32])
    bad = x.copy()
    bad[4, 5, 6, 31] = np.nan  # one value of the last window
    with pytest.raises(ValueError, match="NaN or infinite"):
        estimator.predict_parts(bad)
    with pytest.raises(ValueError, match=r"voltage windows must be \(N, 6, 7, 32\)"):
        estimator.predict_parts(x[:, :5])


def test_a_derived_record_that_is_not_one_is_no_record(tmp_path):
    """derived.json absent, not JSON, not an object, or with files that are not a map: {} (nothing derived
    here, so each file is derived again), never an error at start-up; a record of the right form is kept."""
    run = make_run(tmp_path, {"weights.h5": b"w"})
    assert runs.derived_record(run) == {}
    for text in ("{not json", "[1, 2]", json.dumps({"weights_sha256": sha(b"w"), "files": ["model.onnx"]})):
        (run / "derived.json").write_text(text)
        assert runs.derived_record(run) == {}, text
    good = {"weights_sha256": sha(b"w"), "files": {"model.onnx": sha(b"onnx")}}
    (run / "derived.json").write_text(json.dumps(good))
    assert runs.derived_record(run) == good


def test_the_record_of_derived_files_holds_only_those_of_the_current_weights():
    """derived_files: the hashes derived.json records while its weights hash is the one metadata.json lists; after
    a retrain (another hash listed) none, so every file is derived again; the record written names the listed
    weights."""
    files = {"model.onnx": sha(b"onnx")}
    record = {"weights_sha256": sha(b"w"), "files": files}
    assert runs.Run(Path("r"), {"files_sha256": {"weights.h5": sha(b"w")}}, record).derived_files() == files
    assert runs.Run(Path("r"), {"files_sha256": {"weights.h5": sha(b"new")}}, record).derived_files() == {}
    text = runs.Run(Path("r"), {"files_sha256": {"weights.h5": sha(b"new")}}).derived_json(files, {"onnx": "1"})
    assert json.loads(text) == {"weights_sha256": sha(b"new"), "files": files, "versions": {"onnx": "1"}}


def test_the_check_windows_are_the_same_on_every_call_and_a_few_millivolts():
    """The parity windows are fixed (seeded): a derived file checked on one machine is checked on the same numbers
    on another. Log-normal about 2 mV: positive, median within a factor 1.2 of 2e-3 V."""
    from maghand.net.derived import check_windows

    a, b = check_windows((6, 7, 32)), check_windows((6, 7, 32))
    assert a.shape == (8, 6, 7, 32) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert a.min() > 0 and 2e-3 / 1.2 < np.median(a) < 2e-3 * 1.2


def test_a_run_listing_its_weights_is_finished_by_them_alone_whatever_else_it_lists(tmp_path):
    """weights.h5 listed: it alone decides (every other file derives from it); a listed file not here yet (a
    fresh clone's exports, derived on first use) does not make the run unfinished, and a changed weights.h5
    does."""
    meta = shipped_metadata()
    run = metadata_run(tmp_path, meta)
    (run / "weights.h5").write_bytes(b"w")
    meta["files_sha256"] = {"weights.h5": sha(b"w"), "model.tflite": sha(b"t"), "palm.keras": sha(b"p")}
    (run / "metadata.json").write_text(json.dumps(meta))
    assert runs.finished(run)
    (run / "weights.h5").write_bytes(b"other")
    with pytest.raises(ModelError, match=r"weights\.h5: SHA-256"):
        runs.finished(run)


def test_newest_falls_back_to_the_paper_reference_when_nothing_was_trained_here(tmp_path):
    assert runs.newest(tmp_path / "empty") == "paper"


def test_derived_json_is_an_indented_record_of_the_weights_files_and_versions(tmp_path):
    meta = shipped_metadata()
    meta["files_sha256"] = {"weights.h5": sha(b"w")}
    opened = runs.Run(metadata_run(tmp_path, meta), meta)
    text = opened.derived_json({"model.onnx": sha(b"o")}, {"onnx": "1.0"})
    assert json.loads(text) == {
        "weights_sha256": sha(b"w"),
        "files": {"model.onnx": sha(b"o")},
        "versions": {"onnx": "1.0"},
    }
    assert '\n  "files": {\n    "model.onnx"' in text  # a key per line, two spaces a level: a file a person diffs


def test_the_default_run_is_the_working_directorys_first_then_the_checkouts(tmp_path, monkeypatch):
    """default_run: models/NAME under the working directory where it has a metadata.json; else the checkout's
    (where the commands are run from elsewhere); else the relative path, for the loader to name as missing."""
    checkout = Path(runs.__file__).resolve().parents[2] / "models"
    monkeypatch.chdir(tmp_path)
    assert runs.default_run() == checkout / "general" and runs.default_run("paper") == checkout / "paper"
    assert runs.default_run("none-such") == Path("models") / "none-such"
    (tmp_path / "models" / "general").mkdir(parents=True)
    assert runs.default_run() == checkout / "general"  # a folder without metadata.json is no run
    (tmp_path / "models" / "general" / "metadata.json").write_text("{}")
    assert runs.default_run() == Path("models") / "general" and runs.default_run("paper") == checkout / "paper"


def test_a_run_reads_as_its_folder(tmp_path):
    assert str(runs.Run(tmp_path / "a run", {})) == str(tmp_path / "a run")


def test_a_pose_vector_is_float64_in_output_order_for_a_frame_or_a_batch():
    """pose_vector: the network's float32 parts, named, put in the pose's order (palm position, quaternion,
    fingers) as float64, for one frame (32,) as for a batch (N, 32)."""
    parts = {"finger_angles": np.float32(np.arange(25) + 7), "palm_quaternion": np.float32([3, 4, 5, 6]),
             "palm_position": np.float32([0.1, 1, 2])}  # fmt: skip
    one = runs.pose_vector(parts)
    assert one.dtype == np.float64 and one.shape == (32,)
    np.testing.assert_array_equal(one, np.r_[np.float32(0.1), 1:32])
    batch = runs.pose_vector({k: np.stack([v, v]) for k, v in parts.items()})
    assert batch.shape == (2, 32) and batch.dtype == np.float64
    np.testing.assert_array_equal(batch[1], one)
