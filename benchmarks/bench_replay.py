"""Benchmark: the whole `evade replay` and its parts on long simulated drives, to see the cost grow
linearly with the drive's length (issue 19).

Simulates, once, a drive of each length on a closed oval circuit (20 m/s, one manoeuvre flag so the
planner and the MPC run once) with `evade simulate` into the cache folder, then replays each in a
fresh process, ``--repeat`` times, and prints the median per part: process start-up and imports,
decoding the drive, each stage (navigation, state estimator, control), metrics and the run
directory, the report, and the whole command's wall time, each as a real-time factor (drive
seconds / wall seconds), with the CPU time (user + system) and the peak resident memory
(ru_maxrss), its system time and its minor page faults. The first replay of each drive is a warm-up (kernels loaded or compiled) and is not counted.

    python benchmarks/bench_replay.py                       # 10 min and 1 h drives
    python benchmarks/bench_replay.py --four-hours          # and a 4 h one
    python benchmarks/bench_replay.py --minutes 2 --repeat 1 --no-report

Targets (issue 19, one core for one drive): whole replay of a one-hour drive >= 300x real time,
the stages alone >= 1000x, navigation alone >= 2000x; peak RSS <= 500 MB for four hours.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CACHE = Path(os.environ.get("EVADE_BENCH_CACHE", "/tmp/evade_bench_replay"))

# the replaying process: times each part of runner.replay by wrapping the functions it calls
CHILD = r"""
import json, resource, sys, time
boot = time.time() - float(sys.argv[1])        # process start and the interpreter until here
t0 = time.perf_counter()
import evade.cli.main
evade.cli.main.collect_less_in_this_process()         # as the `evade` command's own process does
getattr(evade.cli.main, "keep_freed_memory_in_this_process", lambda: None)()   # (older evades: none)
import evade.runner, evade.pipeline, evade.formats.drive, evade.formats.rundir, evade.reports.report
import evade.reports.metrics
parts = {"imports": time.perf_counter() - t0}
def timed(module, name, key):
    fn = getattr(module, name)
    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            parts[key] = parts.get(key, 0.0) + time.perf_counter() - t
    setattr(module, name, wrapper)
timed(evade.formats.drive, "open_drive", "decode")
timed(evade.pipeline, "replay", "stages")
timed(evade.reports.metrics, "compute", "metrics")
timed(evade.formats.rundir, "write_run", "write")
timed(evade.reports.report, "write_report", "report")
run = evade.runner.replay(sys.argv[2], (), None, sys.argv[3], report=sys.argv[4] == "1")
stages = {k: v["seconds"] for k, v in run.metrics.get("stages", {}).items()}
print(json.dumps({"parts": parts, "stages": stages, "drive_s": run.metrics["drive"]["duration_s"],
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "cpu": resource.getrusage(resource.RUSAGE_SELF).ru_utime + resource.getrusage(resource.RUSAGE_SELF).ru_stime,
                  "sys": resource.getrusage(resource.RUSAGE_SELF).ru_stime,
                  "minflt": resource.getrusage(resource.RUSAGE_SELF).ru_minflt,
                  "boot": boot}))
evade.cli.main.skip_the_collection_at_exit()
"""


def oval_scenario(duration_s: float) -> str:
    """A closed circuit: two 500 m straights joined by half circles of 150 m radius."""
    s = np.linspace(0.0, 1.0, 60, endpoint=False)
    r, half = 150.0, 250.0
    xs = [*(-half + 2 * half * s), *(half + r * np.sin(np.pi * s)), *(half - 2 * half * s),
          *(-half - r * np.sin(np.pi * s))]
    ys = [*(0.0 * s), *(r - r * np.cos(np.pi * s)), *(2 * r + 0.0 * s), *(r + r * np.cos(np.pi * s))]
    fmt = lambda v: "[" + ", ".join(f"{x:.3f}" for x in v) + "]"   # noqa: E731
    return f"""
