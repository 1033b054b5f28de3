"""The emulator's device clock: each frame stamped at its scheduled acquisition, not when its bytes leave.

A device samples on its own clock; a player that falls behind under load and catches up must not bunch the
stamps (the LSL rate and the device-clock timeline read them). Checked by decoding exactly the bytes written.
"""

from __future__ import annotations

import time

import numpy as np

from maghand.io import protocol
from maghand.live.emulator import MAX_BLOCKED_S, Faults, play

RATE_HZ = 200.0
FRAMES = 12


class SlowPort:
    """A port whose write of frame ``slow_at`` blocks ``block_s`` (a reader that is late), recording the bytes."""

    def __init__(self, slow_at: int, block_s: float) -> None:
        self.slow_at, self.block_s, self.writes, self.data = slow_at, block_s, 0, b""

    def write(self, data: bytes) -> None:
        if self.writes == self.slow_at:
            time.sleep(self.block_s)
        self.writes += 1
        self.data += data


def stamps_of(port: SlowPort) -> np.ndarray:
    frames = protocol.CobsFrameDecoder().feed(port.data)
    assert [f.sequence for f in frames] == list(range(FRAMES))
    return np.array([f.device_time_us for f in frames], dtype=np.int64)


def run(port: SlowPort, start: float) -> np.ndarray:
    volts = np.full((FRAMES, 7, 32), 1e-3)
    frequencies = [float(k) for k in range(1, 8)]
    played = play(port, volts, frequencies, RATE_HZ, protocol.FRAME_DEMODULATED, Faults(), start=start)
    assert played == FRAMES
    return stamps_of(port)


def test_stamps_stay_on_schedule_when_the_player_falls_behind():
    # frame 2's write blocks for 8 periods: the next frames go out in a burst, their stamps still a period apart
    start = time.monotonic()
    stamps = run(SlowPort(slow_at=2, block_s=8 / RATE_HZ), start)
    expected = np.round((start + np.arange(FRAMES) / RATE_HZ) * 1e6)
    assert np.array_equal(stamps, expected.astype(np.int64))
    assert np.all(np.diff(stamps) == np.diff(expected))


def test_a_reader_absent_past_the_limit_moves_the_schedule_on():
    # the other side: a write blocked longer than MAX_BLOCKED_S re-bases the schedule, so the stamps jump by the
    # time nobody read (a device streaming into an unread cable does not send a burst afterwards)
    start = time.monotonic()
    stamps = run(SlowPort(slow_at=3, block_s=MAX_BLOCKED_S + 0.2), start)
    steps = np.diff(stamps) / 1e6
    assert np.allclose(np.delete(steps, 3), 1 / RATE_HZ, atol=2e-6)
    assert steps[3] > MAX_BLOCKED_S
