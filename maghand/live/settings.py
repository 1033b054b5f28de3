"""The settings of a live session, as one frozen object: ``maghand live`` builds it once from its options and every
stage of the frame path (maghand.live.session) reads what it needs from it, whole.

:class:`EstimateSettings` are the estimate stage's (how each frame's pose is made: the window, the network, the
refined fit or the field check, the validity checks); ``maghand estimate``, ``maghand.Tracker`` and the offline
tools estimate by them too. :class:`AdapterSettings` are all of a live session's: the estimate stage's, and the
tracker's port, the outputs, calibration while tracking and when the session ends.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from maghand.live.plausibility import DISTORTION_THRESHOLD, MIN_SIGNAL_V, UNCALIBRATED_THRESHOLD

#: The estimators a session can run: the network finished by the physics, or the network alone.
ESTIMATORS = ("refined", "net")
#: The refined fit's forward-model calls per frame, at most (EstimateSettings.frame_calls): about 2 ms on one
#: core of the 2-core machine of the benchmarks (65-105 us a call), so that a frame's work stays within the 4 ms
#: of a 240 Hz frame with the network and the outputs.
FRAME_CALLS = 24


@dataclass(frozen=True)
class FieldCheck:
    """Settings of the per-frame field-consistency check (maghand.live.consistency).

    Attributes:
        enabled: run it (it costs well under a millisecond a frame).
        noise_v: the unit's noise sigma per channel, V (None: the nominal 40 dB tracker's).
        threshold: reduced chi-square above which a record reads "field distortion" and is invalid (None:
            DISTORTION_THRESHOLD with a device profile, UNCALIBRATED_THRESHOLD without).
    """

    enabled: bool = True
    noise_v: float | None = None
    threshold: float | None = None

    def resolved(self, calibrated: bool) -> FieldCheck:
        """These settings with the threshold chosen for a unit with (``calibrated``) or without a profile."""
        return FieldCheck(self.enabled, self.noise_v, distortion_threshold(self.threshold, calibrated))


def distortion_threshold(given: float | None, calibrated: bool) -> float:
    """The residual (reduced chi-square) above which a record reads "field distortion": ``given``, else the
    default of a unit with (``calibrated``) or without a device profile."""
    if given is not None:
        return given
    return DISTORTION_THRESHOLD if calibrated else UNCALIBRATED_THRESHOLD


@dataclass(frozen=True, kw_only=True)
class EstimateSettings:
    """How each accepted frame's pose is estimated (the estimate stage, maghand.live.estimate).

    Attributes:
        max_fill: longest gap, frames, bridged by holding the last frame.
        trust_model: run the model's SavedModel graph (only for runs you trust).
        min_signal_v: below this largest |V| a frame has no hand over the array, V.
        saturation_v: reject demodulated values at or above this, V (None: no limit).
        runtime: the network's runtime (auto, litert, onnx, tf).
        device: device profile correcting every frame before the model.
        estimator: ``refined`` (network then physics) or ``net``.
        free_gains: refined: fit the marker gains with the pose.
        lag: emit each pose this many frames late, smoothed (maghand.live.lag).
        hand_scale: refined: the hand's size relative to the default hand (None: chosen).
        field_check: net: run the per-frame field check.
        noise_v: the unit's noise sigma per channel, V (None: the nominal tracker's).
        residual_threshold: residual above which a record reads "field distortion" (None: the default).
        frame_calls: refined: the most forward-model calls of one frame's fit, every hypothesis of the hand's side
            and size and a lost track's settling included (maghand.classical.refined.RefinedEstimator; the rest
            carried over the frames after; None: no bound).
    """

    max_fill: int = 5
    trust_model: bool = False
    min_signal_v: float = MIN_SIGNAL_V
    saturation_v: float | None = None
    runtime: str = "auto"
    device: Path | None = None
    estimator: str = "refined"
    free_gains: bool = False
    lag: int = 0
    hand_scale: float | None = None
    field_check: bool = True
    noise_v: float | None = None
    residual_threshold: float | None = None
    frame_calls: int | None = FRAME_CALLS

    @classmethod
    def of(cls, **options: Any) -> EstimateSettings:
        """The settings from keywords of their names; ``field_check`` may be a :class:`FieldCheck` (its
        ``enabled``, ``noise_v`` and ``threshold``), as LiveEstimator's keywords have always taken it."""
        check = options.pop("field_check", True)
        if isinstance(check, FieldCheck):
            options.update(noise_v=check.noise_v, residual_threshold=check.threshold)
            check = check.enabled
        return cls(field_check=check, **options)

    def threshold(self) -> float:
        """The residual above which a record reads "field distortion": this unit's (with or without ``device``)."""
        return distortion_threshold(self.residual_threshold, self.device is not None)


