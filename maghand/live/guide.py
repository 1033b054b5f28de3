"""A guided calibration: a live session's poses say which unit parameters the motion so far determines, and what
motion the rest need (``maghand calibrate --live``).

:class:`CalibrationGuide` takes every emitted pose (``on_pose``: on the frame path, a list append, one frame kept
per ``keep_every_s`` of device time), and a thread of its own has the coverage of the valid poses so far computed
every ``interval_s`` in a worker process (maghand.classical.coverage: about a second of CPU for the joint fit's
240 frames, which in the session's own process held the frame path's p99 latency at 80 ms), so the frame path
never waits for it. Whenever the undetermined parameters change (and every REMIND_EVERY checks while they do
not) it logs them with the motions to make;
once every parameter is determined and the motion passes the self-calibration's own checks (enough frames, the
array and the heights spanned: maghand.classical.selfcal.check_motion) it sets ``done``, which ends the session.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from maghand.classical.calibrate import CalibrationError
from maghand.classical.coverage import Coverage, predicted_coverage
from maghand.classical.selfcal import MIN_FRAMES, check_motion
from maghand.forward.model import ForwardModel

log = logging.getLogger(__name__)

#: Seconds between two coverage checks.
INTERVAL_S = 3.0
#: Checks between two reminders of what is still undetermined.
REMIND_EVERY = 5
#: One pose kept per this much device time, s (the joint fit picks its frames from a recording at 30 frames/s).
KEEP_EVERY_S = 1.0 / 30.0


class CalibrationGuide:
    """Collects a session's valid poses and, on its thread, checks what they determine. ``model_for(side)``: the
    nominal forward model of the hand side the session tracks (its noise_v the noise, V); ``fit_scale`` and
    ``fit_quality``: whether the hand's size and the markers' 1 / Q are to be fitted (undetermined otherwise)."""

    def __init__(
        self,
        model_for: Callable[[str], ForwardModel],
        fit_scale: bool = True,
        fit_quality: bool = True,
        interval_s: float = INTERVAL_S,
        min_frames: int = MIN_FRAMES,
        keep_every_s: float = KEEP_EVERY_S,
    ) -> None:
        self.model_for = model_for
        self.fit_scale, self.fit_quality = fit_scale, fit_quality
        self.interval_s, self.min_frames, self.keep_every_s = interval_s, min_frames, keep_every_s
        self.done = threading.Event()  # every parameter determined: the session may end
        self.latest: Coverage | None = None
        self.reason: str | None = None  # why the motion so far does not yet suffice (None: it does)
        self._poses: list[np.ndarray] = []
        self._side: str | None = None
        self._last_kept_s: float | None = None
        self._said: tuple | None = None
        self._checks_since_said = 0
        #: what the motion still needs, one line (the browser view shows it with each pose: on_pose sets it)
        self.message = "collecting poses"
        self._pool: ProcessPoolExecutor | None = None  # start(): the coverage computed out of the session's process
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._work, name="calibration-guide", daemon=True)

    def start(self) -> CalibrationGuide:
        """Check every ``interval_s`` on a thread of its own, computing in a worker process."""
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the checking thread (it finishes the check in hand) and its worker process."""
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join()
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def on_pose(self, record: dict) -> None:
        """A pose record of the session (maghand.live.estimate's): kept when valid and finite, one per
        ``keep_every_s`` of its device time; the guide's latest ``message`` put in it as ``calibration`` (the
        browser view, which takes the record after this, shows it)."""
        record["calibration"] = self.message
        if not record.get("valid"):
            return
        seconds = record["device_time_us"] * 1e-6
        # a tenth of the interval's slack: frames at 30 frames/s stamped in whole microseconds are 33333 us apart
        if self._last_kept_s is not None and 0.0 <= seconds - self._last_kept_s < 0.9 * self.keep_every_s:
            return
        pose = np.array([*record["palm_position"], *record["palm_quaternion"], *record["finger_angles"]], dtype=float)
        if pose.shape != (32,) or not np.all(np.isfinite(pose)):
            return
        with self._lock:
            self._poses.append(pose)
            self._side = record.get("hand") or self._side
        self._last_kept_s = seconds

    def frames(self) -> int:
        """Poses kept so far."""
        with self._lock:
            return len(self._poses)

    def check(self) -> Coverage | None:
        """The coverage of the poses kept so far (None before two), logged where what is missing changed; sets
        ``done`` once nothing is."""
        with self._lock:
            poses, side = np.array(self._poses), self._side
        if len(poses) < 2 or side is None:
            return None
        arguments = (self.model_for(side), poses, self.fit_scale, self.fit_quality)
        pool = self._pool
        coverage = (
            predicted_coverage(*arguments) if pool is None else pool.submit(predicted_coverage, *arguments).result()
        )
        reason = None
        if len(poses) < self.min_frames:
            reason = f"{len(poses)} of the {self.min_frames} frames needed"
        else:
            try:
                check_motion(poses, "the motion so far")
            except CalibrationError as err:
                reason = str(err)
        self.latest, self.reason = coverage, reason
        missing = coverage.undetermined()
        if missing:
            self.message = f"{len(missing)} undetermined ({', '.join(missing)}); next: {'; '.join(coverage.prompts())}"
        else:
            self.message = f"every parameter determined; {reason}" if reason else "every parameter determined"
        said = (tuple(missing), reason is None)
        self._checks_since_said += 1
        if said != self._said or (missing and self._checks_since_said >= REMIND_EVERY):
            self._said, self._checks_since_said = said, 0
            if missing:
                log.info(f"calibration: {len(poses)} frames; undetermined: {', '.join(missing)}")
                for prompt in coverage.prompts():
                    log.info(f"calibration: next, {prompt}")
            elif reason is not None:
                log.info(f"calibration: every parameter determined; {reason}")
        if not missing and reason is None:
            log.info(f"calibration: every parameter determined by {len(poses)} frames")
            self.done.set()
        return coverage

    def _work(self) -> None:
        while not self._stopping.wait(self.interval_s) and not self.done.is_set():
            try:
                self.check()
            except Exception as err:  # a check that fails must not end the session: said, and tried again
                log.warning(f"calibration: the coverage check failed ({type(err).__name__}: {err})")
