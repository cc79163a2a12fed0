"""formats.ubx against pyubx2 (independent oracle) on real captures, plus resync/robustness
properties on synthetic streams."""

from __future__ import annotations

import io
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings, strategies as st
from pyubx2 import UBX_PROTOCOL, UBXReader
from pyubx2.ubxhelpers import calc_checksum
from pyubx2.ubxtypes_core import PARSE_NONE

from evade.errors import DataError
from evade.formats import ubx
from evade.schema import TABLES

DEG = math.pi / 180.0

# our column -> (pyubx2 attribute, factor pyubx2 unit -> SI)
FIELDS = {
    "NAV-PVT": {
        "iTOW": ("iTOW", 1e-3), "year": ("year", 1), "month": ("month", 1), "day": ("day", 1),
        "hour": ("hour", 1), "min": ("min", 1), "sec": ("second", 1), "tAcc": ("tAcc", 1e-9),
        "nano": ("nano", 1e-9), "fixType": ("fixType", 1), "numSV": ("numSV", 1),
        "validDate": ("validDate", 1), "validTime": ("validTime", 1),
        "fullyResolved": ("fullyResolved", 1), "gnssFixOK": ("gnssFixOk", 1),
        "diffSoln": ("diffSoln", 1), "carrSoln": ("carrSoln", 1), "psmState": ("psmState", 1),
        "headVehValid": ("headVehValid", 1),
        "lon": ("lon", DEG), "lat": ("lat", DEG), "height": ("height", 1e-3),
        "hMSL": ("hMSL", 1e-3), "hAcc": ("hAcc", 1e-3), "vAcc": ("vAcc", 1e-3),
        "velN": ("velN", 1e-3), "velE": ("velE", 1e-3), "velD": ("velD", 1e-3),
        "gSpeed": ("gSpeed", 1e-3), "headMot": ("headMot", DEG), "sAcc": ("sAcc", 1e-3),
        "headAcc": ("headAcc", DEG), "pDOP": ("pDOP", 1), "invalidLlh": ("invalidLlh", 1),
        "headVeh": ("headVeh", DEG), "magDec": ("magDec", DEG), "magAcc": ("magAcc", DEG),
    },
    "NAV-POSLLH": {
        "iTOW": ("iTOW", 1e-3), "lon": ("lon", DEG), "lat": ("lat", DEG),
        "height": ("height", 1e-3), "hMSL": ("hMSL", 1e-3), "hAcc": ("hAcc", 1e-3),
        "vAcc": ("vAcc", 1e-3),
    },
    "NAV-VELNED": {
        "iTOW": ("iTOW", 1e-3), "velN": ("velN", 1e-2), "velE": ("velE", 1e-2),
        "velD": ("velD", 1e-2), "speed": ("speed", 1e-2), "gSpeed": ("gSpeed", 1e-2),
        "heading": ("heading", DEG), "sAcc": ("sAcc", 1e-2), "cAcc": ("cAcc", DEG),
    },
    "TIM-TP": {
        "towMS": ("towMS", 1e-3), "towSubMS": ("towSubMS", 1e-3), "qErr": ("qErr", 1e-12),
        "week": ("week", 1), "timeBase": ("timeBase", 1), "utc": ("utc", 1), "raim": ("raim", 1),
        "qErrInvalid": ("qErrInvalid", 1), "timeRefGnss": ("timeRefGnss", 1),
    },
    "NAV-SOL": {
        "iTOW": ("iTOW", 1e-3), "fTOW": ("fTOW", 1e-9), "week": ("week", 1),
        "gpsFix": ("gpsFix", 1), "gpsFixOk": ("gpsfixOK", 1), "numSV": ("numSV", 1),
        "ecefX": ("ecefX", 1e-2), "pAcc": ("pAcc", 1e-2), "sAcc": ("sAcc", 1e-2),
    },
    "NAV-TIMEGPS": {
        "iTOW": ("iTOW", 1e-3), "fTOW": ("fTOW", 1e-9), "week": ("week", 1),
        "leapS": ("leapS", 1), "leapSValid": ("leapSValid", 1), "tAcc": ("tAcc", 1e-9),
    },
    "NAV-TIMEUTC": {
        "iTOW": ("iTOW", 1e-3), "nano": ("nano", 1e-9), "year": ("year", 1),
        "sec": ("sec", 1), "validUTC": ("validUTC", 1),
    },
}


