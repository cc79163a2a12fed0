"""MCAP read throughput and NCOM decode rate on a drive-sized file.

Builds a one-hour-class drive (default 360 000 NCOM packets = 1 h at 100 Hz, plus a CAN bus at
the same rate and UBX chunks at 10 Hz), writes it with DriveWriter, then measures:

- DriveReader.iter_messages (indexed, with summary) and the record scan of the same file without
  its summary section (truncated copy): messages/s and MB/s of file;
- decode_ncom on all packets: packets/s.

Prints the figures; asserts nothing about time. Usage:
    /work/venv/bin/python benchmarks/bench_mcap_ncom.py [--packets 360000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from evade.formats import mcap as fm
from evade.formats import ncom


def build(path: Path, n: int) -> tuple[int, float]:
    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.01
    psi = 0.05 * t
    ref = pd.DataFrame({"gps_time_s": 1.43e9 + t, "lat": 0.886 + 1e-7 * np.sin(psi), "lon": 0.106 + 1e-7 * np.cos(psi),
                        "height": np.full(n, 200.0), "vel_n": 15 * np.cos(psi), "vel_e": 15 * np.sin(psi),
                        "vel_d": np.zeros(n), "roll": np.zeros(n), "pitch": np.zeros(n), "heading": psi,
                        "f_x": rng.normal(0, 0.1, n), "f_y": rng.normal(0, 0.1, n), "f_z": np.full(n, -9.81),
                        "w_x": np.zeros(n), "w_y": np.zeros(n), "w_z": np.full(n, 0.05)})
    t0 = time.perf_counter()
    packets = ncom.encode_ncom(ref)
    t_enc = time.perf_counter() - t0
    can = rng.integers(0, 256, (n, 16), dtype=np.uint8)
    ubx = rng.integers(0, 256, (n // 10, 200), dtype=np.uint8)
    count = 0
    t0 = time.perf_counter()
    with fm.DriveWriter(path) as w:
        c_n, c_c, c_u = w.channel("/oxts/ncom"), w.channel("/can/vehicle"), w.channel("/gnss/ubx")
        for k in range(n):
            tn = 10**9 + k * 10**7
            w.write(c_n, tn, packets[k])
            w.write(c_c, tn + 1000, can[k].tobytes())
            count += 2
            if k % 10 == 0:
                w.write(c_u, tn + 2000, ubx[k // 10].tobytes())
                count += 1
    t_write = time.perf_counter() - t0
    print(f"encode_ncom: {n / t_enc:,.0f} packets/s ({n} packets in {t_enc:.2f} s)")
    print(f"DriveWriter: {count / t_write:,.0f} messages/s, {path.stat().st_size / 1e6 / t_write:.1f} MB/s "
          f"({count} messages, {path.stat().st_size / 1e6:.1f} MB in {t_write:.2f} s)")
    return count, t_write


def read(path: Path, label: str) -> list[tuple[float, bytes]]:
    t0 = time.perf_counter()
    r = fm.DriveReader(path)
    n = 0
    nbytes = 0
    ncom_chunks: list[tuple[float, bytes]] = []
    for ch, t, data in r.iter_messages():
        n += 1
        nbytes += len(data)
        if ch.message_encoding == "ncom":
            ncom_chunks.append((t * 1e-9, data))
    dt = time.perf_counter() - t0
    size = path.stat().st_size
    print(f"DriveReader ({label}): {n / dt:,.0f} messages/s, {size / 1e6 / dt:.1f} MB/s of file, "
          f"{nbytes / 1e6 / dt:.1f} MB/s of payload ({n} messages in {dt:.2f} s); problems: "
          f"{ {k: v for k, v in r.problems.items() if v} }")
    return ncom_chunks


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--packets", type=int, default=360_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        build(path, args.packets)
        chunks = read(path, "indexed")
        t0 = time.perf_counter()
        s = fm.summary(path)
        rates = ", ".join(f"{c['topic']} {c['rate_hz']:.1f} Hz" for c in s["channels"])
        print(f"summary(): {time.perf_counter() - t0:.3f} s for {s['messages']} messages ({rates})")
        cut = Path(d) / "cut.mcap"
        data = path.read_bytes()
        cut.write_bytes(data[: int(len(data) * 0.999)])  # summary gone: record scan
        read(cut, "no summary, scan")
        ncom.decode_ncom(chunks[:1000])  # warm the numba cache
        t0 = time.perf_counter()
        res = ncom.decode_ncom(chunks)
        dt = time.perf_counter() - t0
        print(f"decode_ncom: {len(res.table) / dt:,.0f} packets/s ({len(res.table)} packets in {dt:.2f} s; "
              f"problems {{{', '.join(f'{k}: {v}' for k, v in res.problems.items() if v)}}})")


if __name__ == "__main__":
    main()
