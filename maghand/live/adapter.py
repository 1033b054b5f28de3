"""Real-time hand pose from an IM3D-style tracker on a serial port: ``maghand live``.

    maghand live --port /dev/ttyUSB0                                   # models/general, refined, JSON lines
    maghand live --port socket://127.0.0.1:7777 --udp 9870 --record live.h5
    maghand live --port /dev/ttyUSB0 --lsl maghand --web 8765          # Lab Streaming Layer and the browser view

Reads frames with pyserial (a device path or any pyserial URL), decodes them
(maghand.io.protocol), demodulates raw ADC blocks by FFT, keeps the 6-frame
window (maghand.live.window), runs the run's model (LiteRT, ONNX Runtime or TensorFlow:
``--runtime``, maghand.net.runtimes), finishes its pose by the physics (``--estimator refined``) and emits each
pose as a JSON line (stdout or ``--out``), optionally as a UDP datagram to a localhost port, as a sample of a
Lab Streaming Layer outlet (``--lsl``, maghand.live.lsl) and to the browser view (``--web``,
maghand.live.webview). It never stops on bad bytes: corrupt frames are counted and
skipped, lost frames counted from sequence gaps, non-finite or saturated
frames rejected with a warning, and a vanished device is reopened when it
comes back. Counters go to stderr on exit (and every ``--status`` seconds). docs/live-output.md.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import host, in_range, non_negative_float, non_negative_int, port, positive_float, positive_int

import argparse
import contextlib
import json
import logging
import signal
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from maghand import logs
from maghand.io import protocol
from maghand.io.frames import FrameAccounting, LiveCounters, frame_voltages
from maghand.io.outputs import GrowingFile
from maghand.io.serial_link import SerialLink
from maghand.live.plausibility import DISTORTION_THRESHOLD, UNCALIBRATED_THRESHOLD
from maghand.live.lag import FixedLag
from maghand.live.nominal import forward_for
from maghand.live.plausibility import INVALIDATING, MIN_SIGNAL_V, finite_list, input_warnings, output_warnings
from maghand.live.window import FrameWindow

log = logging.getLogger(__name__)


class PoseSinks:
    """Where poses go: JSON lines to a stream, and UDP datagrams to a (localhost) port."""

    def __init__(self, stream, udp: tuple[str, int] | None = None):
        self.stream = stream
        self.udp = udp
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if udp else None
        from maghand.live.summary import PoseTally

        self.tally = PoseTally()  # what went out, for the summary at exit

    def emit(self, record: dict) -> None:
        self.tally.add(record)
        line = json.dumps(record, separators=(",", ":"), allow_nan=False)  # strict JSON: never NaN or Infinity
        if self.stream is not None:
            self.stream.write(line + "\n")
            self.stream.flush()
        if self._socket is not None:
            self._socket.sendto(line.encode(), self.udp)

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()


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

    def resolved(self, calibrated: bool) -> "FieldCheck":
        if self.threshold is not None:
            return self
        return FieldCheck(self.enabled, self.noise_v, DISTORTION_THRESHOLD if calibrated else UNCALIBRATED_THRESHOLD)


@dataclass(frozen=True)
class AdapterSettings:
    """What one adapter session reads, how it estimates and where its poses go (``maghand live``'s options).

    Attributes:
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
        max_fill: longest gap, frames, bridged by holding the last frame.
        trust_model: run the model's SavedModel graph (only for runs you trust).
        min_signal_v: below this largest |V| a frame has no hand over the array, V.
        runtime: the network's runtime (auto, litert, onnx, tf).
        device: device profile correcting every frame before the model.
        estimator: ``refined`` (network then physics) or ``net``.
        free_gains: refined: fit the marker gains with the pose.
        lag: emit each pose this many frames late, smoothed.
        hand_scale: refined: the hand's size relative to the default hand (None: chosen).
        field_check: net: run the per-frame field check.
        noise_v: the unit's noise sigma per channel, V (None: the nominal tracker's).
        residual_threshold: residual above which a record reads "field distortion" (None: the default).
        saturation_v: reject demodulated values at or above this, V.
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

    port: str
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
    max_fill: int = 5
    trust_model: bool = False
    min_signal_v: float = MIN_SIGNAL_V
    runtime: str = "auto"
    device: Path | None = None
    estimator: str = "refined"
    free_gains: bool = False
    lag: int = 0
    hand_scale: float | None = None
    field_check: bool = True
    noise_v: float | None = None
    residual_threshold: float | None = None
    saturation_v: float | None = None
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


ESTIMATORS = ("refined", "net")
#: Threads of the network's runtime in the live path.
LIVE_RUNTIME_THREADS = 1