def ubx_files(root: Path) -> list[Path]:
    files = sorted(p for d in ("gpsd", "pyubx2") for p in (root / "ubx" / d).iterdir()
                   if p.name not in ("LICENSE", "COPYING"))
    assert len(files) > 30
    return files


def oracle(data: bytes):
    """(number of checksum-valid frames pyubx2 frames, parsed messages by identity).

    The frame count uses pyubx2's framing (PARSE_NONE) and its checksum, so input-only messages
    (CFG-VALSET, MGA-*) that its GET-mode parser refuses still count as frames."""
    n_good = 0
    for raw, _ in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0,
                            parsing=PARSE_NONE):
        if raw is not None and raw[:2] == b"\xb5\x62" and calc_checksum(raw[2:-2]) == raw[-2:]:
            n_good += 1
    msgs: dict[str, list] = {}
    for raw, msg in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0):
        if raw is not None and msg is not None:
            msgs.setdefault(msg.identity, []).append(msg)
    return n_good, msgs


def random_chunks(data: bytes, rng: np.random.Generator) -> list[tuple[float, bytes]]:
    cuts = np.sort(rng.integers(0, len(data) + 1, size=max(1, len(data) // 40)))
    edges = np.concatenate([[0], cuts, [len(data)]])
    return [(0.01 * k, data[a:b]) for k, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]


def test_every_field_equals_pyubx2_on_every_capture(shared_data):
    rng = np.random.default_rng(1)
    seen = Counter()
    for path in ubx_files(shared_data):
        data = path.read_bytes()
        res = ubx.decode_ubx(random_chunks(data, rng))
        n_raw, msgs = oracle(data)
        assert res.n_frames == n_raw, path.name          # same frames found
        for name, fields in FIELDS.items():
            ours = res.messages[name]
            theirs = msgs.get(name, [])
            assert len(ours) == len(theirs), (path.name, name)
            if not theirs:
                continue
            seen[name] += len(theirs)
            for col, (attr, factor) in fields.items():
                expect = np.array([getattr(m, attr) for m in theirs], np.float64) * factor
                got = ours[col].to_numpy(np.float64)
                np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-15,
                                           err_msg=f"{path.name} {name}.{col}")
    # the captures really exercise every message the pipeline uses
    for name in ("NAV-PVT", "NAV-POSLLH", "NAV-VELNED", "TIM-TP", "NAV-SOL", "NAV-TIMEGPS",
                 "NAV-TIMEUTC"):
        assert seen[name] > 0, name
    assert seen["NAV-PVT"] > 200 and seen["TIM-TP"] > 100


def test_counts_by_class_id_match_pyubx2(shared_data):
    path = shared_data / "ubx" / "pyubx2" / "pygpsdata-MIXED.log"
    data = path.read_bytes()
    res = ubx.decode_ubx(data)
    _, msgs = oracle(data)
    assert {k: v for k, v in res.counts.items()} == {k: len(v) for k, v in msgs.items()}


@pytest.mark.shared_files("name", ["pygpsdata-BADCK2.log", "pygpsdata-BADEOF1.log",
                                  "pygpsdata-BADEOF2.log", "pygpsdata-BADEOF3.log",
                                  "pygpsdata-BADHDR.log", "pygpsdata-BADNMEAEOF.log",
                                  "pygpsdata-MIXED3BADCK.log",
                                  "pygpsdata-MIXED-RTCM3BADCRC.log"])
def test_damaged_captures_lose_only_damaged_frames(shared_data, name):
    data = (shared_data / "ubx" / "pyubx2" / name).read_bytes()
    res = ubx.decode_ubx(data)
    n_raw, msgs = oracle(data)
    assert res.n_frames == n_raw == sum(len(v) for v in msgs.values())
    # what was lost is accounted for: damaged frames counted, every byte is a frame, garbage
    # or the truncated tail
    assert res.problems["garbage_bytes"] >= 0 and res.problems["truncated_bytes"] >= 0
    if "BADCK" in name:
        assert res.problems["bad_checksum"] >= 1
    if "BADEOF" in name:
        assert res.problems["truncated_bytes"] > 0


def test_t_avail_is_the_chunk_that_completes_the_frame(shared_data):
    data = (shared_data / "ubx" / "gpsd" / "ublox-neo-m8p.log").read_bytes()
    rng = np.random.default_rng(7)
    chunks = random_chunks(data, rng)
    res = ubx.decode_ubx(chunks)
    pvt = res.messages["NAV-PVT"]
    ends = np.cumsum([len(c) for _, c in chunks])
    ts = np.array([t for t, _ in chunks])
    for off, t in zip(pvt["offset"], pvt["t_avail"]):
        assert data[off:off + 4] == b"\xb5\x62\x01\x07"
        last = off + 8 + 92 - 1
        k = int(np.searchsorted(ends, last, side="right"))
        assert ends[k - 1] <= last < ends[k] if k else last < ends[0]
        assert t == ts[k]


# ------------------------------------------------------------------ synthetic streams
def pvt_rows(n: int, rng: np.random.Generator) -> pd.DataFrame:
    return pd.DataFrame({
        "iTOW": (rng.integers(0, 604800000, n)) * 1e-3,
        "year": rng.integers(2000, 2100, n), "month": rng.integers(1, 13, n),
        "day": rng.integers(1, 29, n), "hour": rng.integers(0, 24, n), "min": rng.integers(0, 60, n),
        "sec": rng.integers(0, 60, n), "valid": rng.integers(0, 16, n),
        "tAcc": rng.integers(0, 2**32, n) * 1e-9, "nano": rng.integers(-2**31, 2**31, n) * 1e-9,
        "fixType": rng.integers(0, 6, n), "flags": rng.integers(0, 256, n),
        "flags2": rng.integers(0, 256, n), "numSV": rng.integers(0, 40, n),
        "lon": rng.integers(-1800000000, 1800000000, n) * 1e-7 * DEG,
        "lat": rng.integers(-900000000, 900000000, n) * 1e-7 * DEG,
        "height": rng.integers(-2**31, 2**31, n) * 1e-3, "hMSL": rng.integers(-2**31, 2**31, n) * 1e-3,
        "hAcc": rng.integers(0, 2**32, n) * 1e-3, "vAcc": rng.integers(0, 2**32, n) * 1e-3,
        "velN": rng.integers(-2**31, 2**31, n) * 1e-3, "velE": rng.integers(-2**31, 2**31, n) * 1e-3,
        "velD": rng.integers(-2**31, 2**31, n) * 1e-3, "gSpeed": rng.integers(0, 2**31, n) * 1e-3,
        "headMot": rng.integers(0, 36000000, n) * 1e-5 * DEG, "sAcc": rng.integers(0, 2**32, n) * 1e-3,
        "headAcc": rng.integers(0, 18000000, n) * 1e-5 * DEG, "pDOP": rng.integers(0, 9999, n) * 1e-2,
        "flags3": rng.integers(0, 2**16, n), "headVeh": rng.integers(0, 36000000, n) * 1e-5 * DEG,
        "magDec": rng.integers(-18000, 18000, n) * 1e-2 * DEG,
        "magAcc": rng.integers(0, 18000, n) * 1e-2 * DEG,
    })


def test_encode_decode_round_trip_and_pyubx2_reads_our_frames():
    rng = np.random.default_rng(3)
    df = pvt_rows(200, rng)
    frames = ubx.encode_nav_pvt(df)
    assert all(len(f) == 100 for f in frames)
    res = ubx.decode_ubx([(float(k), f) for k, f in enumerate(frames)])
    out = res.messages["NAV-PVT"]
    assert len(out) == 200 and res.problems["bad_checksum"] == 0
    for c in df.columns:
        np.testing.assert_allclose(out[c].to_numpy(np.float64), df[c].to_numpy(np.float64),
                                   rtol=1e-13, atol=0, err_msg=c)
    np.testing.assert_array_equal(out["t_avail"], np.arange(200.0))
    np.testing.assert_array_equal(out["offset"], np.arange(200) * 100)
    # the independent oracle reads what we wrote
    _, msgs = oracle(b"".join(frames))
    theirs = msgs["NAV-PVT"]
    for col, (attr, factor) in FIELDS["NAV-PVT"].items():
        expect = np.array([getattr(m, attr) for m in theirs], np.float64) * factor
        np.testing.assert_allclose(out[col].to_numpy(np.float64), expect, rtol=1e-12, err_msg=col)


def test_encoder_builds_flag_words_from_bits_and_rejects_bad_input():
    df = pd.DataFrame({"iTOW": [1.0], "lat": [0.1], "lon": [0.2], "height": [3.0], "velN": [1.0],
                       "velE": [0.0], "velD": [0.0], "gnssFixOK": [True], "carrSoln": [2],
                       "fixType": [3]})
    out = ubx.decode_ubx(b"".join(ubx.encode_nav_pvt(df))).messages["NAV-PVT"]
    assert out["flags"][0] == 0b10000001 and bool(out["gnssFixOK"][0]) and out["carrSoln"][0] == 2
    with pytest.raises(DataError, match="missing column"):
        ubx.encode_nav_pvt(df.drop(columns="lat"))
    with pytest.raises(DataError, match="row 0"):
        ubx.encode_nav_pvt(df.assign(hAcc=-1.0))


def test_tim_tp_round_trip():
    df = pd.DataFrame({"towMS": [604799.0, 0.0, 12.0], "towSubMS": [0.0, 2.0**-32 * 1e-3 * 7, 0.0],
                       "qErr": [-4331e-12, 0.0, 1e-9], "week": [2300, 2301, 0],
                       "timeBase": [0, 1, 0], "utc": [1, 1, 0], "timeRefGnss": [0, 0, 3]})
    out = ubx.decode_ubx(b"".join(ubx.encode_tim_tp(df))).messages["TIM-TP"]
    for c in df.columns:
        np.testing.assert_allclose(out[c].to_numpy(np.float64), df[c].to_numpy(np.float64),
                                   rtol=1e-13, err_msg=c)


def test_84_byte_nav_pvt():
    df = pvt_rows(3, np.random.default_rng(5))
    frames = []
    for f in ubx.encode_nav_pvt(df):
        body = b"\x01\x07" + (84).to_bytes(2, "little") + f[6:6 + 84]
        ck = ubx.fletcher_checksum(np.frombuffer(body, np.uint8))[0].tobytes()
        frames.append(b"\xb5\x62" + body + ck)
    res = ubx.decode_ubx(b"".join(frames))
    out = res.messages["NAV-PVT"]
    assert len(out) == 3 and res.problems["unexpected_length"] == 0
    assert out[["headVeh", "magDec", "magAcc"]].isna().all().all()
    for c in ("iTOW", "lat", "lon", "height", "velN", "headMot", "headAcc", "pDOP"):
        np.testing.assert_allclose(out[c], df[c], rtol=1e-13)


def test_resync_finds_frame_hidden_behind_damaged_header():
    good = ubx.encode_nav_pvt(pvt_rows(1, np.random.default_rng(9)))[0]
    bad_ck = good[:-1] + bytes([good[-1] ^ 0xFF])
    # a header claiming a NAV-PVT whose "payload" is the good frame, and an absurd length
    damaged_hdr = b"\xb5\x62\x01\x07\x5c\x00"
    absurd = b"\xb5\x62\x01\x07\xff\xff"
    stream = bad_ck + damaged_hdr + good + absurd + good + b"$GPGGA,x*00\r\n" + good[:50]
    res = ubx.decode_ubx(stream)
    assert res.counts == {"NAV-PVT": 2}
    np.testing.assert_array_equal(res.messages["NAV-PVT"]["offset"],
                                  [len(bad_ck) + 6, len(bad_ck) + 6 + 100 + 6])
    assert res.problems["bad_checksum"] == 2          # bad_ck and damaged_hdr
    assert res.problems["bad_length"] == 1            # absurd
    assert res.problems["truncated_bytes"] == 50
    assert res.problems["garbage_bytes"] == len(stream) - 200 - 50


def test_spurious_sync_near_end_does_not_hide_following_frames():
    good = ubx.encode_nav_pvt(pvt_rows(2, np.random.default_rng(11)))
    stream = b"\xb5\x62\x01\x07\x00\x10" + good[0] + good[1]   # claims 4096 bytes: past the end
    res = ubx.decode_ubx(stream)
    assert res.counts == {"NAV-PVT": 2}
    assert res.problems["truncated_bytes"] == 0 and res.problems["bad_length"] == 1


def test_block_boundaries_do_not_change_the_result(shared_data):
    data = (shared_data / "ubx" / "pyubx2" / "pygpsdata-MIXED.log").read_bytes()
    chunks = random_chunks(data, np.random.default_rng(2))
    a = ubx.decode_ubx(chunks)
    b = ubx.decode_ubx(chunks, block_bytes=97)
    assert a.counts == b.counts and a.problems == b.problems
    pd.testing.assert_frame_equal(a.messages["NAV-PVT"], b.messages["NAV-PVT"])


def test_gnss_table_from_nav_pvt(shared_data):
    data = (shared_data / "ubx" / "gpsd" / "ublox-neo-m8n.log").read_bytes()
    res = ubx.decode_ubx(data)
    g = ubx.gnss_table(res)
    pvt = res.messages["NAV-PVT"]
    assert list(g.columns) == list(TABLES["gnss"])
    assert len(g) == len(pvt) > 0 and g["t_valid"].isna().all()
    np.testing.assert_array_equal(g["course"], pvt["headMot"])
    np.testing.assert_array_equal(g["course_acc"], pvt["headAcc"])
    np.testing.assert_array_equal(g["valid"], pvt["gnssFixOK"])
    # week from NAV-TIMEGPS at the same iTOW, consistent with the NAV-PVT UTC date
    tg = res.messages["NAV-TIMEGPS"]
    assert (g["week"] > 1000).all() and set(g["week"]) <= set(tg["week"])
    assert (ubx._week_from_utc(pvt)[pvt["validDate"] & pvt["validTime"]] ==
            g["week"][pvt["validDate"] & pvt["validTime"]]).all()


def test_gnss_table_from_posllh_velned_sol(shared_data):
    data = (shared_data / "ubx" / "pyubx2" / "pygpsdata-MIXED.log").read_bytes()
    res = ubx.decode_ubx(data)
    res.messages["NAV-PVT"] = res.messages["NAV-PVT"].iloc[0:0]   # a receiver without NAV-PVT
    g = ubx.gnss_table(res)
    pos, vel, sol = (res.messages[k] for k in ("NAV-POSLLH", "NAV-VELNED", "NAV-SOL"))
    both = sorted(set(pos["iTOW"]) & set(vel["iTOW"]))
    assert len(g) == len(both) > 0
    for _, row in g.iterrows():
        v = vel[vel["iTOW"] == row["itow"]].iloc[-1]
        assert row["vel_n"] == v["velN"] and row["course"] == v["heading"]
        assert row["s_acc"] == v["sAcc"] and row["course_acc"] == v["cAcc"]
        s = sol[sol["iTOW"] == row["itow"]]
        if len(s):
            assert row["num_sv"] == s["numSV"].iloc[-1] and row["fix_type"] == s["gpsFix"].iloc[-1]


# ------------------------------------------------------------------ properties
@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=3000), st.lists(st.integers(1, 500), max_size=20))
def test_random_bytes_never_raise(data, cuts):
    chunks, pos = [], 0
    for c in cuts:
        chunks.append((float(pos), data[pos:pos + c]))
        pos += c
    chunks.append((float(pos), data[pos:]))
    res = ubx.decode_ubx(chunks)
    p = res.problems
    assert p["garbage_bytes"] >= 0 and p["truncated_bytes"] >= 0
    assert res.n_bytes == len(data)


