"""Field consistency: does the tracker's own physics explain this frame's voltages?

A network returns a pose for any input, including a frame that metal near
the hand has bent out of shape (maghand.sim.objects). The check fits every
marker's 5-DOF pose (position, axis) to its 32 voltages with the nominal
forward model (maghand.classical.inverse.MarkerModel), warm-started from the
previous frames' fits carried on at constant velocity (or, after a reset,
from the markers of the network's pose), and scores the frame by the fit's
reduced chi-square in units of the noise: about 1 when the physics explains
the frame, far above where an object adds a field that no marker pose can
produce. A few Gauss-Newton steps per frame (the markers move little between
frames; the chi-square of the last, linearised step; compiled, with the
analytic field gradient: maghand.forward.kernels.marker_step) keep it within
the adapter's budget; a marker that still scores high gets more steps, then a
refit from the network's pose and from a coarse grid, before the frame is
called distorted.

This is the per-frame distortion report of the trackers users trust (NDI
Aurora, Polhemus), computed from the same voltages the network reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from maghand.classical.inverse import MarkerModel, grid_patterns
from maghand.forward import kernels
from maghand.forward.hand import HandModel
from maghand.forward.model import ForwardModel, forward_of
from maghand.live.plausibility import DISTORTION_THRESHOLD, UNCALIBRATED_THRESHOLD  # noqa: F401 (defined with the checks)

if TYPE_CHECKING:
    from maghand.sim.simulator import Simulator

#: Largest position step of one Gauss-Newton update, m (a bad start must not throw a marker across the array).
MAX_STEP_M = 0.02
#: A marker whose next step would remove less chi-square than this (sum over its 32 channels) has converged: the
#: criterion scales with the marker's signal, so a strong marker close to the array is fitted as tightly as it must.
CONVERGED_CHI2 = 0.5
#: Most Gauss-Newton steps per start (a clean frame tracked at 30-120 Hz needs one to three; more cost more than
#: the false alarms they save), and from the grid.
MAX_ITERATIONS = 3
GLOBAL_ITERATIONS = 8
#: During a run of distorted frames, the fallbacks are tried on every this many frames (and on the first).
FALLBACK_INTERVAL = 10


@dataclass
class ConsistencyResult:
    """One frame's check: the reduced chi-square of the whole frame and of each marker (M,), noise units."""

    score: float
    per_marker: np.ndarray


