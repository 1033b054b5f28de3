"""``maghand calibrate --live``: a live session guided by the coverage of its poses, recorded, then fitted without
truth. The session and the fit are stand-ins that record what they are handed (each is tested on its own:
tests/test_live_e2e.py, tests/test_selfcal.py, tests/test_coverage.py); the guide between them is the real one."""

import contextlib
import json
import signal

import pytest

from maghand.cli import calibrate as command
from maghand.forward.device import DeviceProfile
from maghand.io.recording import save
from maghand.live import session
from maghand.sim.units import unit_session, without_truth


@pytest.fixture(scope="module")
def recorded():
    """A planted unit's free session (60 s at 30 frames/s) as `maghand live --record` writes one: no truth."""
    sim, rec = unit_session(4, 1800, seed=6)
    return rec


def stand_in_session(rec, given: dict, finish: bool = False, code: int = 0, poses: int | None = None):
    """A live session that hands ``rec``'s first ``poses`` true poses (None: all) to ``on_pose`` and writes ``rec``
    without truth where its settings say (``finish``: it ends as the guide's ``done`` would end it)."""

    def run(settings, on_pose=None, stop_event=None):
        given.update(settings=settings, stop_event=stop_event)
        signal.signal(signal.SIGINT, lambda *_: None)  # as the session's own stops it (maghand.live.session)
        for n, pose in enumerate(rec.pose_true[:poses]):
            on_pose(
                {
                    "device_time_us": int(rec.time[n] * 1e6),
                    "hand": "right",
                    "valid": True,
                    "palm_position": pose[:3],
                    "palm_quaternion": pose[3:7],
                    "finger_angles": pose[7:],
                }
            )
        save(without_truth(rec), settings.record)
        if finish:
            stop_event.set()
        return code

    return run


def stand_in_fit(given: dict):
    def fit(rec, sim, source, run=None, frames=None, quality="auto", scale=None):
        given.update(fitted=source, frames=rec.n_frames, quality=quality, scale=scale)
        return DeviceProfile.nominal(rec.n_markers), {"method": "stand-in"}

    return fit


@pytest.mark.parametrize("finish", [True, False], ids=["all determined", "max duration"])
def test_the_live_session_is_recorded_guided_and_fitted(recorded, tmp_path, monkeypatch, capsys, finish):
    given = {}
    # ended by the guide after the whole minute, or by the clock after 200 frames (too few)
    monkeypatch.setattr(session, "run", stand_in_session(recorded, given, finish, poses=None if finish else 200))
    monkeypatch.setattr(command, "calibrate_without_truth", stand_in_fit(given))
    out = tmp_path / "unit.json"
    argv = ["--live", "socket://127.0.0.1:1", "--out", str(out), "--max-duration", "20", "--hand-scale", "1.02"]
    interrupt = signal.getsignal(signal.SIGINT)
    assert command.main([*argv, "--baud", "115200", "--web", "8765"]) == 0
    assert signal.getsignal(signal.SIGINT) is interrupt  # a Ctrl-C during the fit interrupts it again
    said = capsys.readouterr().err
    settings = given["settings"]
    assert settings.port == "socket://127.0.0.1:1" and settings.duration == 20.0 and settings.free_gains
    assert settings.record == tmp_path / "unit.h5" and settings.hand_scale == 1.02 and settings.baud == 115200
    assert settings.web == 8765 and settings.web_host == "127.0.0.1"
    assert given["fitted"] == str(tmp_path / "unit.h5") and given["frames"] == recorded.n_frames
    assert given["scale"] == 1.02 and given["quality"] == "auto"
    report = json.loads(out.read_text())["fit_report"]
    assert report["guided"]["complete"] == finish
    assert report["guided"]["frames_kept"] == (1800 if finish else 200)  # one a frame at 30 frames/s
    assert (
        "max-duration (20 s) reached with" in said and "200 of the 300 frames needed: fitting what" in said
    ) != finish


def test_a_session_that_failed_is_not_fitted(recorded, tmp_path, monkeypatch):
    given = {}
    monkeypatch.setattr(session, "run", stand_in_session(recorded, given, code=2))
    monkeypatch.setattr(command, "calibrate_without_truth", stand_in_fit(given))
    out = tmp_path / "unit.json"
    assert command.main(["--live", "nowhere", "--out", str(out), "--record", str(tmp_path / "s.h5")]) == 2
    assert "fitted" not in given and not out.exists() and (tmp_path / "s.h5").exists()  # the recording kept


@pytest.mark.parametrize(
    "argv, says",
    [
        (
            ["--recording", "r.h5", "--record", "s.h5"],
            "--record, --max-duration, --baud and --web apply to --live only",
        ),
        (
            ["--recording", "r.h5", "--max-duration", "30"],
            "--record, --max-duration, --baud and --web apply to --live only",
        ),
        (
            ["--recording", "r.h5", "--baud", "115200"],
            "--record, --max-duration, --baud and --web apply to --live only",
        ),
        (["--recording", "r.h5", "--web", "8765"], "--record, --max-duration, --baud and --web apply to --live only"),
        (["--live", "p", "--apply", "d.json"], "--apply corrects a --recording"),
        (["--live", "p", "--record", "OUT"], "--record"),
        (["--live", "p", "--max-duration", "5"], "at least 10"),
    ],
)
def test_options_that_do_not_fit_together_are_refused_before_a_session(tmp_path, monkeypatch, capsys, argv, says):
    monkeypatch.setattr(session, "run", lambda *a, **k: pytest.fail("a session was started"))
    out = tmp_path / "unit.json"
    argv = [str(out) if word == "OUT" else word for word in argv]
    with pytest.raises(SystemExit) if says == "at least 10" else contextlib.nullcontext():  # argparse's own
        assert command.main([*argv, "--out", str(out)]) == 2
    assert says in capsys.readouterr().err


def test_an_existing_recording_is_not_written_over_without_overwrite(recorded, tmp_path, monkeypatch):
    given = {}
    monkeypatch.setattr(session, "run", stand_in_session(recorded, given, finish=True))
    monkeypatch.setattr(command, "calibrate_without_truth", stand_in_fit(given))
    earlier = tmp_path / "unit.h5"
    earlier.write_bytes(b"an earlier session")
    argv = ["--live", "p", "--out", str(tmp_path / "unit.json")]
    assert command.main(argv) == 2 and "settings" not in given
    assert earlier.read_bytes() == b"an earlier session"
    assert command.main([*argv, "--overwrite"]) == 0 and given["settings"].overwrite


def test_live_and_recording_exclude_each_other_and_one_is_needed(capsys):
    with pytest.raises(SystemExit):
        command.build_parser().parse_args(["--live", "p", "--recording", "r.h5", "--out", "d.json"])
    assert "not allowed with argument" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        command.build_parser().parse_args(["--out", "d.json"])
    assert "one of the arguments --recording --live is required" in capsys.readouterr().err
    assert command.build_parser().parse_args(["--live", "p", "--out", "d.json"]).max_duration == command.MAX_DURATION_S
