"""Compile the package's numba kernels into their on-disk cache once, before pytest-xdist's workers start.

    python -m tests.numba_cache refined     # the refined fit's kernels (lm, voltages with their Jacobian)
    python -m tests.numba_cache check       # the field check's step, the simulator's batch, the coupled unit

On a fresh clone no kernel is cached (``@njit(cache=True)`` writes beside the source, in ``__pycache__``), and
every process that reaches a kernel before some process has written it compiles it again: both workers and the
adapters the early live tests start, 33 s of CPU each for the refined fit alone. tests/conftest.py runs the two
parts side by side, once, where the cache is cold; the cache is Python's business like ``__pycache__`` (nothing a
user sees: the clean-clone test meets the cold path in a clone of its own).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: The sources whose compiled kernels are cached, and a kernel each whose index shows the cache is warm.
SOURCES = {"maghand/forward/kernels.py": "kernels.marker_step", "maghand/classical/lm.py": "lm.fit_pose"}


def cold() -> bool:
    """Whether some source's cache index is missing or older than the source (numba then compiles again)."""
    for source, stem in SOURCES.items():
        path = ROOT / source
        indexes = list((path.parent / "__pycache__").glob(f"{stem}-*.nbi"))
        if not indexes or max(i.stat().st_mtime for i in indexes) < path.stat().st_mtime:
            return True
    return False


def refined() -> None:
    from maghand.classical.refined import RefinedEstimator
    from maghand.forward.model import ForwardModel
    from maghand.sim.simulator import Simulator

    sim = Simulator()
    rec = sim.session("paper", 3, seed=1)
    model = ForwardModel(hand=sim.hand, noise_v=float(sim.noise_std[0, 0]))
    for free_gains in (False, True):
        RefinedEstimator(model, free_gains=free_gains).fit_session(rec.voltages, rec.pose_true)


def check() -> None:
    from maghand.forward.device import DeviceProfile
    from maghand.forward.model import ForwardModel
    from maghand.live.consistency import FieldConsistency
    from maghand.sim.simulator import Simulator

    rec = Simulator().session("paper", 2, seed=1)
    check = FieldConsistency()
    check.check(rec.voltages[0], rec.pose_true[0])
    check.prepare()  # the coarse search's kernel
    unit = replace(DeviceProfile.nominal(7), quality_factor=100.0, mutual_coupling=True)
    ForwardModel(device=unit).voltages(rec.pose_true)


if __name__ == "__main__":
    {"refined": refined, "check": check}[sys.argv[1]]()
