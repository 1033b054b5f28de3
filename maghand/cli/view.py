"""Replay a recording in the browser view, with a time slider: the hand, the coil intensities, valid and warnings.

    maghand view poses.h5                          # open http://127.0.0.1:8765/ in a browser
    maghand view live.h5 --source estimate --port 9000
    maghand view session.h5 --speed 0.25           # a quarter of real time

The page is the live view's (maghand.live.webview; ``maghand live --web PORT`` shows a tracker live in it). It
plays the recording at its own frame rate (the device's clock where it has it) times ``--speed``, looping; the
slider seeks, the button pauses.
Served on localhost only unless ``--host`` says otherwise. Stop with Ctrl-C.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from maghand import logs
from maghand.cli.options import add_hand_choice, add_pose_source, host, port, positive_float
from maghand.config import command_parser
from maghand.pose import FINGER_SLICE, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = command_parser(__doc__, prog)
    parser.add_argument("recording", type=Path, help="the recording (.h5, docs/recording-format.md)")
    parser.add_argument("--port", type=port, default=8765, help="TCP port of the page (default 8765; 0: any free)")
    parser.add_argument("--host", type=host, default="127.0.0.1", help="interface to serve on (default localhost only)")
    add_pose_source(parser)
    add_hand_choice(parser, "show")
    parser.add_argument("--speed", type=positive_float, default=1.0, help="playback speed relative to real time")
    parser.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    logs.add_arguments(parser)
    return parser


class Replay:
    """A recording's frames as the page's messages, with the page's play/pause and seek."""

    def __init__(self, rec, poses, valid, speed: float, name: str = "recording", hand: str | None = None):
        from maghand.io.timeline import timeline

        self.rec, self.poses, self.valid = rec, poses, valid
        self.hand = hand or rec.attrs.get("hand", "right")  # the side shown (of a two-hand recording, the one chosen)
        frames = timeline(rec, name)  # the device's clock where the recording has it
        self.rate_hz = frames.rate_hz * speed
        #: Seconds from each frame to the next at this speed (the last to the first: one period).
        self.waits_s = np.r_[np.diff(frames.times_s), frames.period_s] / speed
        self.index = 0
        self.playing = True
        self.lock = threading.Lock()

    def control(self, message: dict) -> None:
        """A page's message: ``{"seek": frame}`` or ``{"play": bool}``."""
        with self.lock:
            if "seek" in message:
                self.index = int(min(max(int(message["seek"]), 0), self.rec.n_frames - 1))
            if "play" in message:
                self.playing = bool(message["play"])

    def record(self, k: int) -> dict:
        pose = self.poses[k]
        good = bool(self.valid[k])
        return {
            "seq": int(self.rec.extras.get("sequence", range(self.rec.n_frames))[k]),
            "device_time_us": int(round(float(self.rec.extras.get("device_time_s", self.rec.time)[k]) * 1e6)),
            "hand": self.hand,
            "valid": good,
            "warnings": [] if good else ["not valid"],
            "residual": _finite_or_none(self.rec.extras.get("residual"), k),
            "latency_ms": None,
            "palm_position": pose[PALM_POSITION_SLICE].tolist() if good else None,
            "palm_quaternion": pose[PALM_QUATERNION_SLICE].tolist() if good else None,
            "finger_angles": pose[FINGER_SLICE].tolist() if good else None,
        }


def _finite_or_none(column, k: int):
    import math

    if column is None:
        return None
    value = float(column[k])
    return value if math.isfinite(value) else None


@error_boundary("maghand view")
def main(argv=None, prog: str | None = None) -> int:
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, "view")
    from maghand.exports import poses_of
    from maghand.io.recording import hand_index, load
    from maghand.live.webview import Kinematics, ViewServer, frame_message

    rec = load(args.recording)
    poses, valid, _ = poses_of(rec, args.source, str(args.recording), verb="show", hand=args.hand)
    replay = Replay(rec, poses, valid, args.speed, str(args.recording), args.hand)
    server = ViewServer(args.port, args.host, "replay", on_message=replay.control)
    server.info.update({"name": args.recording.name, "frames": rec.n_frames, "rate_hz": replay.rate_hz})
    print(f"view: {server.url}  ({rec.n_frames} frames at {replay.rate_hz:.1f} frames/s)", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    kinematics = Kinematics()
    per_hand = rec.n_markers // max(len(rec.attrs.get("hands") or ()), 1)
    first = per_hand * hand_index(rec, args.hand, str(args.recording))
    channels = slice(first, first + per_hand)  # the shown hand's marker channels
    deadline = time.monotonic() + args.duration if args.duration else None
    shown = None
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            with replay.lock:
                k = replay.index
                if replay.playing:
                    replay.index = (replay.index + 1) % rec.n_frames
            if k != shown:
                message = frame_message(replay.record(k), rec.voltages[k], channels, kinematics)
                server.publish({**message, "index": k})
                shown = k
            stop.wait(replay.waits_s[k])
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
