"""Calibration while tracking: ``maghand live --calibrate-out device.json [--adapt]``.

The adapter offers every estimated frame; valid frames whose refined residual is below ``MAX_RESIDUAL`` are kept,
one every ``KEEP_EVERY_S`` of device time (30 a second), in a window of the last ``CAPACITY`` (200 s). Every
``interval_s`` the unit is fitted again from them without ground truth (maghand.classical.selfcal: the frames'
raw voltages, their refined poses as starts) in a worker process of its own, so that the tracking loop never
waits for it; a recording that cannot yet determine the unit (too few frames, no motion, one height) is waited
for, said once. Each fitted profile is written to the file, atomically, and again at exit; the file names the
unit it belongs to (``--unit``, default the port), and a file of another unit is never written over.

``--adapt`` applies the improving profile to the live frames: the correction moves toward each new fit with the
time constant ``time_constant_s`` (default 30 s of device time), in log gains and in volts for the background,
so a pose never jumps when a fit arrives. A restart with ``--device device.json`` starts from where the last
session left (the correction, and the profile the first new fit refines).
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from collections.abc import Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path

import numpy as np

from maghand.io.outputs import OutputError, check_output

log = logging.getLogger(__name__)

#: Frames above this refined residual (reduced chi-square, noise units) are not used: the physics does not
#: explain them (metal, a lost fit). An uncalibrated unit's clean frames score about 6 (docs/live-output.md).
MAX_RESIDUAL = 20.0
#: One frame kept per this much device time, s (30 frames/s: the paper's rate; faster frames add little), and at
#: most this many (the last 200 s).
KEEP_EVERY_S = 1.0 / 30.0
CAPACITY = 6000
#: Frames kept before the first fit (selfcal.MIN_FRAMES).
FIRST_FIT_FRAMES = 300
#: Frames of one joint fit.
FIT_FRAMES = 240


def _fit(volts: np.ndarray, poses: np.ndarray, model, frames: int):
    """The worker's job (a function of the module, so that it pickles): the profile and report, or the reason."""
    from maghand.classical.calibrate import CalibrationError
    from maghand.classical.selfcal import self_calibrate

    try:
        # the background where the session is now: the profile corrects the frames that follow (selfcal's drift)
        newest = len(volts) - 1
        result = self_calibrate(
            volts, poses, model, frames=frames, source="the live session", background_at_frame=newest
        )
    except CalibrationError as err:
        return None, str(err)
    return result.profile, result.report


