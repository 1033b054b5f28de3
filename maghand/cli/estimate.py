"""Hand poses for a recording, offline, by the live adapter's own code: the network, then the refined fit.

    maghand estimate --recording IN.h5 --out OUT.h5                      # models/general, refined
    maghand estimate --recording IN.h5 --out OUT.h5 --estimator net --model models/paper
    maghand estimate --recording IN.h5 --out OUT.h5 --device device.json --free-gains --lag 3

Every frame goes through maghand.live.estimate.LiveEstimator.estimate_frame, as a frame from the serial port
would (device correction, 6-frame window with the recorded sequence numbers, network, refined fit), so the
poses equal what the adapter emitted for the same frames (with ``--as-live``; by default, in hindsight, a hand
whose side or size is not given is chosen over the recording's first frames first, every frame estimated as that
hand, forward and then backward in time, and each frame's better-explained pose kept: maghand.live.hindsight; the
adapter chooses while it estimates and sees no frame after a pose). Writes a recording in the documented format
(docs/recording-format.md) whose ``pose`` is the estimate (NaN where it is not valid) and ``valid`` the
estimate's validity; ``extras/estimate`` holds every frame's estimate, ``extras/residual`` the fit's reduced
chi-square, ``extras/position_std_m`` the palm position's standard deviation (m), and ``extras/input_pose`` /
``extras/input_valid`` the input's own pose and flags; the voltages, ``pose_true`` and the attributes are kept.
``--lag N`` smooths the trajectory as the adapter's ``--lag N`` does (maghand.live.lag): the same poses (the
refined estimator's tracking filter: its fixed-lag Rauch-Tung-Striebel smoother; the network alone:
Savitzky-Golay).
The output is written under a temporary name and renamed into place; the input is never written over.
Where the input has ground truth (``pose_true``, or a valid ``pose``), the estimate's median errors are logged
(``maghand score OUT.h5`` gives the table, per-finger errors and a CDF figure).

Many recordings (files or folders of them) go with ``--out-dir``, each output named as its input, on ``--workers``
processes (default: every core) or a Dask cluster (``--dask``, ``--scheduler``); a recording longer than
``--chunk-frames`` is split into chunks, each estimated from ``--warmup-frames`` earlier (maghand.live.chunked:
what differs from one sequential pass, and the seams' measured difference kept in the output's attributes).
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import logging
import os
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from maghand import logs
from maghand.cli.options import non_negative_int, positive_int
from maghand.config import command_parser
from maghand.metrics import summary_report
from maghand.errors import MaghandError
from maghand.io.outputs import check_outputs
from maghand.io.recording import HISTORY, Recording, load
from maghand.live.settings import FieldCheck
from maghand.cli.live import estimator_options, model_options
from maghand.live import chunked
from maghand.live.estimate_output import truth_view, write_estimate
from maghand.live.offline import apply_lag

log = logging.getLogger("maghand.estimate")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument(
        "--recording",
        type=Path,
        nargs="+",
        required=True,
        help="input recording(s) (.h5), or folders of them (every *.h5 inside)",
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", type=Path, help="output recording (.h5) of one input; never the input")
    where.add_argument("--out-dir", type=Path, help="folder of the outputs, each named as its input")
    model_options(parser, two_hands=False)  # the adapter's own declarations: one default each
    estimator_options(parser)
    parser.add_argument(
        "--as-live",
        action="store_true",
        help="refined: the adapter's poses exactly (one pass forward, a hand whose side or size is not given chosen "
        "while it estimates); by default the hand is chosen over the first frames first and the recording estimated "
        "forward and backward as that hand, each frame's better-explained pose kept",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs (never an input)")
    scale = parser.add_argument_group("many and long recordings (maghand.live.chunked)")
    scale.add_argument(
        "--workers",
        type=positive_int,
        default=os.cpu_count() or 1,
        help="worker processes, each with its model (default: the CPU count; 1: in this process)",
    )
    scale.add_argument(
        "--chunk-frames",
        type=positive_int,
        default=chunked.CHUNK_FRAMES,
        help="frames of a chunk of a long recording (default %(default)s; a recording no longer is one pass)",
    )
    scale.add_argument(
        "--warmup-frames",
        type=non_negative_int,
        default=chunked.WARMUP_FRAMES,
        help="frames estimated and dropped before each chunk but the first (default %(default)s)",
    )
    scale.add_argument("--dask", action="store_true", help="run on a local Dask cluster of --workers processes")
    scale.add_argument("--scheduler", help="run on the Dask cluster of this scheduler (e.g. tcp://host:8786)")
    logs.add_arguments(parser)
    return parser


def inputs_of(paths: list[Path]) -> list[Path]:
    """The recordings named: files as given, folders' *.h5 files sorted by name."""
    found: list[Path] = []
    for path in paths:
        found.extend(sorted(path.glob("*.h5")) if path.is_dir() else [path])
    return found


