"""Offline estimates of many and long recordings on every core (or a Dask cluster): recordings split into chunks.

The refined estimator carries state from frame to frame: the network's 6-frame window (recording.HISTORY + 1),
the previous two fitted poses (the warm start and the prediction), a frame counter (the network's start is tried
every ``network_every``-th frame), the lost-track streak and the time of the last settling, the coil gains (with
``--free-gains``), and, where the hand's side or size is not given, the choice made over the first frames. A chunk
therefore starts ``warmup`` frames early: those frames are estimated and dropped. The side and size chosen at the
start of the recording (by :func:`decide_hand`, on its first frames) and the frame counter's phase are carried to
every later chunk, as a sequential pass would carry them. Measured (free sessions, models/general, LiteRT): 2000
frames in two chunks with 600 frames of warm-up gave the sequential pass's poses bit for bit; 400 frames in two, 150
of warm-up, within 2e-11 m and 1e-6 degrees (float rounding of equally converged fits); 240 frames in two, 100 of
warm-up, finger angles up to 60 degrees apart over the whole second chunk, both tracks at the noise floor (the
finger angles are nearly unobservable: two basins fit equally well, and the track keeps the one it is in). Equality
is therefore not guaranteed: each chunk is estimated ``seam`` frames past its end and the largest difference from
the next chunk on those frames, where the previous chunk continues the sequential pass, is reported
(``chunk_seam_*`` attributes of the output). A recording no longer than one chunk is estimated in one pass: its
poses are those of the sequential pass. A sequence gap longer than the window bridges restarts the sequential
pass's choices; a chunk carries the start's instead. With ``--lag N`` each chunk applies the fixed lag itself
(maghand.live.lag, with the tracking filter's states, which never leave the worker), over at least N frames
before and after its own. In hindsight (``maghand estimate``'s default, :class:`ChunkedJob`) the choice is made
first and every chunk estimated for that hand from its warm-up, then backward from ``warmup`` frames past its end
(maghand.live.hindsight): measured, two chunks of 100 frames with 60 of warm-up each way within 1.8e-6 m and
0.018 degrees of the single pass.

Work is submitted through anything with the futures API's ``submit`` (a concurrent.futures executor or a
dask.distributed Client); each worker process builds its estimator (loads the model) once.
"""

from __future__ import annotations

import copy
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from maghand.live import hindsight as hindsight_pass
from maghand.live.estimate import LiveEstimator
from maghand.live.lag import FixedLag
from maghand.live.settings import FieldCheck
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE

#: Frames estimated before a chunk's first and dropped (10 s at 120 Hz; see the module's docstring).
WARMUP_FRAMES = 1_200
#: Frames of a chunk (5 minutes at 120 Hz): a recording no longer is one sequential pass.
CHUNK_FRAMES = 36_000
#: Frames past a chunk's end estimated to measure the seam with the next chunk.
SEAM_FRAMES = 24
#: Most frames the side and size choice and the size's refinement may take (~2 s of device time at any rate, then
#: maghand.classical.handsize.REFINE_FRAMES).
DECIDE_FRAMES = 4_000


@dataclass(frozen=True)
class EstimatorSpec:
    """What a worker needs to build the LiveEstimator of ``maghand estimate`` (picklable: sent to workers)."""

    model: Path
    side: str = "auto"
    trust_model: bool = False
    device: Path | None = None
    runtime: str = "auto"
    estimator: str = "refined"
    free_gains: bool = False
    hand_scale: float | None = None
    field_check: FieldCheck = field(default_factory=FieldCheck)

    def build(self, side: str | None = None, hand_scale: float | None = None) -> LiveEstimator:
        return LiveEstimator(
            {side or self.side: self.model},
            trust_model=self.trust_model,
            device=self.device,
            runtime=self.runtime,
            estimator=self.estimator,
            free_gains=self.free_gains,
            hand_scale=self.hand_scale if hand_scale is None else hand_scale,
            field_check=self.field_check,
        )


@dataclass(frozen=True)
class Carried:
    """The choices of a recording's start carried to its later chunks: the side, the size (relative to the
    default hand, as settled after its refinement: maghand.classical.handsize.REFINE_FRAMES), the refined
    estimator's frame counter minus the frame index (its phase), and the frame from which the size is final."""

    side: str
    hand_scale: float
    counter_offset: int
    settled_at: int = 0


#: Per worker (a process, or a thread of a threaded Dask worker: an estimator serves one frame at a time):
#: (spec, side, scale) -> (estimator, pristine copies of its trackers).
_BUILT = threading.local()


