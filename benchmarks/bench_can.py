"""CAN decode throughput: formats.can.decode (vectorised per message) vs cantools decode_message.

Frames are random payloads of the vw_pq messages the thesis' pipeline reads (wheel speeds,
steering angle, brake pressure/yaw rate, longitudinal and multiplexed lateral acceleration).
Prints frames/s of both and the ratio; also socketcan parsing and encode throughput.

    /work/venv/bin/python benchmarks/bench_can.py [--frames 200000] [--oracle-frames 20000]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from evade.formats import can
from evade.runlog import RunLog

DBC = Path(__file__).resolve().parents[1].parent / "shared/data/dbc/opendbc/vw_pq.dbc"
MESSAGES = ["Bremse_3", "Lenkwinkel_1", "Lenkhilfe_3", "Bremse_5", "Bremse_8", "Bremse_2", "Bremse_1"]


def make_frames(db, n: int, seed: int = 0) -> can.Frames:
    rng = np.random.default_rng(seed)
    msgs = [db.get_message_by_name(name) for name in MESSAGES]
    which = rng.integers(0, len(msgs), n)
    ids = np.array([m.frame_id for m in msgs])[which]
    data = np.zeros((n, 64), np.uint8)
    data[:, :8] = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    return can.Frames(np.arange(n) * 1e-4, ids, np.zeros(n, bool), np.zeros(n, bool),
                      np.zeros(n, bool), np.zeros(n, bool), np.full(n, 8), data)


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--oracle-frames", type=int, default=20_000,
                    help="frames decoded with cantools (its rate is per frame, so a subset suffices)")
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()

    db = can.load_dbc(DBC)
    frames = make_frames(db, args.frames)
    n_signals = sum(len(db.get_message_by_name(m).signals) for m in MESSAGES) / len(MESSAGES)

    can.decode(db, frames.take(slice(0, 1000)), RunLog())   # warm-up (numba cache load)
    m = min(args.oracle_frames, args.frames)
    payloads = [bytes(frames.data[i, :8]) for i in range(m)]
    ids = frames.can_id[:m].tolist()

    def oracle():
        for fid, p in zip(ids, payloads):
            try:
                db.decode_message(fid, p, decode_choices=False)
            except Exception:  # a multiplexer value that selects nothing (Bremse_1/2)
                pass

    # interleaved rounds, best of each: the machine is shared, so load hits both alike
    t_ours, t_ref = np.inf, np.inf
    for _ in range(args.rounds):
        t_ours = min(t_ours, best_of(lambda: can.decode(db, frames, RunLog()), 1))
        t_ref = min(t_ref, best_of(oracle, 1))
    rate_ours = args.frames / t_ours
    rate_ref = m / t_ref

    records = can.to_socketcan(frames)          # one payload per frame (distinct t)
    can.parse_socketcan(records[:1000])
    t_parse = best_of(lambda: can.parse_socketcan(records), 3)

    msg = db.get_message_by_name("Bremse_3")
    n_enc = args.frames
    values = {s.name: np.random.default_rng(1).uniform(0, 100, n_enc) for s in msg.signals}
    t_enc = best_of(lambda: can.encode(db, msg, np.arange(n_enc) * 1e-3, values), 3)

    print(f"CAN decode, {args.frames} frames of {len(MESSAGES)} vw_pq messages "
          f"(~{n_signals:.0f} signals each)")
    print(f"  formats.can.decode        {rate_ours / 1e6:8.2f} M frames/s  ({t_ours * 1e3:.1f} ms)")
    print(f"  cantools decode_message   {rate_ref / 1e3:8.1f} k frames/s  ({m} frames, {t_ref:.2f} s)")
    print(f"  speed-up                  {rate_ours / rate_ref:8.0f} x   (target >= 30x)")
    print(f"  parse_socketcan           {args.frames / t_parse / 1e6:8.2f} M records/s "
          f"({args.frames} single-record payloads)")
    print(f"  encode (Bremse_3)         {n_enc / t_enc / 1e6:8.2f} M frames/s")


if __name__ == "__main__":
    main()
