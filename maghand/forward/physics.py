"""Physics of an IM3D-style tracker: excitation field, LC-marker response, pickup.

Chain for marker i at position p (m) with unit axis n:

1. The excitation coil(s) drive a field B_ex(p) (T, amplitude at the marker's
   resonant frequency f_i).
2. The resonant LC marker develops a moment along its own axis,
   m_i = g(f_i) (B_ex(p) . n) n  (A m^2), with g in A m^2 / T. Only the field
   component along n couples, so a marker perpendicular to B_ex is dark (the
   dead angle) and n -> -n changes nothing.
3. By reciprocity of mutual inductance, the flux of the marker's dipole
   through pickup coil j equals m_i . b_j(p), with b_j the field of coil j per
   unit current (T/A). Its EMF amplitude is V_ij = 2 pi f_i m_i . b_j(p) (V),
   reported as a signed in-phase amplitude after demodulation.

Loop fields: :func:`loop_field`, the closed form of a circular loop, compiled
(maghand.forward.kernels, ``kernel="closed_form"``, the default), or magpylib's
functional interface (``kernel="magpylib"``, the reference the closed form is
tested against to 1e-10). Mutual coupling between markers
(maghand.forward.device) and objects near the tracker (maghand.sim.objects) are
modelled elsewhere.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from magpylib.func import circle_field

from maghand.forward import kernels
from maghand.layout import CoilArray

KERNELS = ("closed_form", "magpylib")


def loop_field(observers: np.ndarray, radii, currents) -> np.ndarray:
    """Field B (K, 3) T of circular loops (radius m, current A) in the plane z = 0, centred on the origin.

    Written out rather than taken from magpylib (which stays the reference, ``kernel="magpylib"``): for one
    frame's markers magpylib's per-call overhead (0.15 ms) is most of the live field check's 1 ms budget, and
    for the simulator's bulk evaluation its iterative ``cel`` is slower. The closed form (Simpson et al., NASA
    TM 2001; Smythe, Static and Dynamic Electricity), compiled in :func:`maghand.forward.kernels.loop_fields`
    (the same code gives the refined fit its gradients): with rho the distance from the axis,
    r^2 = rho^2 + z^2, alpha^2 = a^2 + r^2 - 2 a rho, beta^2 = a^2 + r^2 + 2 a rho, m = 1 - alpha^2 / beta^2,
    C = mu0 I / pi,
    B_z = C [(a^2 - r^2) E(m) + alpha^2 K(m)] / (2 alpha^2 beta),
    B_rho = C z [(a^2 + r^2) E(m) - alpha^2 K(m)] / (2 alpha^2 beta rho).
    Near the axis the field is taken from its on-axis expansion.

    Args:
        observers: (K, 3) m, each relative to its loop's centre.
        radii, currents: loop radius (m) and current (A), scalars or (K,).
    """
    observers = np.ascontiguousarray(observers, dtype=float).reshape(-1, 3)
    a = np.ascontiguousarray(np.broadcast_to(np.asarray(radii, dtype=float), observers.shape[:1]))
    current = np.ascontiguousarray(np.broadcast_to(np.asarray(currents, dtype=float), observers.shape[:1]))
    return kernels.loop_fields(observers, a, current)


def circle_b(observers: np.ndarray, radii, currents, kernel: str = "closed_form") -> np.ndarray:
    """B (K, 3) T of loops (radius m, current A) at observers (K, 3) m relative to each loop's centre."""
    if kernel == "closed_form":
        return loop_field(observers, radii, currents)
    if kernel == "magpylib":
        return circle_field("B", observers, 2 * np.asarray(radii, dtype=float), currents)
    raise ValueError(f"unknown field kernel {kernel!r}; expected one of {KERNELS}")


#: Frames per call of the field kernel: bounds the temporary arrays (5 MB; smaller pieces stay in cache).
CHUNK_FRAMES = 1_000


