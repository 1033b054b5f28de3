"""The public Python API: :class:`Tracker` (frames in, poses out) and :func:`estimate` (a whole recording), with the
commands' defaults: the shipped ``models/general`` resolved as ``maghand estimate`` resolves it, the refined
estimator (the network's pose fitted to the voltages by the physics), the field check on::

    import maghand
    result = maghand.estimate("session.h5")              # or a maghand.io.recording.Recording
    result.pose.shape, result.valid.shape                # (N, 32) recording-format poses, (N,) bool
    result.extras["residual"], result.extras["position_std_m"]   # (N,) reduced chi-square, (N,) m
    tracker = maghand.Tracker()                          # one frame at a time, as the live adapter
    record = tracker.update(volts)                       # (7, 32) V -> a pose record (docs/live-output.md)

(the same calls run in README.md's snippet, which tests/test_api.py executes).

Both run every frame through ``maghand.live.estimate.LiveEstimator.estimate_frame``: the poses are the adapter's
and ``maghand estimate``'s for the same frames.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from maghand.io.recording import Recording, load
from maghand.live.settings import FieldCheck
from maghand.live.estimate import LiveEstimator

if TYPE_CHECKING:
    from maghand.net.run import Run

log = logging.getLogger(__name__)

#: The runtime of the network, as ``maghand estimate`` and ``maghand live`` default to (the first portable runtime
#: installed: LiteRT, else ONNX Runtime).
RUNTIME = "auto"


@dataclass
class Estimate:
    """A recording's estimated poses: every frame's pose (N, 32) in the recording format (palm position m,
    quaternion xyzw, 25 finger angles degrees), its validity (N,), per-frame extras (``residual``: the fit's
    reduced chi-square; ``position_std_m``: the palm position's standard deviation, m; NaN where none), and the
    hand side the estimator reported."""

    pose: np.ndarray
    valid: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    hand: str | None = None


class Tracker:
    """One hand's poses, frame by frame, as the live adapter computes them.

    Args:
        model: an exported run (default: the shipped models/general, found as the commands find it).
        estimator: ``refined`` (network, then the physics fit; the default) or ``net`` (the network alone).
        hand: ``right``, ``left`` or ``auto`` (both tried; default: the run's own side, else auto).
        device: a device profile (``maghand calibrate``) correcting every frame first.
        runtime: the network's runtime (``litert``, ``onnx``, ``tf`` or ``auto``).
        free_gains: refined: fit the 7 marker gains with the pose.
        hand_scale: refined: hand size relative to the default hand (None: chosen over the first frames).
        noise_v: the unit's noise sigma per channel, V (None: the nominal tracker's).
        residual_threshold: residual above which a frame is "field distortion" and not valid (None: the default).
    """

    def __init__(
        self,
        model: str | Path | None = None,
        estimator: str = "refined",
        hand: str | None = None,
        device: str | Path | None = None,
        runtime: str = RUNTIME,
        free_gains: bool = False,
        hand_scale: float | None = None,
        noise_v: float | None = None,
        residual_threshold: float | None = None,
    ):
        from maghand.net.run import default_run, open_run

        if hand not in (None, "right", "left", "auto"):  # refused before the model is read
            raise ValueError(f"hand must be 'right', 'left' or 'auto' (None: the run's own side), got {hand!r}")
        self.model = Path(model) if model is not None else default_run("general")
        run = open_run(self.model)  # once: the estimator takes it opened
        _announce_derivation(run, runtime)
        side = "auto" if hand is None else hand
        self.live = LiveEstimator(
            {side: run},
            device=device,
            runtime=runtime,
            estimator=estimator,
            free_gains=free_gains,
            hand_scale=hand_scale,
            field_check=FieldCheck(True, noise_v, residual_threshold),
        )
        self.estimator = estimator
        self._sequence = -1
        self._start = time.monotonic()

    @property
    def n_markers(self) -> int:
        """Marker channels a frame holds (the run's)."""
        return self.live.n_markers

    def update(self, volts: np.ndarray, time_s: float | None = None, sequence: int | None = None) -> dict:
        """The pose record (docs/live-output.md) of one frame of demodulated voltages (M, 32) V.

        ``time_s``: the frame's device time, s (default: seconds since the tracker was made); ``sequence``: its
        sequence number (default: the previous one plus one; a jump is a gap the window bridges or restarts at).
        """
        volts = np.asarray(volts, dtype=float)
        if volts.shape != (self.n_markers, 32):
            raise ValueError(f"a frame of voltages has shape ({self.n_markers}, 32), got {volts.shape}")
        self._sequence = self._sequence + 1 if sequence is None else int(sequence)
        now = time.monotonic()
        device_s = now - self._start if time_s is None else float(time_s)
        records, _, _ = self.live.estimate_frame(self._sequence, int(round(device_s * 1e6)), volts, now)
        return records[0]

    def estimate(self, recording: Recording | str | Path, lag: int = 0, hindsight: bool = True) -> Estimate:
        """Every frame of a recording (or its path), from a fresh window; ``lag``: refined, the tracking filter's
        fixed-lag smoothing over the lag frames after each (maghand.live.lag); ``hindsight``: refined, a hand whose
        side or size is not given chosen over the first frames first, the recording estimated as that hand forward
        and backward in time and each frame's better-explained pose kept (maghand.live.hindsight; ``maghand
        estimate``'s default); False: the adapter's poses (``--as-live``)."""
        from maghand.live.offline import estimate_recording

        if lag < 0:
            raise ValueError(f"lag must be 0 or more frames, got {lag}")
        from maghand.io.recording import check_compatible

        rec = recording if isinstance(recording, Recording) else load(recording)
        # a recording of another device (markers, frequencies, coil pitch) is not estimated, as in maghand estimate
        check_compatible(rec, self.live.metadata, recording if not isinstance(recording, Recording) else "recording")
        for hand in self.live.hands:
            hand.reset()
        refined = self.estimator == "refined"
        out = estimate_recording(rec, self.live, lag if refined else 0, hindsight and refined)
        extras = {"residual": out["residual"], "position_std_m": out["position_std_m"]}
        return Estimate(out["pose"], out["valid"], extras, out["hand"])


def _announce_derivation(run: Run, runtime: str) -> None:
    """A warning (shown without any logging set up) before a committed run's first use derives its files."""
    from maghand.net.run import portable_files_for

    if runtime == "tf":
        return
    todo = run.missing(portable_files_for(runtime))
    if todo:
        log.warning(f"{run}: first use: deriving {', '.join(todo)} from its weights (about 20 s, once)")


def estimate(
    recording: Recording | str | Path,
    model: str | Path | None = None,
    estimator: str = "refined",
    hand: str | None = None,
    lag: int = 0,
    hindsight: bool = True,
    **options,
) -> Estimate:
    """A recording's (or a recording file's) poses as ``maghand estimate`` computes them: ``model`` default
    models/general, the refined estimator, the hand side from the recording's ``hand`` attribute unless given,
    ``lag`` and ``hindsight`` as :meth:`Tracker.estimate`; further ``options`` as :class:`Tracker` takes them
    (device, runtime, free_gains, hand_scale, noise_v, residual_threshold)."""
    rec = recording if isinstance(recording, Recording) else load(recording)
    return Tracker(model, estimator, hand or rec.attrs.get("hand"), **options).estimate(rec, lag, hindsight)
