"""The 6-frame window of the live adapter: how it fills at start and after a gap."""

from __future__ import annotations

from collections import deque

import numpy as np

SEQUENCE_MODULUS = 2**32


class FrameWindow:
    """Keeps frames t-5 ... t for the model, oldest first.

    At the start (and after a reset) the window is filled by repeating the
    first frame, as the training data pads the start of a session (the
    ``edge`` padding). After a gap of up to ``max_fill`` lost frames the
    missing frames are filled by holding the last received frame (a
    zero-order hold); after a longer gap the history no longer describes the
    motion and the window restarts as at the start.
    """

    def __init__(self, history: int = 5, max_fill: int = 5):
        self.history = history
        self.max_fill = max_fill
        self._frames: deque = deque(maxlen=history + 1)
        self._last_seq: int | None = None
        self.filled_since_reset = 0

    def reset(self) -> None:
        self._frames.clear()
        self._last_seq = None
        self.filled_since_reset = 0

    def push(self, sequence: int, voltages: np.ndarray) -> tuple[np.ndarray, int]:
        """Add a frame; returns the window (history+1, M, 32) and the number of frames lost before it."""
        lost = 0
        if self._last_seq is not None:
            lost = (sequence - self._last_seq - 1) % SEQUENCE_MODULUS
            if lost >= SEQUENCE_MODULUS // 2:  # an old or repeated frame: treat as a restart of the device
                lost = 0
                self.reset()
        if self._last_seq is None or lost > self.max_fill:
            self._frames.clear()
            self._frames.extend([voltages] * (self.history + 1))
            self.filled_since_reset = 1
        else:
            for _ in range(lost):
                self._frames.append(self._frames[-1])
            self._frames.append(voltages)
            self.filled_since_reset += 1 + lost
        self._last_seq = sequence
        return np.stack(self._frames), lost

    @property
    def full_history(self) -> bool:
        """True once the window holds real frames only (no start padding)."""
        return self.filled_since_reset > self.history
