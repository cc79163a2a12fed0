"""Benchmark: `evade import` of a one-hour drive (~2.5 M CAN frames, 18 k NAV-PVT, 360 k NCOM).

Writes a synthetic one-hour drive (with 1 Hz time pulses and TIM-TP) in the DRIVE-FORMAT layout with evade's own encoders (sample
vehicle DBCs), then runs `evade import` on it ``--repeat`` times, each in a fresh process, and
prints per run the wall time of the command (from the call of the CLI's main, so without the
interpreter's start), its CPU time (user + system of that process), the MB/s of MCAP both give,
and the peak memory (VmHWM of that process), then the medians and `uptime`'s load. Targets:
issue 2 <= 60 s and <= 500 MB; issue 19 >= 50 MB/s. On a loaded machine the CPU figure is the
steadier one.

    python benchmarks/bench_import.py [--minutes 60] [--keep DIR] [--repeat 3]
    python benchmarks/bench_import.py --keep DIR --parts     # CPU seconds per part of one import
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd


def make_drive(path: Path, minutes: float) -> dict:
    from evade.formats import can as can_fmt
    from evade.formats import mcap as mcap_fmt
    from evade.formats import ncom as ncom_fmt
    from evade.formats import ubx as ubx_fmt
    from evade.formats.simdrive import dbc_text

    rng = np.random.default_rng(0)
    dur = minutes * 60.0
    t100 = np.arange(0.0, dur, 0.01) + 100.0
    n = len(t100)
    dbs = {bus: can_fmt.load_dbc(dbc_text(bus), name=bus) for bus in ("vehicle", "imu", "testrig")}
    w = mcap_fmt.DriveWriter(path)
    counts = {"can_frames": 0}
    for bus, msgs in {
        "imu": {"IMU_Accel": {"AccelX": rng.normal(0, 1, n), "AccelY": rng.normal(0, 1, n), "AccelZ": rng.normal(-9.81, 0.1, n)},
                "IMU_Rate": {"RateX": rng.normal(0, 1, n), "RateY": rng.normal(0, 1, n), "RateZ": rng.normal(0, 5, n)}},
        "vehicle": {"Bremse_3": {s: np.full(n, 55.0) + rng.normal(0, 0.1, n) for s in
                                 ("Radgeschw__VL_4_1", "Radgeschw__VR_4_1", "Radgeschw__HL_4_1", "Radgeschw__HR_4_1")},
                    "Lenkhilfe_3": {"LH3_BLW": np.abs(rng.normal(0, 30, n)), "LH3_BLWSign": (rng.random(n) > 0.5).astype(float)},
                    "Bremse_5": {"BR5_Bremsdruck": np.abs(rng.normal(0, 5, n))}},
        "testrig": {"Testrig_Cmd": {"SteerAngleRef": rng.normal(0, 2, n), "AccelRef": rng.normal(0, 1, n),
                                    "ManeuverActive": np.zeros(n)},
                    "Correvit": {"VLong": np.full(n, 15.0), "VLat": rng.normal(0, 0.1, n)}},
    }.items():
        parts = [can_fmt.encode(dbs[bus], m, t100, sig) for m, sig in msgs.items()]
        frames = can_fmt.Frames.concat(parts)
        counts["can_frames"] += len(frames.t)
        ch = w.add_channel(f"/can/{bus}", "socketcan")
        payloads = can_fmt.to_socketcan(frames)
        for t, data in payloads:
            w.write(ch, int(round(t * 1e9)), data)
        w.attach(f"{bus}.dbc", dbc_text(bus).encode())
    t5 = np.arange(0.0, dur, 0.2) + 100.0
    pvt = pd.DataFrame({"iTOW": 300000.0 + t5 - 100.0, "lat": np.full(len(t5), 0.88), "lon": np.full(len(t5), 0.106),
                        "height": np.full(len(t5), 200.0), "velN": np.full(len(t5), 15.0), "velE": np.zeros(len(t5)),
                        "velD": np.zeros(len(t5)), "fixType": np.full(len(t5), 3), "numSV": np.full(len(t5), 9),
                        "gnssFixOK": np.ones(len(t5), bool), "hAcc": np.full(len(t5), 2.0), "vAcc": np.full(len(t5), 3.0),
                        "sAcc": np.full(len(t5), 0.1), "headAcc": np.full(len(t5), 0.01)})
    ch = w.add_channel("/gnss/ubx", "ubx")
    for t, frame in zip(t5 + 0.18, ubx_fmt.encode_nav_pvt(pvt)):
        w.write(ch, int(round(t * 1e9)), frame)
    counts["nav_pvt"] = len(t5)
    # 1 Hz time pulses and their TIM-TP announcements, so that the time sync runs as on a real drive
    t1 = np.arange(1.0, dur, 1.0) + 100.0
    tp = pd.DataFrame({"towMS": 300000.0 + t1 - 100.0, "towSubMS": np.zeros(len(t1)), "qErr": np.zeros(len(t1)),
                       "week": np.full(len(t1), 2290), "flags": np.full(len(t1), 1), "refInfo": np.zeros(len(t1), int)})
    for t, frame in zip(t1 - 0.8, ubx_fmt.encode_tim_tp(tp)):
        w.write(ch, int(round(t * 1e9)), frame)
    pps = w.add_channel("/gnss/pps", "json", schema_name="evade.Pps")
    for t in t1:
        w.write(pps, int(round(t * 1e9)), b"{}")
    counts["pps"] = len(t1)
    ref = pd.DataFrame({"t": t100, "gps_time_s": 300000.0 + t100 - 100.0, "lat": np.full(n, 0.88), "lon": np.full(n, 0.106),
                        "height": np.full(n, 200.0), "vel_n": np.full(n, 15.0), "vel_e": np.zeros(n), "vel_d": np.zeros(n),
                        "roll": np.zeros(n), "pitch": np.zeros(n), "heading": np.zeros(n), "f_x": np.zeros(n),
                        "f_y": np.zeros(n), "f_z": np.full(n, -9.81), "w_x": np.zeros(n), "w_y": np.zeros(n),
                        "w_z": np.zeros(n), "nav_status": np.full(n, 4)})
    ch = w.add_channel("/oxts/ncom", "ncom")
    for t, pkt in zip(t100, ncom_fmt.encode_ncom(ref)):
        w.write(ch, int(round(t * 1e9)), pkt)
    counts["ncom"] = n
    w.close()
    return counts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3, help="imports, each in a fresh process (median printed)")
    ap.add_argument("--parts", action="store_true", help="one import, CPU seconds per part")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="evade-bench-import-"))
    work.mkdir(parents=True, exist_ok=True)
    drive = work / "hour.mcap"
    if not drive.exists():
        t0 = time.perf_counter()
        counts = make_drive(drive, args.minutes)
        print(f"wrote {drive} ({drive.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.1f} s: {counts}")
    size_mb = drive.stat().st_size / 1e6
    if args.parts:
        proc = subprocess.run([sys.executable, "-c", PARTS, str(drive), str(work / "tables")], env=CHILD_ENV,
                              capture_output=True, text=True, check=True)
        print(proc.stdout.splitlines()[-1], "| load", f"{os.getloadavg()[0]:.1f}")
        return
    runs = [import_once(drive, work / "tables") for _ in range(args.repeat)]
    for r in runs:
        print(f"evade import: exit {r['rc']}, {r['wall']:.2f} s wall ({size_mb / r['wall']:.1f} MB/s), "
              f"{r['cpu']:.2f} s CPU ({size_mb / r['cpu']:.1f} MB/s), peak RSS {r['rss']:.0f} MB, load {r['load']:.1f}")
    wall, cpu, rss = (statistics.median(r[k] for r in runs) for k in ("wall", "cpu", "rss"))
    print(f"median of {len(runs)}: {size_mb:.1f} MB of MCAP in {wall:.2f} s wall = {size_mb / wall:.1f} MB/s, "
          f"{cpu:.2f} s CPU = {size_mb / cpu:.1f} MB/s; peak RSS {rss:.0f} MB (targets: >= 50 MB/s, <= 500 MB); "
          f"tables: {sorted(p.name for p in (work / 'tables').glob('*.parquet'))}")
    print("uptime:", subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())


# The importing process reads evade's modules from their cached bytecode, as an installed evade
# does: with PYTHONDONTWRITEBYTECODE set (as on the project's VM) an editable install would compile
# its modules from source in every process (about 0.24 s of a 2-3 s import).
CHILD_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}

# VmHWM of the child itself: ru_maxrss would include what the parent held when it forked; main()
# without arguments reads sys.argv and tunes the collector as the `evade` command's process does
CHILD = ("import os,resource,sys,time;from evade.cli.main import main;t=time.perf_counter();"
         "sys.argv=['evade','-q','import',sys.argv[1],'-o',sys.argv[2]];rc=main();w=time.perf_counter()-t;"
         "u=resource.getrusage(resource.RUSAGE_SELF);"
         "hwm=[l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1];"
         "print('RESULT',rc,w,u.ru_utime+u.ru_stime,int(hwm)/1024,os.getloadavg()[0])")


# CPU seconds of the parts of one import: the imports, reading the chunks (with the CAN blocks
# decoded while reading), the CAN blocks, the NCOM decode, the whole decode, the Parquet writing
PARTS = r"""
import resource, sys
def cpu():
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime
c0 = cpu()
import pandas, pyarrow.parquet, cantools, zstandard
import evade.formats.drive as drive, evade.formats.parquet, evade.cli.main, evade.cli.import_cmd
import evade.formats.decoders.socketcan as sc, evade.formats.decoders.ncom as nc
c1 = cpu()
parts = {}
def timed(owner, name, key):
    fn = getattr(owner, name)
    def wrapper(*a, **k):
        c = cpu()
        try:
            return fn(*a, **k)
        finally:
            parts[key] = parts.get(key, 0.0) + cpu() - c
    setattr(owner, name, wrapper)
timed(drive, "_read_messages", "reading (CAN blocks included)")
timed(sc.SocketcanDecoder, "_flush", "CAN blocks")
timed(nc.NcomDecoder, "finish", "NCOM")
timed(drive, "open_drive", "decode")
timed(evade.formats.parquet.TableWriter, "write", "Parquet row groups")
c2 = cpu()
sys.argv = ["evade", "-q", "import", sys.argv[1], "-o", sys.argv[2]]
evade.cli.main.main()
c3 = cpu()
print(f"CPU s: imports {c1 - c0:.2f}, command {c3 - c2:.2f}: "
      + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))
"""


def import_once(drive: Path, out: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", CHILD, str(drive), str(out)], capture_output=True, text=True,
                          env=CHILD_ENV)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")]
    if not line:
        print(proc.stdout, proc.stderr)
        raise SystemExit(1)
    _, rc, wall, cpu, rss, load = line[0].split()
    return {"rc": int(rc), "wall": float(wall), "cpu": float(cpu), "rss": float(rss), "load": float(load)}

if __name__ == "__main__":
    main()
