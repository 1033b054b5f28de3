"""The whole test suite with busy processes beside it: a good change must not be rejected by a busy machine.

    python -m benchmarks.suite_under_load                 # three runs beside two busy processes
    python -m benchmarks.suite_under_load --runs 1 --busy 3 -- -x tests/test_live_e2e.py

Run it with ``-m`` from the repository root: its busy processes are the tests' own (tests/load.py), which the
installed package does not hold.
Each run starts ``--busy`` processes that spin on the CPU for the whole run (tests/load.py), runs
``python -m pytest -q`` (plus anything after ``--``) and prints its exit status, the pass/fail line and its wall
time. A benchmark, not part of CI; the timing is reported, never judged.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from tests.load import busy_processes

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--busy", type=int, default=2, help="busy processes beside each run")
    parser.add_argument("pytest_args", nargs="*", help="after --: passed to pytest")
    args = parser.parse_args(argv)
    failed = 0
    for run in range(1, args.runs + 1):
        started = time.monotonic()
        with busy_processes(args.busy):
            done = subprocess.run(
                [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args.pytest_args],
                cwd=ROOT,
                capture_output=True,
                text=True,
            )
        lines = [line for line in done.stdout.strip().splitlines() if line.strip()]
        summary = lines[-1] if lines else done.stderr.strip()[-200:]
        failures = [line for line in lines if line.startswith("FAILED")]
        failed += done.returncode != 0
        print(
            f"run {run}: exit {done.returncode} in {(time.monotonic() - started) / 60:.1f} min with {args.busy} busy "
            f"processes: {summary}",
            flush=True,
        )
        for line in failures:
            print(f"    {line}")
    print(f"{args.runs - failed} of {args.runs} runs passed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