@dataclass(frozen=True, kw_only=True)
class AdapterSettings(EstimateSettings):
    """What one live session reads, how it estimates and where its poses go (``maghand live``'s options).

    Attributes (the estimate stage's are :class:`EstimateSettings`'):
        port: serial device path or pyserial URL (``socket://``, ``loop://``).
        model: an exported run for one hand (None: models/general, unless ``model_right`` / ``model_left`` are given).
        model_right, model_left: two hands: each hand's run (channels 0-6 and 7-13).
        hand: ``model``'s side (``right``, ``left``; None or ``auto``: the run's, or chosen from the voltages).
        baud: serial baud rate, bit/s.
        wait: wait for the device to appear instead of failing when it cannot be opened.
        out: JSON lines file (None: stdout).
        udp: also send each record as a UDP datagram to this port of ``udp_host``.
        record: record what arrives to this .h5.
        overwrite: replace an existing ``out`` or ``record``.
        view: the matplotlib 3D view (maghand.live.view).
        web: serve the browser view on this TCP port of ``web_host`` (maghand.live.webview).
        lsl: open a Lab Streaming Layer outlet of this name (maghand.live.lsl).
        lsl_scope: how far the outlet can be discovered (liblsl's ResolveScope; ``machine`` by default).
        duration: stop after this many seconds (None: run until stopped).
        max_poses: stop after this many poses.
        status: log the counters every this many seconds (0: at exit only).
        status_format: ``text`` (a readable line) or ``json`` (the counters as JSON).
        calibrate_out: refine the unit's profile from the session and write it here (maghand.live.autocal).
        unit: the name of the unit the profile belongs to (None: the port).
        calibrate_every: fit the profile again every this many seconds of device time, s.
        adapt: apply the improving profile to the live frames.
        adapt_time_constant: how fast the correction follows a new fit, s of device time.
    """

    port: str = field(kw_only=False)
    model: Path | None = None
    model_right: Path | None = None
    model_left: Path | None = None
    hand: str | None = None
    baud: int = 3_000_000
    wait: bool = False
    out: Path | None = None
    udp: int | None = None
    udp_host: str = "127.0.0.1"
    record: Path | None = None
    overwrite: bool = False
    view: bool = False
    web: int | None = None
    web_host: str = "127.0.0.1"
    lsl: str | None = None
    lsl_scope: str = "machine"
    duration: float | None = None
    max_poses: int | None = None
    status: float = 0.0
    status_format: str = "text"
    calibrate_out: Path | None = None
    unit: str | None = None
    calibrate_every: float = 30.0
    adapt: bool = False
    adapt_time_constant: float = 30.0

    def runs(self) -> dict[str, Path]:
        """Hand -> run: ``{"auto": model}`` for one run (or ``model``'s side when ``hand`` names it), or the right
        and/or left hand's; with none given, the shipped ``models/general`` (as ``maghand live`` resolves it)."""
        runs = {self.hand if self.hand in ("right", "left") else "auto": self.model} if self.model else {}
        runs.update({hand: path for hand, path in (("right", self.model_right), ("left", self.model_left)) if path})
        if not runs:
            from maghand.net.run import default_run

            runs = {"auto": default_run("general")}
        return runs

    def shapes_outputs(self) -> bool:
        """Whether an output is shaped by the count of hands (LSL, the web view, a recording, calibration, the
        view): then a both-hands run on a two-hands device is not split into two hands (maghand.live.markers)."""
        return bool(self.lsl or self.web is not None or self.record or self.calibrate_out or self.view)