[meta]
name = "oval_{int(duration_s)}s"
description = "benchmark circuit, 20 m/s, one manoeuvre flag"
[sim]
duration_s = {duration_s}
seed = 7
[path]
kind = "table"
closed = true
x_m = {fmt(xs)}
y_m = {fmt(ys)}
[maneuver]
start_station_m = 300.0
duration_s = 6.0
[origin]
heading_deg = 90.0
[speed]
t_s = [0.0]
v_mps = [20.0]
"""


def drive_for(seconds: float, evade: list[str]) -> Path:
    """The simulated drive of ``seconds``, made once into the cache folder."""
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"oval_{int(seconds)}s.mcap"
    if not path.exists():
        scen = CACHE / f"oval_{int(seconds)}s.toml"
        scen.write_text(oval_scenario(seconds))
        t = time.perf_counter()
        subprocess.run([*evade, "-q", "simulate", str(scen), "-o", str(path), "--force"], check=True)
        print(f"# simulated {seconds:.0f} s in {time.perf_counter() - t:.1f} s -> {path} "
              f"({path.stat().st_size / 2**20:.1f} MiB)", flush=True)
    return path


# The replaying process reads evade's modules from their cached bytecode, as an installed evade
# does (pip compiles it at install): with PYTHONDONTWRITEBYTECODE set, as on the project's VM,
# an editable install would compile its 80-odd modules from source at every start (0.13-0.25 s).
CHILD_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def replay_once(drive: Path, out: Path, report: bool) -> dict:
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, str(time.time()), str(drive), str(out), "1" if report else "0"],
                          capture_output=True, text=True, env=CHILD_ENV)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"replay of {drive} failed:\n{proc.stderr[-3000:]}")
    res = json.loads(proc.stdout.splitlines()[-1])
    res["wall"] = wall
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, nargs="*", default=[10.0, 60.0], help="drive lengths [min]")
    ap.add_argument("--four-hours", action="store_true", help="add a 240-minute drive")
    ap.add_argument("--repeat", type=int, default=3, help="timed replays per drive (median printed)")
    ap.add_argument("--no-report", action="store_true", help="replay without the report (figures)")
    ap.add_argument("--drive", type=Path, nargs="*", default=[],
                    help="recorded drives to replay instead of simulated ones (e.g. sample_logs/dlc_manual_1g.mcap)")
    a = ap.parse_args()
    evade = [sys.executable, "-m", "evade.cli"]
    minutes = [] if a.drive else list(a.minutes) + ([240.0] if a.four_hours else [])
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {os.getloadavg()[0]:.1f}, "
          f"{os.cpu_count()} cpus, python {sys.version.split()[0]}", flush=True)
    cols = ["start-up", "imports", "decode", "nav", "vse", "control", "stages", "metrics", "write", "report", "whole"]
    print("| drive | " + " | ".join(cols) + " | whole, CPU | of which system | page faults | peak RSS |")
    print("|---|" + "---:|" * (len(cols) + 4))
    for m in [*minutes, *a.drive]:
        drive = m if isinstance(m, Path) else drive_for(m * 60.0, evade)
        out = CACHE / (f"run_{drive.stem}" if isinstance(m, Path) else f"run_{int(m * 60)}s")
        label = drive.name if isinstance(m, Path) else f"{m:.0f} min"
        replay_once(drive, out, not a.no_report)                     # warm-up: kernels, OS file cache
        runs = [replay_once(drive, out, not a.no_report) for _ in range(a.repeat)]
        dur = runs[0]["drive_s"]

        def med(get) -> float:
            return statistics.median(get(r) for r in runs)
        secs = {
            "start-up": med(lambda r: r["boot"]),
            "imports": med(lambda r: r["parts"]["imports"]),
            "decode": med(lambda r: r["parts"].get("decode", 0.0)),
            "nav": med(lambda r: r["stages"].get("nav", float("nan"))),
            "vse": med(lambda r: r["stages"].get("vse", float("nan"))),
            "control": med(lambda r: r["stages"].get("control", float("nan"))),
            "stages": med(lambda r: sum(r["stages"].values())),
            "metrics": med(lambda r: r["parts"].get("metrics", 0.0)),
            "write": med(lambda r: r["parts"].get("write", 0.0)),
            "report": med(lambda r: r["parts"].get("report", 0.0)),
            "whole": med(lambda r: r["wall"]),
        }
        cells = [f"{secs[c]:.2f} s ({dur / secs[c]:.0f}x)" if secs[c] > 0 else "–" for c in cols]
        cpu = med(lambda r: r["cpu"])
        print(f"| {label} | " + " | ".join(cells) + f" | {cpu:.2f} s ({dur / cpu:.0f}x) | "
              f"{med(lambda r: r['sys']):.2f} s | {med(lambda r: r['minflt']) / 1000:.0f} k | "
              f"{med(lambda r: r['rss_mb']):.0f} MB |", flush=True)
    print(f"# load {os.getloadavg()[0]:.1f} at the end; start-up = process start and interpreter until the "
          "first import; each cell: median seconds (real-time factor); whole, CPU: user + system time "
          "of the replaying process (the steadier figure on a shared machine); of which system: the "
          "kernel's share, mostly page faults (first touch of fresh memory); page faults: minor faults "
          "of the replaying process (ru_minflt)")


if __name__ == "__main__":
    main()
