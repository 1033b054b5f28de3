"""Training throughput of the paper's models beside this machine's float32 matmul peak.

    python benchmarks/bench_train.py                       # the configured batch size and XLA setting
    python benchmarks/bench_train.py --sweep               # also batch 32/64/128/256, with and without XLA
    python benchmarks/bench_train.py --bf16                # float32 and mixed_bfloat16 (with Conv2D, and with
                                                           # the convolutions as matmuls) side by side

For each setting: samples/s (median over epochs), FLOPs per training sample
(3x the forward pass: forward, and backward for activations and weights),
achieved GFLOP/s and its fraction of the measured peak, and the projected
time of the paper protocol (400 epochs of 4608 windows + testing, both models).
"""

from __future__ import annotations

import argparse
import sys


import numpy as np
from _common import matmul_peak_gflops, median_time

from maghand.config import load_config

TRAIN_WINDOWS, TEST_WINDOWS = 4608, 512  # the paper protocol's split of 5120 frames


def measure(
    part_outputs: int,
    model_cfg: dict,
    batch: int,
    jit: bool,
    epochs: int,
    policy: str = "float32",
    conv: str = "conv2d",
):
    import keras

    from maghand.net.model import build_network, flops_per_window

    keras.mixed_precision.set_global_policy(policy)  # layers built below compute in this precision
    keras.utils.set_random_seed(0)
    net = build_network({**model_cfg, "conv": conv}, part_outputs, 7, 5, "bench")
    net.compile(keras.optimizers.Adam(1e-3), "mae", jit_compile=jit)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(TRAIN_WINDOWS, 6, 7, 32)).astype("float32")
    y = rng.normal(size=(TRAIN_WINDOWS, part_outputs)).astype("float32")
    seconds, _ = median_time(lambda: net.fit(x, y, batch_size=batch, epochs=1, verbose=0), epochs, warmup=1)
    xt = x[:TEST_WINDOWS]
    test_seconds, _ = median_time(lambda: net.evaluate(xt, y[:TEST_WINDOWS], batch_size=batch, verbose=0), 3)
    return TRAIN_WINDOWS / seconds, 3 * flops_per_window(net), seconds + test_seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--epochs", type=int, default=3, help="timed epochs per setting (median)")
    parser.add_argument("--sweep", action="store_true")
    parser.add_argument(
        "--bf16",
        action="store_true",
        help="also Keras' mixed_bfloat16 policy (bfloat16 compute, float32 weights), with its ratio",
    )
    args = parser.parse_args(argv)
    config = load_config()
    train_cfg = config["training"]
    settings = [(train_cfg["batch_size"], bool(train_cfg.get("jit_compile")))]
    if args.sweep:
        settings = [(b, j) for j in (False, True) for b in (32, 64, 128, 256)]
    peak = matmul_peak_gflops()
    print(f"float32 matmul peak (TensorFlow, 2048^3, median): {peak:.0f} GFLOP/s")
    print(
        f"{'model':8s} {'batch':>5s} {'XLA':>5s} {'samples/s':>10s} {'MFLOP/sample':>13s} {'GFLOP/s':>8s} "
        f"{'of peak':>8s} {'400-epoch h':>11s}"
    )
    # (precision, convolutions, XLA or the setting's own): float32 as configured is the reference of every ratio.
    variants = [("float32", "conv2d", None)]
    if args.bf16:
        variants += [
            ("mixed_bfloat16", "conv2d", None),
            ("mixed_bfloat16", "matmul", False),
            ("float32", "matmul", False),
        ]
    for batch, jit in settings:
        rates = {}
        for policy, conv, variant_jit in variants:
            use_jit = jit if variant_jit is None else variant_jit
            label = f"{policy}, {conv}, XLA {use_jit}"
            total_epoch = 0.0
            for part, outputs in (("palm", 7), ("fingers", 25)):
                rate, flops, epoch_seconds = measure(
                    outputs, config["model"], batch, use_jit, args.epochs, policy, conv
                )
                total_epoch += epoch_seconds
                rates[(part, label)] = rate
                achieved = rate * flops / 1e9
                print(
                    f"{part:8s} {batch:5d} {str(use_jit):>5s} {rate:10.0f} {flops / 1e6:13.1f} {achieved:8.1f} "
                    f"{achieved / peak:8.0%} {400 * epoch_seconds / 3600:11.2f}  {policy} {conv}",
                    flush=True,
                )
            print(f"  -> paper protocol, both models, batch {batch}, {label}: {400 * total_epoch / 60:.0f} min")
            reference = f"float32, conv2d, XLA {jit}"
            if label != reference:
                print(
                    f"  -> {label} / {reference} samples/s (same run): "
                    + ", ".join(
                        f"{part} {rates[(part, label)] / rates[(part, reference)]:.2f}x" for part in ("palm", "fingers")
                    )
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
