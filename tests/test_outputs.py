"""No command writes over one of its inputs or an existing file it was not told to replace (maghand.io.outputs)."""

import os
import subprocess
import sys

import pytest

from maghand.io import recording
from maghand.io.outputs import OutputError, check_output, write_text_atomically
from maghand.sim.simulator import Simulator
from tests.conftest import COMMITTED, ROOT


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


def test_calibrate_never_writes_over_its_recording_or_profile(session_file, tmp_path, capsys):
    """In-process (maghand.cli.calibrate.main, as reproduce/calibrate.py calls it); the script itself once."""
    from maghand.cli.calibrate import main as calibrate

    def run_calibrate(*args):
        code = calibrate([str(a) for a in args])
        return code, capsys.readouterr().err

    before = session_file.read_bytes()
    result = run("reproduce/calibrate.py", "--recording", session_file, "--out", session_file)
    assert result.returncode == 2 and "is the input" in result.stderr
    link = tmp_path / "link.h5"
    os.link(session_file, link)
    code, err = run_calibrate("--recording", session_file, "--out", link, "--overwrite")
    assert code == 2 and "is the input" in err
    assert session_file.read_bytes() == before
    profile = tmp_path / "device.json"
    assert run_calibrate("--recording", session_file, "--out", profile)[0] == 0
    kept = profile.read_text()
    code, err = run_calibrate("--apply", profile, "--recording", session_file, "--out", profile)
    assert code == 2 and "is the input" in err and profile.read_text() == kept
    code, err = run_calibrate("--recording", session_file, "--out", profile)
    assert code == 2 and "--overwrite" in err and profile.read_text() == kept


def test_a_mistyped_port_leaves_the_previous_recording_alone(session_file, tmp_path):
    keep = tmp_path / "keep.h5"
    keep.write_bytes(session_file.read_bytes())
    result = run("-m", "maghand.cli.live", "--port", "/dev/ttyNOPE9", "--record", keep, "--out", tmp_path / "o.jsonl")
    assert result.returncode == 2 and "--overwrite" in result.stderr and "Traceback" not in result.stderr
    assert recording.load(keep).n_frames == 300


def test_with_overwrite_a_mistyped_port_still_leaves_the_previous_files_alone(session_file, tmp_path):
    """--overwrite allows replacing them, but a session that never opened its port has nothing to replace them
    with: the recording and the JSON lines stay as they were, and no temporary file is left."""
    keep, lines = tmp_path / "keep.h5", tmp_path / "keep.jsonl"
    keep.write_bytes(session_file.read_bytes())
    lines.write_text('{"seq": 0}\n')
    result = run(
        "-m",
        "maghand.cli.live",
        "--port",
        "/dev/ttyNOPE9",
        "--record",
        keep,
        "--out",
        lines,
        "--overwrite",
        "--model",
        COMMITTED / "general",
    )
    assert result.returncode == 2 and "no such port" in result.stderr and "Traceback" not in result.stderr
    assert recording.load(keep).n_frames == 300 and lines.read_text() == '{"seq": 0}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.h5", "keep.jsonl"]


WRITER = """
import sys
import numpy as np
from maghand.io import recording
from maghand.io.outputs import write_text_atomically
from maghand.forward.device import DeviceProfile
versions = [recording.load(p) for p in sys.argv[1:3]]
target, profile, text = sys.argv[3], sys.argv[4], sys.argv[5]
k = 0
print("writing", flush=True)
while True:
    recording.save(versions[k % 2], target)
    DeviceProfile(np.full(32, 1.0 + 0.01 * (k % 2)), np.ones(7), np.zeros((7, 32)), np.zeros((7, 32))).save(profile)
    write_text_atomically(text, ("a" if k % 2 else "b") * 200_000)
    k += 1
"""