class HandEstimator:
    """One hand's model on its own marker channels, with its own 6-frame window, and either the refined fit
    (``estimator="refined"``: the network's pose finished by the physics, maghand.classical.refined) or the
    network alone with the per-marker field check (``"net"``)."""

    def __init__(
        self,
        run_dir: str | Path,
        first_channel: int = 0,
        hand: str | None = None,
        max_fill: int = 5,
        trust_model: bool = False,
        runtime: str = "auto",
        field_check: FieldCheck = FieldCheck(),
        estimator: str = "refined",
        free_gains: bool = False,
        hand_scale: float | None = None,
    ):
        from maghand.net.runtimes import open_runtime

        if estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {estimator!r}; expected one of {ESTIMATORS}")
        # One inference thread: the refined fit runs beside it, and a second thread that waits for a busy core
        # costs more than it saves (LiteRT, models/general: 0.42 ms on one thread, 1.0 ms on two under load).
        self.runtime = open_runtime(run_dir, runtime, trust_model, threads=LIVE_RUNTIME_THREADS)
        meta = self.runtime.metadata
        self.n_markers = meta["input_shape"][1]
        self.channels = slice(first_channel, first_channel + self.n_markers)
        self.frequencies = meta["marker_frequencies_hz"]
        self.hand = hand or meta.get("hand", "right")
        self.window = FrameWindow(meta["input_shape"][0] - 1, max_fill)
        self.threshold = field_check.threshold  # resolved by LiveEstimator for the unit it serves
        self.refined = (
            refined_for(meta, self.hand, field_check.noise_v, free_gains, hand_scale)
            if estimator == "refined"
            else None
        )
        self.consistency = None
        if estimator == "net" and field_check.enabled:
            self.consistency = consistency_for(meta, self.hand, field_check)

    @property
    def side(self) -> str:
        """The hand this estimator reports: the run's or the option's, or the side the refined fit chose."""
        return self.hand if self.refined is None else self.refined.current_side()

    def estimate(self, sequence: int, volts: np.ndarray) -> tuple[np.ndarray, int]:
        """The network's pose vector (32,) for the newest frame (a buffer the next call reuses), and the sequence
        gap before it."""
        window, gap = self.window.push(sequence, volts[self.channels])
        if gap > self.window.max_fill:  # the window restarted: the tracked poses are stale too
            self.reset_tracking()
        return self.runtime.pose(window), gap

    def refine(
        self, volts: np.ndarray, pose: np.ndarray, device_time_s: float | None = None
    ) -> tuple[np.ndarray, float | None, float | None]:
        """The pose (32,) to emit, its residual (reduced chi-square, noise units) and palm position standard
        deviation (m; None with the network alone): the refined fit from the network's pose, or the network's
        pose and the field check's score."""
        if self.refined is None:
            return pose.copy(), self.field_residual(volts, pose), None
        frame = self.refined.step(volts[self.channels], pose, device_time_s)
        if not (np.isfinite(frame.residual) and np.all(np.isfinite(frame.pose))):
            self.refined.reset()  # a degenerate fit: the network's pose now, a fresh start next frame
            return pose.copy(), None, None
        return frame.pose, frame.residual, frame.position_std_m

    def field_residual(self, volts: np.ndarray, pose: np.ndarray) -> float | None:
        """The frame's field-consistency score (reduced chi-square, noise units), or None without the check."""
        if self.consistency is None:
            return None
        score = self.consistency.check(volts[self.channels], pose).score
        if not np.isfinite(score):  # a degenerate fit: start afresh from the network's pose next time
            self.consistency.reset()
            return None
        return score

    def reset_tracking(self) -> None:
        for tracker in (self.refined, self.consistency):
            if tracker is not None:
                tracker.reset()

    def reset(self) -> None:
        self.window.reset()
        self.reset_tracking()


def check_one_device(runtimes) -> None:
    """The runs of two hands read one device: the same coil pitch and radius (a run trained for another array
    would read this one's voltages wrongly); a ModelError names both runs otherwise."""
    from maghand.net.run import ModelError

    layouts = {(r.metadata["coil_layout"].get("pitch_m"), r.metadata["coil_layout"].get("radius_m")) for r in runtimes}
    if len(layouts) > 1:
        described = ", ".join(
            f"{r.run_dir}: pitch {r.metadata['coil_layout'].get('pitch_m')} m, "
            f"radius {r.metadata['coil_layout'].get('radius_m')} m"
            for r in runtimes
        )
        raise ModelError(f"the runs were trained for different coil arrays, one device has one ({described})")


