"""The adapter's start-up as a user sees it: everything slow happens before the port opens, nothing stale after.

A fresh clone pays for its first session twice: the run's LiteRT/ONNX files are derived from its weights
(maghand.net.derived, ~30 s) and the physics kernels of the refined fit are compiled by numba on their first
call (15-40 s on 2 cores; cached afterwards). Had either happened at the first frame, the frames the device sent
meanwhile would queue in the port's buffer: the first pose seconds late, a "device clock moved" warning (arrival
times of the queued burst against the device's), and the latency high until the backlog was worked off. So:

- :func:`warm_up` runs a few synthetic frames through every hand's network and fit before the port opens (then
  resets them: the session starts from nothing), and readies the field check's coarse search, which clean frames
  never reach;
- :func:`drop_backlog` reads what the port already holds when it opens, decodes it (so that a packet cut at the
  end is completed by the next read) and drops those frames, counted (``backlog_dropped``).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from maghand.pose import PALM_POSITION_SLICE, PALM_QUATERNION_SLICE, POSE_SIZE

log = logging.getLogger(__name__)

#: Synthetic frames of the warm-up: the network, the refined fit's first frame and its tracking path.
WARM_UP_FRAMES = 3
#: The palm of the warm-up frames above the array's centre, m (in the working volume of every run).
WARM_UP_PALM_M = (0.0, 0.0, 0.05)


def warm_up_volts(live) -> tuple[np.ndarray, list[np.ndarray]]:
    """Voltages (M, 32) V of a flat hand above the centre of the array on every hand's channels (the nominal
    forward model of each hand's run), and each hand's pose (32,)."""
    from maghand.live.nominal import forward_for

    volts, poses = [], []
    for hand in live.hands:
        pose = np.zeros(POSE_SIZE)
        pose[PALM_POSITION_SLICE], pose[PALM_QUATERNION_SLICE] = WARM_UP_PALM_M, (0.0, 0.0, 0.0, 1.0)
        side = hand.hand if hand.hand in ("right", "left") else "right"
        volts.append(forward_for(hand.runtime.metadata, side).voltages(pose)[0])
        poses.append(pose)
    return np.concatenate(volts), poses


def warm_up(live) -> float:
    """Run :data:`WARM_UP_FRAMES` synthetic frames through every hand's network, refined fit or field check
    and the whole record path, then reset every hand; the seconds it took. Counters are not touched."""
    started = time.monotonic()
    log.info("preparing the estimator (its first use compiles the physics kernels: up to a minute)")
    volts, poses = warm_up_volts(live)
    for k in range(WARM_UP_FRAMES):
        device_us = k * 10_000
        for hand, pose in zip(live.hands, poses):
            hand.estimate(k, volts)
            hand.refine(volts, pose, device_us * 1e-6)  # from the true pose: the fit runs whatever the network says
        live.estimate_frame(WARM_UP_FRAMES + k, device_us, volts, time.monotonic())
    for hand in live.hands:
        if hand.consistency is not None:  # the field check's coarse search: clean frames never reach it
            hand.consistency.prepare()
        hand.reset()
    seconds = time.monotonic() - started
    log.info(f"estimator ready in {seconds:.1f} s")
    return seconds


def drop_backlog(link, decoder) -> int:
    """Frames the port holds when it has just opened (sent while nothing read them: stale), read without
    waiting, decoded by ``decoder`` (so that the packet arriving at that moment is completed by the next read)
    and dropped; how many. The decoder's counters keep only their bytes: a fault in stale bytes is not the
    session's. (A packet cut by the open itself, pyserial flushing a serial port's input as it opens it, can
    still read as one COBS or CRC error: as on any port opened while the device streams.)"""
    port = link.port
    timeout, port.timeout = port.timeout, 0
    counted = dict(vars(decoder.counters))
    dropped = 0
    try:
        chunk = port.read(1 << 16)
        while chunk:
            dropped += len(decoder.feed(chunk))
            chunk = port.read(1 << 16)
        return dropped
    finally:
        port.timeout = timeout
        for name, value in counted.items():
            if name != "bytes_in":
                setattr(decoder.counters, name, value)
