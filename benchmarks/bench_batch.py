"""Benchmark: `evade batch` wall time over N simulated drives with 1 and 2 worker processes.

    python benchmarks/bench_batch.py [--drives 20] [--duration 20] [--stages nav,vse,control]

Target (issue 9): wall time with 2 workers <= 0.6 x the wall time with 1 on this 2-core machine.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from evade.cli.main import main

SCENARIO = Path(__file__).resolve().parents[1] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"


def run() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=int, default=20)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--stages", default="nav,vse,control")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="evade-bench-batch-"))
    drives = work / "drives"
    drives.mkdir()
    for seed in range(args.drives):
        main(["-q", "simulate", str(SCENARIO), "-o", str(drives / f"d{seed:02d}.mcap"), "--seed", str(seed),
              "--duration", str(args.duration)])
    # warm the numba cache so neither run pays compilation
    main(["-q", "batch", str(drives / "d00.mcap"), "-o", str(work / "warm"), "--stages", args.stages, "--force"])
    walls = {}
    for jobs in (1, 2):
        out = work / f"out{jobs}"
        t0 = time.perf_counter()
        rc = main(["-q", "batch", str(drives), "-o", str(out), "-j", str(jobs), "--stages", args.stages, "--force"])
        walls[jobs] = time.perf_counter() - t0
        print(f"jobs={jobs}: {walls[jobs]:.1f} s wall for {args.drives} drives of {args.duration:.0f} s (exit {rc})")
    print(f"ratio 2 workers / 1 worker: {walls[2] / walls[1]:.2f} (target <= 0.6)")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    run()
