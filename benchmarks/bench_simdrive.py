"""Benchmark: the sensor models and the drive writer of the simulator (evade.sim.sensors,
evade.formats.simdrive), independent of the plant.

A closed-form circle drive (kinematic_circle_block) at the plant rate of the simulator (500 Hz)
is fed to the SensorSuite in 1 s blocks (as simulate() does open loop), then written as an MCAP.
Prints: sensor time per simulated minute, write time, file size per minute. With --scenario, also
the real simulator on that scenario: plant alone (simulate(sensors=False)), plant + sensors, and
write_drive. Usage:

    /work/venv/bin/python benchmarks/bench_simdrive.py [--minutes 10] [--scenario sample_logs/scenarios/dlc_manual_1g.toml]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import pandas as pd

from evade.formats.simdrive import write_drive
from evade.profile import defaults
from evade.sim.sensors import SensorSuite, kinematic_circle_block


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--plant-hz", type=float, default=500.0)
    ap.add_argument("--block-s", type=float, default=1.0)
    ap.add_argument("--scenario", default=None, help="also time evade.sim.simulate on this scenario")
    a = ap.parse_args()
    if a.scenario:
        bench_scenario(Path(a.scenario))
    dur = a.minutes * 60.0
    blk = kinematic_circle_block(dur, rate_hz=a.plant_hz, radius_m=80.0)
    n_block = int(a.block_s * a.plant_hz)
    suite = SensorSuite({}, None, np.random.default_rng(0))
    parts: dict[str, list] = {}
    # blocks as simulate() hands them over: fresh DataFrames (slicing is not part of the figure)
    blocks = [blk.iloc[i:i + n_block].copy() for i in range(0, len(blk), n_block)]
    t0 = time.perf_counter()
    for b in blocks:
        for k, v in suite.sample(b).items():
            parts.setdefault(k, []).append(v)
    t1 = time.perf_counter()
    streams = {k: pd.concat(v, ignore_index=True) for k, v in parts.items()}
    truth = blk.iloc[::5].rename(columns={"t_log": "t"}).reset_index(drop=True)
    out = types.SimpleNamespace(streams=streams, truth=truth, seed=0)
    scen = types.SimpleNamespace(name="bench", profile=defaults(), sensors={})
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        t2 = time.perf_counter()
        write_drive(out, scen, path)
        t3 = time.perf_counter()
        size = path.stat().st_size
    rows = sum(len(v) for v in streams.values())
    print(f"simulated drive: {a.minutes:.1f} min, plant {a.plant_hz:.0f} Hz in {a.block_s:g} s blocks, "
          f"{len(blk)} plant rows -> {rows} sensor rows")
    print(f"sensors: {t1 - t0:.2f} s total, {(t1 - t0) / a.minutes:.3f} s per simulated minute, "
          f"{len(blk) / (t1 - t0) / 1e6:.2f} M plant rows/s")
    print(f"write_drive: {t3 - t2:.2f} s total, {(t3 - t2) / a.minutes:.3f} s per simulated minute")
    print(f"file: {size / 1e6:.2f} MB, {size / 1e6 / a.minutes:.2f} MB per minute (truth at 100 Hz included)")


def bench_scenario(path: Path) -> None:
    from evade.sim import load_scenario, simulate

    scen = load_scenario(path.read_text(encoding="utf-8"), source=str(path))
    simulate(scen, seed=0)                     # compile (numba cache) outside the figures
    t0 = time.perf_counter()
    simulate(scen, seed=0, sensors=False)
    t1 = time.perf_counter()
    out = simulate(scen, seed=0)
    t2 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        write_drive(out, scen, Path(d) / "s.mcap")
        t3 = time.perf_counter()
        size = (Path(d) / "s.mcap").stat().st_size
    print(f"scenario {scen.name} ({scen.duration_s:.0f} s): plant alone {t1 - t0:.2f} s, plant + sensors "
          f"{t2 - t1:.2f} s (sensors {t2 - t1 - (t1 - t0):.2f} s), write_drive {t3 - t2:.2f} s, {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