@dataclass(frozen=True)
class ExcitationCoil:
    """Circular excitation loop(s) in planes parallel to the array.

    The default is one loop of radius 160 mm in the array plane, centred on
    it, enclosing all 32 pickup coils; above the array its field is mostly
    vertical (+z), which is why markers lying flat are nearly invisible.

    Attributes:
        radii: loop radii in m.
        heights: loop heights z in m (array frame, loops centred on the z axis).
        ampere_turns: current amplitude times turns of each loop, in A.
    """

    radii: tuple[float, ...] = (0.160,)
    heights: tuple[float, ...] = (0.0,)
    ampere_turns: tuple[float, ...] = (10.0,)

    def field(self, points: np.ndarray, kernel: str = "closed_form") -> np.ndarray:
        """Excitation field amplitude B_ex (T) at ``points`` (..., 3) m."""
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 3)
        total = np.zeros_like(flat)
        for radius, height, current in zip(self.radii, self.heights, self.ampere_turns):
            total += circle_b(flat - (0.0, 0.0, height), radius, current, kernel)
        return total.reshape(points.shape)


@dataclass(frozen=True)
class MarkerSet:
    """Passive LC resonant coil markers, one resonant frequency each.

    The marker is a ferrite-cored coil of ``turns`` turns and cross-section
    area ``area`` (m^2) with effective permeability ``mu_eff``. At resonance
    its impedance is its AC resistance R(f) = r_ac * sqrt(f / 100 kHz) (ohm,
    skin effect), so the moment per unit field is
    g(f) = 2 pi f (N mu_eff A)^2 / R(f)  (A m^2 / T), rising as sqrt(f):
    markers differ in amplitude at the same pose, as the paper observed.

    Attributes:
        frequencies_hz: resonant frequency of each marker, Hz.
        turns, area, mu_eff, r_ac: coil parameters (-, m^2, -, ohm).
    """

    frequencies_hz: tuple[float, ...] = (100e3, 115e3, 130e3, 145e3, 160e3, 175e3, 190e3)
    turns: int = 300
    area: float = float(np.pi * 0.002**2)
    mu_eff: float = 8.0
    r_ac: float = 10.0

    @property
    def n_markers(self) -> int:
        return len(self.frequencies_hz)

    @property
    def omega(self) -> np.ndarray:
        """Angular resonant frequencies (M,), rad/s."""
        return 2 * np.pi * np.asarray(self.frequencies_hz, dtype=float)

    @property
    def gain(self) -> np.ndarray:
        """Moment per unit axial field g(f) (M,), A m^2 / T."""
        f = np.asarray(self.frequencies_hz, dtype=float)
        resistance = self.r_ac * np.sqrt(f / 100e3)
        return self.omega * (self.turns * self.mu_eff * self.area) ** 2 / resistance


