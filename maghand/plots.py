"""Figures: the hand over the coil array, marker heat maps, and the paper's figures 4 and 5.

The figures are matplotlib ``Figure`` objects of their own, not pyplot's: writing one needs no backend, so
importing this module chooses none (the live view, which draws with these functions, gets an interactive one).
"""

from __future__ import annotations

import io
from pathlib import Path
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from maghand.layout import CoilArray, to_grid
from maghand.pose import FINGERS
from maghand.report import HEADLINE, MEASURES
from maghand.io.outputs import write_bytes_atomically

if TYPE_CHECKING:
    import pandas as pd

MARKER_LABELS = ("thumb", "index", "middle", "ring", "little", "back 1", "back 2")


def save_figure(fig: Figure, path: Path) -> Path:
    """Write a figure to ``path`` (format from its suffix, no version or date in a PNG) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".") or "png"
    # no version or date in a PNG: the same figure is the same bytes on every machine and release
    metadata = {"Software": None} if fmt == "png" else None
    image = io.BytesIO()  # the format from the final name's suffix
    fig.savefig(image, dpi=120, bbox_inches="tight", format=fmt, metadata=metadata)
    return write_bytes_atomically(path, image.getbuffer())


def new_figure(*grid: int, figsize: tuple[float, float], **layout: Any) -> tuple[Figure, Any]:
    """A figure of inches ``figsize`` and its axes, as ``pyplot.subplots`` makes them, without pyplot."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*grid, **layout)


def draw_skeleton_3d(ax, kin: dict, frame: int, color="tab:blue", label=None, markers=True, alpha=1.0):
    """Draw one frame of forward kinematics (``HandModel.forward`` output) on a 3D axis, in mm."""
    joints = kin["joints"][frame] * 1e3
    palm = kin["palm"][frame] * 1e3
    for f in range(len(FINGERS)):
        chain = np.vstack([palm, joints[f]])
        ax.plot(
            chain[:, 0],
            chain[:, 1],
            chain[:, 2],
            "-o",
            color=color,
            ms=2,
            lw=1.5,
            alpha=alpha,
            label=label if f == 0 else None,
        )
    if markers:
        pos = kin["marker_positions"][frame] * 1e3
        axes = kin["marker_axes"][frame]
        ax.scatter(pos[:, 0], pos[:, 1], pos[:, 2], color="tab:red", s=18, depthshade=False)
        ax.quiver(pos[:, 0], pos[:, 1], pos[:, 2], axes[:, 0], axes[:, 1], axes[:, 2], length=15, color="tab:red")


def _array_view(ax, title: str) -> None:
    """The 3D axes of the hand over the array: mm, the working volume, the same view in every figure."""
    ax.set(
        xlabel="x (mm)",
        ylabel="y (mm)",
        zlabel="z (mm)",
        xlim=(-130, 130),
        ylim=(-130, 130),
        zlim=(0, 200),
        title=title,
    )
    ax.view_init(elev=25, azim=-60)


def draw_coil_array_3d(ax, layout: CoilArray):
    """Draw the pickup coils as circles in the z = 0 plane (mm)."""
    t = np.linspace(0, 2 * np.pi, 40)
    for cx, cy, _ in layout.centers * 1e3:
        r = layout.radius * 1e3
        ax.plot(cx + r * np.cos(t), cy + r * np.sin(t), np.zeros_like(t), color="0.5", lw=0.8)