def refined_for(meta: dict, hand: str, noise_v: float | None, free_gains: bool, hand_scale: float | None = None):
    """The refined estimator of a run: one side where the run or the option names it, else both tried; the hand
    size given, or chosen over the first frames (maghand.classical.refined.HandSelectingEstimator)."""
    from maghand.classical.refined import refined_estimator

    return refined_estimator(
        forward_for(meta, "right", noise_v),
        hand if hand in ("right", "left") else None,
        hand_scale,
        free_gains=free_gains,
    )


def consistency_for(meta: dict, hand: str, check: FieldCheck):
    """The field check of a run: the nominal forward model with the run's marker frequencies, coil layout and
    side (a both-hands run's check starts its marker fits from right-hand kinematics)."""
    from maghand.live.consistency import FieldConsistency

    return FieldConsistency(
        forward_for(meta, hand if hand in ("right", "left") else "right"),
        noise_v=check.noise_v,
        threshold=check.threshold,
    )


class LiveEstimator:
    """Frames in, pose records out: validation, demodulation, then each hand's window and model.

    With one run, the model reads channels 0..M-1. With two (``runs`` maps
    hand -> run), the right hand reads channels 0..6 and the left 7..13
    (maghand.sim.twohands), and every record names its hand.
    """

    def __init__(
        self,
        runs: dict[str, str | Path],
        saturation_v: float | None = None,
        max_fill: int = 5,
        min_signal_v: float = MIN_SIGNAL_V,
        trust_model: bool = False,
        device: str | Path | None = None,
        runtime: str = "auto",
        field_check: FieldCheck = FieldCheck(),
        estimator: str = "refined",
        free_gains: bool = False,
        hand_scale: float | None = None,
    ):
        self.hands = []
        field_check = field_check.resolved(calibrated=device is not None)
        #: How each hand's estimator was built: the second hand of a both-hands run is built alike
        #: (maghand.live.markers.serve_both_hands).
        self.hand_options = dict(
            max_fill=max_fill,
            trust_model=trust_model,
            runtime=runtime,
            field_check=field_check,
            estimator=estimator,
            free_gains=free_gains,
            hand_scale=hand_scale,
        )
        #: Whether a both-hands run may take a device with twice its markers as two hands (set by the adapter
        #: when no output is shaped by the hand count yet).
        self.may_add_hand = False
        for hand in sorted(runs, key=lambda h: h != "right"):  # right first: channels 0-6
            first = self.hands[-1].channels.stop if self.hands else 0
            self.hands.append(
                HandEstimator(
                    runs[hand],
                    first,
                    None if hand == "auto" else hand,
                    max_fill,
                    trust_model,
                    runtime,
                    field_check,
                    estimator,
                    free_gains,
                    hand_scale,
                )
            )
        self.n_markers = self.hands[-1].channels.stop
        self.frequencies = [f for h in self.hands for f in h.frequencies]
        check_one_device([h.runtime for h in self.hands])
        self.saturation_v = saturation_v
        self.min_signal_v = min_signal_v
        self.counters = LiveCounters()
        self.device = None
        if device is not None:  # a calibrated unit: every accepted frame is corrected before the models
            from maghand.forward.device import DeviceProfile
            from maghand.forward.model import reference_peak_v

            self.device = DeviceProfile.load(device, n_markers=self.n_markers)
            self.device.check_plausible(reference_peak_v(forward_for(self.metadata).tracker), str(device))
        self.accounting = FrameAccounting(self.counters)  # counts each frame once; the clock checks
        from maghand.live.markers import MarkerCountNotice

        self.marker_notice = MarkerCountNotice(dict(runs), self.n_markers)  # said once, with what to give

    @property
    def metadata(self) -> dict:
        return self.hands[0].runtime.metadata

    def voltages_of(self, frame: protocol.Frame) -> np.ndarray | None:
        """Demodulated (M, 32) V of a frame, or None if it must be rejected (with a warning; of a frame of
        another marker count, once)."""
        if frame.n_markers != self.n_markers and self.may_add_hand and self.counters.poses_out == 0:
            from maghand.live.markers import serve_both_hands

            serve_both_hands(self, frame.n_markers)
        if frame.n_markers != self.n_markers:
            self.counters.rejected_shape += 1
            self.marker_notice.rejected(frame.sequence, frame.n_markers)
            return None
        return frame_voltages(frame, self.n_markers, self.frequencies, self.counters, self.saturation_v)

    def estimate_frame(
        self, sequence: int, device_time_us: int, volts: np.ndarray, arrival_s: float
    ) -> tuple[list[dict], np.ndarray, int]:
        """Pose records (one per hand), the estimates (hands x 32) and the sequence gap of one accepted frame of
        voltages (M, 32) V as measured: the device correction, each hand's window, network and refined fit.
        ``reproduce/estimate.py`` runs recorded frames through this, so offline and live poses are the same."""
        records, estimates = [], []
        model_input = volts if self.device is None else self.device.correct(volts)
        for hand in self.hands:
            net_pose, gap = hand.estimate(sequence, model_input)
            # the signal as the model sees it: a profile whose gains shrink every frame leaves no signal
            warnings = input_warnings(model_input[hand.channels], self.min_signal_v) + output_warnings(net_pose)
            residual = position_std = None
            pose = net_pose.copy()
            if not warnings:  # no field to fit or check without a signal and a believable start
                pose, residual, position_std = hand.refine(model_input, net_pose, device_time_us * 1e-6)
                warnings = output_warnings(pose)
            estimates.append(pose)
            if residual is not None and residual > hand.threshold:
                warnings.append("field distortion")
            if 0 < gap <= hand.window.max_fill:
                warnings.append("gap bridged")
            records.append(
                {
                    "seq": sequence,
                    "device_time_us": device_time_us,
                    "hand": hand.side,
                    "latency_ms": round((time.monotonic() - arrival_s) * 1e3, 3),
                    "emitted_monotonic_us": time.monotonic_ns() // 1000,
                    "full_history": hand.window.full_history,
                    "gap_before": gap,
                    "residual": None if residual is None else round(residual, 3),
                    "position_std_m": None
                    if position_std is None or not np.isfinite(position_std)
                    else round(position_std, 7),
                    "valid": not INVALIDATING.intersection(warnings),
                    "warnings": warnings,
                    "palm_position": finite_list(pose[:3], 6),
                    "palm_quaternion": finite_list(pose[3:7], 6),
                    "finger_angles": finite_list(pose[7:], 3),
                }
            )
        return records, np.concatenate(estimates), gap

    def process(self, frame: protocol.Frame, arrival_s: float) -> tuple[list[dict], np.ndarray, np.ndarray] | None:
        """Pose records (one per hand), the frame's voltages and the estimates (hands x 32); None if rejected."""
        if not self.accounting.arrived(frame, arrival_s):
            return None
        volts = self.voltages_of(frame)
        if volts is None:
            self.accounting.rejected()
            return None
        records, estimates, _ = self.estimate_frame(frame.sequence, frame.device_time_us, volts, arrival_s)
        self.accounting.accepted(frame)  # counted once: what arrived unreadable is not lost
        self.counters.poses_out += 1
        return records, volts, estimates