class FieldConsistency:
    """The field-consistency score of live frames, one hand's markers.

    Args:
        model: the nominal forward model (maghand.forward.ForwardModel, or a Simulator's: tracker, unit gains,
            hand, noise sigma; default: the paper's tracker, right hand, 40 dB).
        noise_v: noise sigma per channel, V (default the model's).
        hand: the hand model whose markers start a fit from a pose (default: the model's).
        threshold: reduced chi-square above which a frame is distorted.
    """

    def __init__(
        self,
        model: ForwardModel | Simulator | None = None,
        noise_v: float | None = None,
        hand: HandModel | None = None,
        threshold: float = DISTORTION_THRESHOLD,
    ) -> None:
        self.forward = forward_of(model)
        self.model = MarkerModel(self.forward)
        self.hand = hand or self.forward.hand
        self.sigma = float(noise_v if noise_v is not None else self.forward.noise_v)
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"noise sigma must be a positive voltage, got {noise_v!r} V")
        self.threshold = threshold
        self.markers = np.arange(self.forward.n_markers)
        # The compiled kernels take contiguous float64 arrays: the model's gains, the grid and the fitted poses are
        # float64 already, and check() makes the voltages and the pose so once per frame.
        self._omega_gain = np.ascontiguousarray(self.model.omega_gain)
        self._coil_gains = np.ascontiguousarray(self.model.coil_gains)
        self._state: tuple[np.ndarray, np.ndarray] | None = None
        self._previous: np.ndarray | None = None
        self._streak = 0  # frames in a row scored above the threshold
        # The search grid's positions, axes, (axes, positions) shape, flat coil patterns and their squared norms.
        self._grid: tuple[np.ndarray, np.ndarray, tuple[int, ...], np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        """Forget the tracked marker poses (after a gap or a reconnection)."""
        self._state = None
        self._previous = None
        self._streak = 0

    def _step(self, volts: np.ndarray, positions: np.ndarray, axes: np.ndarray, markers: np.ndarray):
        """One damped Gauss-Newton step for the given markers (maghand.forward.kernels.marker_step, compiled): the
        linearised chi-square after it (K,), the new positions (K, 3) and axes (K, 3), and the chi-square the step
        is expected to remove (K,)."""
        return kernels.marker_step(
            np.ascontiguousarray(volts[markers]),
            np.ascontiguousarray(positions),
            np.ascontiguousarray(axes),
            self._omega_gain[markers],
            self._coil_gains,
            self.forward.loop_arrays,
            self.sigma,
            MAX_STEP_M,
        )

    def prepare(self) -> tuple[np.ndarray, np.ndarray, tuple[int, ...], np.ndarray, np.ndarray]:
        """The coarse search grid (maghand.classical.inverse.grid_patterns: about 3 MB, 40-50 ms) and its compiled
        search, made ready once: the adapter's start-up (maghand.live.startup.warm_up) calls this before the port
        opens, so that the first lost frame does not pay for it."""
        if self._grid is None:
            positions, axes, shapes = grid_patterns(self.model)
            flat = np.ascontiguousarray(shapes.reshape(-1, shapes.shape[-1]))  # (A * P, 32)
            self._grid = (positions, axes, shapes.shape[:2], flat, np.einsum("cj,cj->c", flat, flat))
            kernels.best_projections(flat[:1], self._grid[4][:1], np.zeros((1, flat.shape[1])))  # compiled or loaded
        return self._grid

    def _global_start(self, volts: np.ndarray, markers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The best candidate of the search grid (:meth:`prepare`) for each given marker."""
        grid = self.prepare()
        positions, axes, shape, flat, norms = grid
        # The best amplitude per candidate is free (a least-squares scale), so the least residual is the largest
        # projection: robust to a marker's gain being off; compiled on one thread (no BLAS threads on the frame path).
        best = kernels.best_projections(flat, norms, np.ascontiguousarray(volts[markers]))
        a, p = np.unravel_index(best, shape)
        return positions[p], axes[a]

    def _fit(
        self,
        volts: np.ndarray,
        positions: np.ndarray,
        axes: np.ndarray,
        markers: np.ndarray,
        iterations: int | None = None,
    ):
        """Gauss-Newton from the given start until no marker's step is expected to remove more than CONVERGED_CHI2
        (at most MAX_ITERATIONS steps); chi-square (K,), positions and axes. A marker still moving at the end
        keeps the linearised chi-square of its last step."""
        positions, axes = positions.copy(), axes.copy()
        chi2 = np.empty(len(markers))
        active = np.arange(len(markers))
        for _ in range(iterations or MAX_ITERATIONS):
            c, p, n, gain = self._step(volts, positions[active], axes[active], markers[active])
            positions[active], axes[active], chi2[active] = p, n, c
            active = active[gain > CONVERGED_CHI2]
            if not active.size:
                break
        return chi2, positions, axes

    def _predicted(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The tracked marker poses carried one frame on at constant velocity (the last two fits)."""
        if self._state is None:
            return None
        positions, axes = self._state
        if self._previous is not None:
            positions = positions + np.clip(positions - self._previous, -MAX_STEP_M, MAX_STEP_M)
        return positions.copy(), axes.copy()

    def check(self, volts: np.ndarray, pose: np.ndarray | None = None) -> ConsistencyResult:
        """Score one frame of voltages (M, 32) V (corrected for the unit, if a profile is known).

        ``pose`` (32,) is the network's estimate: it starts the fit after a reset, and refits the markers that
        the tracked start leaves above the threshold.
        """
        volts = np.asarray(volts, dtype=float)
        usable = pose is not None and np.all(np.isfinite(pose))
        start = self._predicted()
        if start is None:
            if pose is None or not usable:
                raise ValueError("the first frame after a reset needs a pose to start the fit from")
            start, usable = self._from_pose(pose), False  # already the pose's start: no second try
        chi2, positions, axes = self._fit(volts, *start, self.markers)
        # The fallbacks below rescue a lost track; while a run of frames stays distorted they are tried only every
        # FALLBACK_INTERVAL frames (a distorted frame is what they cannot fix, and they cost ten times the track).
        self._streak += 1  # back to 0 at the end if the frame comes out clean
        retry = self._streak <= 1 or self._streak % FALLBACK_INTERVAL == 0
        bad = np.flatnonzero(retry & (chi2 > self.threshold))
        if bad.size:  # first more steps from where the track ended: a strong marker close to the array needs them
            c2, p2, n2 = self._fit(volts, positions[bad], axes[bad], bad)
            better = c2 < chi2[bad]
            chi2[bad[better]], positions[bad[better]], axes[bad[better]] = c2[better], p2[better], n2[better]
            bad = bad[chi2[bad] > self.threshold]
        if usable and pose is not None and bad.size:
            p0, n0 = self._from_pose(pose)
            c2, p2, n2 = self._fit(volts, p0[bad], n0[bad], bad)
            better = c2 < chi2[bad]
            chi2[bad[better]], positions[bad[better]], axes[bad[better]] = c2[better], p2[better], n2[better]
        bad = np.flatnonzero(retry & (chi2 > self.threshold))
        if bad.size:  # lost (a weak marker, a fast move): the coarse global search, then Gauss-Newton again
            p0, n0 = self._global_start(volts, bad)
            c2, p2, n2 = self._fit(volts, p0, n0, bad, GLOBAL_ITERATIONS)
            better = c2 < chi2[bad]
            chi2[bad[better]], positions[bad[better]], axes[bad[better]] = c2[better], p2[better], n2[better]
        self._previous = None if self._state is None else self._state[0]
        self._state = (positions, axes)
        score = float(chi2.mean())
        if score <= self.threshold:
            self._streak = 0
        return ConsistencyResult(score, chi2)

    def _from_pose(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        positions, axes = self.hand.marker_poses(np.asarray(pose, dtype=float)[None])
        return positions[0], axes[0]
