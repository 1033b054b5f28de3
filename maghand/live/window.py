"""The 6-frame window of the live adapter: how it fills at start and after a gap."""

from __future__ import annotations


import numpy as np

from maghand.io.frames import SEQUENCE_MODULUS  # (one definition: the protocol's uint32)


class FrameWindow:
    """Keeps frames t-5 ... t for the model, oldest first, in one preallocated float32 buffer.

    At the start (and after a reset) the window is filled by repeating the
    first frame, as the training data pads the start of a session (the
    ``edge`` padding). After a gap of up to ``max_fill`` lost frames the
    missing frames are filled by holding the last received frame (a
    zero-order hold); after a longer gap the history no longer describes the
    motion and the window restarts as at the start. ``push`` returns the
    buffer itself (no copy per frame): use it before the next push.
    """

    def __init__(self, history: int = 5, max_fill: int = 5):
        self.history = history
        self.max_fill = max_fill
        self._buffer: np.ndarray | None = None
        self._last_seq: int | None = None
        self.filled_since_reset = 0

    def reset(self) -> None:
        self._last_seq = None
        self.filled_since_reset = 0

    def push(self, sequence: int, voltages: np.ndarray) -> tuple[np.ndarray, int]:
        """Add a frame; returns the window (history+1, M, 32) float32 and the number of frames lost before it."""
        if self._buffer is None or self._buffer.shape[1:] != np.shape(voltages):
            self._buffer = np.empty((self.history + 1, *np.shape(voltages)), dtype=np.float32)
            self._last_seq = None
        lost = 0
        if self._last_seq is not None:
            lost = (sequence - self._last_seq - 1) % SEQUENCE_MODULUS
            if lost >= SEQUENCE_MODULUS // 2:  # an old or repeated frame: treat as a restart of the device
                lost = 0
                self.reset()
        buf = self._buffer
        if self._last_seq is None or lost > self.max_fill:
            buf[:] = voltages
            self.filled_since_reset = 1
        else:
            n = len(buf)
            keep = max(n - 1 - lost, 0)  # frames of the old window that stay in the new one
            if keep:
                buf[:keep] = buf[n - keep :]  # an overlapping copy: NumPy makes it as if buffered
                buf[keep : n - 1] = buf[keep - 1]  # hold the last received frame over the gap
            else:
                buf[: n - 1] = buf[n - 1]
            buf[-1] = voltages
            self.filled_since_reset += 1 + lost
        self._last_seq = sequence
        return buf, lost

    @property
    def full_history(self) -> bool:
        """True once the window holds real frames only (no start padding)."""
        return self.filled_since_reset > self.history