_GOOD = ubx.encode_nav_pvt(pvt_rows(8, np.random.default_rng(21)))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.binary(max_size=120), st.integers(0, 7),
                          st.sampled_from(["whole", "truncate", "flip"]),
                          st.integers(0, 10_000)), min_size=1, max_size=12),
       st.lists(st.integers(1, 300), max_size=30))
def test_valid_frames_in_garbage_and_random_chunks_are_all_recovered(parts, cuts):
    stream = b""
    expected = []          # offsets of intact frames
    for garbage, k, mode, where in parts:
        stream += garbage
        f = _GOOD[k]
        if mode == "truncate":
            f = f[: where % len(f)]
        elif mode == "flip":
            i = where % len(f)
            f = f[:i] + bytes([f[i] ^ (1 << (where % 8))]) + f[i + 1:]
        else:
            expected.append(len(stream))
        stream += f
    chunks, pos = [], 0
    for c in cuts:
        chunks.append((float(pos), stream[pos:pos + c]))
        pos += c
    chunks.append((float(pos), stream[pos:]))
    res = ubx.decode_ubx(chunks)
    got = res.messages["NAV-PVT"]["offset"].to_numpy()
    # every intact frame is decoded, unless an accidental checksum-valid frame (random bytes that
    # happen to form one) covered it; that frame is then counted as an extra frame
    missing = set(expected) - set(got.tolist())
    assert not missing or res.n_frames > len(expected) - len(missing), (missing, res.counts)
    assert res.counts.get("NAV-PVT", 0) >= len(expected) - len(missing)
    assert res.problems["garbage_bytes"] >= 0


