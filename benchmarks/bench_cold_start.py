"""Benchmark: the README's set-up command as a new user meets it (issue 19): a fresh clone of this
checkout, a new virtual environment, ``pip install .``, then the first and a second
``evade replay`` of the sample drive, each with an empty kernel cache (its own ``EVADE_CACHE_DIR``).

Prints, per variant, the wall time and the CPU time of the children (user + sys, the steadier
figure on a shared machine) of the install, of the first replay and of the second one, with the
load average (``uptime``) before each step, as JSON lines. Variants:

- ``kernels``: the default build, the numba kernels compiled into the wheel (_build/evade_build.py);
- ``plain``: ``EVADE_BUILD_KERNELS=0``, the wheel without them (the first replay compiles them).

    python benchmarks/bench_cold_start.py                         # both variants, one after the other
    python benchmarks/bench_cold_start.py --variant kernels       # only the default build
    python benchmarks/bench_cold_start.py --work /tmp/cold        # where the clones and venvs go

Target (issue 19): first ``evade replay`` of the sample drive after ``pip install`` <= 15 s wall,
including any compilation. Slow: minutes per variant (the install downloads nothing, wheels come
from pip's cache, but the kernels' compilation is a minute or two of CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SAMPLE = "sample_logs/dlc_manual_1g.mcap"
VARIANTS = {"kernels": {}, "plain": {"EVADE_BUILD_KERNELS": "0"}}


def _load() -> str:
    return Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"


def _timed(cmd: list[str], cwd: Path, env: dict[str, str]) -> dict:
    """Wall and children's CPU seconds of one command (it must succeed)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = _load()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    compiled = [ln for ln in proc.stderr.splitlines() if ln.startswith("evade: compiled ")]
    return {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "load_before": load,
            "compiled": compiled[0] if compiled else None}


def run_variant(name: str, work: Path) -> dict:
    clone, venv, cache = work / f"clone-{name}", work / f"venv-{name}", work / f"cache-{name}"
    for p in (clone, venv, cache):
        shutil.rmtree(p, ignore_errors=True)
    subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "EVADE_BUILD_KERNELS")}
    env.update(EVADE_CACHE_DIR=str(cache), **VARIANTS[name])
    row = {"variant": name, "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=clone,
                                                     capture_output=True, text=True).stdout.strip(),
           "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    row["install"] = _timed([str(venv / "bin" / "pip"), "install", "-q", "."], clone, env)
    evade = str(venv / "bin" / "evade")
    row["first_replay"] = _timed([evade, "replay", SAMPLE, "-o", "runs/first"], clone, env)
    row["second_replay"] = _timed([evade, "replay", SAMPLE, "-o", "runs/second"], clone, env)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", choices=sorted(VARIANTS), action="append",
                    help="kernels (default build) or plain (EVADE_BUILD_KERNELS=0); default both")
    ap.add_argument("--work", type=Path, default=Path("/tmp/evade-cold-start"))
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    for name in args.variant or ["kernels", "plain"]:
        print(json.dumps(run_variant(name, args.work)), flush=True)


if __name__ == "__main__":
    main()
