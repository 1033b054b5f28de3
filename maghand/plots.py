"""Figures: the hand over the coil array, marker heat maps, and the paper's figures 4 and 5."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from maghand.hand import FINGERS  # noqa: E402
from maghand.layout import CoilArray, to_grid  # noqa: E402

MARKER_LABELS = ("thumb", "index", "middle", "ring", "little", "back 1", "back 2")


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def draw_skeleton_3d(ax, kin: dict, frame: int, color="tab:blue", label=None, markers=True, alpha=1.0):
    """Draw one frame of forward kinematics (``HandModel.forward`` output) on a 3D axis, in mm."""
    joints = kin["joints"][frame] * 1e3
    palm = kin["palm"][frame] * 1e3
    for f in range(len(FINGERS)):
        chain = np.vstack([palm, joints[f]])
        ax.plot(chain[:, 0], chain[:, 1], chain[:, 2], "-o", color=color, ms=2, lw=1.5, alpha=alpha,
                label=label if f == 0 else None)
    if markers:
        pos = kin["marker_positions"][frame] * 1e3
        axes = kin["marker_axes"][frame]
        ax.scatter(pos[:, 0], pos[:, 1], pos[:, 2], color="tab:red", s=18, depthshade=False)
        ax.quiver(pos[:, 0], pos[:, 1], pos[:, 2], axes[:, 0], axes[:, 1], axes[:, 2], length=15, color="tab:red")


def draw_coil_array_3d(ax, layout: CoilArray):
    """Draw the pickup coils as circles in the z = 0 plane (mm)."""
    t = np.linspace(0, 2 * np.pi, 40)
    for cx, cy, _ in layout.centers * 1e3:
        r = layout.radius * 1e3
        ax.plot(cx + r * np.cos(t), cy + r * np.sin(t), np.zeros_like(t), color="0.5", lw=0.8)


def plot_hand_over_array(layout: CoilArray, kin: dict, frames, path: Path, title: str) -> Path:
    """The hand skeleton and its markers (axes as arrows) over the coil array, for a few frames."""
    frames = list(frames)
    fig = plt.figure(figsize=(5 * len(frames), 5))
    for k, frame in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), k + 1, projection="3d")
        draw_coil_array_3d(ax, layout)
        draw_skeleton_3d(ax, kin, frame)
        ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)", xlim=(-130, 130), ylim=(-130, 130), zlim=(0, 200),
               title=f"frame {frame}")
        ax.view_init(elev=25, azim=-60)
    fig.suptitle(title)
    return _save(fig, path)


def plot_marker_heatmaps(voltages: np.ndarray, path: Path, title: str) -> Path:
    """The 7 marker channels of one frame (M, 32) V as 6x6 heat maps (corners blank), in mV."""
    grid = to_grid(np.asarray(voltages, dtype=float) * 1e3)
    m = grid.shape[0]
    fig, axes = plt.subplots(1, m, figsize=(2.3 * m, 2.6))
    for i, ax in enumerate(np.atleast_1d(axes)):
        image = np.ma.masked_array(grid[i], mask=np.zeros_like(grid[i], dtype=bool))
        image.mask[[0, 0, -1, -1], [0, -1, 0, -1]] = True
        limit = np.abs(grid[i]).max() or 1.0
        im = ax.imshow(image, origin="lower", cmap="RdBu_r", vmin=-limit, vmax=limit)
        ax.set_title(MARKER_LABELS[i] if i < len(MARKER_LABELS) else f"marker {i}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).ax.tick_params(labelsize=6)
    fig.suptitle(title + "  (mV; x right, y up)", fontsize=10)
    return _save(fig, path)