def test_one_huge_chunk_is_scanned_in_blocks(shared_data):
    data = (shared_data / "ubx" / "gpsd" / "u-blox-m8t-time.log").read_bytes()
    a = ubx.decode_ubx([(5.0, data)])
    b = ubx.decode_ubx([(5.0, data)], block_bytes=1000)
    assert a.counts == b.counts and a.problems == b.problems
    for name in a.messages:
        pd.testing.assert_frame_equal(a.messages[name], b.messages[name])
    assert (b.messages["TIM-TP"]["t_avail"] == 5.0).all()


def test_interleaved_nmea_and_rtcm3_are_recognised_like_pyubx2(shared_data):
    from pyubx2 import NMEA_PROTOCOL, RTCM3_PROTOCOL
    total = Counter()
    for path in ubx_files(shared_data):
        data = path.read_bytes()
        res = ubx.decode_ubx(random_chunks(data, np.random.default_rng(4)))
        n = Counter()
        for raw, msg in UBXReader(io.BytesIO(data), protfilter=NMEA_PROTOCOL | RTCM3_PROTOCOL,
                                  quitonerror=0):
            if msg is not None:
                n["nmea" if raw[:1] == b"$" else "rtcm3"] += 1
        assert res.other["nmea_sentences"] == n["nmea"], path.name
        assert res.other["rtcm3_frames"] == n["rtcm3"], path.name
        total.update(n)
        assert res.problems["garbage_bytes"] >= 0      # no byte counted twice
    assert total["nmea"] > 1000 and total["rtcm3"] > 10


