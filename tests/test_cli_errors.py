"""Every command's failures are one line and exit 2 (maghand.cli.boundary), its options are checked where they
enter (maghand.cli.options), and a full disk or an unwritable folder at any write point leaves the previous file
whole and no temporary behind (maghand.io.outputs). Commands run in-process, through ``maghand.cli.main``."""

from __future__ import annotations

import errno
import logging
import os
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from maghand.cli import main
from maghand.forward.device import DeviceProfile
from maghand.io import recording


@pytest.fixture(scope="module")
def rec_path(tmp_path_factory):
    """R: a 60-frame free-motion recording, made by the command itself."""
    out = tmp_path_factory.mktemp("r")
    assert main(["simulate", "--protocol", "free", "--seed", "3", "--frames", "60", "--out", str(out)]) == 0
    return out / "free_3.h5"


@pytest.fixture(scope="module")
def profile_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("p") / "device.json"
    return DeviceProfile(np.ones(32), np.ones(7), np.zeros((7, 32)), np.zeros((7, 32))).save(path)


def one_error_line(capsys, prog: str) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and lines and lines[-1].startswith(f"{prog}: error: "), err
    return lines[-1]


# -- one way to write ---------------------------------------------------------------------------------------------


def test_simulate_refuses_to_replace_a_session_without_overwrite(tmp_path, capsys):
    (tmp_path / "free_3.h5").write_text("precious")
    args = ["simulate", "--protocol", "free", "--seed", "3", "--frames", "10", "--out", str(tmp_path)]
    assert main(args) == 2
    assert "--overwrite" in one_error_line(capsys, "maghand simulate")
    assert (tmp_path / "free_3.h5").read_text() == "precious"
    assert main([*args, "--overwrite"]) == 0 and recording.load(tmp_path / "free_3.h5").n_frames == 10


@pytest.mark.parametrize("kind", ["fifo", "device", "directory"])
def test_special_files_are_never_replaced(rec_path, tmp_path, capsys, kind):
    target = tmp_path / "target"
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "directory":
        target.mkdir()
    else:
        target = "/dev/null"
    assert main(["export", str(rec_path), "--csv", str(target), "--overwrite"]) == 2
    line = one_error_line(capsys, "maghand export")
    assert {"fifo": "a FIFO", "device": "a character device", "directory": "a directory"}[kind] in line
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")
    assert main(["estimate", "--recording", str(rec_path), "--out", "/dev/null", "--overwrite"]) == 2
    assert "a character device" in one_error_line(capsys, "maghand estimate")


def test_one_command_never_writes_two_outputs_to_one_file(rec_path, tmp_path, capsys):
    x = tmp_path / "x.h5"
    assert main(["live", "--port", "/dev/ttyNOPE9", "--out", str(x), "--record", str(x)]) == 2
    assert "--record is also --out" in one_error_line(capsys, "maghand live")
    for option in ("--out", "--record"):  # the profile written while tracking is an output too, not "the input"
        assert main(["live", "--port", "/dev/ttyNOPE9", option, str(x), "--calibrate-out", str(x)]) == 2
        assert f"--calibrate-out is also {option}" in one_error_line(capsys, "maghand live")
    link = tmp_path / "y.csv"
    os.symlink(tmp_path / "z.csv", link)
    assert main(["export", str(rec_path), "--csv", str(tmp_path / "z.csv"), "--bvh", str(link), "--overwrite"]) == 2
    assert "--csv is also --bvh" in one_error_line(capsys, "maghand export")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["y.csv"]