@dataclass(frozen=True)
class Tracker:
    """The physical tracker: pickup array, excitation coil(s) and markers."""

    coils: CoilArray = field(default_factory=CoilArray)
    excitation: ExcitationCoil = field(default_factory=ExcitationCoil)
    markers: MarkerSet = field(default_factory=MarkerSet)
    kernel: str = "closed_form"

    def moments(self, positions: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """Induced marker moments m (..., M, 3) A m^2 at positions (..., M, 3) m, unit axes (..., M, 3)."""
        b_ex = self.excitation.field(positions, self.kernel)
        along = np.sum(b_ex * axes, axis=-1, keepdims=True)
        return self.markers.gain[:, None] * along * axes

    def coil_field_per_ampere(self, points: np.ndarray) -> np.ndarray:
        """Field b_j per unit coil current (T/A) of every pickup coil at points.

        Args:
            points: (K, 3) observer positions in m, array frame.
        Returns:
            (K, 32, 3): field of coil j (all its turns) for 1 A.
        """
        rel = (points[:, None, :] - self.coils.centers[None, :, :]).reshape(-1, 3)
        radii, turns = self.coils.loop_radii()
        total = np.zeros_like(rel)
        for radius, n_turns in zip(radii, turns):
            total += circle_b(rel, radius, n_turns, self.kernel)
        return total.reshape(points.shape[0], self.coils.n_coils, 3)

    def fields(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Excitation field B_ex (K, 3) T and per-ampere coil fields b (K, 32, 3) T/A at points (K, 3) m.

        The same values as :meth:`ExcitationCoil.field` and :meth:`coil_field_per_ampere`, from one call of
        the field kernel over every (point, loop) pair: for a handful of points (one frame's markers) the
        per-call overhead, not the arithmetic, dominates, so the live path's checks use this.
        """
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        k = points.shape[0]
        centres, loop_radii, currents = self.loop_rows
        b = circle_b(
            (points[:, None, :] - centres[None]).reshape(-1, 3),
            np.tile(loop_radii, k),
            np.tile(currents, k),
            self.kernel,
        ).reshape(k, centres.shape[0], 3)
        n_ex = len(self.excitation.radii)
        n_radii = len(self.coils.loop_radii()[0])
        return b[:, :n_ex].sum(axis=1), b[:, n_ex:].reshape(k, self.coils.n_coils, n_radii, 3).sum(axis=2)

    @cached_property
    def loop_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centres (L, 3) m of every loop (excitation first, then each coil's), their radii (L,) m and currents
        (L,) A: fixed for a tracker, so computed once (the live check asks for fields every frame)."""
        radii, turns = self.coils.loop_radii()
        ex = self.excitation
        centres = np.concatenate(
            [
                np.column_stack([np.zeros((len(ex.radii), 2)), ex.heights]),
                np.repeat(self.coils.centers, len(radii), axis=0),
            ]
        )
        loop_radii = np.concatenate([np.asarray(ex.radii, float), np.tile(radii, self.coils.n_coils)])
        currents = np.concatenate([np.asarray(ex.ampere_turns, float), np.tile(turns, self.coils.n_coils)])
        return centres, loop_radii, currents

    def voltages(self, positions: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """Noise-free demodulated coil voltages V (N, M, 32) in V.

        Args:
            positions: marker positions (N, M, 3), m, array frame.
            axes: marker unit axes (N, M, 3).
        """
        positions = np.asarray(positions, dtype=float)
        axes = np.asarray(axes, dtype=float)
        if positions.shape != axes.shape or positions.ndim != 3 or positions.shape[-1] != 3:
            raise ValueError(f"positions and axes must both be (N, M, 3); got {positions.shape} and {axes.shape}")
        n, m = positions.shape[:2]
        if m != self.markers.n_markers:
            raise ValueError(f"{m} markers given, the tracker has {self.markers.n_markers} frequencies")
        out = np.empty((n, m, self.coils.n_coils))
        scale = self.markers.omega[:, None]
        for start in range(0, n, CHUNK_FRAMES):
            sl = slice(start, start + CHUNK_FRAMES)
            mom = self.moments(positions[sl], axes[sl])
            b = self.coil_field_per_ampere(positions[sl].reshape(-1, 3))
            flux = np.einsum("kjc,kc->kj", b, mom.reshape(-1, 3))
            out[sl] = flux.reshape(-1, m, self.coils.n_coils) * scale
        return out

    def feedthrough_voltages(self) -> np.ndarray:
        """Direct excitation-to-pickup EMF amplitude (M, 32) in V, before any background subtraction.

        EMF_ij = 2 pi f_i * sum over coil j's turns of the flux of B_ex,z
        through the turn, by a midpoint rule on rings (radius) and sectors
        (angle): near the excitation wire B_ex varies by several per cent
        across a pickup coil, so the field at its centre is not enough.
        """
        radii, turns = self.coils.loop_radii()
        n_rings, n_sectors = 16, 64
        emf = np.zeros(self.coils.n_coils)
        for radius, n_turns in zip(radii, turns):
            r = (np.arange(n_rings) + 0.5) * radius / n_rings
            phi = (np.arange(n_sectors) + 0.5) * 2 * np.pi / n_sectors
            disc = np.stack([np.outer(r, np.cos(phi)), np.outer(r, np.sin(phi)), np.zeros((n_rings, n_sectors))], -1)
            area = np.broadcast_to((r * (radius / n_rings) * (2 * np.pi / n_sectors))[:, None], disc.shape[:2])
            points = disc.reshape(1, -1, 3) + self.coils.centers[:, None, :]
            bz = self.excitation.field(points.reshape(-1, 3), self.kernel)[:, 2].reshape(self.coils.n_coils, -1)
            emf += n_turns * bz @ area.ravel()
        return self.markers.omega[:, None] * emf[None, :]