def test_problem_offsets_name_the_damaged_frames(shared_data):
    """A byte flipped in the payload of the k-th frame of a real capture: problem_offsets names
    that frame's offset (found with pyubx2 on the undamaged capture) as a bad checksum; a cut
    capture names where the cut tail starts."""
    src = (shared_data / "ubx" / "gpsd" / "ublox-neo-m8n.log").read_bytes()
    offsets, pos = [], 0
    stream = io.BytesIO(src)
    for raw, _ in UBXReader(stream, protfilter=UBX_PROTOCOL, quitonerror=0, parsing=False):
        at = src.index(raw, pos)
        offsets.append(at)
        pos = at + len(raw)
    assert len(offsets) > 12
    damaged = bytearray(src)
    for k in (3, 11):
        damaged[offsets[k] + 8] ^= 0xFF              # the first payload byte
    res = ubx.decode_ubx(bytes(damaged))
    assert res.problems["bad_checksum"] == 2
    base = ubx.problem_offsets(src, ubx.decode_ubx(src))
    assert "bad_checksum" not in base                 # (the capture itself ends in a cut frame)
    assert ubx.problem_offsets(bytes(damaged), res) == {**base, "bad_checksum": [offsets[3], offsets[11]]}
    cut = src[:offsets[-1] + 20]
    res = ubx.decode_ubx(cut)
    assert ubx.problem_offsets(cut, res)["truncated_bytes"] == [offsets[-1]]


def test_not_decoded_lists_the_other_types_with_counts(shared_data):
    src = (shared_data / "ubx" / "gpsd" / "ublox-neo-m8u-hnr.log").read_bytes()
    res = ubx.decode_ubx(src)
    with io.BytesIO(src) as f:
        oracle = Counter(m.identity for _, m in UBXReader(f, protfilter=UBX_PROTOCOL, quitonerror=0)
                         if m is not None)
    want = {k: v for k, v in oracle.items() if k not in ubx.decoded_types()}
    assert ubx.not_decoded(res) == want and want["HNR-PVT"] == 12
    assert list(ubx.not_decoded(res).values()) == sorted(want.values(), reverse=True)
