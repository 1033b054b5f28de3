"""The main job on a clean clone of the committed HEAD, with no fixture that derives or trains first: the
committed reference run is neither trained over nor rewritten, and re-scoring it leaves its committed files as
they are (the same bytes, or on another CPU the same scores within float noise)."""

import hashlib
import os
import subprocess
import sys

import pytest

from tests.conftest import COMMITTED_FILES, COMMITTED_RUNS, ROOT, STATUS_AT_START, checkout_status

REFERENCE = ("models/paper", "results/paper")


def git(*args, cwd):
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


def digests(clone):
    return {
        str(p.relative_to(clone)): hashlib.sha256(p.read_bytes()).hexdigest()
        for folder in REFERENCE
        for p in sorted((clone / folder).rglob("*"))
        if p.is_file()
    }


def python(clone, *args):
    env = {**os.environ, "PYTHONPATH": str(clone)}
    return subprocess.run([sys.executable, *args], cwd=clone, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_the_main_job_on_a_clean_clone_leaves_the_reference_and_git_status_alone(tmp_path):
    try:
        head = git("rev-parse", "HEAD", cwd=ROOT).strip()
    except (subprocess.CalledProcessError, FileNotFoundError):
        pytest.skip("not a git checkout")
    clone = tmp_path / "clone"
    git("clone", "--quiet", "--no-checkout", str(ROOT), str(clone), cwd=tmp_path)
    git("checkout", "--quiet", head, cwd=clone)
    before = digests(clone)
    assert "models/paper/weights.h5" in before and not (clone / "models" / "paper" / "savedmodel").exists()

    # The default path (no --run) at the smallest size: the paper protocol on short sessions, one epoch; its weights
    # alone (the default --export all converts to SavedModel, LiteRT and ONNX, ~10 s: the quick_run fixture's run
    # takes that default and the model tests serve what it wrote).
    config = tmp_path / "tiny.yaml"
    config.write_text(
        "base: paper\ndata:\n  dir: data/tiny\n  train_frames: 600\n  eval_frames: 150\ntraining:\n  jit_compile: false\n"
    )
    trained = python(clone, "reproduce/train.py", "--epochs", "1", "--config", str(config), "--export", "weights")
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert "run 'paper-local'" in trained.stderr and "ETA" in trained.stderr  # progress as log lines in a pipe
    assert (clone / "models" / "paper-local" / "metadata.json").exists()
    from maghand.net.run import DERIVABLE, open_run

    assert open_run(clone / "models" / "paper-local").missing() == list(DERIVABLE)  # to be derived where served
    assert (clone / "results" / "paper-local" / "history.csv").exists()
    assert digests(clone) == before
    assert git("status", "--porcelain", cwd=clone) == ""

    scored = python(clone, "reproduce/evaluate.py", "--run", "paper")
    assert scored.returncode == 0, scored.stderr[-3000:]
    assert "results in results/paper/" in scored.stdout
    # the same bytes, or on another CPU the same scores within float noise: the committed files kept
    assert git("status", "--porcelain", cwd=clone) == ""
    assert not (clone / "models" / "paper" / "savedmodel").exists()  # scored from weights.h5: nothing derived


def test_the_tests_derive_the_committed_runs_outside_the_checkout_and_leave_its_status_alone(derived_runs, request):
    """The derived copy the tests serve is outside the checkout and complete; the checkout's models/ shows in
    ``git status --ignored`` what it showed when the session started (on a fresh clone: nothing derived)."""
    assert not derived_runs.resolve().is_relative_to(ROOT.resolve())
    for run in COMMITTED_RUNS:
        held = {p.name for p in (derived_runs / run).iterdir()}
        assert held == {*COMMITTED_FILES, "derived.json", "savedmodel", "model.tflite", "model.onnx"}
    before = request.config.stash[STATUS_AT_START]
    if before is None:
        pytest.skip("not a git checkout")
    after = checkout_status()
    assert after is not None
    assert [line for line in after.splitlines() if " models/" in line] == [
        line for line in before.splitlines() if " models/" in line
    ]
