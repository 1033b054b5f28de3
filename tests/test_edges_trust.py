"""The exported run's trust decisions (maghand.net.run) against hashes computed here with hashlib: a folder's
digest, the hash list an export writes, which listed keys belong to a name, which derivable files are missing,
and which file each way of loading reads after checking it. Small stand-in runs of a few bytes a file."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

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
    with pytest.raises(ModelError, match="no SavedModel"):
        runs.Run(make_run(tmp_path / "bare", {"weights.h5": b"w"}), meta).trusted_savedmodel()


def test_a_trusted_savedmodel_with_a_file_its_export_did_not_write_is_refused(tmp_path):
    """Every listed file checked is not enough for a graph folder: an added file (here an asset the graph
    could read) makes it another SavedModel. Its weights read as data (the variables file only) and the
    portable files (single files) are not concerned by it."""
    run = make_run(tmp_path, {"weights.h5": b"w", **SAVED, "model.tflite": b"lite"})
    opened = runs.Run(run, {"files_sha256": runs.file_hashes(run)})
    assert opened.trusted_savedmodel() == run / "savedmodel"
    (run / "savedmodel" / "assets").mkdir()
    (run / "savedmodel" / "assets" / "extra.txt").write_bytes(b"added")
    with pytest.raises(ModelError, match=r"savedmodel/assets/extra\.txt: not listed in metadata\.json"):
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
