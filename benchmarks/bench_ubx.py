"""NAV-PVT decode throughput: evade.formats.ubx.decode_ubx vs pyubx2 on the same stream.

The stream is synthesised with formats.ubx.encode_nav_pvt (18 000 NAV-PVT = one hour at 5 Hz),
with NMEA sentences interleaved and split into random chunks as the logger writes them. Prints
messages/s of both decoders and their ratio (target >= 30x). Usage:

    /work/venv/bin/python benchmarks/bench_ubx.py [--n 18000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import io
import time

import numpy as np
import pandas as pd
from pyubx2 import UBX_PROTOCOL, UBXReader

from evade.formats import ubx


def stream(n: int, seed: int = 0) -> tuple[bytes, list[tuple[float, bytes]]]:
    rng = np.random.default_rng(seed)
    deg = np.pi / 180
    df = pd.DataFrame({
        "iTOW": np.arange(n) * 0.2 + 100000.0, "year": 2024, "month": 5, "day": 7,
        "valid": 7, "fixType": 3, "flags": 1, "numSV": rng.integers(5, 20, n),
        "lat": (50.78 + 1e-5 * rng.standard_normal(n)) * deg,
        "lon": (6.07 + 1e-5 * rng.standard_normal(n)) * deg,
        "height": 200 + rng.standard_normal(n), "hMSL": 150 + rng.standard_normal(n),
        "hAcc": 2.0, "vAcc": 3.0, "velN": 10 + rng.standard_normal(n), "velE": rng.standard_normal(n),
        "velD": 0.1 * rng.standard_normal(n), "gSpeed": 10.0, "headMot": 0.3, "sAcc": 0.3,
        "headAcc": 0.01, "pDOP": 1.5,
    })
    frames = ubx.encode_nav_pvt(df)
    nmea = b"$GNGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n"
    data = b"".join(f + (nmea if k % 5 == 0 else b"") for k, f in enumerate(frames))
    cuts = np.sort(rng.integers(0, len(data), n))
    edges = np.concatenate([[0], cuts, [len(data)]])
    chunks = [(0.2 * k, data[a:b]) for k, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]
    return data, chunks


def time_best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=18000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    data, chunks = stream(a.n)
    ubx.decode_ubx(chunks[:10])                     # numba compile / cache load, not timed

    res = ubx.decode_ubx(chunks)
    assert len(res.messages["NAV-PVT"]) == a.n, res.problems

    def ours():
        ubx.decode_ubx(chunks)

    def theirs():
        k = 0
        for raw, msg in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0):
            if msg is not None and msg.identity == "NAV-PVT":
                k += 1
        assert k == a.n

    t_ours = time_best(ours, a.repeat)
    t_theirs = time_best(theirs, max(1, a.repeat // 3))
    print(f"stream: {a.n} NAV-PVT, {len(data) / 1e6:.2f} MB, {len(chunks)} chunks, NMEA interleaved")
    print(f"evade decode_ubx : {a.n / t_ours:12,.0f} NAV-PVT/s  ({t_ours * 1e3:8.1f} ms)")
    print(f"pyubx2 UBXReader : {a.n / t_theirs:12,.0f} NAV-PVT/s  ({t_theirs * 1e3:8.1f} ms)")
    print(f"ratio            : {t_theirs / t_ours:12.1f} x  (target >= 30 x)")
    # the decoded table to the canonical gnss table
    t_gnss = time_best(lambda: ubx.gnss_table(res), a.repeat)
    print(f"gnss_table       : {t_gnss * 1e3:8.1f} ms for {a.n} rows")


if __name__ == "__main__":
    main()