def run(settings: AdapterSettings, on_pose=None, stop_event=None) -> int:
    """The adapter loop. ``on_pose(record)`` is called for each pose (the viewer uses it);
    ``stop_event`` (a threading.Event) stops the loop from another thread."""
    import threading

    live = LiveEstimator(
        settings.runs(),
        saturation_v=settings.saturation_v,
        max_fill=settings.max_fill,
        min_signal_v=settings.min_signal_v,
        trust_model=settings.trust_model,
        device=settings.device,
        runtime=settings.runtime,
        field_check=FieldCheck(settings.field_check, settings.noise_v, settings.residual_threshold),
        estimator=settings.estimator,
        free_gains=settings.free_gains,
        hand_scale=settings.hand_scale,
    )
    from maghand.live.startup import warm_up

    warm_up(live)  # before the port opens: a first frame that compiles the physics would queue the ones after it
    # a both-hands run on a two-hands device serves each hand, unless an output is already shaped for one hand
    shaped = settings.lsl or settings.web is not None or settings.record or settings.calibrate_out or settings.view
    live.may_add_hand = not shaped
    decoder = protocol.CobsFrameDecoder(counters=live.counters.decoder)
    lagger = FixedLag(settings.lag)
    outputs = FrameOutputs.open(settings, live)  # first: an outlet or port that cannot be opened leaves no file
    out_file = GrowingFile(settings.out) if settings.out else None  # NAME.partial-PID.jsonl until the session ends
    stream = open(out_file.partial, "w") if out_file else sys.stdout
    sinks = PoseSinks(stream, (settings.udp_host, settings.udp) if settings.udp else None)
    recorder = open_recorder(settings, live) if settings.record else None
    calibration = open_calibration(settings, live) if settings.calibrate_out else None
    stopping = {"now": False}

    def stop(*_):
        stopping["now"] = True

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGTERM, stop)
    link = SerialLink(settings.port, baudrate=settings.baud, wait=settings.wait)
    deadline = time.monotonic() + settings.duration if settings.duration else None

    def done():
        return (
            stopping["now"]
            or (stop_event is not None and stop_event.is_set())
            or (deadline is not None and time.monotonic() > deadline)
            or (settings.max_poses is not None and live.counters.poses_out >= settings.max_poses)
        )

    code = 1
    try:
        code = serve(link, decoder, live, lagger, sinks, recorder, settings, done, on_pose, outputs, calibration)
        return code
    finally:  # whatever ends the session, what was recorded is flushed, closed and renamed into place
        link.close()
        # a session that failed before any frame (a wrong --port) leaves the files it was given as they were
        finish(
            live,
            sinks,
            recorder,
            stream,
            lagger,
            out_file,
            keep=code == 0 or live.counters.poses_out > 0 or (recorder is not None and recorder.frames_pending),
            outputs=outputs,
        )
        if calibration is not None:
            calibration.close()


