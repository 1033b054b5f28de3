"""Candidate generalist architectures on one short schedule, scored on the fixed validation set.

    python reproduce/architectures.py                 # writes results/general/architectures.{json,md}
    python reproduce/architectures.py --batches 300   # a shorter probe

Each candidate trains from the same seed on the same stream (configs/general.yaml,
``--batches`` batches, cosine schedule) and is scored on the same validation
windows: medians of palm position error (mm), palm rotation error (degrees),
finger angle error (degrees), with the training speed in windows/s.
"""

from __future__ import annotations

from maghand.cli.boundary import error_boundary
from maghand.cli.options import positive_int

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

from maghand import logs
from maghand.config import load_config
from maghand.io.outputs import write_text_atomically
from maghand.report import HEADLINE, MEASURES, table

CANDIDATES = {
    "paper": {"architecture": "paper"},
    "scale_free": {"architecture": "scale_free"},
    "scale_free_narrow": {"architecture": "scale_free", "conv_filters": [128, 256, 256, 256]},
    "per_marker": {"architecture": "per_marker"},
    "per_marker_narrow": {"architecture": "per_marker", "marker_filters": [16, 32, 64, 64], "marker_units": 128},
}


@error_boundary("architectures.py")
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=Path("configs/general.yaml"))
    parser.add_argument("--batches", type=positive_int, default=1000, help="training batches per candidate")
    parser.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    parser.add_argument("--out", type=Path, default=Path("results/general"))
    logs.add_arguments(parser)
    args = parser.parse_args(argv)
    logs.configure(args.verbose, args.quiet, None, tensorflow=True)
    from maghand.net import generalist

    base = load_config(args.config)
    rows = {}
    for name in args.candidates:
        config = copy.deepcopy(base)
        config["model"].update(CANDIDATES[name])
        config["stream"]["batches_per_epoch"] = args.batches // 4
        config["training"]["epochs"] = 4
        config["training"]["warmup_batches"] = min(config["training"]["warmup_batches"], args.batches // 10)
        with tempfile.TemporaryDirectory() as tmp:
            started = time.monotonic()
            generalist.train_general(config, Path(tmp) / "m", Path(tmp) / "r", verbose=0)
            seconds = time.monotonic() - started
            import pandas as pd

            history = pd.read_csv(Path(tmp) / "r" / "history_general.csv")
        last = history.iloc[-1]
        batch = config["stream"]["clips_per_batch"] * config["stream"]["windows_per_clip"]
        rows[name] = {
            "model": config["model"],
            "batches": args.batches,
            "windows": args.batches * batch,
            "seconds": round(seconds, 1),
            "windows_per_s": round(args.batches * batch / seconds, 1),
            **{k: float(last[k]) for k in HEADLINE},
            "curve": history[["windows_seen", *HEADLINE]].to_dict("list"),
        }
        shown = " / ".join(MEASURES[k].show(rows[name][k]) for k in HEADLINE)
        print(
            f"{name}: {shown} (palm mm / rotation ° / fingers °) in {seconds:.0f} s "
            f"({rows[name]['windows_per_s']} windows/s)",
            flush=True,
        )
    args.out.mkdir(parents=True, exist_ok=True)
    write_text_atomically((args.out / "architectures.json"), json.dumps(rows, indent=2))
    lines = table(
        ["candidate", *(MEASURES[k].label for k in HEADLINE), "windows/s"],
        [[k, *(MEASURES[m].show(r[m]) for m in HEADLINE), r["windows_per_s"]] for k, r in rows.items()],
    )
    write_text_atomically((args.out / "architectures.md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
