"""The recorder's second PC: receives IM3D + OptiTrack, reads Leap Motion, aligns and writes the session.

    maghand record client --server 192.168.1.10:9876 --token-file token.txt --leap ultraleap --out s.h5

Clock offset: every 0.25 s the client pings the server with its own time
t0; the server answers with its time ts; the answer arrives at t1. The
offset ``ts - (t0 + t1) / 2`` of the exchange with the smallest round trip
among the last 32 is used (error at most half that round trip). Leap frames
are stamped with the Leap's own clock, mapped onto this host's clock
(running minimum of arrival minus device time, the first 0.15 s in
hindsight) and then onto the server's.

Alignment: each IM3D frame time (server clock) takes the OptiTrack palm and
the Leap fingers interpolated between the samples that bracket it
(maghand.record.align), if both are valid and at most ``--optitrack-gap`` /
``--leap-gap`` apart; otherwise the frame is invalid for that source. A
frame is aligned once both sources have a sample after it, or, for a
source gone quiet, ``--stale`` seconds after it (then it is invalid).

Writing: maghand.io.streaming.StreamingRecordingWriter (HDF5 SWMR, flushed every
0.5 s), so after a SIGKILL of either process the file is readable and holds
every frame received more than a second earlier.
"""

from __future__ import annotations

import json
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from maghand.cli import boundary
from maghand.errors import EXIT_USER_ERROR
from maghand.io.outputs import OutputWriteError
from maghand.io.streaming import StrictlyIncreasing
from maghand.record import wire
from maghand.record.align import merge_pose
from maghand.io.clock import HostClock, RoundTripOffset, StreamClock
from maghand.forward.hand import HandModel

if TYPE_CHECKING:
    from maghand.io.streaming import StreamingRecordingWriter
    from maghand.record.leap import LeapFrame
    from maghand.record.lsl_source import LslSource

log = logging.getLogger(__name__)

#: Per-frame extras of a recorded session (name: width, 0 for a scalar).
EXTRAS = {
    "sequence": 0,
    "device_time_s": 0,
    "server_time_s": 0,
    "optitrack_valid": 0,
    "leap_valid": 0,
    "optitrack_gap_s": 0,
    "leap_gap_s": 0,
}


class GapCounter:
    """Samples lost on a link, from gaps in the sender's frame numbers (reordering is not expected)."""

    def __init__(self, modulo: int = 2**32) -> None:
        self.modulo, self.lost = modulo, 0
        self.last: int | None = None

    def __call__(self, number: int) -> None:
        if self.last is not None:
            self.lost += (number - self.last - 1) % self.modulo
        self.last = number