def open_recorder(settings: AdapterSettings, live: LiveEstimator):
    """The recording of what arrives (``--record``): voltages as measured, and each frame's estimates."""
    from maghand.io.streaming import StreamingRecordingWriter

    attrs = {
        "marker_frequencies_hz": list(live.frequencies),
        "source": "maghand.live.adapter",
        **recorded_sides(live, settled=False),  # the side the fit chose is written at the end
        "coil_pitch_m": live.metadata["coil_layout"]["pitch_m"],
        "coil_radius_m": live.metadata["coil_layout"]["radius_m"],
        "port": settings.port,
    }
    if settings.device:
        attrs["device_profile"] = str(settings.device)  # the voltages are recorded as measured, uncorrected
    return StreamingRecordingWriter(
        settings.record,
        live.n_markers,
        attrs,
        extra={
            "estimate": 32 * len(live.hands),
            "estimate_valid": len(live.hands),
            "device_time_s": 0,
            "sequence": 0,
        },
    )


def recorded_sides(live: LiveEstimator, settled: bool = True) -> dict:
    """The hand attributes of a recording: ``hand``, the side of the first hand (channels 0-6, the first 32 values
    of extras/estimate), and with two hands ``hands``, every hand's side in channel order (docs/recording-format.md).
    ``settled``: the sides as the adapter resolved them (the refined fit's choice for a both-hands run), written
    at the end; else the runs' (``both`` for a both-hands run), written at the start."""
    sides = [h.side if settled else h.hand for h in live.hands]
    # the side the adapter was told (auto: chosen from the voltages), so that maghand estimate does as it did
    attrs: dict = {
        "hand": sides[0],
        "live_hand": live.hands[0].hand if live.hands[0].hand in ("right", "left") else "auto",
    }
    if len(sides) > 1:
        attrs["hands"] = sides
    return attrs


def open_calibration(settings: AdapterSettings, live: LiveEstimator):
    """The online calibration of ``--calibrate-out`` (one hand, refined), starting from ``--device`` if given."""
    from maghand.live.autocal import OnlineCalibration

    hand = live.hands[0]  # a both-hands run's side is known after its first frames: read when a fit starts
    return OnlineCalibration(
        settings.calibrate_out,
        lambda: forward_for(live.metadata, hand.side, settings.noise_v),
        settings.unit or settings.port,
        start=live.device,
        interval_s=settings.calibrate_every,
        adapt=settings.adapt,
        time_constant_s=settings.adapt_time_constant,
    )


class FrameOutputs:
    """The outputs that take a frame's records with its voltages: the Lab Streaming Layer outlet (``--lsl``)
    and the browser view (``--web``). Each is opened only when asked for, so that neither library is imported
    otherwise."""

    def __init__(self, outputs: list):
        self.outputs = outputs

    @classmethod
    def open(cls, settings: AdapterSettings, live: LiveEstimator) -> "FrameOutputs":
        outputs = []
        if settings.lsl:
            from maghand.live.lsl import PoseOutlet

            outputs.append(
                PoseOutlet(
                    settings.lsl, [h.side for h in live.hands], source_id=settings.port, scope=settings.lsl_scope
                )
            )
        if settings.web is not None:
            from maghand.live.webview import LiveWebView

            outputs.append(LiveWebView(settings.web, settings.web_host, live.n_markers))
        return cls(outputs)

    def emit(
        self, records: list[dict], volts: np.ndarray | None, arrival_s: float, device_time_us: int | None = None
    ) -> None:
        """One frame's records (after the lag) and the newest frame's voltages (M, 32) V, its device time (µs) and
        arrival (time.monotonic, s); None for the lagged tail emitted at the end."""
        for output in self.outputs:
            output.emit(records, volts, arrival_s, device_time_us)

    def close(self) -> None:
        for output in self.outputs:
            output.close()


