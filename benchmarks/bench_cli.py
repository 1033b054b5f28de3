"""How long each ``maghand SUBCOMMAND --help`` takes, as a user starts it (a new process each time).

    python benchmarks/bench_cli.py              # median of 5 per subcommand
    python benchmarks/bench_cli.py --repeats 9

Target: every subcommand's help in <= 1 s (TensorFlow, magpylib and the compiled kernels are imported only where
a command runs). Prints the CPU model, the median and the slowest run per subcommand; a figure, not a test.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

from _common import cpu_model  # benchmarks/ is the script's folder

from maghand.cli import COMMANDS


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    print(f"CPU: {cpu_model()}")
    print(f"{'command':<28} {'median s':>9} {'max s':>7}")
    for command in [None, *COMMANDS]:
        argv_ = [sys.executable, "-m", "maghand.cli", *([command] if command else []), "--help"]
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            subprocess.run(argv_, check=True, capture_output=True)
            times.append(time.perf_counter() - start)
        print(f"{'maghand ' + (command or '') + ' --help':<28} {statistics.median(times):9.2f} {max(times):7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