class SampleBuffer:
    """Recent samples of one source: times (s, strictly increasing), values (S, D), valid (S,);
    appended by one thread, read by another."""

    def __init__(self, width: int):
        self.width = width
        self._times: list[float] = []
        self._values: list[np.ndarray] = []
        self._valid: list[bool] = []
        self._lock = threading.Lock()
        self.received = 0
        self.invalid = 0
        self.frame_gaps = GapCounter()

    def append(self, t: float, values, valid: bool, number: int | None = None) -> None:
        """One sample at time ``t`` (s); ``number``, the sender's frame number, counts lost samples."""
        if number is not None:
            self.frame_gaps(number)
        with self._lock:
            self._times.append(t)
            self._values.append(np.asarray(values, dtype=float))
            self._valid.append(bool(valid))
            self.received += 1
            self.invalid += not valid

    def snapshot(self, shift_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with self._lock:
            times = np.asarray(self._times) + shift_s
            values = np.asarray(self._values).reshape(len(self._times), self.width)
            return times, values, np.asarray(self._valid, dtype=bool)

    def latest(self) -> float:
        with self._lock:
            return self._times[-1] if self._times else -np.inf

    def trim_before(self, t: float) -> None:
        """Forget samples older than the last one before ``t`` (it is still needed as a bracket)."""
        with self._lock:
            k = max(int(np.searchsorted(self._times, t)) - 1, 0)
            del self._times[:k], self._values[:k], self._valid[:k]


class ClockUncertainty:
    """The largest and the last estimated uncertainty (s) of each clock mapping of a session: each stream's
    device clock onto its host (maghand.io.clock.DeviceClock.uncertainty_s) and the server's clock onto
    this host's (half the fastest round trip); written to the recording's ``clock_uncertainty_s`` attribute."""

    def __init__(self):
        self._values: dict[str, dict] = {}

    def add(self, stream: str, value) -> None:
        if value is None or not np.isfinite(value):
            return
        entry = self._values.setdefault(stream, {"max": 0.0, "last": 0.0})
        entry["max"], entry["last"] = max(entry["max"], float(value)), float(value)

    def as_dict(self) -> dict:
        return {stream: dict(entry) for stream, entry in self._values.items()}


@dataclass
class ClientState:
    frames: list = field(default_factory=list)  # (server time, sequence, device time, voltages), arrival order
    frames_lock: threading.Lock = field(default_factory=threading.Lock)
    received_frames: int = 0
    im3d_gaps: GapCounter = field(default_factory=GapCounter)
    malformed: int = 0
    ended: bool = False
    end_reason: str = ""


@dataclass(frozen=True)
class ClientSettings:
    """Where the record client connects, what it reads beside the stream and where it writes
    (``maghand record client``'s options).

    Attributes:
        out: the recording to write (.h5).
        server: ``HOST:PORT`` of the record server.
        leap: ``ultraleap`` (the Python bindings) or ``emulated:UDP_PORT``.
        lsl: also record this Lab Streaming Layer stream (its name), aligned to the frames (None: none).
        hand: ``right`` or ``left``.
        optitrack_gap: widest OptiTrack bracket interpolated across, s.
        leap_gap: widest Leap bracket interpolated across, s.
        lsl_gap: widest bracket of the LSL stream interpolated across, s.
        stale: a source silent this long is missing, s.
        token: the server's shared secret.
        token_file: where the token was read from.
        status: a status line every this many seconds (0: off).
        duration: stop after this many seconds (None: until the server ends).
        clock_offset: added to this host's clock, s (testing two PCs on one).
    """

    # a field list, one field an option (token to clock_offset as the server's: each command's own options)
    out: str
    server: str = "127.0.0.1:9876"
    leap: str = "ultraleap"
    lsl: str | None = None
    hand: str = "right"
    optitrack_gap: float = 0.030
    leap_gap: float = 0.030
    lsl_gap: float = 0.100
    stale: float = 0.25
    token: str | None = None
    token_file: str | None = None
    status: float = 1.0
    duration: float | None = None
    clock_offset: float = 0.0


class RecordClient:
    def __init__(self, settings: ClientSettings) -> None:
        self.settings = settings
        self.clock = HostClock(settings.clock_offset)
        self.hand = HandModel(settings.hand)
        self.offset = RoundTripOffset()
        self.state = ClientState()
        self.optitrack = SampleBuffer(7)
        self.leap = SampleBuffer(25)  # times on this host's clock; shifted to the server's when aligned
        self.leap_clock: StreamClock[LeapFrame] = StreamClock()
        self.session_times = StrictlyIncreasing()
        self.stop = threading.Event()
        self.thread_failures = 0  # loops that failed (each one error line): the session ends, exit 2
        self.writer: StreamingRecordingWriter | None = None  # opened by run()
        self.first_time: float | None = None
        self.written = 0
        self.valid_written = 0
        # Recent frame-to-nearest-sample distances, s.
        self.alignment_gaps: dict[str, list[float]] = {"optitrack": [], "leap": []}
        self.clock_uncertainty = ClockUncertainty()
        self.lsl: LslSource | None = None  # when --lsl names a stream; main sets lsl_buffer with it
        self.lsl_buffer: SampleBuffer | None = None

    def _lsl_stream(self) -> tuple[LslSource, SampleBuffer] | None:
        """The LSL source and the buffer of its samples when --lsl names a stream, else None."""
        if self.lsl is None:
            return None
        if self.lsl_buffer is None:
            raise RuntimeError("the record client's LSL source has no sample buffer (set lsl_buffer with lsl)")
        return self.lsl, self.lsl_buffer

    # -- network ------------------------------------------------------------------------------------------------
    def connect(self) -> dict:
        host, _, port = self.settings.server.rpartition(":")
        sock = socket.create_connection((host or "127.0.0.1", int(port)), timeout=10.0)
        sock.settimeout(None)
        self.conn = wire.Connection(sock)
        self.conn.send({"type": "hello", "version": wire.VERSION, "token": self.settings.token})
        reply = self.conn.receive()
        if reply is None or reply.get("type") == "refused":
            reason = "connection closed" if reply is None else reply.get("reason", "?")
            raise PermissionError(f"the record server refused the connection: {reason}")
        if reply.get("type") != "welcome":
            raise wire.WireError(f"expected 'welcome' from the server, got {reply.get('type')!r}")
        return reply["session"]

    def receive_loop(self, n_markers: int) -> None:
        try:
            while not self.stop.is_set():
                message = self.conn.receive()
                if message is None:
                    self.state.end_reason = "server closed the connection"
                    break
                if message["type"] == "end":
                    self.state.end_reason = "server finished"
                    break
                try:
                    self.take(message, n_markers)
                except (KeyError, TypeError, ValueError, wire.WireError) as err:
                    self.state.malformed += 1  # one bad message is skipped; the stream goes on
                    if self.state.malformed <= 3:
                        log.warning(f"malformed {message.get('type')!r} message ({err!r})")
        except (OSError, wire.WireError) as err:
            self.state.end_reason = f"connection lost ({err})"
        self.state.ended = True

    def take(self, message: dict, n_markers: int) -> None:
        """File one message of the server's stream."""
        kind = message["type"]
        if kind in ("im3d", "optitrack"):
            self.clock_uncertainty.add(kind, message.get("tu"))
        if kind == "im3d":
            volts = wire.unpack_voltages(message["v"], n_markers)
            with self.state.frames_lock:
                self.state.frames.append((float(message["t"]), int(message["seq"]), float(message["device_t"]), volts))
                self.state.received_frames += 1
            self.state.im3d_gaps(int(message["seq"]))
        elif kind == "optitrack":
            self.optitrack.append(
                float(message["t"]),
                list(message["p"]) + list(message["q"]),
                bool(message["valid"]),
                int(message["frame"]),
            )
        elif kind == "pong":
            self.offset.add(float(message["t0"]), float(message["ts"]), self.clock.now())

    def ping_loop(self) -> None:
        k = 0
        while not self.stop.is_set() and not self.state.ended:
            try:
                self.conn.send({"type": "ping", "t0": self.clock.now()})
            except OSError:
                return
            k += 1
            self.stop.wait(0.02 if k < 20 else 0.25)  # a quick first estimate, then a steady trickle

    def leap_loop(self, source) -> None:
        while not self.stop.is_set():
            for frame in source.read(0.05):
                self.clock_uncertainty.add("leap", self.leap_clock.mapper.uncertainty_s)
                for local, ready in self.leap_clock.push(frame.device_time_s, frame.arrival_s, frame):
                    values = ready.finger_angles_deg if ready.tracked else np.full(25, np.nan)
                    self.leap.append(local, values, ready.tracked, ready.frame_id)

    def lsl_loop(self, source: LslSource, buffer: SampleBuffer) -> None:
        while not self.stop.is_set():
            for t, values, valid in source.read(self.clock.now):
                buffer.append(t, values, valid)

    # -- alignment and writing ------------------------------------------------------------------------------------
    def ready_frames(self, final: bool) -> list:
        """IM3D frames every source has moved past (or that have gone stale); all of them when ``final``."""
        if not self.offset.ready:
            return []
        now = self.clock.now() + self.offset.offset_s
        horizon = self.horizon()
        with self.state.frames_lock:
            frames = self.state.frames
            k = 0
            while k < len(frames) and (final or frames[k][0] < horizon or frames[k][0] < now - self.settings.stale):
                k += 1
            ready, self.state.frames = frames[:k], frames[k:]
        return ready

    def horizon(self) -> float:
        """The server time (s) every source has sent a sample past: frames before it are bracketed on all sides."""
        horizon = min(self.optitrack.latest(), self.leap.latest() + self.offset.offset_s)
        if self.lsl_buffer is not None:
            horizon = min(horizon, self.lsl_buffer.latest() + self.offset.offset_s)
        return horizon

    def sources_received(self) -> tuple[int, ...]:
        """Samples received so far from each source beside the stream."""
        buffers = (self.optitrack, self.leap, *([self.lsl_buffer] if self.lsl_buffer is not None else []))
        return tuple(buffer.received for buffer in buffers)

    def drain_sources(self, limit_s: float = 2.0) -> str:
        """After the stream has ended: wait for the sources' last samples until every source has passed the last
        frame, or none has sent a sample for ``stale`` seconds, or ``limit_s`` has passed. A sender that a busy
        machine starved lags the stream by hundreds of ms; a fixed wait cut its samples of the last frames off (a
        recording then held them invalid though every sample was sent). Returns why it stopped: ``passed``,
        ``quiet`` or ``limit`` (``no clock`` before the server's clock is known)."""
        if not self.offset.ready:
            return "no clock"
        start = quiet_since = time.monotonic()
        received = self.sources_received()
        while time.monotonic() - start < limit_s:
            with self.state.frames_lock:
                last = self.state.frames[-1][0] if self.state.frames else None
            if last is None or self.horizon() > last:
                return "passed"
            now_received = self.sources_received()
            if now_received != received:
                received, quiet_since = now_received, time.monotonic()
            elif time.monotonic() - quiet_since > self.settings.stale:
                return "quiet"
            time.sleep(0.02)
        return "limit"

    def write(self, frames: list) -> None:
        if not frames:
            return
        writer = self.writer
        if writer is None:
            raise RuntimeError("the record client writes frames only once run() has opened the recording")
        times = np.array([f[0] for f in frames])
        pose, valid, opti, leap = merge_pose(
            times,
            self.optitrack.snapshot(),
            self.leap.snapshot(self.offset.offset_s),
            self.settings.optitrack_gap,
            self.settings.leap_gap,
        )
        if self.first_time is None:
            self.first_time = times[0]
        side: dict[str, np.ndarray] = {}
        lsl = self._lsl_stream()
        if lsl is not None:  # the LSL stream's samples on the server's clock, interpolated at each frame
            from maghand.record.align import Columns, align

            _, lsl_buffer = lsl
            lsl_times, lsl_values, lsl_valid = lsl_buffer.snapshot(self.offset.offset_s)
            aligned = align(
                times,
                lsl_times,
                lsl_values,
                lsl_valid,
                Columns(linear=tuple(range(lsl_buffer.width))),
                self.settings.lsl_gap,
            )
            side = {"lsl": aligned.values, "lsl_valid": aligned.valid.astype(float), "lsl_gap_s": aligned.gap_s}
        for k, (t, seq, device_t, volts) in enumerate(frames):
            writer.append(
                time=self.session_times(t - self.first_time),
                voltages=volts,
                pose=pose[k],
                valid=bool(valid[k]),
                sequence=seq,
                device_time_s=device_t,
                server_time_s=t,
                optitrack_valid=float(opti.valid[k]),
                leap_valid=float(leap.valid[k]),
                optitrack_gap_s=opti.gap_s[k],
                leap_gap_s=leap.gap_s[k],
                **{name: column[k] for name, column in side.items()},
            )
        self.written += len(frames)
        self.valid_written += int(valid.sum())
        for name, a in (("optitrack", opti), ("leap", leap)):
            recent = self.alignment_gaps[name] + a.gap_s[np.isfinite(a.gap_s)].tolist()
            self.alignment_gaps[name] = recent[-500:]
        keep_from = times[-1] - 1.0
        self.optitrack.trim_before(keep_from)
        self.leap.trim_before(keep_from - self.offset.offset_s)
        if lsl is not None:
            lsl[1].trim_before(keep_from - self.offset.offset_s)

    def status(self, rates) -> str:
        def median_ms(values):
            return f"{1e3 * np.median(values):.1f}" if values else "-"

        offset = (
            f"{self.offset.offset_s:+.4f} s +- {1e3 * self.offset.uncertainty_s:.2f} ms" if self.offset.ready else "?"
        )
        return (
            f"im3d {rates['im3d']:5.1f}/s received {self.state.received_frames} lost {self.state.im3d_gaps.lost} | "
            f"optitrack {rates['optitrack']:5.1f}/s lost {self.optitrack.frame_gaps.lost} invalid {self.optitrack.invalid} | "
            f"leap {rates['leap']:5.1f}/s lost {self.leap.frame_gaps.lost} no-hand {self.leap.invalid} | "
            f"align {median_ms(self.alignment_gaps['optitrack'])}/{median_ms(self.alignment_gaps['leap'])} ms | offset {offset} | "
            f"written {self.written}"
        )

    def run(self, leap_source) -> int:
        """Record the session (exit 0; 2 when a loop failed or the server is unreachable; 3 when refused); the Leap
        source is closed however it ends."""
        try:
            return self._record(leap_source)
        finally:
            leap_source.close()

    def _record(self, leap_source) -> int:
        from maghand.io.streaming import StreamingRecordingWriter

        try:
            session = self.connect()
        except PermissionError as err:
            log.error(f"{err}")
            return 3
        except OSError as err:  # refused, unreachable, timed out: a message, not a traceback
            log.error(f"cannot reach the record server at {self.settings.server}: {err.strerror or err}")
            return 2
        freqs = session["marker_frequencies_hz"]
        attrs: dict[str, Any] = {
            "marker_frequencies_hz": freqs,
            "coil_pitch_m": session["coil_pitch_m"],
            "coil_radius_m": session["coil_radius_m"],
            "source": "maghand.record",
            "hand": self.settings.hand,
            "recorder": {
                "server": session,
                "leap": self.settings.leap,
                "optitrack_gap_s": self.settings.optitrack_gap,
                "leap_gap_s": self.settings.leap_gap,
            },
        }
        extras = dict(EXTRAS)
        lsl = self._lsl_stream()
        if lsl is not None:
            attrs["recorder"]["lsl"] = lsl[0].description
            attrs["recorder"]["lsl_gap_s"] = self.settings.lsl_gap
            extras.update({"lsl": lsl[1].width, "lsl_valid": 0, "lsl_gap_s": 0})
        self.writer = writer = StreamingRecordingWriter(self.settings.out, len(freqs), attrs, extra=extras)
        loops: list[tuple[Callable[..., None], tuple]] = [
            (self.receive_loop, (len(freqs),)),
            (self.ping_loop, ()),
            (self.leap_loop, (leap_source,)),
        ]
        if lsl is not None:
            loops.append((self.lsl_loop, lsl))
        threads = [  # a loop that fails is one counted line and ends the session (exit 2), the frames kept
            threading.Thread(target=boundary.guarded(loop, log, self.thread_failed), args=args, daemon=True)
            for loop, args in loops
        ]
        for t in threads:
            t.start()
        log.info(f"recording to {self.settings.out}")
        started = time.monotonic()
        deadline = time.monotonic() + self.settings.duration if self.settings.duration else None
        counts = {"im3d": 0, "optitrack": 0, "leap": 0}
        last_status = time.monotonic()
        try:
            while not self.stop.is_set() and not self.state.ended:
                self.write(self.ready_frames(final=False))
                writer.flush_if_due()
                if self.settings.status and time.monotonic() - last_status >= self.settings.status:
                    now = time.monotonic()
                    totals = {
                        "im3d": self.state.received_frames,
                        "optitrack": self.optitrack.received,
                        "leap": self.leap.received,
                    }
                    rates = {k: (totals[k] - counts[k]) / (now - last_status) for k in totals}
                    counts, last_status = totals, now
                    log.info(self.status(rates))
                if deadline is not None and time.monotonic() > deadline:
                    break
                time.sleep(0.02)
            if self.state.ended:
                self.drain_sources()
            self.stop.set()
            self.write(self.ready_frames(final=True))
            self.clock_uncertainty.add("host_offset", self.offset.uncertainty_s if self.offset.ready else None)
            writer.close(attrs={"clock_uncertainty_s": self.clock_uncertainty.as_dict()})
        except OSError as err:  # a full disk or a lost folder: the frames flushed so far are kept, renamed into place
            self.stop.set()
            try:
                writer.close()
            except OSError:
                pass
            raise OutputWriteError(
                f"{self.settings.out}: recording stopped after {self.written} frames: {err.strerror or err}",
                err.errno,
            ) from err
        summary = {
            "frames": self.written,
            "valid": self.valid_written,
            "end": self.state.end_reason or "stopped",
            "clock_offset_s": self.offset.offset_s if self.offset.ready else None,
            "im3d_lost": self.state.im3d_gaps.lost,
            "malformed_messages": self.state.malformed,
            "optitrack_samples": self.optitrack.received,
            "optitrack_lost": self.optitrack.frame_gaps.lost,
            "optitrack_invalid": self.optitrack.invalid,
            "leap_samples": self.leap.received,
            "leap_lost": self.leap.frame_gaps.lost,
            "leap_no_hand": self.leap.invalid,
        }
        for line in summary_lines(summary, time.monotonic() - started, self.settings.out):
            log.info(line)
        log.info(f"done {json.dumps(summary)}")
        return EXIT_USER_ERROR if self.thread_failures else 0

    def thread_failed(self) -> None:
        """Count a failed source or sender thread and end the session."""
        self.thread_failures += 1
        self.stop.set()


def summary_lines(summary: dict, seconds: float, out) -> list[str]:
    """The client's session in words (``summary``: the ``done`` record; ``seconds``: how long it recorded)."""
    from maghand.live.summary import percent

    frames = summary["frames"]
    return [
        f"{frames} frames in {seconds:.1f} s ({frames / max(seconds, 1e-9):.1f} frames/s), "
        f"{percent(summary['valid'], frames)} with ground truth; ended: {summary['end']}",
        f"im3d lost {summary['im3d_lost']}, malformed messages {summary['malformed_messages']}; optitrack "
        f"{summary['optitrack_samples']} samples, lost {summary['optitrack_lost']}, invalid "
        f"{summary['optitrack_invalid']}; leap {summary['leap_samples']} samples, lost {summary['leap_lost']}, "
        f"no hand {summary['leap_no_hand']}",
        f"wrote {out}",
    ]


def main(settings: ClientSettings) -> int:
    import os
    from dataclasses import replace

    from maghand.record.leap import open_leap
    from maghand.record.server import resolve_token

    token, generated = resolve_token(settings.token, settings.token_file, os.environ)
    if generated:
        print("record client: no token given (--token, --token-file or $MAGHAND_RECORD_TOKEN)", file=sys.stderr)
        return 2
    client = RecordClient(replace(settings, token=token))
    if settings.lsl:
        from maghand.record.lsl_source import LslSource

        client.lsl = lsl = LslSource(settings.lsl)  # a stream not found: LslSourceError, the command's one error line
        client.lsl_buffer = SampleBuffer(lsl.width)
    leap_source = open_leap(settings.leap, client.hand, clock=client.clock.now)
    signal.signal(signal.SIGTERM, lambda *_: client.stop.set())
    signal.signal(signal.SIGINT, lambda *_: client.stop.set())
    return client.run(leap_source)