def plot_hand_over_array(layout: CoilArray, kin: dict, frames: Iterable[int], path: Path, title: str) -> Path:
    """The hand skeleton and its markers (axes as arrows) over the coil array, for a few frames."""
    frames = list(frames)
    fig = Figure(figsize=(5 * len(frames), 5))
    for k, frame in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), k + 1, projection="3d")
        draw_coil_array_3d(ax, layout)
        draw_skeleton_3d(ax, kin, frame)
        _array_view(ax, f"frame {frame}")
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_marker_heatmaps(voltages: np.ndarray, path: Path, title: str) -> Path:
    """The 7 marker channels of one frame (M, 32) V as 6x6 heat maps (corners blank), in mV."""
    grid = to_grid(np.asarray(voltages, dtype=float) * 1e3)
    m = grid.shape[0]
    fig, axes = new_figure(1, m, figsize=(2.3 * m, 2.6))
    for i, ax in enumerate(np.atleast_1d(axes)):
        mask = np.zeros_like(grid[i], dtype=bool)
        mask[[0, 0, -1, -1], [0, -1, 0, -1]] = True  # the grid's four corners hold no coil
        image = np.ma.masked_array(grid[i], mask=mask)
        limit = np.abs(grid[i]).max() or 1.0
        im = ax.imshow(image, origin="lower", cmap="RdBu_r", vmin=-limit, vmax=limit)
        ax.set_title(MARKER_LABELS[i] if i < len(MARKER_LABELS) else f"marker {i}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).ax.tick_params(labelsize=6)
    fig.suptitle(title + "  (mV; x right, y up)", fontsize=10)
    return save_figure(fig, path)


def plot_loss_history(
    history: pd.DataFrame, path: Path, reference: pd.DataFrame | None = None, reference_name: str = "paper"
) -> Path:
    """Fig. 4: train and test loss (MAE, normalized units) per epoch of the palm and fingers models.

    ``history`` is a DataFrame indexed by epoch with columns
    ``<part>_train_loss`` and ``<part>_test_loss``; ``reference`` (the same, of the committed reference
    run ``reference_name``) is drawn beside it in grey.
    """
    fig, axes = new_figure(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, part in zip(axes, ("palm", "fingers")):
        for kind, style in (("train", "-"), ("test", "--")):
            column = f"{part}_{kind}_loss"
            if reference is not None and column in reference:
                ax.plot(
                    reference.index,
                    reference[column],
                    style,
                    color="0.6",
                    lw=1,
                    label=f"run '{reference_name}': {kind}",
                )
            if column in history:
                ax.plot(history.index, history[column], style, label=f"{kind} loss")
        ax.set(title=f"{part} model", xlabel="epoch", yscale="log")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("MAE (normalized outputs)")
    fig.suptitle("Fig. 4 (reproduced): training and test loss")
    return save_figure(fig, path)


def _cdf(ax, values, label, **style):
    v = np.sort(np.asarray(values).ravel())
    ax.plot(v, np.arange(1, v.size + 1) / v.size, label=label, **style)


#: Fig. 5's panels: (title, key of the errors, scale to the plotted unit, unit).
FIG5_PANELS = (
    ("(a) palm position", "palm_position_m", 1e3, "error (mm)"),
    ("(b) palm rotation", "palm_rotation_quat", 1.0, "quaternion distance |q - p|"),
    ("(c) finger angles", "finger_angle_deg", 1.0, "error (degrees)"),
)


def plot_error_figure(
    frames: np.ndarray,
    errors: dict,
    path: Path,
    full_history_from: int = 5,
    paper: dict | None = None,
    reference: dict | None = None,
    reference_name: str = "paper",
) -> Path:
    """Fig. 5: CDFs of (a) palm position, (b) palm rotation, (c) finger angle errors, and each against frame index.

    ``errors`` is :func:`maghand.metrics.per_frame_errors` output for the scored frames ``frames``;
    ``paper``: the paper's published medians by the same keys (SI), drawn as reference lines labelled
    "paper"; ``reference``: another run's errors by the same keys (the committed run ``reference_name``),
    its CDF drawn beside this run's. The curves differ in colour, width and dash, so that each one the
    legend names can be seen where they overlap (all frames and full history differ in a few frames only).
    """
    paper = paper or {}
    fig, axes = new_figure(3, 2, figsize=(11, 10))
    for row, (title, key, scale, unit) in enumerate(FIG5_PANELS):
        values = errors[key] * scale
        ax = axes[row, 0]
        if reference is not None and key in reference:
            _cdf(ax, reference[key] * scale, f"run '{reference_name}' (reference)", color="0.55", lw=3, zorder=1)
        _cdf(ax, values, "all frames", color="tab:blue", lw=2.5, alpha=0.6, zorder=2)
        late = frames >= full_history_from
        _cdf(
            ax,
            values[late],
            f"frames >= {full_history_from} (full history)",
            color="tab:orange",
            ls="--",
            lw=1.3,
            zorder=3,
        )
        median = np.median(values)
        ax.axvline(median, color="k", lw=0.8, ls=":", label=f"median {median:.4g}")
        if key in paper:
            ax.axvline(
                paper[key] * scale, color="tab:red", lw=1.2, ls="-.", label=f"paper: median {paper[key] * scale:.4g}"
            )
        ax.set(title=f"{title}: CDF (median {median:.4g})", xlabel=unit, ylabel="fraction of frames")
        ax.legend(fontsize=8, loc="lower right")
        per_frame = values.mean(axis=1) if values.ndim == 2 else values
        axes[row, 1].plot(frames, per_frame, lw=0.8)
        axes[row, 1].axvspan(0, full_history_from - 0.5, color="tab:red", alpha=0.15, label="history incomplete")
        axes[row, 1].set(
            title=f"{title} against frame index",
            xlabel="frame",
            ylabel=unit + (" (mean of 25)" if values.ndim == 2 else ""),
            yscale="log",
        )
        axes[row, 1].legend(fontsize=8)
        for ax in axes[row]:
            ax.grid(alpha=0.3)
    fig.suptitle("Fig. 5 (reproduced): estimation errors on the evaluation session")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_estimated_skeletons(
    layout: CoilArray,
    kin_true: dict,
    kin_est: dict,
    frames: Iterable[int],
    path: Path,
    labels: Sequence[object] | None = None,
) -> Path:
    """Estimated (orange) and true (blue) hand skeletons over the coil array for a few frames.

    ``frames`` index the kinematics arrays; ``labels`` (default: the same) title each panel.
    """
    frames = list(frames)
    shown = list(frames if labels is None else labels)
    fig = Figure(figsize=(5 * len(frames), 5))
    for k, frame in enumerate(frames):
        ax = fig.add_subplot(1, len(frames), k + 1, projection="3d")
        draw_coil_array_3d(ax, layout)
        draw_skeleton_3d(ax, kin_true, frame, color="tab:blue", label="truth", markers=False)
        draw_skeleton_3d(ax, kin_est, frame, color="tab:orange", label="estimate", markers=False, alpha=0.9)
        _array_view(ax, f"frame {shown[k]}")
        ax.legend(fontsize=8)
    fig.suptitle("Estimated and true hand skeletons (evaluation session)")
    return save_figure(fig, path)


def plot_comparison_cdfs(curves: dict, path: Path, measures: Sequence[str] = HEADLINE) -> Path:
    """Error CDFs of several estimators per session and measure (names of maghand.report.MEASURES), with the
    median CRLB marked."""
    sessions = list(curves)
    scale = {key: MEASURES[key].scale for key in measures}
    fig, axes = new_figure(len(sessions), len(measures), figsize=(5 * len(measures), 4 * len(sessions)), squeeze=False)
    for r, session in enumerate(sessions):
        for c, key in enumerate(measures):
            label = MEASURES[key].label
            ax = axes[r, c]
            for name, errors in curves[session].items():
                if name == "bound":
                    continue
                _cdf(ax, errors[key] * scale[key], name)
            bound = np.asarray(curves[session].get("bound", {}).get(key, [np.nan]), dtype=float).ravel() * scale[key]
            median = np.median(bound)
            if np.isfinite(median):
                ax.axvline(median, color="k", ls="--", lw=1, label=f"CRLB median {median:.3g}")
            ax.set(xscale="log", title=f"{session}: {label}", xlabel=label, ylabel="fraction")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_learning_curve(history: Mapping[str, Any], path: Path) -> Path:
    """Validation medians (palm mm, rotation and finger degrees) against simulated windows seen in training."""
    fig, ax = new_figure(figsize=(7, 4.5))
    seen = np.asarray(history["windows_seen"], dtype=float)
    for key in HEADLINE:
        ax.plot(seen, np.asarray(history[key]) * MEASURES[key].scale, label=MEASURES[key].label)
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="simulated windows seen",
        ylabel="validation median",
        title="generalist: validation error during training",
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    return save_figure(fig, path)


def plot_bound_map(x: np.ndarray, z: np.ndarray, bound_m: np.ndarray, path: Path) -> Path:
    """Per-marker position CRLB (mm, log colour) over lateral position x and height z (mm)."""
    fig, ax = new_figure(figsize=(7, 4.5))
    from matplotlib.colors import LogNorm

    data = np.ma.masked_invalid(bound_m * 1e3)
    im = ax.pcolormesh(
        x * 1e3,
        z * 1e3,
        data,
        norm=LogNorm(vmin=max(data.min(), 1e-3), vmax=min(data.max(), 1e3)),
        shading="auto",
        cmap="viridis",
    )
    levels = [0.1, 0.3, 1, 3, 10]
    cs = ax.contour(x * 1e3, z * 1e3, data.filled(np.nan), levels=levels, colors="w", linewidths=0.8)
    ax.clabel(cs, fmt="%g mm", fontsize=7)
    fig.colorbar(im, ax=ax, label="position bound (mm)")
    ax.set(
        xlabel="x (mm), y = 0",
        ylabel="height z (mm)",
        title="CRLB of one marker's position (axis +z, median-frequency marker, 40 dB reference SNR)",
    )
    return save_figure(fig, path)


#: The SNR figure's colour and line style of each estimator and bound (a data table).
SNR_STYLES = {
    "cnn": ("tab:blue", "o-"),
    "cnn_400_epochs": ("tab:blue", "s"),
    "two_step": ("tab:orange", "o-"),
    "direct_fit": ("tab:green", "o-"),
    "bound_frame": ("k", "--"),
    "bound_window": ("k", "-"),
    "bound_window_static": ("0.5", ":"),
}


def plot_error_against_snr(report: dict, paper_medians: dict, measures: Sequence[str], path: Path) -> Path:
    """Median errors of every estimator against the reference SNR (dB), one panel per measure, paper as lines."""
    fig, axes = new_figure(1, len(measures), figsize=(4.2 * len(measures), 4))
    snr = [lv["snr_db"] for lv in report["levels"]]
    for ax, measure in zip(axes, measures):
        label, k = MEASURES[measure].label, MEASURES[measure].scale
        for name, (color, style) in SNR_STYLES.items():
            pts = [
                (lv["snr_db"], lv["estimators"][name][measure]["median"] * k)
                for lv in report["levels"]
                if name in lv["estimators"]
            ]
            if pts:
                ax.plot(*zip(*pts), style, color=color, label=name.replace("_", " "), ms=4)
        ax.axhline(paper_medians[measure] * k, color="tab:red", lw=1, label="paper's median")
        ax.set(yscale="log", xlabel="reference SNR (dB)", ylabel=f"median {label}", xticks=snr)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle("paper evaluation session: error against SNR")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_sweep_histories(histories: dict, path: Path) -> Path:
    """Held-out loss per epoch of each level's palm and fingers models (the shortened schedule's convergence)."""
    fig, axes = new_figure(1, 2, figsize=(9, 3.8), sharey=False)
    for ax, part in zip(axes, ("palm", "fingers")):
        for level, parts in histories.items():
            if part in parts:
                ax.plot(parts[part]["epoch"], parts[part]["val_loss"], label=f"{level:g} dB")
        ax.set(title=f"{part}: held-out loss (MAE, normalised)", xlabel="epoch", yscale="log")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_distortion_errors(report: dict, path: Path) -> Path:
    """Median palm error of every estimator against each object's size or distance, one panel per group."""
    groups = [g for g in dict.fromkeys(c["group"] for c in report["conditions"]) if g != "none"]
    clean = next(c for c in report["conditions"] if c["group"] == "none")
    names = list(clean["estimators"])
    cols = 4
    rows = -(-len(groups) // cols)
    fig, axes = new_figure(rows, cols, figsize=(4.0 * cols, 3.3 * rows), squeeze=False)
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, group in zip(axes.ravel(), groups):
        rows_ = [c for c in report["conditions"] if c["group"] == group]
        x = [c["value"] for c in rows_]
        for k, name in enumerate(names):
            ax.plot(
                x,
                [c["estimators"][name]["palm_position_m"] * 1e3 for c in rows_],
                "o-",
                color=colors[k % 10],
                label=name,
                ms=4,
            )
            ax.axhline(clean["estimators"][name]["palm_position_m"] * 1e3, color=colors[k % 10], lw=0.8, ls=":")
        ax.set(title=group, xlabel=rows_[0]["unit"], ylabel="median palm error (mm)", yscale="log")
        ax.grid(alpha=0.3, which="both")
    for ax in axes.ravel()[len(groups) :]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("paper motion with objects: median palm error (dotted: the same motion without the object)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_optical_losses(report: dict, path: Path) -> Path:
    """Fraction of frames Leap Motion and OptiTrack would lose in each condition, beside the magnetic estimators'
    failed fraction."""
    conds = report["conditions"]
    names = list(conds[0]["estimators"])
    y = np.arange(len(conds))
    fig, ax = new_figure(figsize=(9, 0.32 * len(conds) + 1.5))
    series = {
        "Leap Motion (a fingertip hidden)": [c["optical"]["leap_lost_fraction"] for c in conds],
        "OptiTrack (rigid body hidden)": [c["optical"]["optitrack_lost_fraction"] for c in conds],
    }
    series.update({f"{n}: palm error > 5 mm": [c["estimators"][n]["failed_fraction"] for c in conds] for n in names})
    height = 0.8 / len(series)
    for k, (label, values) in enumerate(series.items()):
        ax.barh(y + k * height, values, height, label=label)
    ax.set(yticks=y + 0.4, yticklabels=[c["name"] for c in conds], xlabel="fraction of frames", xlim=(0, 1))
    ax.invert_yaxis()
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_roc(curves: dict, threshold: float, path: Path) -> Path:
    """ROC curves (false alarms on clean sessions, detection of bad frames) of the field-consistency score."""
    fig, ax = new_figure(figsize=(5.5, 4.5))
    for label, (fpr, tpr) in curves.items():
        ax.plot(fpr, tpr, label=label, lw=1.2, ls="-" if label.endswith("shifted") else "--")
    ax.axvline(0.02, color="gray", lw=0.8, ls=":", label="2 % false alarms")
    ax.set(
        xscale="log",
        xlim=(1e-4, 1),
        ylim=(0, 1),
        xlabel="false alarms (clean sessions)",
        ylabel="detection",
        title=f"field-consistency score (threshold {threshold})",
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_error_cdfs(errors: dict, path: Path, title: str) -> Path:
    """Fig. 5-style CDFs of one recording's errors (maghand.metrics.per_frame_errors of its scored frames): palm
    position, palm rotation (the paper's quaternion distance), finger angles, each with its median and the
    paper's, and the finger angles of each finger."""
    from maghand.report import PAPER_MEASURES, PAPER_MEDIANS

    fig, axes = new_figure(1, 4, figsize=(18, 4))
    for ax, key in zip(axes, PAPER_MEASURES):
        measure = MEASURES[key]
        values = np.asarray(errors[key]) * measure.scale
        median = float(np.median(values))
        _cdf(ax, values, "this recording")
        ax.axvline(median, color="k", lw=0.8, ls=":", label=f"median {measure.show(median / measure.scale)}")
        paper = PAPER_MEDIANS[key] * measure.scale
        ax.axvline(paper, color="tab:red", lw=0.8, ls="--", label=f"paper's median {paper:.3g}")
        ax.set(title=measure.name, xlabel=measure.label, ylabel="fraction of frames", ylim=(0, 1))
    fingers = np.asarray(errors["finger_angle_deg"])
    for i, finger in enumerate(FINGERS):
        _cdf(
            axes[3], fingers[:, 5 * i : 5 * i + 5], f"{finger} (median {np.median(fingers[:, 5 * i : 5 * i + 5]):.3g})"
        )
    axes[3].set(title="finger angles, per finger", xlabel=MEASURES["finger_angle_deg"].label, ylim=(0, 1))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_session(
    time_s: np.ndarray, pose: np.ndarray, valid: np.ndarray, path: Path, title: str, **series: Any
) -> Path:
    """A session over time (s): palm position (mm) and the finger angles named in ``angles`` (degrees), with
    invalid frames shaded; then valid, and each per-frame series given and present: ``truth`` (N, 32, drawn
    dashed), ``residual`` (reduced chi-square), ``position_std_m`` (m, shown in mm), ``latency_ms`` (ms)."""
    from maghand.pose import FINGER_NAMES

    angles = series.pop("angles", ("index_proximal_flexion", "middle_proximal_flexion"))
    truth = series.pop("truth", None)
    t = np.asarray(time_s, dtype=float)
    valid = np.asarray(valid, bool)
    shown = {
        "residual": ("residual (reduced χ²)", 1.0, "log"),
        "position_std_m": ("palm position std (mm)", 1e3, "log"),
        "latency_ms": ("latency (ms)", 1.0, "linear"),
    }
    extra = [k for k in shown if series.get(k) is not None and np.isfinite(np.asarray(series[k], float)).any()]
    heights = [2.0, 2.0, 0.6] + [1.2] * len(extra)
    fig, axes = new_figure(
        len(heights), 1, figsize=(11, 1.6 * sum(heights) + 1), sharex=True, squeeze=False, height_ratios=heights
    )
    axes = axes[:, 0]
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, axis in enumerate("xyz"):
        axes[0].plot(t, pose[:, k] * 1e3, color=colors[k], lw=0.9, label=f"palm {axis}")
        if truth is not None:
            axes[0].plot(t, truth[:, k] * 1e3, color=colors[k], lw=0.7, ls="--")
    axes[0].set(ylabel="palm position (mm)")
    for k, name in enumerate(angles):
        column = 7 + FINGER_NAMES.index(name)
        axes[1].plot(t, pose[:, column], color=colors[k % 10], lw=0.9, label=name.replace("_", " "))
        if truth is not None:
            axes[1].plot(t, truth[:, column], color=colors[k % 10], lw=0.7, ls="--")
    axes[1].set(ylabel="finger angle (°)")
    for ax in axes[:2]:
        ax.fill_between(t, 0, 1, where=~valid, transform=ax.get_xaxis_transform(), color="tab:red", alpha=0.12, lw=0)
        ax.legend(fontsize=7, loc="upper right", ncol=3)
    axes[2].step(t, valid.astype(int), where="post", color="k", lw=0.9)
    axes[2].set(ylabel="valid", yticks=[0, 1], yticklabels=["no", "yes"], ylim=(-0.2, 1.2))
    for ax, key in zip(axes[3:], extra):
        label, scale, yscale = shown[key]
        ax.plot(t, np.asarray(series[key], float) * scale, color="0.2", lw=0.8)
        ax.set(ylabel=label, yscale=yscale)
    axes[-1].set(xlabel="time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(
        title + ("  (dashed: ground truth; shaded: not valid)" if truth is not None else "  (shaded: not valid)")
    )
    fig.tight_layout()
    return save_figure(fig, path)