def test_an_unwritable_folder_is_refused_before_any_work(rec_path, profile_path, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access

    def access(path, mode, *args, **kwargs):  # root passes any chmod: the check itself is what is tested
        return False if os.fspath(path) == os.fspath(locked) else real_access(path, mode, *args, **kwargs)

    r, p = str(rec_path), str(profile_path)
    commands = [
        ("maghand estimate", ["estimate", "--recording", r, "--out", str(locked / "o.h5")]),
        *(("maghand export", ["export", r, f"--{kind}", str(locked / f"o.{kind}")]) for kind in ("bvh", "csv", "c3d")),
        ("maghand simulate", ["simulate", "--protocol", "free", "--frames", "10", "--out", str(locked)]),
        ("maghand live", ["live", "--port", "/dev/ttyNOPE9", "--record", str(locked / "o.h5")]),
        ("maghand live", ["live", "--port", "/dev/ttyNOPE9", "--out", str(locked / "o.jsonl")]),
        ("maghand emulate", ["emulate", "--pty", "--log", str(locked / "o.json")]),
        ("maghand calibrate", ["calibrate", "--recording", r, "--out", str(locked / "device.json")]),
        ("maghand calibrate", ["calibrate", "--apply", p, "--recording", r, "--out", str(locked / "c.h5")]),
        ("maghand record", ["record", "client", "--out", str(locked / "c.h5"), "--token", "t"]),
        (
            "maghand record",
            ["record", "import", "--im3d", r, "--motive", r, "--leap", r, "--out", str(locked / "i.h5")],
        ),
    ]
    with mock.patch("os.access", access):
        for prog, args in commands:
            assert main(args) == 2, prog
            assert f"folder {locked} is not writable" in one_error_line(capsys, prog), args
    assert not list(locked.iterdir())
    (tmp_path / "file").write_text("x")
    assert main(["export", str(rec_path), "--csv", str(tmp_path / "file" / "a.csv")]) == 2
    assert "is not a directory" in one_error_line(capsys, "maghand export")


def writing_commands(
    rec_path: Path, profile_path: Path, out_dir: Path, runs: Path
) -> list[tuple[str, list[str], Path]]:
    """Each writing command as (program name, arguments with --overwrite, the output it replaces); ``runs``: the
    derived copy of the committed runs (the default run served from there, not from the checkout)."""
    r, p, model = str(rec_path), str(profile_path), str(runs / "general")
    commands = [
        (
            "maghand estimate",
            ["estimate", "--recording", r, "--out", "e.h5", "--estimator", "net", "--model", model],
            "e.h5",
        ),
        ("maghand export", ["export", r, "--bvh", "h.bvh"], "h.bvh"),
        ("maghand export", ["export", r, "--csv", "h.csv"], "h.csv"),
        ("maghand export", ["export", r, "--c3d", "h.c3d"], "h.c3d"),
        (
            "maghand simulate",
            ["simulate", "--protocol", "free", "--seed", "3", "--frames", "10", "--out", "."],
            "free_3.h5",
        ),
        ("maghand calibrate", ["calibrate", "--apply", p, "--recording", r, "--out", "c.h5"], "c.h5"),
    ]
    return [
        (prog, [str(out_dir / a) if a in (target, ".") else a for a in args] + ["--overwrite"], out_dir / target)
        for prog, args, target in commands
    ]


def fail_on_partials(error: int):
    """An ``os.write`` that fails with ``error`` on a maghand temporary file (and only there)."""
    real_write = os.write

    def write(fd, data):
        if ".partial-" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(error, os.strerror(error))
        return real_write(fd, data)

    return write


def truncating_c3d_write(real_write):
    """ezc3d's write as on a nearly full disk: it stops after 8 kB and says nothing."""

    def write(self, path, *args, **kwargs):
        real_write(self, path, *args, **kwargs)
        os.truncate(path, 8192)

    return write


@pytest.mark.parametrize("fault", ["write", "fsync", "replace"])
def test_a_full_disk_or_read_only_folder_at_any_write_point_keeps_the_old_file(
    rec_path, profile_path, tmp_path, capsys, fault, derived_runs
):
    """ENOSPC on the data (os.write; for C3D, ezc3d's silent short write), ENOSPC when synced (os.fsync), EROFS
    on the rename (os.replace): exit 2 with one line naming the output, the old file byte for byte, no temporary."""
    import ezc3d

    for prog, args, target in writing_commands(rec_path, profile_path, tmp_path, derived_runs):
        target.write_bytes(b"the previous file, whole")
        patches = {
            "write": [mock.patch("os.write", fail_on_partials(errno.ENOSPC))],
            "fsync": [mock.patch("os.fsync", side_effect=OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))],
            "replace": [mock.patch("os.replace", side_effect=OSError(errno.EROFS, os.strerror(errno.EROFS)))],
        }[fault]
        if fault == "write" and target.suffix == ".c3d":
            patches = [mock.patch.object(ezc3d.c3d, "write", truncating_c3d_write(ezc3d.c3d.write))]
        with patches[0]:
            code = main(args)
        assert code == 2, (prog, args)
        line = one_error_line(capsys, prog)
        assert str(target) in line and "not written" in line, line
        reason = (
            "stopped short"
            if fault == "write" and target.suffix == ".c3d"
            else os.strerror(errno.EROFS if fault == "replace" else errno.ENOSPC)
        )
        assert reason in line, line
        assert target.read_bytes() == b"the previous file, whole", prog
        assert [p.name for p in tmp_path.iterdir() if ".partial" in p.name] == [], prog


