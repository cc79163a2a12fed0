"""open_drive decodes CAN in blocks of frames and NCOM in blocks of bytes, in file order: the
tables must not depend on the block size, and a channel written out of log-time order must come
out as a log-time-ordered reading would give it."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from evade.formats import can as can_fmt
from evade.formats import drive as drive_fmt
from evade.formats import mcap as mcap_fmt
from evade.formats import ncom as ncom_fmt
from evade.formats import ubx as ubx_fmt
from evade.formats.decoders import payloads as payloads_mod
from evade.formats.decoders import socketcan as socketcan_dec
from evade.formats.simdrive import dbc_text


def _write_drive(path, seconds: float = 6.0, shuffle_chunks: bool = False):
    """A drive written one channel after the other (every chunk of one channel overlaps all
    chunks of the others in time), 100 Hz CAN and NCOM, 5 Hz NAV-PVT, small chunks."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, seconds, 0.01) + 100.0
    n = len(t)
    w = mcap_fmt.DriveWriter(path, chunk_size=4096)
    for bus, msgs in {
        "imu": {"IMU_Accel": {"AccelX": rng.normal(0, 1, n), "AccelY": rng.normal(0, 1, n), "AccelZ": rng.normal(-9.81, 0.1, n)},
                "IMU_Rate": {"RateX": rng.normal(0, 1, n), "RateY": rng.normal(0, 1, n), "RateZ": rng.normal(0, 5, n)}},
        "vehicle": {"Bremse_3": {s: 55.0 + rng.normal(0, 0.1, n) for s in
                                 ("Radgeschw__VL_4_1", "Radgeschw__VR_4_1", "Radgeschw__HL_4_1", "Radgeschw__HR_4_1")},
                    "Lenkhilfe_3": {"LH3_BLW": np.abs(rng.normal(0, 30, n)), "LH3_BLWSign": (rng.random(n) > 0.5) * 1.0},
                    "Bremse_5": {"BR5_Bremsdruck": np.abs(rng.normal(0, 5, n))}},
    }.items():
        db = can_fmt.load_dbc(dbc_text(bus), name=bus)
        # the second message 0.3 ms after the first, as on a real bus
        frames = can_fmt.Frames.concat([can_fmt.encode(db, m, t + 3e-4 * k, sig) for k, (m, sig) in enumerate(msgs.items())])
        ch = w.add_channel(f"/can/{bus}", "socketcan")
        payloads = can_fmt.to_socketcan(frames)
        if shuffle_chunks:  # the logger's writer threads got ahead of each other: blocks of 50 swapped
            blocks = [payloads[i:i + 50] for i in range(0, len(payloads), 50)]
            for i in range(0, len(blocks) - 1, 2):
                blocks[i], blocks[i + 1] = blocks[i + 1], blocks[i]
            payloads = [p for b in blocks for p in b]
        for ti, data in payloads:
            w.write(ch, int(round(ti * 1e9)), data)
        w.attach(f"{bus}.dbc", dbc_text(bus).encode())
    t5 = t[::20]
    pvt = pd.DataFrame({"iTOW": 300000.0 + t5 - 100.0, "lat": np.full(len(t5), 0.88), "lon": np.full(len(t5), 0.106),
                        "height": np.full(len(t5), 200.0), "velN": np.full(len(t5), 15.0), "velE": np.zeros(len(t5)),
                        "velD": np.zeros(len(t5)), "fixType": np.full(len(t5), 3), "numSV": np.full(len(t5), 9),
                        "gnssFixOK": np.ones(len(t5), bool)})
    ch = w.add_channel("/gnss/ubx", "ubx")
    for ti, frame in zip(t5 + 0.18, ubx_fmt.encode_nav_pvt(pvt)):
        w.write(ch, int(round(ti * 1e9)), frame)
    ref = pd.DataFrame({"gps_time_s": 1.4e9 + t, "lat": 0.88 + 1e-7 * np.arange(n), "lon": np.full(n, 0.106),
                        "height": np.full(n, 200.0), "vel_n": np.full(n, 15.0), "vel_e": np.zeros(n),
                        "vel_d": np.zeros(n), "roll": np.zeros(n), "pitch": np.zeros(n),
                        "heading": np.zeros(n), "f_x": rng.normal(0, 1, n), "f_y": np.zeros(n),
                        "f_z": np.full(n, -9.81), "w_x": np.zeros(n), "w_y": np.zeros(n), "w_z": np.zeros(n),
                        "nav_status": np.full(n, 4)})
    ch = w.add_channel("/oxts/ncom", "ncom")
    order = np.arange(n)
    if shuffle_chunks:
        assert n % 100 == 0
        order = order.reshape(-1, 50)[np.arange(n // 50) ^ 1].reshape(-1)  # blocks of 50 swapped
    pk = ncom_fmt.encode_ncom(ref)
    for k in order:
        w.write(ch, int(round(t[k] * 1e9)), pk[k])
    w.close()
    return path


def _assert_tables_equal(a, b):
    assert sorted(a.tables) == sorted(b.tables)
    for name in a.tables:
        pd.testing.assert_frame_equal(a.tables[name], b.tables[name], check_like=False)


def test_can_and_ncom_blocks_equal_one_block(tmp_path, monkeypatch):
    path = _write_drive(tmp_path / "d.mcap")
    assert len(mcap_fmt.DriveReader(path)._summary.chunk_indexes) > 10
    whole = drive_fmt.open_drive(path)
    assert {"imu", "vehicle", "reference", "gnss"} <= set(whole.tables)
    assert len(whole.tables["imu"]) == 600 and len(whole.tables["reference"]) == 600
    assert whole.tables["imu"]["f_x"].notna().all() and whole.tables["vehicle"]["steer_angle"].notna().all()
    monkeypatch.setattr(socketcan_dec, "CAN_BLOCK_FRAMES", 37)
    block_bytes = []
    real = ncom_fmt.NcomDecoder

    def small_blocks():
        dec = real(block_bytes=1000)
        block_bytes.append(dec.block_bytes)
        return dec

    monkeypatch.setattr(ncom_fmt, "NcomDecoder", small_blocks)
    blocks = drive_fmt.open_drive(path)
    assert block_bytes == [1000]
    _assert_tables_equal(blocks, whole)
    assert blocks.info["can"] == whole.info["can"] and blocks.info["ncom"] == whole.info["ncom"]


def test_channels_out_of_log_time_order_in_the_file(tmp_path):
    ordered = drive_fmt.open_drive(_write_drive(tmp_path / "a.mcap"))
    shuffled_path = _write_drive(tmp_path / "b.mcap", shuffle_chunks=True)
    # the file really holds them out of order
    for topic in ("/can/imu", "/oxts/ncom"):
        times = [t for c, t, _ in mcap_fmt.DriveReader(shuffled_path).iter_messages(log_time_order=False)
                 if c.topic == topic]
        assert (np.diff(times) < 0).any()
    shuffled = drive_fmt.open_drive(shuffled_path)
    _assert_tables_equal(shuffled, ordered)
    assert np.all(np.diff(shuffled.tables["reference"]["t"].to_numpy()) > 0)


def test_payloads_sort_stably_by_log_time():
    p = payloads_mod.Payloads()
    for t, d in [(1.0, b"a"), (3.0, b"bb"), (2.0, b"c"), (3.0, b"d"), (0.5, b"")]:
        p.append(t, d)
    assert not p.ordered
    buf, ends, times = p.arrays()
    assert bytes(buf) == b"acbbd" and list(ends) == [0, 1, 2, 4, 5] and list(times) == [0.5, 1.0, 2.0, 3.0, 3.0]


def test_import_of_a_clean_drive_does_not_load_numba(tmp_path):
    """numba costs about 100 MB of resident memory (import + LLVM for the first kernel); the
    vectorised paths decode a clean drive without it."""
    path = _write_drive(tmp_path / "d.mcap")
    code = ("import sys; from evade.formats.drive import open_drive; d = open_drive(sys.argv[1]); "
            "print(sorted(d.tables), 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['gnss', 'imu', 'reference', 'vehicle'] False"


def test_file_order_reading_yields_every_message_once(tmp_path):
    path = _write_drive(tmp_path / "d.mcap", seconds=2.0, shuffle_chunks=True)
    r = mcap_fmt.DriveReader(path)
    merged = [(c.topic, t, bytes(d)) for c, t, d in r.iter_messages()]
    filed = [(c.topic, t, bytes(d)) for c, t, d in r.iter_messages(log_time_order=False)]
    assert sorted(filed) == sorted(merged) and filed != merged
    assert [m[1] for m in merged] == sorted(m[1] for m in merged)
    # file order: the channels essentially one after the other, as they were written
    first = {}
    for k, m in enumerate(filed):
        first.setdefault(m[0], k)
    assert sorted(first, key=first.get) == ["/can/imu", "/can/vehicle", "/gnss/ubx", "/oxts/ncom"]
    only = [(c.topic, t) for c, t, _ in r.iter_messages(topics=["/oxts/ncom"], log_time_order=False)]
    assert only == [(m[0], m[1]) for m in filed if m[0] == "/oxts/ncom"]


def test_ncom_in_segments_equals_one_buffer(tmp_path, monkeypatch):
    """The NCOM packets held in segments, each decoded and let go in turn, give the tables one
    buffer gives, in log-time order or not."""
    from evade.formats.decoders import ncom as ncom_dec

    for name, shuffle in (("a.mcap", False), ("b.mcap", True)):
        path = _write_drive(tmp_path / name, shuffle_chunks=shuffle)
        whole = drive_fmt.open_drive(path)
        with monkeypatch.context() as m:
            m.setattr(ncom_dec, "NCOM_SEGMENT_BYTES", 1000)   # 14 packets a segment, 31 segments
            segmented = drive_fmt.open_drive(path)
        _assert_tables_equal(segmented, whole)
        assert segmented.info["ncom"] == whole.info["ncom"]


def test_payload_segments_drain_as_one_payloads_gives():
    rng = np.random.default_rng(2)
    for disorder in (False, True):
        times = np.round(np.cumsum(rng.uniform(0.0, 0.02, 300)), 3)   # with ties
        if disorder:
            times[150:160] = times[150:160][::-1]
        datas = [bytes(rng.integers(0, 256, int(k), dtype=np.uint8)) for k in rng.integers(0, 40, 300)]
        whole, segs = payloads_mod.Payloads(), payloads_mod.PayloadSegments(segment_bytes=256)
        for t, d in zip(times, datas):
            whole.append(float(t), d)
            segs.append(float(t), d)
        assert len(segs.segments) > 10 and len(segs) == 300
        buf, ends, t_all = whole.arrays()
        drained = list(segs.drain())
        assert len(drained) == (1 if disorder else len(drained)) and not segs.segments
        assert b"".join(bytes(b) for b, _, _ in drained) == bytes(buf)
        assert np.array_equal(np.concatenate([t for _, _, t in drained]), t_all)
        offsets = np.cumsum([0] + [len(b) for b, _, _ in drained[:-1]])
        assert np.array_equal(np.concatenate([e + o for (_, e, _), o in zip(drained, offsets)]), ends)


def test_canonical_tables_let_each_message_go_after_its_last_table(monkeypatch):
    """consume=True gives the tables consume=False gives, drops each signal once its last reader is
    converted and each message once the last table that reads it is built (here Bremse_3 feeds
    vehicle and, by the profile, correvit); without it the frames are left as they were."""
    from evade.formats.decoders import signals as signals_mod
    from evade.profile import load_profile
    from evade.runlog import RunLog

    rng = np.random.default_rng(3)
    t = 100.0 + 0.01 * np.arange(400)
    dbs = {bus: can_fmt.load_dbc(dbc_text(bus), name=bus) for bus in ("imu", "vehicle")}
    kept = {bus: {m.name: pd.DataFrame({"t": t + 3e-4 * k, **{s.name: rng.uniform(0.0, 5.0, len(t)) for s in m.signals}})
                  for k, m in enumerate(db.messages)} for bus, db in dbs.items()}
    given = {bus: {m: df.copy() for m, df in msgs.items()} for bus, msgs in kept.items()}   # to give up
    profile = load_profile(sets=['signals.correvit_v_long.bus="vehicle"', 'signals.correvit_v_long.message="Bremse_3"',
                                 'signals.correvit_v_long.signal="Radgeschw__VL_4_1"',
                                 'signals.correvit_v_long.unit="km/h"', 'signals.correvit_v_lat.bus="absent"'])
    there_when_built: dict[str, set[str]] = {}
    bremse_3_columns: dict[str, list[str]] = {}
    build = signals_mod._canonical_table

    def watched(table, entries, decoded, dbcs, log, converted=None):
        there_when_built[table] = {m for msgs in decoded.values() for m in msgs}
        if "Bremse_3" in decoded.get("vehicle", {}):
            bremse_3_columns[table] = list(decoded["vehicle"]["Bremse_3"].columns)
        return build(table, entries, decoded, dbcs, log, converted)

    monkeypatch.setattr(signals_mod, "_canonical_table", watched)
    consumed = signals_mod.canonical_from_signals(profile, given, dbs, RunLog(), consume=True)
    monkeypatch.setattr(signals_mod, "_canonical_table", build)
    whole = signals_mod.canonical_from_signals(profile, kept, dbs, RunLog())
    assert sorted(consumed) == sorted(whole) == ["correvit", "imu", "vehicle"]
    for name in whole:
        pd.testing.assert_frame_equal(consumed[name], whole[name])
    np.testing.assert_array_equal(whole["correvit"]["v_long"], whole["vehicle"]["wheel_speed_fl"])
    # correvit, the last table, was built with Bremse_3 still there and the others gone, and of
    # Bremse_3 only the column it reads (the other wheels went once vehicle had converted them)
    assert "Bremse_3" in there_when_built["correvit"]
    assert bremse_3_columns["correvit"] == ["t", "Radgeschw__VL_4_1"]
    assert "Radgeschw__VR_4_1" in bremse_3_columns["vehicle"]
    assert not {"IMU_Accel", "IMU_Rate", "Lenkhilfe_3", "Bremse_5"} & there_when_built["correvit"]
    mapped = {"IMU_Accel", "IMU_Rate", "Bremse_3", "Lenkhilfe_3", "Bremse_5"}
    assert not mapped & {m for msgs in given.values() for m in msgs}          # all let go at the end
    assert mapped <= {m for msgs in kept.values() for m in msgs}              # without consume: kept
    assert all(len(df.columns) == len(m.signals) + 1 for bus, db in dbs.items() for m in db.messages
               for df in [kept[bus][m.name]])                                 # ... with every column