def _worker_estimator(spec: EstimatorSpec, carried: Carried | None) -> LiveEstimator:
    """The worker's estimator for ``spec`` (the model loaded once per process), every tracker as new."""
    key = (spec, None if carried is None else (carried.side, carried.hand_scale))
    if not hasattr(_BUILT, "cache"):
        _BUILT.cache = {}
    built = _BUILT.cache
    if key not in built:
        live = spec.build(*((carried.side, carried.hand_scale) if carried else (None, None)))
        built[key] = (live, [(copy.deepcopy(h.refined), copy.deepcopy(h.consistency)) for h in live.hands])
    live, pristine = built[key]
    for hand, (refined, consistency) in zip(live.hands, pristine):
        hand.refined, hand.consistency = copy.deepcopy(refined), copy.deepcopy(consistency)
        hand.window.reset()
    return live


def forget_built() -> None:
    """Forget the estimators this worker built: the next chunk builds its own again (they hold the model and
    profile files as they were when read)."""
    _BUILT.cache = {}


def check_run(spec: EstimatorSpec) -> tuple[int, str]:
    """The marker channels the run of ``spec`` reads and the runtime it runs in (``auto`` resolved: the fastest
    here, by timing; every chunk then runs in that one, so that all give the same poses), its model, device
    profile and options checked by building its estimator; raises what LiveEstimator raises on a bad one."""
    live = _worker_estimator(spec, None)
    name = live.hands[0].runtime.name
    _BUILT.cache[(replace(spec, runtime=name), None)] = _BUILT.cache[(spec, None)]  # this worker's chunks use it
    return live.n_markers, name