def test_with_the_disk_back_every_writing_command_writes(rec_path, profile_path, tmp_path, derived_runs):
    for prog, args, _ in writing_commands(rec_path, profile_path, tmp_path, derived_runs):
        assert main(args) == 0, prog
    assert recording.load(tmp_path / "e.h5").n_frames == 60 and recording.load(tmp_path / "c.h5").n_frames == 60
    assert (tmp_path / "h.csv").read_text().startswith("time_s,valid,")
    assert (tmp_path / "h.bvh").read_text().startswith("HIERARCHY")
    assert os.path.getsize(tmp_path / "h.c3d") > 8192
    assert not [p for p in tmp_path.iterdir() if ".partial" in p.name]


# -- names and options validated where they enter --------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--frames", "0"],
        ["simulate", "--frames", "-5"],
        ["estimate", "--recording", "r.h5", "--out", "o.h5", "--residual-threshold", "nan"],
        ["estimate", "--recording", "r.h5", "--out", "o.h5", "--noise-v", "-1"],
        ["live", "--port", "loop://", "--duration", "-1"],
        ["live", "--port", "loop://", "--web", "70000"],
        ["emulate", "--pty", "--bit-flip", "-1"],
        ["emulate", "--pty", "--lose", "2"],
        ["emulate", "--socket", "-1"],
        ["emulate", "--socket", "70000"],
        ["emulate", "--pty", "--stall-s", "-1"],
        ["emulate", "--pty", "--frames", "-5"],
        ["record", "server", "--im3d", "loop://", "--port", "-1"],
        ["record", "server", "--im3d", "loop://", "--frequencies", "-1", "2", "3"],
        ["record", "server", "--im3d", "loop://", "--frequencies", "1", "2", "3"],
        ["record", "server", "--im3d", "loop://", "--coil-pitch", "0"],
        ["record", "server", "--im3d", "loop://", "--backlog", "-5"],
        ["record", "server", "--im3d", "loop://", "--send-timeout", "0"],
        ["record", "server", "--im3d", "loop://", "--bind", "300.1.1.1"],
        ["record", "server", "--im3d", "loop://", "--optitrack", "nonsense"],
        ["record", "client", "--out", "o.h5", "--leap", "bogus"],
        ["record", "client", "--out", "o.h5", "--leap", "emulated:99999"],
        ["record", "client", "--out", "o.h5", "--server", "nonsense"],
        ["view", "r.h5", "--port", "-1"],
        ["estimate", "--recording", "r.h5", "--out", "o.h5", "--hand-scale", "1e308"],
        ["live", "--port", "loop://", "--hand-scale", "3"],
        ["emulate", "--pty", "--start-delay", "1e308"],
        ["emulate", "--pty", "--stall-s", "1e308"],
        ["emulate", "--socket", "0", "--reopen-after", "1e308"],
    ],
)
def test_options_out_of_range_are_refused_by_argparse(args, capsys, tmp_path):
    with pytest.raises(SystemExit) as stop:
        main(args)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "error: " in err and "Traceback" not in err and not list(tmp_path.iterdir())


def test_the_option_table_accepts_the_edges_and_refuses_past_them():
    import argparse

    from maghand.cli import options

    assert options.port("0") == 0 and options.port("65535") == 65535
    assert options.probability("0") == 0.0 and options.probability("1") == 1.0
    assert options.positive_int("1") == 1 and options.non_negative_float("0") == 0.0
    assert options.host("192.168.1.10") and options.host("::1") and options.host("tracker-pc.local")
    assert options.host_port("127.0.0.1:1510") == ("127.0.0.1", 1510)
    assert options.plain_name("unit1") == "unit1" and options.plain_name("paper_v2.1") == "paper_v2.1"
    for check, text in [
        (options.port, "65536"),
        (options.port, "-1"),
        (options.probability, "1.01"),
        (options.positive_int, "0"),
        (options.positive_float, "0"),
        (options.finite_float, "inf"),
        (options.finite_float, "nan"),
        (options.non_negative_float, "-0.1"),
        (options.positive_int, "1.5"),
        (options.host, "300.1.1.1"),
        (options.host, "a b"),
        (options.host_port, "host"),
        (options.host_port, "host:70000"),
        (options.plain_name, "../../../etc/passwd"),
        (options.plain_name, "/abs"),
        (options.plain_name, "a/b"),
        (options.plain_name, ".."),
        (options.plain_name, ".hidden"),
        (options.plain_name, ""),
    ]:
        with pytest.raises(argparse.ArgumentTypeError):
            check(text)


