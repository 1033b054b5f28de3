"""Shared helpers of the benchmarks: timing medians and this machine's float32 matmul peak."""

from __future__ import annotations

import os
import statistics
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from maghand.logs import cpu_model  # noqa: E402,F401  (re-exported for the benchmarks)


def median_time(fn, repeats: int, warmup: int = 1) -> tuple[float, list[float]]:
    """Median wall time (s) of ``fn()`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def matmul_peak_gflops(n: int = 2048, repeats: int = 7) -> float:
    """Measured float32 matrix-multiply rate (GFLOP/s) of TensorFlow on this machine (median)."""
    import tensorflow as tf

    a = tf.random.normal((n, n))
    b = tf.random.normal((n, n))
    matmul = tf.function(lambda: tf.reduce_sum(tf.matmul(a, b)))
    seconds, _ = median_time(lambda: matmul().numpy(), repeats, warmup=2)
    return 2 * n**3 / seconds / 1e9


def process_cpu_s(pid: int) -> float:
    """CPU time (user + system, s) a running process has used so far (Linux /proc)."""
    from pathlib import Path

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