@pytest.mark.slow
def test_sigkill_at_random_moments_of_any_write_leaves_the_previous_file_whole(session_file, tmp_path):
    """A writer replaces a recording, a profile and a text file in a loop and is killed at 12 random moments:
    each file then is one of its complete versions, never a mixture, never unreadable."""
    import signal
    import time

    import numpy as np

    from maghand.forward.device import DeviceProfile

    other = tmp_path / "other.h5"
    recording.save(Simulator().session("free", 500, seed=9), other)
    versions = [recording.load(session_file), recording.load(other)]
    target, profile, text = tmp_path / "target.h5", tmp_path / "device.json", tmp_path / "out.txt"
    recording.save(versions[0], target)
    rng = np.random.default_rng(27)
    for delay in rng.uniform(0.0, 0.75, 12):  # each moment within several write cycles of the three files
        proc = subprocess.Popen(
            [sys.executable, "-c", WRITER, str(session_file), str(other), str(target), str(profile), str(text)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        loaded = recording.load(target)
        assert any(loaded.n_frames == v.n_frames and np.array_equal(loaded.voltages, v.voltages) for v in versions)
        if profile.exists():
            assert DeviceProfile.load(profile).coil_gains[0] in (1.0, 1.01)
        if text.exists():
            assert text.read_text() in ("a" * 200_000, "b" * 200_000)


def test_check_output_refuses_special_files_and_names_each(tmp_path):
    import socket

    from maghand.io.outputs import check_outputs

    sock_path = tmp_path / "s.sock"
    with socket.socket(socket.AF_UNIX) as server:
        server.bind(str(sock_path))
        with pytest.raises(OutputError, match="is a socket"):
            check_output(sock_path, overwrite=True)
    os.mkfifo(tmp_path / "f")
    with pytest.raises(OutputError, match="is a FIFO"):
        check_output(tmp_path / "f", overwrite=True)
    with pytest.raises(OutputError, match="is a character device"):
        check_output("/dev/null", overwrite=True)
    os.symlink("/dev/null", tmp_path / "null.csv")  # a link counts as what it points to
    with pytest.raises(OutputError, match="is a character device"):
        check_output(tmp_path / "null.csv", overwrite=True)
    with pytest.raises(OutputError, match="is a directory"):
        check_output(tmp_path, overwrite=True)
    assert check_output(tmp_path / "new" / "deeper" / "x.h5") == tmp_path / "new" / "deeper" / "x.h5"
    given = check_outputs({"--a": tmp_path / "a", "--b": None, "--c": tmp_path / "c"})
    assert list(given) == ["--a", "--c"]
    with pytest.raises(OutputError, match="--c is also --a"):
        check_outputs({"--a": tmp_path / "a", "--c": tmp_path / "." / "a"})


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    from maghand.io.outputs import OutputWriteError, check_size, replaced_atomically, write_bytes_atomically

    target = tmp_path / "t.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="boom"):
        with replaced_atomically(target) as partial:
            partial.write_bytes(b"half")
            raise RuntimeError("boom")
    with pytest.raises(OutputWriteError, match="left an empty file"):
        with replaced_atomically(target) as partial:
            partial.write_bytes(b"")
    with pytest.raises(OutputWriteError, match="stopped short"):
        with replaced_atomically(target, verify=check_size(10)) as partial:
            partial.write_bytes(b"12345")
    with pytest.raises(OutputWriteError, match="left no file"):
        with replaced_atomically(target):
            pass
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["t.bin"]
    with replaced_atomically(target, verify=check_size(10)) as partial:
        partial.write_bytes(b"0123456789")
    assert write_bytes_atomically(tmp_path / "u.bin", b"new").read_bytes() == b"new"
    assert target.read_bytes() == b"0123456789" and sorted(p.name for p in tmp_path.iterdir()) == ["t.bin", "u.bin"]


def test_a_link_or_fifo_at_the_temporary_name_is_never_written_through(tmp_path):
    from maghand.io.outputs import write_text_atomically

    target, victim = tmp_path / "t.json", tmp_path / "victim.txt"
    victim.write_text("keep")
    partial = tmp_path / f".t.partial-{os.getpid()}.json"
    for planted in ("link", "fifo"):
        os.symlink(victim, partial) if planted == "link" else os.mkfifo(partial)
        write_text_atomically(target, planted)
        assert target.read_text() == planted and victim.read_text() == "keep" and not os.path.lexists(partial)


def test_the_growing_file_is_the_newest_temporary_and_then_the_file_itself(tmp_path):
    """A killed session left one temporary (``s.partial-PID.h5``), the running one writes another: the one
    modified last is the one growing, whichever sorts first by name or PID; another output's temporary never
    counts; once the session has renamed its file, the file itself."""
    from maghand.io.outputs import GrowingFile, growing_path

    path = tmp_path / "s.h5"
    assert growing_path(path) == path
    low, high = tmp_path / "s.partial-100.h5", tmp_path / "s.partial-999.h5"
    (tmp_path / "t.partial-1.h5").write_bytes(b"x")  # another output's: never this one's
    for newest, oldest in ((low, high), (high, low)):
        for p in (low, high):
            p.write_bytes(b"x")
        os.utime(oldest, ns=(10**18, 10**18))  # 2001
        os.utime(newest, ns=(2 * 10**18, 2 * 10**18))  # 2033
        assert growing_path(path) == newest
    low.unlink()
    high.unlink()
    growing = GrowingFile(path)
    assert growing.partial == tmp_path / f"s.partial-{os.getpid()}.h5" and growing_path(path) == path
    growing.partial.write_bytes(b"frames")
    assert growing_path(path) == growing.partial
    assert growing.finish() == path and path.read_bytes() == b"frames" and growing_path(path) == path


def test_a_write_that_fails_names_the_path_and_keeps_the_old_file(tmp_path):
    """A full disk inside the block is an OutputWriteError naming the final path, with the errno; a directory at
    the temporary name is refused, never removed; an output under a regular file is refused before any work."""
    import errno

    from maghand.io.outputs import GrowingFile, OutputWriteError, _partial_of, replaced_atomically

    target = tmp_path / "t.bin"
    target.write_bytes(b"old")
    with pytest.raises(OutputWriteError, match=r"t.bin: not written: No space left on device") as err:
        with replaced_atomically(target) as partial:
            partial.write_bytes(b"half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert err.value.errno == errno.ENOSPC and target.read_bytes() == b"old" and not partial.exists()
    _partial_of(target).mkdir()
    with pytest.raises(OutputWriteError, match="its temporary name .* is a directory"):
        with replaced_atomically(target):
            pass
    assert _partial_of(target).is_dir() and target.read_bytes() == b"old"
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(OutputError, match="is not a directory"):
        check_output(tmp_path / "file.txt" / "out.h5")
    growing = GrowingFile(tmp_path / "g.h5")
    growing.partial.write_bytes(b"session")
    growing.discard()
    assert not growing.partial.exists() and not (tmp_path / "g.h5").exists()
    growing.partial.write_bytes(b"session")
    assert growing.finish() == growing.finish() == tmp_path / "g.h5"  # the second does nothing
    assert (tmp_path / "g.h5").read_bytes() == b"session"


# issue 39, mutmut io (mrec)


def test_each_refusal_names_the_option_the_path_and_why(tmp_path):
    """The option named in a refusal is the one given (``--out`` when none is): an output under a regular file,
    a symbolic link that loops (the output cannot be checked) and a block device each name it and say why."""
    import stat

    from maghand.io.outputs import _kind, check_directory

    (tmp_path / "file.txt").write_text("x")
    under = tmp_path / "file.txt" / "out.bvh"
    for option, call in (
        ("--bvh", lambda: check_output(under, option="--bvh")),
        ("--out", lambda: check_output(under)),
    ):
        with pytest.raises(OutputError, match=rf"out.bvh: {option}'s folder .*file.txt is not a directory"):
            call()
    with pytest.raises(OutputError, match=r"out.bvh: --out's folder .*file.txt is not a directory"):
        check_directory(under)
    os.symlink(tmp_path / "loop", tmp_path / "loop")  # a link to itself: stat fails with ELOOP
    with pytest.raises(OutputError, match=r"loop: --c3d cannot be checked: Too many levels of symbolic links"):
        check_output(tmp_path / "loop", option="--c3d", overwrite=True)
    assert _kind(stat.S_IFBLK | 0o660) == "a block device"  # no block device is ours to create in a test
    assert _kind(stat.S_IFLNK | 0o777) == "not a regular file"


def test_a_folder_must_be_both_writable_and_searchable(tmp_path, monkeypatch):
    """Writing a file in a folder needs write and search (x) permission: a folder lacking either is refused naming
    the folder (``os.access`` is stood in for, as root may write anywhere)."""
    from maghand.io.outputs import check_directory

    real = os.access
    for denied in (os.W_OK, os.X_OK):
        monkeypatch.setattr(os, "access", lambda p, mode, denied=denied: not mode & denied and real(p, mode))
        with pytest.raises(OutputError, match=rf"x.csv: --csv's folder {tmp_path} is not writable"):
            check_output(tmp_path / "x.csv", option="--csv")
        with pytest.raises(OutputError, match=rf"x.csv: --out's folder {tmp_path} is not writable"):
            check_directory(tmp_path / "x.csv")
    monkeypatch.setattr(os, "access", real)
    check_directory(tmp_path / "x.csv")


def test_check_outputs_replaces_an_existing_file_only_with_overwrite(tmp_path):
    """``check_outputs`` refuses an existing output by default and accepts it with ``overwrite=True``."""
    from maghand.io.outputs import check_outputs

    (tmp_path / "old.csv").write_text("x")
    with pytest.raises(OutputError, match="old.csv: --csv exists; give --overwrite"):
        check_outputs({"--csv": tmp_path / "old.csv"})
    assert check_outputs({"--csv": tmp_path / "old.csv"}, overwrite=True) == {"--csv": tmp_path / "old.csv"}


def test_an_atomic_write_makes_a_plain_file_and_never_writes_through_a_planted_link(tmp_path, monkeypatch):
    """The file written is rw for whom the umask allows and never executable (mode 0o666 & ~umask: 0o644 under
    umask 0o022); a link planted at the temporary name between its removal and the open is refused (O_EXCL,
    O_NOFOLLOW), its target untouched, rather than written through."""
    from maghand.io.outputs import OutputWriteError, write_bytes_atomically

    old = os.umask(0o022)
    try:
        path = write_bytes_atomically(tmp_path / "a.bin", b"abc")
    finally:
        os.umask(old)
    assert path.read_bytes() == b"abc" and os.stat(path).st_mode & 0o777 == 0o644
    victim = tmp_path / "victim.txt"
    victim.write_text("keep")
    real_open = os.open

    def racing_open(p, flags, *mode):
        if ".partial-" in str(p) and not os.path.lexists(p):
            os.symlink(victim, p)  # another process wins the race for the temporary name
        return real_open(p, flags, *mode)

    monkeypatch.setattr(os, "open", racing_open)
    with pytest.raises(OutputWriteError, match="b.bin: not written"):
        write_bytes_atomically(tmp_path / "b.bin", b"overwritten")
    monkeypatch.setattr(os, "open", real_open)
    assert victim.read_text() == "keep" and not (tmp_path / "b.bin").exists()


def test_a_growing_file_makes_its_folders_clears_a_stale_temporary_and_discards_nothing_quietly(tmp_path):
    """A session's file may go in folders not yet made; a stale temporary (a file or a link a killed session
    left) is removed before recording, a link's target untouched; discarding a session that wrote nothing is
    no error."""
    from maghand.io.outputs import GrowingFile

    growing = GrowingFile(tmp_path / "a" / "b" / "s.h5")
    assert growing.partial.parent.is_dir() and not growing.partial.exists()
    growing.discard()
    growing.discard()
    stale = tmp_path / f"t.partial-{os.getpid()}.h5"
    stale.write_bytes(b"old session")
    assert not GrowingFile(tmp_path / "t.h5").partial.exists()
    victim = tmp_path / "victim.h5"
    victim.write_bytes(b"keep")
    os.symlink(victim, stale)
    assert not os.path.lexists(GrowingFile(tmp_path / "t.h5").partial) and victim.read_bytes() == b"keep"