#: A worker's numerical libraries on one thread each (the runtime's own is maghand.live.estimate's one thread):
#: the workers share the cores. Set in this process's environment while the workers start, which they inherit.
ONE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "TF_NUM_INTRAOP_THREADS", "TF_NUM_INTEROP_THREADS")}


@contextmanager
def environment(values: dict[str, str]):
    """``os.environ`` with ``values`` for the block, as it was after."""
    before = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


class Inline:
    """The futures API's ``submit`` run at once in this process (``--workers 1``)."""

    def submit(self, fn, *args) -> Future:
        future: Future = Future()
        future.set_result(fn(*args))
        return future


#: How long a --scheduler address has to answer as a Dask scheduler, s.
SCHEDULER_TIMEOUT_S = 10.0


def check_scheduler(address: str, timeout_s: float = SCHEDULER_TIMEOUT_S) -> None:
    """Refuse an address that is not a Dask scheduler answering within ``timeout_s`` (s): distributed's Client
    waits forever on a server that accepts the connection and never speaks Dask (a web server, a closed tunnel).
    Asked through distributed's own RPC (its ``identity`` call), with asyncio's deadline around it."""
    import asyncio

    from distributed.core import rpc

    async def identity() -> dict:
        remote = rpc(address, timeout=timeout_s)
        try:
            return await asyncio.wait_for(remote.identity(), timeout_s)
        finally:
            await remote.close_rpc()

    try:
        answer = asyncio.run(identity())
    except (ValueError, TypeError) as err:  # distributed's parsing of the address
        raise MaghandError(f"--scheduler {address}: not a scheduler address ({err})") from None
    except (OSError, asyncio.TimeoutError) as err:
        detail = f" ({err})" if str(err) else ""
        raise MaghandError(
            f"--scheduler {address}: no Dask scheduler answered within {timeout_s:g} s{detail}"
        ) from None
    if not isinstance(answer, dict) or answer.get("type") != "Scheduler":
        raise MaghandError(f"--scheduler {address}: the server there is not a Dask scheduler")


@contextmanager
def executor(args: argparse.Namespace, tasks: int):
    """What runs the ``tasks`` chunks: a Dask cluster where asked, else a pool of spawned processes (no more than
    there are chunks), or this process where one would do."""
    if args.dask or args.scheduler:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise MaghandError("--dask/--scheduler need Dask: python -m pip install 'dask[distributed]'") from None
        if args.scheduler:
            check_scheduler(args.scheduler)
            with Client(args.scheduler) as client:
                yield client
        else:
            with environment(ONE_THREAD), LocalCluster(n_workers=args.workers, threads_per_worker=1) as cluster:
                with Client(cluster) as client:
                    yield client
    elif min(args.workers, tasks) == 1:
        yield Inline()
    else:
        with environment(ONE_THREAD), ProcessPoolExecutor(min(args.workers, tasks), get_context("spawn")) as pool:
            yield pool


