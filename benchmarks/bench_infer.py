"""Inference side by side: the SavedModel, LiteRT and ONNX Runtime, single windows and batches, both models.

    python benchmarks/bench_infer.py [--run paper] [--calls 500]

For each runtime the run has (maghand.net.runtimes), in one process and one
run: the median and p99 latency of one (1, 6, M, 32) window through the
runtime's single-window path (the adapter's), the batched windows/s, and both
as ratios to the SavedModel measured beside them; then the FLOPs per window
and the measured float32 matmul peak with the throughput floor it implies.
The runtimes are interleaved in rounds, so a load change on the machine
falls on all of them alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


import numpy as np
from _common import matmul_peak_gflops, median_time


def meta_shape(run: Path) -> tuple:
    import json

    return tuple(json.loads((run / "metadata.json").read_text())["input_shape"])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default="paper")
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--batch", type=int, default=256)
    args = parser.parse_args(argv)
    import keras
    import tensorflow as tf

    import maghand.net.layers  # noqa: F401
    from maghand.net.model import flops_per_window

    run = args.models_dir / args.run
    if not (run / "savedmodel").exists():
        print(f"{run}/savedmodel not found: train it first (python reproduce/train.py [--quick])")
        return 2
    keras_files = [run / f"{p}.keras" for p in ("palm", "fingers")]
    if all(f.exists() for f in keras_files):
        flops = sum(flops_per_window(keras.saving.load_model(f)) for f in keras_files)
    else:  # a clone holds only the SavedModel: rebuild the architecture from the run's configuration
        import json

        from maghand.net.model import build_network

        meta = json.loads((run / "metadata.json").read_text())
        _, markers, _ = meta["input_shape"]
        flops = sum(
            flops_per_window(
                build_network(meta["config"]["model"], n, markers, meta["config"]["preprocess"]["history"], "net")
            )
            for n in (7, 25)
        )
    from maghand.net.runtimes import available, open_runtime

    rng = np.random.default_rng(0)
    window = rng.normal(size=(6, *meta_shape(run)[1:])).astype("float32") * 1e-3
    batch = rng.normal(size=(args.batch, 6, *meta_shape(run)[1:])).astype("float32") * 1e-3
    saved = tf.saved_model.load(str(run / "savedmodel"))  # the graph as exported (trusted: our own run)
    one = tf.constant(window[None])

    def savedmodel_one():
        saved.serve(one)["finger_angles"].numpy()

    single = {"savedmodel": savedmodel_one}
    batched = {"savedmodel": lambda: saved.serve(tf.constant(batch))["finger_angles"].numpy()}
    for kind in [k for k in available(run) if k != "tf"]:
        runtime = open_runtime(run, kind)
        single[kind] = (lambda r: lambda: r.pose(window))(runtime)
        batched[kind] = (lambda r: lambda: r.serve(batch))(runtime)
    for fn in single.values():
        for _ in range(20):
            fn()
    latencies = {name: [] for name in single}
    rounds = 10
    for _ in range(rounds):  # interleaved: each runtime sees the same machine state
        for name, fn in single.items():
            for _ in range(args.calls // rounds):
                start = time.perf_counter()
                fn()
                latencies[name].append(time.perf_counter() - start)
    rates = {name: args.batch / median_time(fn, 5, warmup=2)[0] for name, fn in batched.items()}
    peak = matmul_peak_gflops()
    print(f"run {run}: {flops / 1e6:.1f} MFLOP per window through both models")
    base = np.median(latencies["savedmodel"])
    print(
        f"{'runtime':<11} {'single median':>14} {'p99':>9} {'x SavedModel':>13} {'batched/s':>11} {'x SavedModel':>13}"
    )
    for name in single:
        lat = np.array(latencies[name]) * 1e3
        print(
            f"{name:<11} {np.median(lat):11.3f} ms {np.percentile(lat, 99):6.2f} ms {base * 1e3 / np.median(lat):12.2f}x "
            f"{rates[name]:11,.0f} {rates[name] / rates['savedmodel']:12.2f}x"
        )
    best = max(rates.values())
    print(
        f"TensorFlow float32 matmul rate {peak:.0f} GFLOP/s -> {peak * 1e9 / flops:,.0f} windows/s at that rate; the fastest batched "
        f"runtime reaches {best * flops / 1e9 / peak:.0%} of it (another runtime's kernels can exceed it)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