def test_train_takes_plain_run_names_and_positive_epochs(tmp_path, capsys):
    import importlib.util

    from tests.conftest import ROOT

    spec = importlib.util.spec_from_file_location("train_script", ROOT / "reproduce" / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    dirs = ["--models-dir", str(tmp_path / "models"), "--results-dir", str(tmp_path / "results")]
    for bad in (["--run", "../../../etc/passwd"], ["--run", "/tmp/x"], ["--epochs", "-1"], ["--epochs", "0"]):
        with pytest.raises(SystemExit) as stop:
            train.main([*bad, *dirs])
        assert stop.value.code == 2
        assert "error: argument" in capsys.readouterr().err
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    for name in ("metadata.json", "palm.keras"):
        (outside / name).write_text("keep")
    (outside / "savedmodel").mkdir()
    (tmp_path / "models").mkdir()
    os.symlink(outside, tmp_path / "models" / "linked")
    assert train.main(["--run", "linked", "--overwrite", *dirs]) == 2
    assert "symbolic link" in one_error_line(capsys, "train.py")
    assert sorted(p.name for p in outside.iterdir()) == ["metadata.json", "palm.keras", "savedmodel"]


# -- one error boundary -------------------------------------------------------------------------------------------


def test_config_errors_are_one_line(tmp_path, capsys):
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{n}: &{n} [{', '.join([f'*{p}'] * 9)}]\n" for p, n in zip("abcd", "bcde")
    )
    for name, text, says in [
        ("missing.yaml", None, "no such configuration file"),
        ("bad.yaml", "kind: [\n", "not valid YAML"),
        ("unknown.yaml", "base: paper\nbogus: 1\n", "unknown section 'bogus'"),
        ("bomb.yaml", bomb, "bomb.yaml"),
    ]:
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        out = tmp_path / "out"
        args = ["simulate", "--protocol", "free", "--frames", "10", "--out", str(out), "--config", str(path)]
        assert main(args) == 2, name
        assert says in one_error_line(capsys, "maghand simulate"), name
        assert not out.exists()


def test_missing_inputs_libraries_and_taken_ports_are_one_line(rec_path, tmp_path, capsys):
    import socket

    assert main(["record", "client", "--out", str(tmp_path / "c.h5"), "--token", "t"]) == 2  # no Ultraleap bindings
    assert "Ultraleap" in one_error_line(capsys, "maghand record")
    assert main(["record", "import", "--im3d", str(tmp_path), "--motive", "m.csv", "--leap", "l.csv", "--out",
                 str(tmp_path / "i.h5")]) == 2  # fmt: skip
    assert "Is a directory" in one_error_line(capsys, "maghand record")
    (tmp_path / "empty.txt").write_text("")
    assert main(["record", "server", "--im3d", "loop://", "--token-file", str(tmp_path / "none.txt")]) == 2
    assert "cannot read the token file" in one_error_line(capsys, "maghand record")
    args = ["record", "client", "--out", str(tmp_path / "c.h5"), "--leap", "emulated:0"]
    assert main([*args, "--token-file", str(tmp_path / "empty.txt")]) == 2
    assert "the token file is empty" in one_error_line(capsys, "maghand record")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        assert main(["emulate", "--socket", str(taken.getsockname()[1]), "--frames", "5"]) == 2
    assert "cannot be opened" in one_error_line(capsys, "maghand emulate")
    with mock.patch("maghand.exports.c3d.write_c3d", side_effect=ModuleNotFoundError("no", name="ezc3d")):
        assert main(["export", str(rec_path), "--c3d", str(tmp_path / "x.c3d")]) == 2
    assert "optional library 'ezc3d' is missing" in one_error_line(capsys, "maghand export")


