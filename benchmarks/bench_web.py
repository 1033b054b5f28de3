"""Does the browser view keep up with the tracker? Frames drawn per second and how far the page is behind.

    python benchmarks/bench_web.py                      # 120 frames/s, 20 s, 3 runs, headless Chromium
    python benchmarks/bench_web.py --rate 240 --estimator refined

Emulator (pty) -> adapter ``--web`` -> Debian's Chromium (headless, playwright). Once a second the page's newest
drawn frame is compared with the adapter's newest JSON line: "behind" is the difference in frames (a page that
fell behind would show it growing). Prints the drawn rate, the median and largest "behind", and the CPU model;
figures, not a test. Needs ``chromium`` on the PATH.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import cpu_model  # benchmarks/ is the script's folder

from maghand.live.testing import start_emulator_and_adapter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the tests' browser (tests/browser.py), which the installed package does not hold
from tests.browser import CHROMIUM, free_port, launch  # noqa: E402


def last_seq(path: Path) -> int | None:
    from maghand.io.outputs import growing_path

    lines = growing_path(path).read_text().splitlines()
    return json.loads(lines[-1])["seq"] if lines else None


def one_run(browser, model: Path, rate: int, seconds: float, estimator: str) -> dict:
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "poses.jsonl"
        emulator, adapter = start_emulator_and_adapter(
            ["--session", "free", "--frames", str(int(rate * (seconds + 3))), "--rate", str(rate)],
            model,
            out,
            ["--estimator", estimator, "--web", str(port)],
        )
        page = browser.new_page(viewport={"width": 1100, "height": 700})
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_function("() => document.getElementById('connection').textContent === 'connected'")
        emulator.stdin.write("go\n")
        emulator.stdin.flush()
        page.wait_for_function("() => window.maghandView.drawn > 10")
        behind, start, drawn0 = [], time.monotonic(), page.evaluate("window.maghandView.drawn")
        while time.monotonic() - start < seconds:
            time.sleep(1.0)
            drawn = page.evaluate("window.maghandView.recent.at(-1).seq")
            newest = last_seq(out)
            if newest is not None:
                behind.append(newest - drawn)
        rate_drawn = (page.evaluate("window.maghandView.drawn") - drawn0) / (time.monotonic() - start)
        page.close()
        adapter.send_signal(signal.SIGINT)
        adapter.communicate(timeout=60)
        emulator.kill()
    return {"drawn_per_s": rate_drawn, "behind_median": float(np.median(behind)), "behind_max": int(np.max(behind))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "general")
    parser.add_argument("--rate", type=int, default=120)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--estimator", default="net")
    args = parser.parse_args(argv)
    if CHROMIUM is None:
        print("no chromium on the PATH (apt-get install chromium)")
        return 2
    from playwright.sync_api import sync_playwright

    print(f"CPU: {cpu_model()}; {args.rate} frames/s, --estimator {args.estimator}, {args.seconds:.0f} s per run")
    print(f"{'run':>3} {'drawn/s':>8} {'behind median (frames)':>23} {'behind max':>10}")
    with sync_playwright() as playwright:
        browser = launch(playwright)
        for k in range(args.runs):
            r = one_run(browser, args.model, args.rate, args.seconds, args.estimator)
            print(f"{k:3d} {r['drawn_per_s']:8.1f} {r['behind_median']:23.1f} {r['behind_max']:10d}", flush=True)
        browser.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