def serve(
    link,
    decoder,
    live,
    lagger,
    sinks,
    recorder,
    settings: AdapterSettings,
    done,
    on_pose,
    outputs: FrameOutputs | None = None,
    calibration=None,
) -> int:
    """Read, estimate and emit until ``done()``; the exit code (2: the port could not be opened, a user error)."""
    import serial

    from maghand.io.streaming import StrictlyIncreasing

    outputs = outputs or FrameOutputs([])
    increasing = StrictlyIncreasing()  # arrival times within a burst may repeat
    session_start = last_status = time.monotonic()
    log.info(f"opening {settings.port} at {settings.baud} baud")
    if not link.open(done):
        if link.last_error is not None:
            log.error(f"{settings.port}: {link.last_error}")
            return 2
        return 0
    link.wait = True  # once it has been open, a vanished device is waited for and reopened
    from maghand.live.startup import drop_backlog

    live.counters.backlog_dropped += drop_backlog(link, decoder)
    if live.counters.backlog_dropped:
        log.info(f"dropped {live.counters.backlog_dropped} frames the device sent before the port was read")
    log.info(f"reading {settings.port}: ready")
    while not done():
        try:
            chunk = link.read()
        except (serial.SerialException, OSError) as err:
            log.info(f"device vanished ({err}); waiting for it to come back")
            link.close()
            if recorder is not None:
                recorder.flush()  # everything that arrived is on disk before an indefinite wait
            for hand in live.hands:
                hand.reset()
            if not link.open(done):
                break
            live.counters.reconnects += 1
            log.info(f"{settings.port} is back")
            continue
        if recorder is not None:
            recorder.flush_if_due()  # also while no frames arrive: a kill after an idle spell loses nothing
        if not chunk:
            continue
        arrival = time.monotonic()
        for frame in decoder.feed(chunk):
            result = live.process(frame, arrival)
            if result is None:
                continue
            records, volts, estimate = result
            for k, emitted in enumerate(lagger.push(records)):  # whole frames, oldest first
                for record in emitted:
                    sinks.emit(record)
                    if on_pose is not None:
                        on_pose(record)
                outputs.emit(emitted, volts, arrival, frame.device_time_us if k == 0 else None)
            if calibration is not None:  # the frame as measured and its emitted pose teach the unit's profile
                device_s = frame.device_time_us * 1e-6
                calibration.offer(volts, estimate[:32], records[0]["residual"], records[0]["valid"], device_s)
                correction = calibration.poll(device_s)
                if correction is not None:
                    live.device = correction
            if recorder is not None:
                recorder.append(
                    time=increasing(arrival - session_start),
                    voltages=volts,
                    pose=np.full(32, np.nan),
                    valid=False,
                    estimate=estimate,
                    estimate_valid=[float(r["valid"]) for r in records],
                    device_time_s=frame.device_time_us * 1e-6,
                    sequence=frame.sequence,
                )
                recorder.flush_if_due()  # a long chunk of frames is flushed as it goes, not only after it
        if settings.status and time.monotonic() - last_status > settings.status:
            from maghand.live.summary import status_line

            counters = live.counters.as_dict()
            log.info(json.dumps(counters) if settings.status_format == "json" else status_line(counters))
            last_status = time.monotonic()
    return 0


def finish(
    live, sinks, recorder, stream, lagger=None, out_file=None, keep: bool = True, outputs: FrameOutputs | None = None
) -> None:
    """Emit the lagged tail, close the recording and the outputs, rename them into place (``keep``) or remove
    them (a session that produced nothing), log the summary (maghand.live.summary) and the counters (JSON)."""
    try:
        tail = lagger.flush() if lagger is not None else []
        for emitted in tail:  # the last frames of a lagged stream
            for record in emitted:
                sinks.emit(record)
            if outputs is not None:
                outputs.emit(emitted, None, time.monotonic())
    finally:
        with contextlib.ExitStack() as closing:  # each output closed even where another fails (a full disk)
            if out_file is not None:
                closing.callback(out_file.finish if keep else out_file.discard)
                closing.callback(stream.close)
            if outputs is not None:
                closing.callback(outputs.close)
            closing.callback(sinks.close)
            if recorder is not None:  # first: the callbacks run last-in, first-out
                closing.callback(recorder.close, keep=keep, attrs=recorded_sides(live))
        live.accounting.summarize()
        from maghand.live.summary import live_counts

        counters = live.counters.as_dict()
        files = [f.path for f in (out_file, recorder) if f is not None and keep]
        for line in sinks.tally.lines(counters["frames_in"], live_counts(counters), files):
            log.info(line)
        log.info(f"counters {json.dumps(counters)}")


