"""One live session (``maghand live``): the frame path's stages wired together and run until it ends.

    read -> decode (maghand.live.source) -> window -> estimate (maghand.live.estimate) -> lag (maghand.live.lag)
         -> outputs (maghand.live.outputs), and calibration while tracking (maghand.live.autocal)

:func:`run` takes the one :class:`~maghand.live.settings.AdapterSettings` the command built and hands it whole
to each stage. Everything slow happens before the port opens (maghand.live.startup). It never stops on bad
bytes: corrupt frames are counted and skipped, lost frames counted from sequence gaps, non-finite or saturated
frames rejected with a warning, and a vanished device is reopened when it comes back. Counters go to stderr on
exit (and every ``status`` seconds). docs/live-output.md.
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from maghand.live.estimate import LiveEstimator
from maghand.live.lag import FixedLag
from maghand.live.nominal import forward_for
from maghand.live.outputs import SessionOutputs
from maghand.live.settings import AdapterSettings
from maghand.live.source import FrameSource

log = logging.getLogger(__name__)


def open_calibration(path: Path, settings: AdapterSettings, live: LiveEstimator) -> Any:
    """The online calibration of ``--calibrate-out PATH`` (one hand, refined), starting from ``--device`` if given."""
    from maghand.live.autocal import OnlineCalibration

    hand = live.hands[0]  # a both-hands run's side is known after its first frames: read when a fit starts
    return OnlineCalibration(
        path,
        lambda: forward_for(live.metadata, hand.side, settings.noise_v),
        settings.unit or settings.port,
        start=live.device,
        interval_s=settings.calibrate_every,
        adapt=settings.adapt,
        time_constant_s=settings.adapt_time_constant,
    )


class Session:
    """The stages of one session, built from ``settings`` in the order that fails before anything is written:
    the estimator (its runs and profile checked, warmed up), the outputs, the calibration, then the port."""

    def __init__(
        self,
        settings: AdapterSettings,
        on_pose: Callable[[dict], None] | None = None,
        stop_event: threading.Event | None = None,
    ) -> None:
        from maghand.live.startup import warm_up

        self.settings = settings
        self.live = LiveEstimator(settings.runs(), settings)
        warm_up(self.live)  # before the port opens: a first frame that compiles the physics would queue the rest
        # a both-hands run on a two-hands device serves each hand, unless an output is already shaped for one hand
        self.live.may_add_hand = not settings.shapes_outputs()
        self.lagger = FixedLag(settings.lag)
        self.outputs = SessionOutputs(settings, self.live, on_pose)
        out = settings.calibrate_out
        self.calibration = open_calibration(out, settings, self.live) if out is not None else None
        self.stop_event = stop_event
        self.stopping = False
        self.source = FrameSource(settings, self.live.counters)
        self.deadline = time.monotonic() + settings.duration if settings.duration else None
        self.last_status = time.monotonic()  # when the status line was last logged

    def stop(self, *_: object) -> None:
        """End the session after the frame in hand (SIGINT, SIGTERM)."""
        self.stopping = True

    def done(self) -> bool:
        """Whether the session is over: stopped, past its duration or its count of poses."""
        settings = self.settings
        return (
            self.stopping
            or (self.stop_event is not None and self.stop_event.is_set())
            or (self.deadline is not None and time.monotonic() > self.deadline)
            or (settings.max_poses is not None and self.live.counters.poses_out >= settings.max_poses)
        )

    def run(self) -> int:
        """Serve until done, then close everything: what was recorded is flushed, closed and renamed into place
        whatever ends the session; one that failed before any frame (a wrong port) leaves its files as they were."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.stop)
            signal.signal(signal.SIGTERM, self.stop)
        code = 1
        try:
            code = self.serve()
            return code
        finally:
            self.source.close()
            keep = code == 0 or self.live.counters.poses_out > 0 or self.outputs.produced()
            self.outputs.finish(self.live, self.lagger.flush(), keep=keep)
            if self.calibration is not None:
                self.calibration.close()

    def vanished(self) -> None:
        """The device is gone: everything that arrived on disk, and every hand's window and tracking restarted."""
        self.outputs.flush()
        for hand in self.live.hands:
            hand.reset()

    def serve(self) -> int:
        """Read, estimate and emit until done; the exit code (2: the port could not be opened, a user error)."""
        live, outputs = self.live, self.outputs
        session_start = self.last_status = time.monotonic()
        code = self.source.open(self.done)
        if code is not None:
            return code
        for frames, arrival in self.source.frames(self.done, self.vanished, outputs.flush_if_due):
            for frame in frames:
                result = live.process(frame, arrival)
                if result is None:
                    continue
                records, volts, estimate = result
                for k, emitted in enumerate(
                    self.lagger.push(records, live.filter_states())
                ):  # whole frames, oldest first
                    outputs.emit(emitted, volts, arrival, frame.device_time_us if k == 0 else None)
                if self.calibration is not None:  # the frame as measured and its emitted pose teach the profile
                    device_s = frame.device_time_us * 1e-6
                    self.calibration.offer(volts, estimate[:32], records[0]["residual"], records[0]["valid"], device_s)
                    correction = self.calibration.poll(device_s)
                    if correction is not None:
                        live.device = correction
                outputs.record(arrival - session_start, volts, estimate, records, frame.device_time_us, frame.sequence)
            self.log_status()
        return 0

    def log_status(self) -> None:
        """The counters as a status line (or JSON) every ``status`` seconds."""
        if self.settings.status and time.monotonic() - self.last_status > self.settings.status:
            from maghand.live.summary import status_line

            counters = self.live.counters.as_dict()
            log.info(json.dumps(counters) if self.settings.status_format == "json" else status_line(counters))
            self.last_status = time.monotonic()


def run(
    settings: AdapterSettings,
    on_pose: Callable[[dict], None] | None = None,
    stop_event: threading.Event | None = None,
) -> int:
    """A live session as ``settings`` say; its exit code. ``on_pose(record)`` is called for each pose (the viewer
    uses it); ``stop_event`` (a threading.Event) stops the session from another thread."""
    return Session(settings, on_pose, stop_event).run()
