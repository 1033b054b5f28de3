"""Frames of the wrong marker count, said once: a device with two hands' markers on a one-hand model.

``maghand emulate --session two-hands`` (14 markers) into ``maghand live`` with one 7-marker run rejected
every frame with a warning of its own (1200 lines in 20 s) and never said what to do. The adapter now says it
once per marker count, with the options that serve the frames (the generalist serves either hand), and counts
the rest (``rejected_shape``, in the summary at exit).
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


class MarkerCountNotice:
    """Warns once per marker count that the runs do not serve; ``runs``: hand -> run, as the adapter has them."""

    def __init__(self, runs: dict, n_markers: int):
        self.runs = runs
        self.n_markers = n_markers
        self.seen: set[int] = set()

    def hint(self, n_markers: int) -> str:
        """What to do about frames of ``n_markers`` markers."""
        if n_markers == 2 * self.n_markers and len(self.runs) == 1:
            run = next(iter(self.runs.values()))
            return f"; two hands: give --model-right {run} --model-left {run} (models/general serves either hand)"
        if len(self.runs) == 2 and 2 * n_markers == self.n_markers:
            return "; one hand: give --model instead of --model-right and --model-left"
        return "; is --model the run for this device?"

    def rejected(self, sequence: int, n_markers: int) -> None:
        """A frame of ``n_markers`` markers was rejected: a warning the first time this count arrives."""
        if n_markers in self.seen:
            return
        self.seen.add(n_markers)
        log.warning(
            f"frame {sequence}: {n_markers} markers, expected {self.n_markers}{self.hint(n_markers)}; "
            f"every such frame is rejected and counted (rejected_shape), not warned of again"
        )


def serve_both_hands(live, n_markers: int) -> bool:
    """A one-hand session of a run that serves either hand (``hand: both``, the generalist) on frames of twice
    its markers: the same run on each hand, right on the first half of the channels and left on the second (the
    layout of ``--model-right RUN --model-left RUN``, maghand.sim.twohands). True if ``live`` now serves them.

    Only before the first pose and without a device profile (its gains are of one hand's markers); the
    adapter allows it only when no output is shaped by the count of hands (LSL, the web view, a recording).
    """
    if len(live.hands) != 1 or live.device is not None or n_markers != 2 * live.n_markers:
        return False
    only, run = live.hands[0], live.marker_notice.runs.get("auto")
    if run is None or only.hand != "both":  # a run of one side (models/paper), or a side given
        return False
    make = type(only)  # maghand.live.estimate's HandEstimator (not imported: that module imports this one)
    right = make(run, 0, "right", live.settings)
    left = make(run, right.channels.stop, "left", live.settings)
    live.hands = [right, left]
    live.n_markers = left.channels.stop
    live.frequencies = [f for h in live.hands for f in h.frequencies]
    live.marker_notice = MarkerCountNotice({"right": run, "left": run}, live.n_markers)
    log.info(
        f"{n_markers} markers: two hands; serving both with {run} (right: channels 0-{right.channels.stop - 1}, "
        f"left: {left.channels.start}-{left.channels.stop - 1}), as --model-right and --model-left would"
    )
    return True