def unit_of(path: Path) -> str | None:
    """The unit a profile file was fitted for (its report's ``unit``), or None (no file, no unit named)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    report = data.get("fit_report") if isinstance(data, dict) else None
    return report.get("unit") if isinstance(report, dict) else None


def check_calibration_output(path: Path, unit: str, others: Iterable[tuple[str, Path | str | None]] = ()) -> None:
    """OutputError unless ``path`` may receive this unit's profile: none of the command's ``others`` outputs
    (``(option, path)``), no directory, and no existing file but one this adapter wrote for the same unit (its
    ``--device`` profile may be its ``--calibrate-out``: a restart)."""
    path = check_output(path, (), True, "--calibrate-out", others)  # a regular file in a writable folder
    if path.exists():
        owner = unit_of(path)
        if owner is None:
            raise OutputError(
                f"{path}: --calibrate-out exists and is not a profile of this adapter's making (no "
                "unit named in it); give another file"
            )
        if owner != unit:
            raise OutputError(
                f"{path}: --calibrate-out holds the profile of unit {owner!r}, not {unit!r}; give "
                "another file (or --unit if it is the same unit)"
            )


class OnlineCalibration:
    """Frames in while tracking; a profile fitted in a worker every ``interval_s``; the correction to apply."""

    def __init__(
        self,
        path: Path,
        model_of,
        unit: str,
        start=None,
        interval_s: float = 30.0,
        adapt: bool = False,
        time_constant_s: float = 30.0,
        frames: int = FIT_FRAMES,
    ):
        self.path = Path(path)
        self.model_of = model_of  # () -> the nominal ForwardModel of the hand being tracked
        self.unit = unit
        self.interval_s = float(interval_s)
        self.adapt = adapt
        self.time_constant_s = float(time_constant_s)
        self.frames = int(frames)
        self.volts: deque = deque(maxlen=CAPACITY)
        self.poses: deque = deque(maxlen=CAPACITY)
        self.applied = start  # the correction in use (None: nominal)
        self.target = start  # the newest fitted profile
        self.report: dict | None = None
        self.fits = 0
        self._last_kept: float | None = None
        self._last_submit: float | None = None
        self._last_time: float | None = None
        self._pending: Future | None = None
        self._said: str | None = None
        self._pool: ProcessPoolExecutor | None = None

    def offer(
        self, volts: np.ndarray, pose: np.ndarray, residual: float | None, valid: bool, device_time_s: float
    ) -> None:
        """One estimated frame: raw voltages (M, 32) V, the emitted pose (32,), its residual and validity."""
        if not valid or residual is None or not math.isfinite(residual) or residual > MAX_RESIDUAL:
            return
        if self._last_kept is not None and 0 <= device_time_s - self._last_kept < KEEP_EVERY_S:
            return
        self._last_kept = device_time_s
        self.volts.append(np.array(volts, dtype=float))
        self.poses.append(np.array(pose, dtype=float))

    def poll(self, device_time_s: float):
        """Take a finished fit, start the next when due; the correction to apply now (``--adapt``) or None."""
        if self._pending is not None and self._pending.done():
            self._take(self._pending)
            self._pending = None
        due = self._last_submit is None or device_time_s - self._last_submit >= self.interval_s
        if self._pending is None and due and len(self.volts) >= FIRST_FIT_FRAMES:
            self._submit()
            self._last_submit = device_time_s
        if not self.adapt or self.target is None:
            self._last_time = device_time_s
            return None
        elapsed = 0.0 if self._last_time is None else max(device_time_s - self._last_time, 0.0)
        self._last_time = device_time_s
        if self.applied is None:  # an uncalibrated start: the correction begins at the nominal unit
            from maghand.forward.device import DeviceProfile

            self.applied = DeviceProfile.nominal(len(self.target.marker_gains), len(self.target.coil_gains))
        self.applied = blend(self.applied, self.target, 1.0 - math.exp(-elapsed / self.time_constant_s))
        return self.applied

    def _submit(self) -> None:
        if self._pool is None:  # spawn: a fresh interpreter, nothing of the adapter's threads inherited
            import multiprocessing

            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        self._pending = self._pool.submit(
            _fit, np.array(self.volts), np.array(self.poses), self.model_of(), self.frames
        )

    def _take(self, future: Future) -> None:
        try:
            profile, report = future.result()
        except Exception as err:  # a worker that died: said, and the next interval tries again
            log.warning(f"online calibration failed ({err!r}); trying again at the next interval")
            return
        if profile is None:
            if report != self._said:
                log.info(f"online calibration waits for more varied motion: {report}")
                self._said = report
            return
        self._accept(profile, report)

    def _accept(self, profile, report: dict) -> None:
        """A fitted profile becomes the target (and the correction's goal with --adapt) and is written."""
        self.fits += 1
        self.target, self.report = (
            profile,
            {**report, "unit": self.unit, "online_fits": self.fits, "frames_kept": len(self.volts)},
        )
        self.write()
        log.info(
            f"online calibration {self.fits}: reduced chi-square {report['reduced_chi2']:.2f}, coil gains "
            f"{report['coil_gain_range'][0]:.3f}-{report['coil_gain_range'][1]:.3f}, marker gains "
            f"{report['marker_gain_range'][0]:.3f}-{report['marker_gain_range'][1]:.3f}; wrote {self.path}"
        )

    def write(self) -> None:
        if self.target is not None and self.report is not None:
            self.target.save(self.path, self.report)

    def close(self, wait_s: float = 120.0) -> None:
        """Wait for a running fit (at most ``wait_s``), write the newest profile, stop the worker."""
        if self._pending is not None:
            try:
                self._pending.result(timeout=wait_s)
                self._take(self._pending)
            except Exception as err:  # a fit that did not finish in time is dropped; the last one stays written
                log.warning(f"online calibration: the last fit did not finish ({err!r})")
            self._pending = None
        if self.fits == 0:  # every accepted fit was written when it came; a session without one fits once now
            if len(self.volts) >= FIRST_FIT_FRAMES:
                self._take_now()
            else:
                log.info(
                    f"online calibration: no profile written: {len(self.volts)} frames with a low residual were "
                    f"kept, a fit needs {FIRST_FIT_FRAMES} (10 s of tracking)"
                )
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _take_now(self) -> None:
        """A session that ended before its first interval: fit once at exit, here."""
        profile, report = _fit(np.array(self.volts), np.array(self.poses), self.model_of(), self.frames)
        if profile is None:
            log.info(f"online calibration: no profile written: {report}")
            return
        self._accept(profile, report)


def blend(current, target, fraction: float):
    """The profile ``fraction`` of the way from ``current`` to ``target``: log gains and background linearly."""
    from dataclasses import replace

    f = float(min(max(fraction, 0.0), 1.0))
    mix = lambda a, b: (1 - f) * np.asarray(a, float) + f * np.asarray(b, float)  # noqa: E731
    return replace(
        target,
        coil_gains=np.exp(mix(np.log(current.coil_gains), np.log(target.coil_gains))),
        marker_gains=np.exp(mix(np.log(current.marker_gains), np.log(target.marker_gains))),
        background_v=mix(current.background_v, target.background_v),
        background_quadrature_v=mix(current.background_quadrature_v, target.background_quadrature_v),
    )
