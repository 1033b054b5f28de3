"""The live calibration guide's schedule (maghand.live.guide.CalibrationGuide) with stand-in coverage: which poses it
keeps, when it checks and where (a spawned worker), what it says and when it says it again, when it ends the
session and what its thread does with a check that fails. The coverage itself is tested in tests/test_coverage.py
and the guided session end to end in tests/test_calibrate_live.py."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest

from maghand.classical.calibrate import CalibrationError
from maghand.live import guide as guide_module
from maghand.live.guide import REMIND_EVERY, CalibrationGuide


class StandInCoverage:
    """What the guide reads of a Coverage: the names still undetermined and the motions that determine them."""

    def __init__(self, missing=(), prompts=()):
        self.missing, self.asked = list(missing), list(prompts)

    def undetermined(self):
        return list(self.missing)

    def prompts(self):
        return list(self.asked)


class Calls:
    """A stand-in predicted_coverage and check_motion: each call's arguments kept, the coverage and the motion's
    refusal set by the test."""

    def __init__(self, monkeypatch):
        self.coverage_calls: list[tuple] = []
        self.motion_calls: list[tuple] = []
        self.coverage = StandInCoverage()
        self.refusal: str | None = None
        monkeypatch.setattr(guide_module, "predicted_coverage", self.predicted_coverage)
        monkeypatch.setattr(guide_module, "check_motion", self.check_motion)

    def predicted_coverage(self, *arguments):
        self.coverage_calls.append(arguments)
        return self.coverage

    def check_motion(self, poses, name):
        self.motion_calls.append((len(poses), name))
        if self.refusal is not None:
            raise CalibrationError(self.refusal)


def record(seconds: float, hand: str | None = "right", valid: bool = True, x: float = 0.0) -> dict:
    out = {
        "device_time_us": int(round(seconds * 1e6)),
        "valid": valid,
        "palm_position": [x, 0.0, 0.05],
        "palm_quaternion": [1.0, 0.0, 0.0, 0.0],
        "finger_angles": [0.0] * 25,
    }
    if hand is not None:
        out["hand"] = hand
    return out


def fed(n: int, hand: str | None = "right", **settings) -> tuple[CalibrationGuide, list]:
    """A guide given ``n`` valid poses 0.1 s apart; the sides model_for was asked for."""
    sides: list = []
    guide = CalibrationGuide(lambda side: sides.append(side) or f"model of {side}", **settings)
    for k in range(n):
        guide.on_pose(record(0.1 * k, hand, x=float(k)))
    return guide, sides


def close_within(guide: CalibrationGuide, seconds: float = 30.0) -> None:
    """Close the guide, failing (not hanging) where its thread does not stop: close() joins it."""
    closer = threading.Thread(target=guide.close, daemon=True)
    closer.start()
    closer.join(seconds)
    assert not closer.is_alive(), "the guide's thread did not stop when closed"


def test_a_new_guide_has_said_nothing_and_kept_nothing():
    guide = CalibrationGuide(lambda side: None)
    assert guide.message == "collecting poses" and guide.latest is None and guide.reason is None
    assert guide.frames() == 0 and not guide.done.is_set()
    assert guide.fit_scale is True and guide.fit_quality is True  # the size and 1 / Q fitted unless told


def test_a_pose_at_the_same_device_time_or_too_soon_after_the_last_kept_one_is_not_kept():
    guide = CalibrationGuide(lambda side: None, keep_every_s=0.1)
    for seconds in (10.0, 10.0, 10.05, 10.089, 10.1, 10.15, 10.2):
        guide.on_pose(record(seconds))
    assert guide.frames() == 3  # 10.0, 10.1, 10.2
    guide.on_pose(record(9.0))  # the device clock went back (a reconnect): kept
    assert guide.frames() == 4


def test_a_pose_exactly_nine_tenths_of_the_interval_after_the_last_kept_one_is_kept():
    guide = CalibrationGuide(lambda side: None, keep_every_s=1.25)  # 0.9 x 1.25 s = 1.125 s, exact in binary
    guide.on_pose(record(0.0))
    guide.on_pose(record(1.124999))
    guide.on_pose(record(1.125))
    assert guide.frames() == 2


def test_the_coverage_is_asked_for_the_sessions_side_with_the_fits_settings_and_the_poses_kept(monkeypatch):
    calls = Calls(monkeypatch)
    guide, sides = fed(2, hand="left", fit_scale=False, fit_quality=True, min_frames=2)
    assert guide.check() is calls.coverage and guide.latest is calls.coverage
    model, poses, fit_scale, fit_quality = calls.coverage_calls[0]
    assert sides == ["left"] and model == "model of left" and (fit_scale, fit_quality) == (False, True)
    np.testing.assert_array_equal(poses[:, 0], [0.0, 1.0])
    assert poses.shape == (2, 32)
    guide, _ = fed(2, fit_scale=True, fit_quality=False, min_frames=2)
    guide.check()
    assert calls.coverage_calls[-1][2:] == (True, False)


def test_no_check_before_two_poses_or_before_the_side_is_known(monkeypatch):
    calls = Calls(monkeypatch)
    assert fed(1)[0].check() is None
    guide, sides = fed(3, hand=None)  # records that do not name their hand
    assert guide.check() is None and sides == [] and calls.coverage_calls == []
    guide.on_pose(record(5.0, hand="right"))
    assert guide.check() is calls.coverage and sides == ["right"]


def test_a_worker_pools_check_is_submitted_to_it(monkeypatch):
    calls = Calls(monkeypatch)

    class Pool:
        submitted: list = []

        def submit(self, function, *arguments):
            self.submitted.append((function, arguments))

            class Done:
                def result(self):
                    return function(*arguments)

            return Done()

    guide, _ = fed(2, min_frames=2)
    guide._pool = Pool()
    assert guide.check() is calls.coverage
    ((function, arguments),) = Pool.submitted
    assert function == calls.predicted_coverage and arguments[0] == "model of right" and len(arguments[1]) == 2


def test_start_makes_one_spawned_worker_and_close_shuts_it_cancelling_what_waits(monkeypatch):
    made: list = []

    class Executor:
        def __init__(self, **settings):
            self.settings, self.shut = settings, None
            made.append(self)

        def shutdown(self, **settings):
            self.shut = settings

    monkeypatch.setattr(guide_module, "ProcessPoolExecutor", Executor)
    guide = CalibrationGuide(lambda side: None, interval_s=60.0).start()
    try:
        (pool,) = made
        assert pool.settings["max_workers"] == 1
        assert pool.settings["mp_context"].get_start_method() == "spawn"  # no fork of a process with model threads
        (thread,) = [t for t in threading.enumerate() if t.name == "calibration-guide"]
        assert thread.daemon  # a session that ends without close() is not held open by it
    finally:
        close_within(guide)
    assert pool.shut == {"cancel_futures": True} and guide._pool is None
    assert not thread.is_alive()
    guide.close()  # a second close does nothing


def test_below_the_frames_needed_the_reason_says_how_many_and_at_them_the_motions_own_checks_decide(monkeypatch):
    calls = Calls(monkeypatch)
    guide, _ = fed(4, min_frames=5)
    guide.check()
    assert guide.reason == "4 of the 5 frames needed" and calls.motion_calls == [] and not guide.done.is_set()
    assert guide.message == "every parameter determined; 4 of the 5 frames needed"
    guide.on_pose(record(10.0))
    calls.refusal = "the motion so far spans 20 mm of the array"
    guide.check()
    assert calls.motion_calls == [(5, "the motion so far")]
    assert guide.reason == "the motion so far spans 20 mm of the array" and not guide.done.is_set()
    assert guide.message == "every parameter determined; the motion so far spans 20 mm of the array"
    calls.refusal = None
    guide.check()
    assert guide.reason is None and guide.done.is_set() and guide.message == "every parameter determined"


def test_what_is_undetermined_and_the_motions_for_it_go_in_the_message(monkeypatch):
    calls = Calls(monkeypatch)
    calls.coverage = StandInCoverage(["coil 3", "hand size"], ["bend the fingers", "tilt the palm"])
    guide, _ = fed(2, min_frames=2)
    guide.check()
    assert guide.message == "2 undetermined (coil 3, hand size); next: bend the fingers; tilt the palm"
    assert not guide.done.is_set() and guide.reason is None
    pose = record(50.0)
    guide.on_pose(pose)
    assert pose["calibration"] == guide.message


def test_it_says_what_changed_and_reminds_every_few_checks_of_what_did_not(monkeypatch, caplog):
    calls = Calls(monkeypatch)
    calls.coverage = StandInCoverage(["coil 3"], ["move over coil 3"])
    guide, _ = fed(2, min_frames=2)
    said = []
    with caplog.at_level(logging.INFO, logger="maghand.live.guide"):
        for _ in range(2 * REMIND_EVERY + 1):
            caplog.clear()
            guide.check()
            said.append([r.getMessage() for r in caplog.records])
    spoken = [k for k, lines in enumerate(said) if lines]
    assert spoken == [0, REMIND_EVERY, 2 * REMIND_EVERY]
    assert said[0] == ["calibration: 2 frames; undetermined: coil 3", "calibration: next, move over coil 3"]
    calls.coverage = StandInCoverage(["coil 3", "hand size"], ["a", "b"])
    with caplog.at_level(logging.INFO, logger="maghand.live.guide"):
        caplog.clear()
        guide.check()  # what is missing changed: said at once
    assert [r.getMessage() for r in caplog.records][0] == "calibration: 2 frames; undetermined: coil 3, hand size"


def test_it_says_once_that_every_parameter_is_determined_and_why_it_goes_on(monkeypatch, caplog):
    calls = Calls(monkeypatch)
    calls.refusal = "too flat"
    guide, _ = fed(3, min_frames=2)
    with caplog.at_level(logging.INFO, logger="maghand.live.guide"):
        for _ in range(REMIND_EVERY + 1):
            guide.check()
        assert [r.getMessage() for r in caplog.records] == ["calibration: every parameter determined; too flat"]
        caplog.clear()
        calls.refusal = None
        guide.check()
    assert [r.getMessage() for r in caplog.records] == ["calibration: every parameter determined by 3 frames"]
    assert guide.done.is_set()


def test_its_thread_checks_until_done_and_a_failing_check_is_said_and_tried_again(monkeypatch, caplog):
    """The thread (no worker pool: checked in process) checks every interval; the first check fails and is
    logged with its error; the third finds everything determined, and no check follows it."""
    calls = Calls(monkeypatch)
    checks = []
    real_check = CalibrationGuide.check

    def check(self):
        checks.append(len(checks))
        if len(checks) == 1:
            raise RuntimeError("boom")
        if len(checks) == 3:
            calls.coverage = StandInCoverage()
        return real_check(self)

    calls.coverage = StandInCoverage(["coil 3"], ["move"])
    monkeypatch.setattr(CalibrationGuide, "check", check)
    guide, _ = fed(2, min_frames=2, interval_s=0.01)
    with caplog.at_level(logging.WARNING, logger="maghand.live.guide"):
        guide._thread.start()
        assert guide.done.wait(30.0)
        guide._thread.join(30.0)
    assert not guide._thread.is_alive() and len(checks) == 3
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == ["calibration: the coverage check failed (RuntimeError: boom)"]
    close_within(guide)


def test_a_stopped_thread_checks_no_more(monkeypatch):
    Calls(monkeypatch)
    guide, _ = fed(2, interval_s=0.01)
    checks = []
    monkeypatch.setattr(guide, "check", lambda: checks.append(1))
    guide._thread.start()
    for _ in range(3000):
        if len(checks) >= 2:
            break
        threading.Event().wait(0.01)
    close_within(guide)
    counted = len(checks)
    threading.Event().wait(0.05)
    assert counted >= 2 and len(checks) == counted and not guide._thread.is_alive()


@pytest.mark.parametrize("interval", [0.01])
def test_the_thread_waits_its_interval_between_checks(monkeypatch, interval):
    """The wait is the interval (a mutant waiting for ever never checks): two checks arrive within 30 s."""
    Calls(monkeypatch)
    guide, _ = fed(2, interval_s=interval)
    two = threading.Event()
    checks = []
    monkeypatch.setattr(guide, "check", lambda: checks.append(1) or (len(checks) >= 2 and two.set()))
    guide._thread.start()
    try:
        assert two.wait(30.0)
    finally:
        close_within(guide)
