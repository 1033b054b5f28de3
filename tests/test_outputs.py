"""No command writes over one of its inputs or an existing file it was not told to replace (maghand.io.outputs)."""

import os
import subprocess
import sys

import pytest

from maghand.io import recording
from maghand.io.outputs import OutputError, check_output, write_text_atomically
from maghand.sim.simulator import Simulator
from tests.conftest import ROOT


def run(*args):
    return subprocess.run([sys.executable, *map(str, args)], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_check_output_refuses_inputs_links_and_existing_files(tmp_path):
    source = tmp_path / "in.h5"
    source.write_text("data")
    link = tmp_path / "link.h5"
    os.link(source, link)
    for path in (source, link, tmp_path / "." / "in.h5"):
        with pytest.raises(OutputError, match="is the input"):
            check_output(path, (source,), overwrite=True)
    with pytest.raises(OutputError, match="--overwrite"):
        check_output(link, ())
    assert check_output(link, (), overwrite=True) == link
    assert check_output(tmp_path / "new.h5", (source,)) == tmp_path / "new.h5"
    write_text_atomically(tmp_path / "p.json", "{}")
    assert (tmp_path / "p.json").read_text() == "{}" and not list(tmp_path.glob(".p.partial*.json"))


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("outputs") / "rec.h5"
    recording.save(Simulator().session("paper", 300, seed=3), path)
    return path


def test_calibrate_never_writes_over_its_recording_or_profile(session_file, tmp_path):
    before = session_file.read_bytes()
    result = run("reproduce/calibrate.py", "--recording", session_file, "--out", session_file)
    assert result.returncode == 2 and "is the input" in result.stderr
    link = tmp_path / "link.h5"
    os.link(session_file, link)
    result = run("reproduce/calibrate.py", "--recording", session_file, "--out", link, "--overwrite")
    assert result.returncode == 2 and "is the input" in result.stderr
    assert session_file.read_bytes() == before
    profile = tmp_path / "device.json"
    assert run("reproduce/calibrate.py", "--recording", session_file, "--out", profile).returncode == 0
    kept = profile.read_text()
    result = run("reproduce/calibrate.py", "--apply", profile, "--recording", session_file, "--out", profile)
    assert result.returncode == 2 and "is the input" in result.stderr and profile.read_text() == kept
    result = run("reproduce/calibrate.py", "--recording", session_file, "--out", profile)
    assert result.returncode == 2 and "--overwrite" in result.stderr and profile.read_text() == kept


def test_a_mistyped_port_leaves_the_previous_recording_alone(session_file, tmp_path):
    keep = tmp_path / "keep.h5"
    keep.write_bytes(session_file.read_bytes())
    result = run("-m", "maghand.live.adapter", "--port", "/dev/ttyNOPE9", "--record", keep, "--out", tmp_path / "o.jsonl")
    assert result.returncode == 2 and "--overwrite" in result.stderr and "Traceback" not in result.stderr
    assert recording.load(keep).n_frames == 300