EXAMPLES = """examples:
  maghand live --port /dev/ttyUSB0                                  # models/general, refined fit, JSON lines on stdout
  maghand live --port /dev/ttyUSB0 --out poses.jsonl --record session.h5
  maghand live --port socket://127.0.0.1:7777 --lsl maghand --web 8765   # LSL outlet, and the view at
                                                                         # http://127.0.0.1:8765/
  maghand emulate --socket 7777 &                                   # a simulated tracker to try it on
"""


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    from maghand.config import help_formatter

    parser = argparse.ArgumentParser(
        prog=prog,
        description=__doc__.split("\n\n")[0],
        epilog=EXAMPLES,
        formatter_class=help_formatter(),
    )
    for options in (
        device_options,
        model_options,
        estimator_options,
        output_options,
        calibration_options,
        session_options,
    ):
        options(parser)
    logs.add_arguments(parser)
    return parser


def device_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("the tracker and its frames")
    group.add_argument("--port", required=True, help="serial device path or pyserial URL (socket://, loop://)")
    group.add_argument("--baud", type=positive_int, default=3_000_000, help="serial baud rate (docs/protocol.md)")
    group.add_argument(
        "--wait",
        action="store_true",
        help="wait for the device to appear instead of exiting with an error when it cannot be opened",
    )
    group.add_argument(
        "--saturation-v", type=positive_float, default=None, help="reject demodulated values at or above (V)"
    )
    group.add_argument(
        "--min-signal-v",
        type=non_negative_float,
        default=MIN_SIGNAL_V,
        help="a frame whose largest |V| is below this (V) has no hand over the array: valid false",
    )
    group.add_argument(
        "--max-fill", type=non_negative_int, default=5, help="longest gap (frames) bridged by holding the last frame"
    )


def model_options(parser: argparse.ArgumentParser, two_hands: bool = True) -> None:
    """The model's options, declared here once for ``maghand live`` and ``maghand estimate`` (one hand: no
    ``--model-right`` / ``--model-left``)."""
    group = parser.add_argument_group("the model")
    group.add_argument(
        "--model",
        type=Path,
        default=None,
        help="an exported run (default models/general: either hand, and both on a 14-marker device unless an "
        "output is shaped for one; models/paper is the paper's reproduction)",
    )
    group.add_argument(
        "--hand",
        choices=("right", "left", "auto"),
        default=None,
        help="the hand's side (default: a recording's 'hand' attribute, else the run's; auto, or a both-hands "
        "run: chosen from the voltages over the first frames)",
    )
    if two_hands:
        group.add_argument(
            "--model-right", type=Path, default=None, help="two hands: the right hand's run (channels 0-6)"
        )
        group.add_argument(
            "--model-left", type=Path, default=None, help="two hands: the left hand's run (channels 7-13)"
        )
    group.add_argument(
        "--trust-model",
        action="store_true",
        help="run the model's SavedModel graph (a program: only for runs you trust); by default the "
        "verified weights are read as data",
    )
    group.add_argument(
        "--runtime",
        choices=("auto", "litert", "onnx", "tf"),
        default="auto",
        help="inference runtime (auto: the fastest of LiteRT and ONNX Runtime the run has files for, "
        "timed at start-up; tf: the SavedModel / .keras route)",
    )
    group.add_argument(
        "--device",
        type=Path,
        default=None,
        help="device profile (maghand calibrate): correct every frame before the model",
    )


def estimator_options(parser: argparse.ArgumentParser) -> None:
    """The estimator's options, declared here once for ``maghand live`` and ``maghand estimate``."""
    group = parser.add_argument_group("the estimator and its checks")
    group.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="refined",
        help="refined (default): the network's pose fitted to the frame's voltages by the physics "
        "(residual and position_std_m per record); net: the network alone",
    )
    group.add_argument(
        "--free-gains",
        action="store_true",
        help="refined: fit the 7 marker gains with the pose (an uncalibrated unit's marker spread)",
    )
    group.add_argument(
        "--lag",
        type=non_negative_int,
        default=0,
        help="smooth each pose over the valid, consecutive frames within this many of it (live: each pose "
        "leaves this many frames late; maghand.live.lag); default 0: none",
    )
    group.add_argument(
        "--hand-scale",
        type=in_range(float, 0.5, 2.0),
        default=None,
        help="refined: the user's hand size relative to the default hand (default: chosen from "
        "0.88-1.12 over the first 12 frames)",
    )
    group.add_argument(
        "--no-field-check",
        dest="field_check",
        action="store_false",
        help="net: skip the per-frame field-consistency check (no residual, no 'field distortion')",
    )
    group.add_argument(
        "--noise-v",
        type=positive_float,
        default=None,
        help="the unit's noise sigma per channel (V) that the residual is stated in "
        "(default: the nominal 40 dB tracker's, 82 uV)",
    )
    group.add_argument(
        "--residual-threshold",
        "--distortion-threshold",
        type=positive_float,
        default=None,
        help="residual above which a record reads 'field distortion' and is invalid (default "
        f"{DISTORTION_THRESHOLD} with --device, {UNCALIBRATED_THRESHOLD} without: an "
        "uncalibrated unit's gain spread alone raises the residual: calibrate for the tighter one)",
    )