def test_verbose_shows_the_traceback_and_a_bug_keeps_it(rec_path, tmp_path, capsys, monkeypatch):
    args = ["export", str(rec_path), "--csv", "/dev/null", "--overwrite"]
    assert main([*args, "--verbose"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.rstrip().splitlines()[-1].startswith("maghand export: error: ")
    monkeypatch.setenv("MAGHAND_VERBOSE", "1")
    assert main(args) == 2 and "Traceback" in capsys.readouterr().err
    monkeypatch.delenv("MAGHAND_VERBOSE")
    with mock.patch("maghand.exports.table.write_csv", side_effect=ZeroDivisionError("a bug")):
        with pytest.raises(ZeroDivisionError):
            main(["export", str(rec_path), "--csv", str(tmp_path / "a.csv")])
    with mock.patch("maghand.exports.table.write_csv", side_effect=KeyboardInterrupt):
        assert main(["export", str(rec_path), "--csv", str(tmp_path / "a.csv")]) == 130
    assert "Traceback" not in capsys.readouterr().err


def test_a_subcommand_main_called_directly_has_the_same_boundary(capsys):
    from maghand.cli import simulate

    assert simulate.main(["--config", "/nonexistent.yaml", "--frames", "5"]) == 2
    assert "no such configuration file" in one_error_line(capsys, "maghand simulate")


def test_a_failing_server_thread_is_one_counted_line_and_exit_2(caplog):
    from maghand.record.server import RecordServer, ServerSettings

    server = RecordServer(ServerSettings(im3d="loop://", token="t"))

    def read_optitrack():
        raise OSError(errno.ENETUNREACH, os.strerror(errno.ENETUNREACH))

    with caplog.at_level("ERROR", logger="maghand.record.server"):
        server.run_guarded(read_optitrack)
    assert server.counters["thread_failures"] == 1 and server.stop.is_set()
    assert "read_optitrack: " + os.strerror(errno.ENETUNREACH) in caplog.text and "Traceback" not in caplog.text


def test_a_failing_client_loop_is_counted_and_ends_the_session(caplog):
    from maghand.cli.boundary import guarded
    from maghand.record.client import ClientSettings, RecordClient

    client = RecordClient(ClientSettings(out="unused.h5", token="t"))

    def leap_loop(source):
        raise ValueError(f"{source}: a malformed frame")

    with caplog.at_level("ERROR", logger="maghand.record.client"):
        guarded(leap_loop, logging.getLogger("maghand.record.client"), client.thread_failed)("leap")
    assert client.thread_failures == 1 and client.stop.is_set()
    assert "leap_loop: leap: a malformed frame" in caplog.text and "Traceback" not in caplog.text


def test_duplicate_frames_are_one_warning_and_one_summary(caplog):
    from maghand.io import protocol
    from maghand.io.frames import FrameAccounting, LiveCounters

    accounting = FrameAccounting(LiveCounters(), source="im3d0")
    frame = protocol.Frame(7, 1000, protocol.FRAME_DEMODULATED, 7, np.zeros((7, 32), np.float32))
    with caplog.at_level("WARNING", logger="maghand.io.frames"):
        assert accounting.arrived(frame, 0.0)
        accounting.accepted(frame)
        assert not any(accounting.arrived(frame, 0.0) for _ in range(4999))
        accounting.summarize()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "duplicate skipped" in lines[0] and "4999 duplicate frames skipped" in lines[1]


def test_the_web_view_answers_only_get_and_head():
    import http.client

    from maghand.live.webview import ViewServer

    server = ViewServer(0)
    try:
        for method, status in (("GET", 200), ("HEAD", 200), ("POST", 405), ("PUT", 405), ("DELETE", 405)):
            conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=5)
            conn.request(method, "/")
            response = conn.getresponse()
            response.read()  # read whole: the server's connection then closes at once
            assert response.status == status, method
            if status == 405:
                assert response.getheader("Allow") == "GET, HEAD"
            conn.close()
    finally:
        server.close()


def test_hand_scale_is_accepted_at_its_bounds_and_refused_past_them():
    from maghand.cli.live import build_parser

    parser = build_parser("maghand live")
    for accepted in ("0.5", "2"):
        assert parser.parse_args(["--port", "loop://", "--hand-scale", accepted]).hand_scale == float(accepted)
    for refused in ("0.49", "2.01"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--port", "loop://", "--hand-scale", refused])


def test_a_fifo_given_as_a_text_input_is_refused_not_read_for_ever(tmp_path, capsys):
    """A FIFO as --config or --device would block the read for ever: refused as not a regular file."""
    import threading

    from maghand.io.safe import UnsafeInputError, read_text

    fifo = tmp_path / "ff"
    os.mkfifo(fifo)
    outcome: list = []

    def attempt():
        try:
            read_text(fifo, "configuration")
        except UnsafeInputError as err:
            outcome.append(str(err))

    reader = threading.Thread(target=attempt, daemon=True)
    reader.start()
    reader.join(10)
    assert not reader.is_alive() and "not a regular file" in outcome[0]
    assert (
        main(["simulate", "--protocol", "free", "--frames", "5", "--out", str(tmp_path / "s"), "--config", str(fifo)])
        == 2
    )
    assert "not a regular file" in one_error_line(capsys, "maghand simulate")


def test_estimate_out_dir_refuses_two_recordings_of_one_name(rec_path, tmp_path, capsys):
    """Two inputs named alike would be one output: refused before any work, naming both; distinct names pass."""
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / rec_path.name).write_bytes(rec_path.read_bytes())
    with pytest.raises(SystemExit) as stop:
        main(["estimate", "--recording", str(rec_path), str(other / rec_path.name), "--out-dir", str(tmp_path / "o")])
    assert stop.value.code == 2 and str(other / rec_path.name) in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
