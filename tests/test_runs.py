"""maghand.net.run: a run is finished by its committed files alone; the newest finished run trained here."""

import json
import os

import pytest

from maghand.net.run import ModelError, finished, newest
from tests.conftest import ROOT


def committed_copy(run_dir):
    """models/paper as a fresh clone has it: metadata.json (a copy) and weights.h5 (a hard link), nothing derived."""
    run_dir.mkdir(parents=True)
    (run_dir / "metadata.json").write_bytes((ROOT / "models" / "paper" / "metadata.json").read_bytes())
    os.link(ROOT / "models" / "paper" / "weights.h5", run_dir / "weights.h5")
    return run_dir


def broken(run_dir):
    run_dir.mkdir(parents=True)
    (run_dir / "metadata.json").write_text((ROOT / "models" / "paper" / "metadata.json").read_text())
    (run_dir / "weights.h5").write_bytes(b"altered")
    return run_dir


def test_finished_needs_only_metadata_and_the_weights_it_lists(tmp_path):
    assert not finished(tmp_path / "none")
    run = committed_copy(tmp_path / "paper")
    assert not (run / "savedmodel").exists() and finished(run)
    (run / "metadata.json").unlink()
    assert not finished(run)  # still training: it resumes


def test_finished_names_weights_that_differ_from_metadata(tmp_path):
    with pytest.raises(ModelError, match="weights.h5"):
        finished(broken(tmp_path / "mine"))
    meta = json.loads((ROOT / "models" / "paper" / "metadata.json").read_text())
    run = tmp_path / "gone"
    run.mkdir()
    (run / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="missing"):
        finished(run)


def test_newest_is_the_last_finished_run_trained_here_else_the_reference(tmp_path):
    models = tmp_path / "models"
    committed_copy(models / "paper")
    committed_copy(models / "general")
    assert newest(models) == "paper"  # only the references: the paper's
    older, newer = committed_copy(models / "older"), committed_copy(models / "newer")
    os.utime(older / "metadata.json", ns=(1, 1))
    os.utime(newer / "metadata.json", ns=(2, 2))
    assert newest(models) == "newer"
    os.utime(older / "metadata.json", ns=(3, 3))
    assert newest(models) == "older"
    broken(models / "broken")  # newest by time, but not a finished run
    (models / "unfinished").mkdir()
    assert newest(models) == "older"
