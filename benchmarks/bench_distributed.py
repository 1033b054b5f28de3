"""The generalist trained on two replicas (tf.distribute MirroredStrategy over two logical CPUs) beside one device:
the same global batches, so the loss curves should agree; prints both and their largest relative difference.

    python benchmarks/bench_distributed.py          # two --quick generalist runs (about a minute on 2 cores)

A pipeline check moved out of the test suite (it trains twice): run it after a change to the training loop,
the strategy set-up or the data pipeline.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def train(base: Path, name: str, *extra: str) -> tuple[pd.DataFrame, dict]:
    """One quick generalist run; its loss history and metadata."""
    cmd = [sys.executable, "reproduce/train.py", "--config", "configs/general.yaml", "--quick", "--run", name]
    cmd += ["--models-dir", str(base / "m"), "--results-dir", str(base / "r"), "--progress", "0", *extra]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        sys.exit(f"{name}: train.py failed:\n{done.stderr[-3000:]}")
    meta = json.loads((base / "m" / name / "metadata.json").read_text())
    return pd.read_csv(base / "r" / name / "history_general.csv"), meta


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        single, meta1 = train(Path(tmp), "one")
        mirrored, meta2 = train(Path(tmp), "two", "--strategy", "mirrored", "--cpu-devices", "2")
    print(f"replicas: {meta1['training_data']['replicas']} and {meta2['training_data']['replicas']}")
    for column in ("loss", "val_loss"):
        rel = np.abs(mirrored[column] - single[column]) / np.abs(single[column])
        print(f"{column}: one device {single[column].round(4).tolist()}")
        print(
            f"{column}: mirrored   {mirrored[column].round(4).tolist()}  (largest relative difference {rel.max():.3%})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
