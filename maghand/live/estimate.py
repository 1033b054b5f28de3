"""The estimate stage of the frame path: an accepted frame's voltages in, one pose record per hand out.

:class:`LiveEstimator` takes each frame the source decoded (maghand.live.source), rejects what cannot be
estimated (another marker count, non-finite or saturated values), corrects it by the unit's profile for the
network (the refined fit's forward model is told the unit instead: its gains, crosstalk and coupling), and runs
each hand's :class:`HandEstimator`: its 6-frame window (maghand.live.window), the run's network and either the
refined fit (the network's pose finished by the physics, maghand.classical.refined) or the field check. The
settings are one :class:`~maghand.live.settings.EstimateSettings`, passed whole to every hand. ``maghand
estimate``, ``maghand.Tracker`` and the offline tools run recorded frames through the same code.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from maghand.io import protocol
from maghand.io.frames import FrameAccounting, LiveCounters, frame_voltages
from maghand.live.nominal import forward_for
from maghand.live.lag import FilterStates
from maghand.live.plausibility import INVALIDATING, finite_list, input_warnings, output_warnings
from maghand.live.settings import ESTIMATORS, EstimateSettings
from maghand.live.window import FrameWindow

if TYPE_CHECKING:
    from maghand.net.run import Run

#: Threads of the network's runtime in the live path.
LIVE_RUNTIME_THREADS = 1


class HandEstimator:
    """One hand's model on its own marker channels, with its own 6-frame window, and either the refined fit
    (``estimator="refined"``: the network's pose finished by the physics, maghand.classical.refined) or the
    network alone with the per-marker field check (``"net"``)."""

    def __init__(
        self, run_dir: str | Path | Run, first_channel: int, hand: str | None, settings: EstimateSettings
    ) -> None:
        """``run_dir``'s model (a folder, or a run opened: maghand.net.run.open_run) on channels ``first_channel``..
        (as many as its markers), for ``hand`` (None: the run's), as ``settings`` say (the field check's threshold
        that of a unit with or without ``device``)."""
        from maghand.net.runtimes import open_runtime

        if settings.estimator not in ESTIMATORS:
            raise ValueError(f"unknown estimator {settings.estimator!r}; expected one of {ESTIMATORS}")
        # One inference thread: the refined fit runs beside it, and a second thread that waits for a busy core
        # costs more than it saves (LiteRT, models/general: 0.42 ms on one thread, 1.0 ms on two under load).
        self.runtime = open_runtime(run_dir, settings.runtime, settings.trust_model, threads=LIVE_RUNTIME_THREADS)
        meta = self.runtime.metadata
        self.n_markers = meta["input_shape"][1]
        self.channels = slice(first_channel, first_channel + self.n_markers)
        self.frequencies = meta["marker_frequencies_hz"]
        self.hand = hand or meta.get("hand", "right")
        self.window = FrameWindow(meta["input_shape"][0] - 1, settings.max_fill)
        self.threshold = settings.threshold()
        self.refined = refined_for(meta, self.hand, settings) if settings.estimator == "refined" else None
        self.consistency = None
        #: The tracking filter's states of the last frame (maghand.live.lag.FilterStates; None: not tracked).
        self.states: FilterStates | None = None
        #: Whether the last frame's track was lost and its settling still under way (``frame_calls``).
        self.settling = False
        if settings.estimator == "net" and settings.field_check:
            self.consistency = consistency_for(meta, self.hand, settings)

    @property
    def side(self) -> str:
        """The hand this estimator reports: the run's or the option's, or the side the refined fit chose."""
        return self.hand if self.refined is None else self.refined.current_side()

    def estimate(self, sequence: int, volts: np.ndarray) -> tuple[np.ndarray, int]:
        """The network's pose vector (32,) for the newest frame (a buffer the next call reuses), and the sequence
        gap before it."""
        self.states = None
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
        self.settling = False
        if self.refined is None:
            return pose.copy(), self.field_residual(volts, pose), None
        frame = self.refined.step(volts[self.channels], pose, device_time_s)
        self.settling = frame.settling
        if not (np.isfinite(frame.residual) and np.all(np.isfinite(frame.pose))):
            self.refined.reset()  # a degenerate fit: the network's pose now, a fresh start next frame
            return pose.copy(), None, None
        if frame.track is not None:
            self.states = (frame.track, frame.prediction)
        return frame.pose, frame.residual, frame.position_std_m

    def use_device(self, device: Any) -> None:
        """The refined fit's forward model told this unit (a DeviceProfile; None: the nominal unit): its gains,
        crosstalk and coupling on this hand's markers (DeviceProfile.of_markers), so that the fit takes frames with
        only the background removed (DeviceProfile.without_background). The track goes on (a profile refitted
        while tracking, maghand.live.autocal)."""
        if self.refined is not None:
            self.refined.use_device(None if device is None else device.of_markers(self.channels))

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

    @contextmanager
    def hand_known(self, side: str, scale: float) -> Iterator[None]:
        """Within the block, the refined fit for a hand of ``side`` and size ``scale`` known from the first frame
        (HandSelectingEstimator.decided; the estimator reset on entry and exit); afterwards the choosing one again."""
        choosing = self.refined
        if choosing is None or not hasattr(choosing, "decided"):
            raise ValueError("the hand's side and size are known already: nothing to choose")
        self.refined = choosing.decided(side, scale)
        self.reset()
        try:
            yield
        finally:
            self.refined = choosing
            self.reset()


def check_one_device(runtimes: Sequence[Any]) -> None:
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


def refined_for(meta: dict, hand: str, settings: EstimateSettings) -> Any:
    """The refined estimator of a run: one side where the run or the option names it, else both tried; the hand
    size given, or chosen over the first frames (maghand.classical.refined.HandSelectingEstimator)."""
    from maghand.classical.refined import refined_estimator

    return refined_estimator(
        forward_for(meta, "right", settings.noise_v),
        hand if hand in ("right", "left") else None,
        settings.hand_scale,
        free_gains=settings.free_gains,
        frame_calls=settings.frame_calls,
    )


def consistency_for(meta: dict, hand: str, settings: EstimateSettings) -> Any:
    """The field check of a run: the nominal forward model with the run's marker frequencies, coil layout and
    side (a both-hands run's check starts its marker fits from right-hand kinematics)."""
    from maghand.live.consistency import FieldConsistency

    return FieldConsistency(
        forward_for(meta, hand if hand in ("right", "left") else "right"),
        noise_v=settings.noise_v,
        threshold=settings.threshold(),
    )


class LiveEstimator:
    """Frames in, pose records out: validation, demodulation, then each hand's window and model.

    With one run, the model reads channels 0..M-1. With two (``runs`` maps
    hand -> run), the right hand reads channels 0..6 and the left 7..13
    (maghand.sim.twohands), and every record names its hand.
    """

    def __init__(
        self, runs: Mapping[str, str | Path | Run], settings: EstimateSettings | None = None, **options: Any
    ) -> None:
        """``runs``: hand (``right``, ``left``, ``auto``) -> run (a folder, or opened: maghand.net.run.open_run);
        ``settings`` whole (a session's), or as keywords of their names (:meth:`EstimateSettings.of`:
        ``field_check`` may be a FieldCheck)."""
        self.settings = settings if settings is not None else EstimateSettings.of(**options)
        self.hands: list[HandEstimator] = []
        #: Whether a both-hands run may take a device with twice its markers as two hands (set by the adapter
        #: when no output is shaped by the hand count yet).
        self.may_add_hand = False
        for hand in sorted(runs, key=lambda h: h != "right"):  # right first: channels 0-6
            first = self.hands[-1].channels.stop if self.hands else 0
            self.hands.append(HandEstimator(runs[hand], first, None if hand == "auto" else hand, self.settings))
        self.n_markers = self.hands[-1].channels.stop
        self.frequencies = [f for h in self.hands for f in h.frequencies]
        check_one_device([h.runtime for h in self.hands])
        self.saturation_v = self.settings.saturation_v
        self.min_signal_v = self.settings.min_signal_v
        self.counters = LiveCounters()
        self._device: Any = None
        device = self.settings.device
        if device is not None:  # a calibrated unit: the network's input corrected, the refined fit told the unit
            from maghand.forward.device import DeviceProfile
            from maghand.forward.model import reference_peak_v

            profile = DeviceProfile.load(device, n_markers=self.n_markers)
            profile.check_plausible(reference_peak_v(forward_for(self.metadata).tracker), str(device))
            self.device = profile
        self.accounting = FrameAccounting(self.counters)  # counts each frame once; the clock checks
        from maghand.live.markers import MarkerCountNotice

        self.marker_notice = MarkerCountNotice(dict(runs), self.n_markers)  # said once, with what to give

    @property
    def metadata(self) -> dict:
        return self.hands[0].runtime.metadata

    @property
    def device(self) -> Any:
        """The unit's profile (maghand.forward.device.DeviceProfile; None: nominal). The network reads frames
        corrected by it (DeviceProfile.correct); the refined fit reads them with the background removed and the
        gains kept, its forward model told the unit's gains, crosstalk and coupling (HandEstimator.use_device).
        Set while tracking by an online calibration."""
        return self._device

    @device.setter
    def device(self, profile: Any) -> None:
        self._device = profile
        for hand in self.hands:
            hand.use_device(profile)

    def filter_states(self) -> list[FilterStates | None]:
        """Each hand's tracking-filter states of the last frame estimated (None: not tracked), for the lag stage
        (maghand.live.lag.FixedLag): they travel beside the records, never in them."""
        return [hand.states for hand in self.hands]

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
        voltages (M, 32) V as measured: the device correction (the network's input), each hand's window, network and
        refined fit (the unit in its model).
        ``reproduce/estimate.py`` runs recorded frames through this, so offline and live poses are the same."""
        records, estimates = [], []
        model_input = volts if self.device is None else self.device.correct(volts)
        fit_input = volts if self.device is None else self.device.without_background(volts)
        for hand in self.hands:
            net_pose, gap = hand.estimate(sequence, model_input)
            # the signal as the model sees it: a profile whose gains shrink every frame leaves no signal
            warnings = input_warnings(model_input[hand.channels], self.min_signal_v) + output_warnings(net_pose)
            residual = position_std = None
            pose = net_pose.copy()
            if not warnings:  # no field to fit or check without a signal and a believable start
                physics = fit_input if hand.refined is not None else model_input  # the field check is nominal
                pose, residual, position_std = hand.refine(physics, net_pose, device_time_us * 1e-6)
                warnings = output_warnings(pose)
            estimates.append(pose)
            if residual is not None and residual > hand.threshold:
                warnings.append("field distortion")
            if hand.settling:
                warnings.append("settling")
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
