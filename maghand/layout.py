"""The pickup-coil array: geometry, coil order and the 32 <-> 6x6 grid map.

Coil k = 0..31 walks the 6x6 grid row by row (row r along +y, column c along
+x), skipping the four corners. Cell (r, c) has its centre at
x = (c - 2.5) * pitch, y = (r - 2.5) * pitch, z = 0 (array frame, metres).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRID_SIZE = 6
N_COILS = 32
_CORNERS = {(0, 0), (0, GRID_SIZE - 1), (GRID_SIZE - 1, 0), (GRID_SIZE - 1, GRID_SIZE - 1)}

#: (row, column) of each coil k, in coil order.
COIL_CELLS = np.array(
    [(r, c) for r in range(GRID_SIZE) for c in range(GRID_SIZE) if (r, c) not in _CORNERS],
    dtype=np.int64,
)
assert len(COIL_CELLS) == N_COILS


@dataclass(frozen=True)
class CoilArray:
    """A planar array of identical pickup coils with axes along +z.

    Attributes:
        pitch: grid pitch in m (default 40 mm).
        radius: mean coil radius in m (the paper's 15 mm).
        turns: number of turns of each pickup coil.
        winding_width: radial width of the winding in m; 0 puts all turns on
            one loop of ``radius`` (the thin-coil limit).
        winding_layers: number of concentric loops the turns are spread over
            when ``winding_width > 0`` (a finite-width coil as a sum of loops).
    """

    pitch: float = 0.040
    radius: float = 0.015
    turns: int = 50
    winding_width: float = 0.0
    winding_layers: int = 5
    centers: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if self.pitch <= 2 * (self.radius + self.winding_width / 2):
            raise ValueError(f"coil pitch {self.pitch} m is too small for coils of radius {self.radius} m")
        rows, cols = COIL_CELLS[:, 0], COIL_CELLS[:, 1]
        half = (GRID_SIZE - 1) / 2
        centers = np.stack([(cols - half) * self.pitch, (rows - half) * self.pitch, np.zeros(N_COILS)], axis=1)
        object.__setattr__(self, "centers", centers)

    @property
    def n_coils(self) -> int:
        return N_COILS

    def loop_radii(self) -> tuple[np.ndarray, np.ndarray]:
        """Radii (m) of the concentric loops that model one coil, and the turns on each.

        A finite-width winding is a sum of thin loops spread evenly over
        [radius - width/2, radius + width/2], each carrying its share of turns.
        """
        if self.winding_width <= 0:
            return np.array([self.radius]), np.array([float(self.turns)])
        radii = self.radius + np.linspace(-0.5, 0.5, self.winding_layers) * self.winding_width
        return radii, np.full(self.winding_layers, self.turns / self.winding_layers)


def to_grid(values: np.ndarray) -> np.ndarray:
    """Map per-coil values (..., 32) onto the 6x6 grid (..., 6, 6), zeros in the corners."""
    values = np.asarray(values)
    if values.shape[-1] != N_COILS:
        raise ValueError(f"to_grid expects a last axis of {N_COILS} coils, got shape {values.shape}")
    grid = np.zeros(values.shape[:-1] + (GRID_SIZE, GRID_SIZE), dtype=values.dtype)
    grid[..., COIL_CELLS[:, 0], COIL_CELLS[:, 1]] = values
    return grid


def from_grid(grid: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_grid`: (..., 6, 6) -> (..., 32) in coil order."""
    grid = np.asarray(grid)
    if grid.shape[-2:] != (GRID_SIZE, GRID_SIZE):
        raise ValueError(f"from_grid expects (..., 6, 6), got shape {grid.shape}")
    return grid[..., COIL_CELLS[:, 0], COIL_CELLS[:, 1]]


def grid_permutation(rotation_quarters: int = 0, mirror_x: bool = False) -> np.ndarray:
    """Coil permutation for a symmetry of the square grid.

    The symmetry maps a point (x, y) first by the mirror x -> -x (if
    ``mirror_x``), then by a rotation of ``rotation_quarters`` * 90 degrees
    about +z. Returns ``perm`` with ``perm[k]`` = the coil that coil k is
    carried onto, so that ``v_new[..., perm] = v_old``.
    """
    half = (GRID_SIZE - 1) / 2
    rows, cols = COIL_CELLS[:, 0].astype(float), COIL_CELLS[:, 1].astype(float)
    x, y = cols - half, rows - half
    if mirror_x:
        x = -x
    for _ in range(rotation_quarters % 4):
        x, y = -y, x
    index = {tuple(cell): k for k, cell in enumerate(COIL_CELLS.tolist())}
    return np.array([index[(int(round(yy + half)), int(round(xx + half)))] for xx, yy in zip(x, y)])