def output_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("outputs")
    group.add_argument("--out", type=Path, default=None, help="JSON lines file (default stdout)")
    group.add_argument("--udp", type=port, default=None, help="also send each pose as a UDP datagram to this port")
    group.add_argument("--udp-host", type=host, default="127.0.0.1", help="UDP destination (default localhost)")
    group.add_argument(
        "--lsl",
        default=None,
        metavar="NAME",
        help="also stream the poses as a Lab Streaming Layer outlet of this name (type MoCap; docs/lsl.md)",
    )
    group.add_argument(
        "--lsl-scope",
        default="machine",
        choices=("machine", "link", "site", "organization", "global"),
        help="how far the LSL outlet can be discovered (default machine: this PC only; site: the "
        "local network, for LabRecorder on another PC)",
    )
    group.add_argument(
        "--web",
        type=port,
        default=None,
        metavar="PORT",
        help="serve the live 3D view in the browser on this port (docs/web-view.md)",
    )
    group.add_argument(
        "--web-host",
        type=host,
        default="127.0.0.1",
        help="interface the view listens on (default localhost only; 0.0.0.0 shares it on the network)",
    )
    group.add_argument("--record", type=Path, default=None, help="record what arrives to this .h5")
    group.add_argument("--overwrite", action="store_true", help="replace an existing --out or --record file")
    group.add_argument("--view", action="store_true", help="live 3D view of the estimated hand (a matplotlib window)")


def calibration_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("calibration while tracking (docs/calibration.md)")
    group.add_argument(
        "--calibrate-out",
        type=Path,
        default=None,
        metavar="DEVICE_JSON",
        help="refine the unit's profile from this session's frames (no ground truth) and write "
        "it here every --calibrate-every s and at exit; never over another unit's file",
    )
    group.add_argument("--unit", default=None, help="the unit's name in the profile (default: the port)")
    group.add_argument("--calibrate-every", type=positive_float, default=30.0, help="s of device time between fits")
    group.add_argument(
        "--adapt", action="store_true", help="apply the improving profile to the live poses (with --calibrate-out)"
    )
    group.add_argument(
        "--adapt-time-constant",
        type=positive_float,
        default=30.0,
        help="s of device time in which the correction moves 63 %% of the way to a new fit",
    )


def session_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("when the session ends")
    group.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    group.add_argument("--max-poses", type=positive_int, default=None, help="stop after this many poses")
    group.add_argument(
        "--status",
        type=non_negative_float,
        default=0.0,
        help="log a status line (frames, poses, lost, rejected) every N s (0: off)",
    )
    group.add_argument(
        "--status-format",
        choices=("text", "json"),
        default="text",
        help="the --status line as readable text, or as the counters' JSON (docs/live-output.md)",
    )


@error_boundary("maghand live")
def main(argv=None, prog: str | None = None) -> int:
    from maghand.config import settings_from

    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, "adapter")  # TensorFlow only if the tf runtime is opened
    from maghand.io.outputs import check_outputs

    if args.model is None and args.model_right is None and args.model_left is None:
        from maghand.net.run import default_run

        args.model = default_run("general")
    if args.calibrate_out is not None and (args.estimator != "refined" or args.model_right or args.model_left):
        parser.error("--calibrate-out needs one hand and --estimator refined (its residual picks the frames)")
    if args.adapt and args.calibrate_out is None:
        parser.error("--adapt needs --calibrate-out")
    # before the port opens: a mistyped --port must not have emptied last session's files
    inputs = (args.device, args.model, args.model_right, args.model_left, args.calibrate_out)
    check_outputs({"--out": args.out, "--record": args.record}, inputs, args.overwrite)
    if args.calibrate_out is not None:
        from maghand.live.autocal import check_calibration_output

        check_calibration_output(args.calibrate_out, args.unit or args.port)
    models = [m for m in (args.model, args.model_right, args.model_left) if m is not None]
    if args.model is not None and len(models) > 1:
        parser.error("give --model, or --model-right and/or --model-left")
    if args.hand is not None and args.model is None:
        parser.error("--hand is the side of --model; --model-right and --model-left name their sides")
    settings = settings_from(AdapterSettings, args)
    if settings.view:
        from maghand.live.view import run_with_view

        return run_with_view(settings, run)
    return run(settings)  # a bad run or profile is named before any frame is read, by the error boundary


if __name__ == "__main__":
    sys.exit(main())