def read_frames(path: Path, start: int, stop: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sequence numbers, device times (us) and voltages (N, M, 32) V of frames [start, stop) of a recording that
    maghand.io.recording.load accepted, read by slicing (a chunk's frames only in memory)."""
    from maghand.io.hdf5 import open_contained
    from maghand.io.recording import RecordingError

    with open_contained(path, RecordingError, "recording file", swmr=True) as (f, _):  # no link followed
        volts = f["voltages"][start:stop]
        extras = f["extras"] if "extras" in f else {}
        sequence = extras["sequence"][start:stop] if "sequence" in extras else np.arange(start, stop)
        times = extras["device_time_s"][start:stop] if "device_time_s" in extras else f["time"][start:stop]
    return np.asarray(sequence, np.int64), np.round(np.asarray(times) * 1e6).astype(np.int64), volts


def run_frames(
    live: LiveEstimator,
    sequence: Any,
    device_us: Any,
    volts: Any,
    keep_from: int = 0,
    records: bool = True,
    lag: int = 0,
) -> dict:
    """Frames through the live estimator in order (one hand); the estimates of frames ``keep_from``... : poses
    (N, 32), validity, residuals, position deviations (m), each frame's record (with ``records``: the fixed lag
    needs them) and the last record's side. With ``lag`` the records are the fixed lag's (maghand.live.lag.FixedLag,
    given each frame's tracking-filter states: they stay in this process), ``lag_frames`` in each; the frames
    before ``keep_from`` are its context."""
    n = len(volts) - keep_from
    out: dict[str, Any] = {
        "pose": np.full((n, 32), np.nan),
        "valid": np.zeros(n, bool),
        "residual": np.full(n, np.nan),
        "position_std_m": np.full(n, np.nan),
        "records": [],
        "hand": None,
    }
    from maghand.logs import progress

    lagger = FixedLag(lag) if records and lag > 0 else None
    lagged: list[dict] = []
    for k in progress(range(len(volts)), "estimating"):
        frame_records, estimate, _ = live.estimate_frame(
            int(sequence[k]), int(device_us[k]), np.asarray(volts[k], dtype=float), time.monotonic()
        )
        if lagger is not None:
            lagged.extend(frame[0] for frame in lagger.push(frame_records[:1], live.filter_states()[:1]))
        if k < keep_from:
            continue
        record, i = frame_records[0], k - keep_from
        out["pose"][i] = estimate[:32]
        out["valid"][i] = record["valid"]
        out["residual"][i] = np.nan if record["residual"] is None else record["residual"]
        out["position_std_m"][i] = np.nan if record["position_std_m"] is None else record["position_std_m"]
        if records:
            out["records"].append(record)
        out["hand"] = record["hand"]
    if lagger is not None:
        lagged.extend(frame[0] for frame in lagger.flush())
        out["records"] = lagged[keep_from:]
    return out


def choose_hand(live: LiveEstimator, sequence: Any, device_us: Any, volts: Any, *, final: bool) -> Carried | None:
    """The side and size the refined estimator of ``live`` (its first hand, reset first and after) chooses over
    these frames of a recording's start, and its frame counter's phase once chosen; None where nothing is chosen
    (both given, the network alone) or nothing could be. The size is final once refined (REFINE_FRAMES after the
    choice); with ``final`` a choice the frames end before then is taken as it stands (a short recording), its
    ``settled_at`` the frames' count."""
    hand = live.hands[0]
    refined = hand.refined
    if refined is None or not hasattr(refined, "hypotheses"):
        return None
    hand.reset()
    try:
        for k in range(len(volts)):
            live.estimate_frame(int(sequence[k]), int(device_us[k]), np.asarray(volts[k], float), time.monotonic())
            if refined.size_settled and refined.hypotheses:  # the size refined after the choice, then final
                (estimator,) = refined.hypotheses.values()
                return Carried(refined.side, float(refined.scale), estimator.frame_count - (k + 1), k + 1)
        if final and refined.side is not None and refined.scale is not None:
            return Carried(refined.side, float(refined.scale), 0, len(volts))
        return None
    finally:
        hand.reset()


def decide_hand(spec: EstimatorSpec, path: Path, n_frames: int, final: bool = False) -> Carried | None:
    """:func:`choose_hand` over a recording's first frames (at most DECIDE_FRAMES)."""
    live = _worker_estimator(spec, None)
    return choose_hand(live, *read_frames(path, 0, min(n_frames, DECIDE_FRAMES)), final=final)


def estimate_span(
    spec: EstimatorSpec,
    path: Path,
    first: int,
    start: int,
    stop: int,
    carried: Carried | None,
    records: bool = True,
    lag: int = 0,
    hindsight: bool = False,
    backward_stop: int | None = None,
    n_frames: int | None = None,
) -> dict[str, Any]:
    """Estimates of frames [start, stop) of a recording, the frames from ``first`` estimated before and dropped;
    from the recording's start as the sequential pass, else with the start's choices ``carried`` (with
    ``hindsight``, from the start too: the side and size known from the first frame); ``records`` and ``lag`` as
    :func:`run_frames`. With ``hindsight`` and the refined estimator, the frames are estimated backward too, from
    ``backward_stop`` (the frames after ``stop`` its warm-up) of the recording's ``n_frames`` (both needed then:
    :class:`ChunkedJob` gives them), and each frame's better-explained pose kept (maghand.live.hindsight)."""
    known = first > 0 or (hindsight and carried is not None)
    live = _worker_estimator(spec, carried if known else None)
    refined = live.hands[0].refined
    if known and refined is not None and not hasattr(refined, "hypotheses"):  # one side and size: its counter
        refined.frame_count = first + (carried.counter_offset if carried is not None else 0)  # as the sequential pass's
    if not (hindsight and refined is not None):
        return run_frames(live, *read_frames(path, first, stop), keep_from=start - first, records=records, lag=lag)
    if backward_stop is None or n_frames is None or backward_stop < stop:
        raise ValueError("a span estimated in hindsight needs the recording's n_frames and a backward_stop >= stop")
    sequence, device_us, volts = read_frames(path, first, backward_stop)  # once for both passes, [first, backward_stop)
    ahead = slice(stop - first)  # [first, stop)
    forward = run_frames(
        live, sequence[ahead], device_us[ahead], volts[ahead], keep_from=start - first, records=records, lag=lag
    )
    live = _worker_estimator(spec, carried)  # every tracker as new
    refined = live.hands[0].refined
    if refined is not None and not hasattr(refined, "hypotheses"):  # the counter as from the recording's end
        refined.frame_count = n_frames - backward_stop
    behind = slice(start - first, None)  # [start, backward_stop)
    frames = hindsight_pass.reversed_frames(sequence[behind], device_us[behind], volts[behind])
    passed = run_frames(live, *frames, keep_from=backward_stop - stop, records=records, lag=lag)
    return hindsight_pass.merge(forward, hindsight_pass.in_time_order(passed))


@dataclass(frozen=True)
class Chunk:
    """Frames [start, stop) of a recording, estimated from ``first`` (the warm-up), kept up to ``stop`` and
    estimated up to ``end`` (the seam with the next chunk)."""

    first: int
    start: int
    stop: int
    end: int


def plan_chunks(n: int, chunk_frames: int = CHUNK_FRAMES, warmup: int = WARMUP_FRAMES, seam: int = SEAM_FRAMES):
    """The chunks of a recording of ``n`` frames: one where it is no longer than ``chunk_frames``."""
    if n <= chunk_frames:
        return [Chunk(0, 0, n, n)]
    starts = list(range(0, n, chunk_frames))
    return [Chunk(max(s - warmup, 0), s, min(s + chunk_frames, n), min(s + chunk_frames + seam, n)) for s in starts]


class ChunkedJob:
    """A recording's chunks on ``submit`` (``submit(fn, *args)`` -> a future: a concurrent.futures executor's or
    a dask.distributed Client's), ``records`` and ``lag`` as :func:`run_frames` (each chunk estimated at least
    ``lag`` frames before and past it). Made, it submits the first chunk (the sequential pass's start, which needs no
    choice) and, where there are more, the start's side and size choice (:func:`decide_hand`) beside it;
    :meth:`launch` submits the other chunks once the choice is made; :meth:`assemble` gives the estimates of
    :func:`run_frames` for every frame, in order, and the seams' differences. Many jobs made before any is
    launched choose in parallel.

    With ``hindsight`` the choice is made first (on the recording's first frames, a short recording's as it
    stands at its end) and every chunk, the first too, is estimated for that side and size from its first frame,
    then backward from ``warmup`` frames past its end (the recording's end for the last), each frame's
    better-explained pose kept (maghand.live.hindsight): not the adapter's poses, whose first seconds are
    estimated while it still chooses and which see no frame after a pose (docs/live-output.md)."""

    def __init__(
        self,
        submit,
        spec: EstimatorSpec,
        path: Path,
        n: int,
        chunk_frames: int = CHUNK_FRAMES,
        warmup: int = WARMUP_FRAMES,
        records: bool = True,
        lag: int = 0,
        hindsight: bool = False,
    ):
        self.submit, self.spec, self.path, self.records, self.lag = submit, spec, path, records, lag
        self.hindsight, self.n, self.warmup = hindsight, n, max(warmup, lag)
        # the lag's frames before and after a chunk estimated with it
        self.chunks = plan_chunks(n, chunk_frames, max(warmup, lag), max(SEAM_FRAMES, lag))
        if hindsight:  # the choice first, every chunk after it
            self.futures: list = []
            self.choice = submit(decide_hand, spec, path, n, True)
            return
        first = self.chunks[0]
        args = (spec, path, first.first, first.start, first.end, None, records, lag, False)
        self.futures = [submit(estimate_span, *args)]
        self.choice = submit(decide_hand, spec, path, n) if len(self.chunks) > 1 else None

    def launch(self) -> None:
        carried = None if self.choice is None else self.choice.result()
        for c in self.chunks[len(self.futures) :]:
            # a warm-up that would start while the size was still being refined starts at the session's start
            # instead (chunks far shorter than CHUNK_FRAMES): its frames would not see the single pass's sizes
            late = not self.hindsight and carried is not None and c.first < carried.settled_at
            first = 0 if late else c.first
            backward_stop = min(c.end + self.warmup, self.n)  # the backward pass's warm-up: the frames after
            args = (self.spec, self.path, first, c.start, c.end, carried, self.records, self.lag, self.hindsight)
            self.futures.append(self.submit(estimate_span, *args, backward_stop, self.n))

    def assemble(self) -> dict[str, Any]:
        self.launch()
        chunks, parts = self.chunks, [f.result() for f in self.futures]
        seams_m, seams_deg = [0.0], [0.0]
        for chunk, part, after in zip(chunks, parts, parts[1:]):
            extra = chunk.end - chunk.stop
            d = np.abs(part["pose"][-extra:] - after["pose"][:extra]) if extra else np.zeros((0, 32))
            seams_m.append(float(np.nanmax(d[:, PALM_POSITION_SLICE], initial=0.0)))
            seams_deg.append(float(np.nanmax(d[:, FINGER_SLICE], initial=0.0)))
        kept = [c.stop - c.start for c in chunks]
        out: dict[str, Any] = {
            key: np.concatenate([p[key][:k] for p, k in zip(parts, kept)])
            for key in ("pose", "valid", "residual", "position_std_m")
        }
        out["records"] = [r for p, k in zip(parts, kept) for r in p["records"][:k]]
        out["hand"] = parts[-1]["hand"]
        out["chunks"], out["seam_position_m"], out["seam_angle_deg"] = len(chunks), max(seams_m), max(seams_deg)
        return out
