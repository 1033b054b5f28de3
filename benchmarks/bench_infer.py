"""SavedModel inference: single-window latency and batched throughput through both models.

    python benchmarks/bench_infer.py [--run paper]

Prints the median and p99 latency of one (1, 6, 7, 32) window, the batched
windows/s, the FLOPs per window of both models together, and the measured
float32 matmul peak with the throughput floor it implies.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from _common import matmul_peak_gflops, median_time  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", default="paper")
    parser.add_argument("--models-dir", type=Path, default=Path("models"))
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--batch", type=int, default=1024)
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
        flops = sum(flops_per_window(build_network(meta["config"]["model"], n, markers,
                                                   meta["config"]["preprocess"]["history"], "net"))
                    for n in (7, 25))
    model = tf.saved_model.load(str(run / "savedmodel"))
    rng = np.random.default_rng(0)
    one = tf.constant(rng.normal(size=(1, 6, 7, 32)).astype("float32") * 1e-3)
    for _ in range(20):
        model.serve(one)["finger_angles"].numpy()
    latencies = []
    for _ in range(args.calls):
        start = time.perf_counter()
        model.serve(one)["finger_angles"].numpy()
        latencies.append(time.perf_counter() - start)
    latencies = np.array(latencies) * 1e3
    batch = tf.constant(rng.normal(size=(args.batch, 6, 7, 32)).astype("float32") * 1e-3)
    seconds, _ = median_time(lambda: model.serve(batch)["finger_angles"].numpy(), 7, warmup=2)
    peak = matmul_peak_gflops()
    print(f"run {run}: {flops / 1e6:.1f} MFLOP per window through both models")
    print(f"single window latency: median {np.median(latencies):.2f} ms, p99 {np.percentile(latencies, 99):.2f} ms "
          f"({args.calls} calls)")
    rate = args.batch / seconds
    print(f"batched ({args.batch} windows): {rate:,.0f} windows/s = {rate * flops / 1e9:.0f} GFLOP/s")
    print(f"float32 matmul peak {peak:.0f} GFLOP/s -> floor {peak * 1e9 / flops:,.0f} windows/s; "
          f"achieved {rate * flops / 1e9 / peak:.0%} of peak")
    return 0


if __name__ == "__main__":
    sys.exit(main())
