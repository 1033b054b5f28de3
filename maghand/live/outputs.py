"""The outputs stage of the frame path: where a session's poses and frames go.

Each pose record as a JSON line (stdout or ``--out``, written as NAME.partial-PID.jsonl and renamed into place
at the end) and a UDP datagram (:class:`PoseSinks`); each frame's records with its voltages to the Lab Streaming
Layer outlet and the browser view (:class:`FrameOutputs`); what arrives, with each frame's estimates, to a
recording (:func:`open_recorder`). :class:`SessionOutputs` holds them all for a session (maghand.live.session):
opened in an order that leaves no file behind when one cannot be opened, closed each even where another fails.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from maghand.io.outputs import GrowingFile
from maghand.live.estimate import LiveEstimator
from maghand.live.settings import AdapterSettings

if TYPE_CHECKING:
    from maghand.io.streaming import StreamingRecordingWriter

log = logging.getLogger(__name__)


class PoseSinks:
    """Where poses go: JSON lines to a stream, and UDP datagrams to a (localhost) port."""

    def __init__(self, stream: IO[str] | None, udp: tuple[str, int] | None = None) -> None:
        self.stream = stream
        # the socket and its destination together: one exists only with the other
        self._datagrams = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM), udp) if udp else None
        from maghand.live.summary import PoseTally

        self.tally = PoseTally()  # what went out, for the summary at exit

    def emit(self, record: dict) -> None:
        self.tally.add(record)
        line = json.dumps(record, separators=(",", ":"), allow_nan=False)  # strict JSON: never NaN or Infinity
        if self.stream is not None:
            self.stream.write(line + "\n")
            self.stream.flush()
        if self._datagrams is not None:
            sock, address = self._datagrams
            sock.sendto(line.encode(), address)

    def close(self) -> None:
        if self._datagrams is not None:
            self._datagrams[0].close()


def open_recorder(path: Path, settings: AdapterSettings, live: LiveEstimator) -> StreamingRecordingWriter:
    """The recording of what arrives (``--record PATH``): voltages as measured, and each frame's estimates."""
    from maghand.io.streaming import StreamingRecordingWriter

    attrs = {
        "marker_frequencies_hz": list(live.frequencies),
        "source": "maghand.live.adapter",  # as recordings have always named it (the module before the split)
        **recorded_sides(live, settled=False),  # the side the fit chose is written at the end
        "coil_pitch_m": live.metadata["coil_layout"]["pitch_m"],
        "coil_radius_m": live.metadata["coil_layout"]["radius_m"],
        "port": settings.port,
    }
    if settings.device:
        attrs["device_profile"] = str(settings.device)  # the voltages are recorded as measured, uncorrected
    return StreamingRecordingWriter(
        path,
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


class FrameOutputs:
    """The outputs that take a frame's records with its voltages: the Lab Streaming Layer outlet (``--lsl``)
    and the browser view (``--web``). Each is opened only when asked for, so that neither library is imported
    otherwise."""

    def __init__(self, outputs: list[Any]) -> None:
        self.outputs = outputs

    @classmethod
    def open(cls, settings: AdapterSettings, live: LiveEstimator) -> FrameOutputs:
        outputs: list[Any] = []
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


class SessionOutputs:
    """Every output of one session, as its settings ask: the frame outputs (opened first: an outlet or port that
    cannot be opened leaves no file), the JSON lines file or stdout, the UDP datagrams and the recording.
    ``on_pose(record)`` is called for each pose emitted while the session runs (the matplotlib view)."""

    def __init__(
        self, settings: AdapterSettings, live: LiveEstimator, on_pose: Callable[[dict], None] | None = None
    ) -> None:
        from maghand.io.streaming import StrictlyIncreasing

        self.frames = FrameOutputs.open(settings, live)
        self.out_file = GrowingFile(settings.out) if settings.out else None  # NAME.partial-PID.jsonl until the end
        self.stream: IO[str] = open(self.out_file.partial, "w") if self.out_file else sys.stdout
        self.sinks = PoseSinks(self.stream, (settings.udp_host, settings.udp) if settings.udp else None)
        self.recorder = open_recorder(settings.record, settings, live) if settings.record else None
        self.on_pose = on_pose
        self.increasing = StrictlyIncreasing()  # arrival times within a burst may repeat

    def emit(
        self, records: list[dict], volts: np.ndarray | None, arrival_s: float, device_time_us: int | None = None
    ) -> None:
        """One frame's records (after the lag) to every output, with the newest frame's voltages (M, 32) V, its
        device time (µs) and arrival (time.monotonic, s); None for the lagged tail emitted at the end (which
        ``on_pose`` does not see)."""
        for record in records:
            self.sinks.emit(record)
            if self.on_pose is not None and volts is not None:
                self.on_pose(record)
        self.frames.emit(records, volts, arrival_s, device_time_us)

    def record(
        self,
        session_s: float,
        volts: np.ndarray,
        estimate: np.ndarray,
        records: list[dict],
        device_time_us: int,
        sequence: int,
    ) -> None:
        """A frame that arrived ``session_s`` s into the session, as measured (voltages (M, 32) V), with its
        estimates (hands x 32, before any lag) and their validity, to the recording (if any)."""
        if self.recorder is None:
            return
        self.recorder.append(
            time=self.increasing(session_s),
            voltages=volts,
            pose=np.full(32, np.nan),
            valid=False,
            estimate=estimate,
            estimate_valid=[float(r["valid"]) for r in records],
            device_time_s=device_time_us * 1e-6,
            sequence=sequence,
        )
        self.recorder.flush_if_due()  # a long chunk of frames is flushed as it goes, not only after it

    def flush_if_due(self) -> None:
        """Flush the recording if its interval has passed (also while no frames arrive: a kill after an idle
        spell loses nothing)."""
        if self.recorder is not None:
            self.recorder.flush_if_due()

    def flush(self) -> None:
        """Everything that arrived on disk (before an indefinite wait for a vanished device)."""
        if self.recorder is not None:
            self.recorder.flush()

    def produced(self) -> bool:
        """Whether the recording holds frames not yet written out (a session that made no pose still keeps them)."""
        return self.recorder is not None and bool(self.recorder.frames_pending)

    def finish(self, live: LiveEstimator, tail: list[list[dict]], keep: bool = True) -> None:
        """Emit the lagged ``tail``, close the recording and the outputs, rename them into place (``keep``) or
        remove them (a session that produced nothing), log the summary (maghand.live.summary) and the counters
        (JSON)."""
        try:
            for emitted in tail:  # the last frames of a lagged stream
                self.emit(emitted, None, time.monotonic())
        finally:
            with contextlib.ExitStack() as closing:  # each output closed even where another fails (a full disk)
                if self.out_file is not None:
                    closing.callback(self.out_file.finish if keep else self.out_file.discard)
                    closing.callback(self.stream.close)
                closing.callback(self.frames.close)
                closing.callback(self.sinks.close)
                if self.recorder is not None:  # first: the callbacks run last-in, first-out
                    closing.callback(self.recorder.close, keep=keep, attrs=recorded_sides(live))
            live.accounting.summarize()
            from maghand.live.summary import live_counts

            counters = live.counters.as_dict()
            files = [f.path for f in (self.out_file, self.recorder) if f is not None and keep]
            for line in self.sinks.tally.lines(counters["frames_in"], live_counts(counters), files):
                log.info(line)
            log.info(f"counters {json.dumps(counters)}")
