"""The symmetry study: one-condition training, augmented training and the all-conditions reference, on all 8 conditions.

    maghand simulate --conditions --frames 5120 --seed 1000 --out data/all8   # reference training data
    python reproduce/train.py --run paper_d4 --augment d4 --epochs E
    python reproduce/train.py --run all8 --data data/all8/*.h5 --epochs E
    python reproduce/evaluate.py --conditions --run paper    # then --run paper_d4 and --run all8
    python reproduce/symmetry.py                             # -> results/symmetry/

Reads results/<run>/conditions.json of each run and writes results/symmetry/README.md and symmetry.png.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary

import argparse
import json
import sys
from pathlib import Path


import numpy as np

from maghand import logs
from maghand.io.outputs import replaced_atomically, write_text_atomically
from maghand.report import HEADLINE, MEASURES, table

LABELS = {
    "paper": "paper run (right hand, -y edge)",
    "paper_d4": "same, trained with d4 augmentation",
    "all8": "reference: trained on all 8 conditions",
}


@error_boundary("symmetry.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", default=["paper", "paper_d4", "all8"])
    parser.add_argument("--results-dir", type=Path, default=Path("results"))
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--out", type=Path, default=Path("results/symmetry"))
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    tables = {}
    for run in args.runs:
        path = args.results_dir / run / "conditions.json"
        if path.exists():
            tables[run] = json.loads(path.read_text())["medians"]
        else:
            print(f"skipping {run}: {path} missing (python reproduce/evaluate.py --conditions --run {run})")
    if not tables:
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    figure(tables, args.out / "symmetry.png")
    write_text_atomically(args.out / "README.md", readme(tables, args.models_dir))
    print(f"wrote {args.out}/README.md")
    return 0


def readme(tables: dict, models_dir: Path) -> str:
    """results/symmetry/README.md: each run's training, then one table per measure (condition x run)."""
    conditions = list(next(iter(tables.values())))
    lines = [
        "# Both hands, every entry edge",
        "",
        "Written by `reproduce/symmetry.py`: median errors on 8 simulated "
        "evaluation sessions (498 frames each, against the recorded ground truth), one per hand and entry edge.",
        "",
    ]
    for run in tables:
        meta_path = models_dir / run / "metadata.json"
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            data = meta["training_data"]
            lines.append(
                f"- `{run}`: {meta['config']['training']['epochs']} epochs, {data['train_windows']} training "
                f"windows (augmentation: {data.get('augmentation', 'none')}), "
                f"batch {meta['config']['training']['batch_size']}."
            )
    lines.append("")
    for key in HEADLINE:
        lines += [
            f"## {MEASURES[key].label}",
            "",
            *table(
                ["condition", *(LABELS.get(r, r) for r in tables)],
                [[cond, *(MEASURES[key].show(tables[r][cond][key]) for r in tables)] for cond in conditions],
            ),
            "",
        ]
    return "\n".join(lines + ["![symmetry](symmetry.png)", ""])


def figure(tables: dict, path: Path) -> None:
    """One log-scale bar panel per measure: each run's median on each condition."""
    from maghand.plots import new_figure

    conditions = list(next(iter(tables.values())))
    fig, axes = new_figure(1, len(HEADLINE), figsize=(6 * len(HEADLINE), 4.5))
    width = 0.8 / len(tables)
    for ax, key in zip(axes, HEADLINE):
        label = MEASURES[key].label
        for i, run in enumerate(tables):
            values = [tables[run][c][key] * MEASURES[key].scale for c in conditions]
            ax.bar(np.arange(len(conditions)) + i * width, values, width, label=LABELS.get(run, run))
        ax.set_xticks(np.arange(len(conditions)) + width * (len(tables) - 1) / 2, conditions, rotation=45)
        ax.set(yscale="log", ylabel=f"median {label}", title=label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    with replaced_atomically(path) as partial:
        fig.savefig(partial, dpi=120, format="png")


if __name__ == "__main__":
    sys.exit(main())