@error_boundary("maghand estimate")
def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None)
    if args.model is None:
        from maghand.net.run import default_run

        args.model = default_run("general")
    inputs = inputs_of(args.recording)
    if not inputs:
        parser.error(f"--recording {' '.join(map(str, args.recording))}: no .h5 recording there")
    if args.out is not None and len(inputs) > 1:
        parser.error(f"--out names one output for {len(inputs)} recordings: give --out-dir")
    if args.out is None and len({i.name for i in inputs}) < len(inputs):
        clash = sorted(str(i) for i in inputs if sum(j.name == i.name for j in inputs) > 1)
        parser.error(f"--out-dir: recordings of one name would be one output: {', '.join(clash)}; rename one")
    outputs = (
        {f"--out-dir {i.name}": args.out_dir / i.name for i in inputs} if args.out is None else {"--out": args.out}
    )
    outputs = check_outputs(outputs, (*inputs, args.device, args.model / "metadata.json"), args.overwrite)
    jobs = list(zip(inputs, outputs.values()))

    def spec(hand: str) -> chunked.EstimatorSpec:
        return chunked.EstimatorSpec(
            args.model.resolve(),
            hand,
            args.trust_model,
            None if args.device is None else args.device.resolve(),
            args.runtime,
            args.estimator,
            args.free_gains,
            args.hand_scale,
            FieldCheck(args.field_check, args.noise_v, args.residual_threshold),
        )

    from maghand.io.recording import check_compatible
    from maghand.net.run import open_run

    meta = open_run(args.model).metadata
    frames = {}
    for path, _ in jobs:  # each input read whole once by the safe loader, before any work; the chunks by slicing
        rec = load(path)
        # a recording of another device (frequencies, coil pitch, markers) is not estimated (docs/model-contract.md)
        check_compatible(rec, meta, path)
        frames[path] = (rec.n_frames, rec.n_markers, _side_of(args.hand, rec), rec.attrs.get("hand", "right"))
        del rec
    tasks = sum(len(chunked.plan_chunks(n, args.chunk_frames, args.warmup_frames)) for n, *_ in frames.values())
    start = time.perf_counter()
    with executor(args, tasks) as runner:
        n_markers, args.runtime = runner.submit(chunked.check_run, spec(args.hand or "auto")).result()
        for path, (n, markers, *_) in frames.items():
            if markers != n_markers:
                print(
                    f"error: {path}: {markers} marker channels, the run {args.model} reads {n_markers}", file=sys.stderr
                )
                return 2
        pending = []
        for path, out_path in jobs:
            n, _, hand, _ = frames[path]
            job = chunked.ChunkedJob(
                runner.submit,
                spec(hand),
                path.resolve(),
                n,
                args.chunk_frames,
                args.warmup_frames,
                args.lag > 0,
                args.lag,
                not args.as_live,
            )
            pending.append((path, out_path, job))
        for *_, job in pending:  # every recording's first chunk and start-up choice submitted: the others
            job.launch()
        total = 0
        for path, out_path, job in pending:
            out = apply_lag(job.assemble(), args.lag)
            write(out, args, path, out_path, frames[path][3])
            total += len(out["valid"])
            log_score(truth_view(path), out, out_path)
            del out
    seconds = time.perf_counter() - start
    log.info(f"{len(jobs)} recordings, {total} frames in {seconds:.1f} s ({total / max(seconds, 1e-9):.0f} frames/s)")
    return 0


def _side_of(hand: str | None, rec: Recording) -> str:
    """The side to estimate: the option's, else the one the adapter recorded (if it made the recording)."""
    side = hand or rec.attrs.get("live_hand") or rec.attrs.get("hand")
    return side if side in ("right", "left") else "auto"


def write(out: dict, args: argparse.Namespace, source: Path, path: Path, hand: str) -> None:
    """The output recording (maghand.live.estimate_output), its attributes telling how it was made."""
    attrs = {
        "hand": out["hand"] or hand,
        "estimator": args.estimator,
        "estimated_from": str(source),
        "model": str(args.model),
        "lag_frames": int(args.lag),
        "hindsight": not args.as_live,
        "chunks": int(out["chunks"]),
    }
    if out["chunks"] > 1:  # the measured difference from one pass on the seams (maghand.live.chunked)
        attrs["chunk_seam_position_m"], attrs["chunk_seam_angle_deg"] = out["seam_position_m"], out["seam_angle_deg"]
    if args.device:
        attrs["device_profile"] = str(args.device)
    write_estimate(source, path, out, attrs)
    n = len(out["valid"])
    seams = f", {out['chunks']} chunks (seams within {out['seam_position_m']:.2g} m, {out['seam_angle_deg']:.2g} deg)"
    log.info(f"{n} frames, {int(out['valid'].sum())} valid{seams if out['chunks'] > 1 else ''}; wrote {path}")


def log_score(rec: Any, out: dict, path: Path) -> None:
    """The estimate's median errors where the input has ground truth (maghand score tells more); a long
    recording's per-frame errors computed SLICE_FRAMES frames at a time (their temporaries bounded), the frames
    those of maghand.live.scoring.score: a valid truth and a valid estimate."""
    from maghand.live.estimate_output import SLICE_FRAMES
    from maghand.live.scoring import ScoreError, medians_line, score, truth_of
    from maghand.metrics import per_frame_errors

    try:
        truth, truth_valid, kind = truth_of(rec)
        if len(truth) <= SLICE_FRAMES:
            report = score(out["pose"], out["valid"], truth, truth_valid)[0]
        else:
            frames = np.flatnonzero(truth_valid & out["valid"] & np.isfinite(out["pose"]).all(axis=1))
            if frames.size == 0:
                return
            parts = [
                per_frame_errors(out["pose"][f], truth[f])
                for f in np.array_split(frames, -(-frames.size // SLICE_FRAMES))
            ]
            errors = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
            report = summary_report(errors, frames >= HISTORY)
            report["frames"] = {"scored": int(frames.size)}
    except ScoreError:  # no truth, or no frame with a valid estimate: nothing to score
        return
    log.info(f"against the {kind} truth, {medians_line(report)} (maghand score {path} for more)")


if __name__ == "__main__":
    sys.exit(main())
