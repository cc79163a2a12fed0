"""Replay speed of the navigation filter (evade.nav.run_nav): real-time factor per delay mode.

    /work/venv/bin/python benchmarks/bench_nav.py [--minutes 10] [--gnss-hz 5 10] [--repeat 3]

A synthetic straight drive (100 Hz IMU with white noise, GNSS with 0.18 s delay) of the given
length is replayed once to warm the numba cache, then ``--repeat`` times per configuration; the
best run is reported as drive seconds per wall-clock second (the target is >= 500x on one core)
and as microseconds per IMU sample. With ``--sim`` the simulated manual double lane change
(evade.sim, sample_logs/scenarios/dlc_manual_1g.toml) is timed as well.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd

from evade.geo import dcm_from_euler, earth_rate_n, geodetic_add_ned, normal_gravity
from evade.nav import run_nav
from evade.profile import defaults
from evade.runlog import RunLog


def synthetic_drive(minutes: float, gnss_hz: float, seed: int = 0) -> dict[str, pd.DataFrame]:
    rng = np.random.default_rng(seed)
    lat0, lon0, h0, yaw, speed = math.radians(50.78), math.radians(6.07), 200.0, math.radians(30.0), 15.0
    n = int(minutes * 60 * 100) + 1
    t = np.arange(n) * 0.01
    R = dcm_from_euler(0.0, 0.0, yaw)
    f = -R.T @ np.array([0.0, 0.0, normal_gravity(lat0, h0)])
    w = R.T @ earth_rate_n(lat0)
    imu = pd.DataFrame({"t": t, **{c: f[i] + rng.normal(0, 0.02, n) for i, c in enumerate(("f_x", "f_y", "f_z"))},
                        **{c: w[i] + rng.normal(0, 0.003, n) for i, c in enumerate(("w_x", "w_y", "w_z"))}})
    tg = np.arange(1, int(minutes * 60 * gnss_hz)) / gnss_hz
    v = speed * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    rows = []
    for tv in tg:
        lat, lon, h = geodetic_add_ned(lat0, lon0, h0, v * tv + rng.normal(0, 0.5, 3))
        vel = v + rng.normal(0, 0.05, 3)
        rows.append((tv, tv + 0.18 + rng.uniform(-0.01, 0.01), lat, lon, h, *vel, yaw, 3, 10, True))
    gnss = pd.DataFrame(rows, columns=["t_valid", "t_avail", "lat", "lon", "height", "vel_n", "vel_e", "vel_d",
                                       "course", "fix_type", "num_sv", "valid"])
    flag = (t > 0.5 * t[-1]) & (t < 0.5 * t[-1] + 6.0)
    commands = pd.DataFrame({"t": t, "steer_angle_ref": 0.0, "accel_ref": 0.0, "maneuver_active": flag})
    return {"imu": imu, "gnss": gnss, "commands": commands}


def time_run(tables, profile, repeat: int) -> tuple[float, float]:
    """Best wall-clock and best CPU (process) time of ``repeat`` runs [s]. On a shared machine the
    CPU time is the figure to compare with the one-core target."""
    best_wall = best_cpu = math.inf
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        run_nav(tables, profile, RunLog())
        best_wall = min(best_wall, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return best_wall, best_cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--gnss-hz", type=float, nargs="+", default=[5.0, 10.0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sim", action="store_true", help="also time the simulated dlc_manual_1g drive")
    args = ap.parse_args()
    prof = defaults()
    print(f"{'drive':<28} {'delay_mode':<10} {'wall [s]':>9} {'RTF wall':>9} {'cpu [s]':>8} {'RTF cpu':>8} "
          f"{'us/IMU cpu':>10}")
    for hz in args.gnss_hz:
        tables = synthetic_drive(args.minutes, hz)
        run_nav(tables, prof, RunLog())       # numba cache load / compile
        n = len(tables["imu"])
        dur = float(tables["imu"]["t"].iloc[-1] - tables["imu"]["t"].iloc[0])
        for mode in ("ignore", "approx", "reprocess"):
            wall, cpu = time_run(tables, prof.with_set([f"nav.delay_mode={mode}"]), args.repeat)
            print(f"{f'synthetic {args.minutes:g} min, GNSS {hz:g} Hz':<28} {mode:<10} {wall:9.3f} {dur / wall:9.0f} "
                  f"{cpu:8.3f} {dur / cpu:8.0f} {cpu / n * 1e6:10.1f}")
    if args.sim:
        from evade.sim import load_scenario, simulate
        from evade.sim.sensors import canonical_tables
        path = Path(__file__).resolve().parents[1] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"
        out = simulate(load_scenario(path.read_text(), source=str(path)), seed=1)
        tables = canonical_tables(out.streams)
        run_nav(tables, prof, RunLog())
        n = len(tables["imu"])
        dur = float(tables["imu"]["t"].iloc[-1] - tables["imu"]["t"].iloc[0])
        for mode in ("ignore", "approx", "reprocess"):
            wall, cpu = time_run(tables, prof.with_set([f"nav.delay_mode={mode}"]), max(args.repeat, 5))
            print(f"{'sim dlc_manual_1g (24 s)':<28} {mode:<10} {wall:9.3f} {dur / wall:9.0f} {cpu:8.3f} "
                  f"{dur / cpu:8.0f} {cpu / n * 1e6:10.1f}")


if __name__ == "__main__":
    main()
