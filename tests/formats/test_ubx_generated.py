"""formats.ubx against pyubx2 on streams built with pyubx2's own generator (siblings of the
real-capture tests of test_ubx.py, which skip without ../shared).

The frames come from ``pyubx2.UBXMessage(...).serialize()`` (random payloads: every bit of every
field is exercised, and physically meaningful drives for the gnss table), NMEA sentences from
pynmeagps and RTCM 3 frames from pyrtcm (pyubx2's own dependencies); the expected values are
pyubx2's parse of the same bytes, never evade's encoder.
"""

from __future__ import annotations

import io
import math
from collections import Counter

import numpy as np
import pandas as pd
import pytest
from pynmeagps import NMEAMessage
from pyrtcm import RTCMMessage
from pyubx2 import GET, NMEA_PROTOCOL, RTCM3_PROTOCOL, UBX_PROTOCOL, UBXMessage, UBXReader
from pyubx2.ubxhelpers import calc_checksum
from pyubx2.ubxtypes_core import PARSE_NONE

from evade import timesync
from evade.formats import ubx
from evade.profile import defaults
from evade.runlog import RunLog
from evade.schema import TABLES

DEG = math.pi / 180.0

# payload length of each decoded type (u-blox interface description) and its class name
DECODED = {"NAV-PVT": 92, "NAV-POSLLH": 28, "NAV-VELNED": 36, "NAV-SOL": 52, "NAV-STATUS": 16,
           "NAV-TIMEUTC": 20, "NAV-TIMEGPS": 16, "TIM-TP": 16}
# types evade does not decode, as a receiver sends them besides
OTHER = {"NAV-DOP": 18, "NAV-CLOCK": 20, "NAV-TIMELS": 24, "HNR-PVT": 72, "NAV-EOE": 4, "ACK-ACK": 2}

# evade column -> (pyubx2 attribute, factor pyubx2 unit -> SI), from the interface description
FIELDS = {
    "NAV-PVT": {
        "iTOW": ("iTOW", 1e-3), "year": ("year", 1), "month": ("month", 1), "day": ("day", 1),
        "hour": ("hour", 1), "min": ("min", 1), "sec": ("second", 1), "tAcc": ("tAcc", 1e-9),
        "nano": ("nano", 1e-9), "fixType": ("fixType", 1), "numSV": ("numSV", 1),
        "validDate": ("validDate", 1), "validTime": ("validTime", 1),
        "fullyResolved": ("fullyResolved", 1), "validMag": ("validMag", 1),
        "gnssFixOK": ("gnssFixOk", 1), "diffSoln": ("diffSoln", 1), "psmState": ("psmState", 1),
        "headVehValid": ("headVehValid", 1), "carrSoln": ("carrSoln", 1),
        "confirmedAvai": ("confirmedAvai", 1), "confirmedDate": ("confirmedDate", 1),
        "confirmedTime": ("confirmedTime", 1),
        "lon": ("lon", DEG), "lat": ("lat", DEG), "height": ("height", 1e-3),
        "hMSL": ("hMSL", 1e-3), "hAcc": ("hAcc", 1e-3), "vAcc": ("vAcc", 1e-3),
        "velN": ("velN", 1e-3), "velE": ("velE", 1e-3), "velD": ("velD", 1e-3),
        "gSpeed": ("gSpeed", 1e-3), "headMot": ("headMot", DEG), "sAcc": ("sAcc", 1e-3),
        "headAcc": ("headAcc", DEG), "pDOP": ("pDOP", 1), "invalidLlh": ("invalidLlh", 1),
        "lastCorrectionAge": ("lastCorrectionAge", 1),
        "headVeh": ("headVeh", DEG), "magDec": ("magDec", DEG), "magAcc": ("magAcc", DEG),
    },
    "NAV-POSLLH": {
        "iTOW": ("iTOW", 1e-3), "lon": ("lon", DEG), "lat": ("lat", DEG), "height": ("height", 1e-3),
        "hMSL": ("hMSL", 1e-3), "hAcc": ("hAcc", 1e-3), "vAcc": ("vAcc", 1e-3),
    },
    "NAV-VELNED": {
        "iTOW": ("iTOW", 1e-3), "velN": ("velN", 1e-2), "velE": ("velE", 1e-2), "velD": ("velD", 1e-2),
        "speed": ("speed", 1e-2), "gSpeed": ("gSpeed", 1e-2), "heading": ("heading", DEG),
        "sAcc": ("sAcc", 1e-2), "cAcc": ("cAcc", DEG),
    },
    "NAV-SOL": {
        "iTOW": ("iTOW", 1e-3), "fTOW": ("fTOW", 1e-9), "week": ("week", 1), "gpsFix": ("gpsFix", 1),
        "gpsFixOk": ("gpsfixOK", 1), "diffSoln": ("diffSoln", 1), "wknSet": ("wknSet", 1),
        "towSet": ("towSet", 1), "ecefX": ("ecefX", 1e-2), "ecefY": ("ecefY", 1e-2),
        "ecefZ": ("ecefZ", 1e-2), "pAcc": ("pAcc", 1e-2), "ecefVX": ("ecefVX", 1e-2),
        "ecefVY": ("ecefVY", 1e-2), "ecefVZ": ("ecefVZ", 1e-2), "sAcc": ("sAcc", 1e-2),
        "pDOP": ("pDOP", 1), "numSV": ("numSV", 1),
    },
    "NAV-STATUS": {
        "iTOW": ("iTOW", 1e-3), "gpsFix": ("gpsFix", 1), "gpsFixOk": ("gpsFixOk", 1),
        "diffSoln": ("diffSoln", 1), "wknSet": ("wknSet", 1), "towSet": ("towSet", 1),
        "diffCorr": ("diffCorr", 1), "carrSolnValid": ("carrSolnValid", 1),
        "mapMatching": ("mapMatching", 1), "psmState": ("psmState", 1),
        "spoofDetState": ("spoofDetState", 1), "carrSoln": ("carrSoln", 1),
        "ttff": ("ttff", 1e-3), "msss": ("msss", 1e-3),
    },
    "NAV-TIMEUTC": {
        "iTOW": ("iTOW", 1e-3), "tAcc": ("tAcc", 1e-9), "nano": ("nano", 1e-9), "year": ("year", 1),
        "month": ("month", 1), "day": ("day", 1), "hour": ("hour", 1), "min": ("min", 1),
        "sec": ("sec", 1), "validTOW": ("validTOW", 1), "validWKN": ("validWKN", 1),
        "validUTC": ("validUTC", 1), "utcStandard": ("utcStandard", 1),
    },
    "NAV-TIMEGPS": {
        "iTOW": ("iTOW", 1e-3), "fTOW": ("fTOW", 1e-9), "week": ("week", 1), "leapS": ("leapS", 1),
        "towValid": ("towValid", 1), "weekValid": ("weekValid", 1), "leapSValid": ("leapSValid", 1),
        "tAcc": ("tAcc", 1e-9),
    },
    "TIM-TP": {
        "towMS": ("towMS", 1e-3), "towSubMS": ("towSubMS", 1e-3), "qErr": ("qErr", 1e-12),
        "week": ("week", 1), "timeBase": ("timeBase", 1), "utc": ("utc", 1), "raim": ("raim", 1),
        "qErrInvalid": ("qErrInvalid", 1), "timeRefGnss": ("timeRefGnss", 1),
        "utcStandard": ("utcStandard", 1),
    },
}


# ------------------------------------------------------------------------ pyubx2's generator
def frame(name: str, payload: bytes) -> bytes:
    return UBXMessage(name.split("-")[0], name, GET, payload=payload).serialize()


def random_frames(name: str, n: int, rng: np.random.Generator, length: int | None = None) -> list[bytes]:
    length = (DECODED | OTHER)[name] if length is None else length
    return [frame(name, rng.bytes(length)) for _ in range(n)]


def nmea(rng: np.random.Generator) -> bytes:
    return NMEAMessage("GP", "GGA", GET, lat=50.0 + rng.random(), NS="N", lon=6.0 + rng.random(), EW="E",
                       quality=1, numSV=int(rng.integers(4, 20))).serialize()


def rtcm3(rng: np.random.Generator) -> bytes:
    # 1005: stationary reference station ARP (19 bytes), random coordinates behind the header
    return RTCMMessage(payload=bytes.fromhex("3ED0") + rng.bytes(17)).serialize()


def mixed_stream(rng: np.random.Generator, n_per_type: int = 6, nmea_every: int = 5) -> bytes:
    """Every decoded and some undecoded types in random order, NMEA and RTCM 3 in between."""
    frames = [f for name in (*DECODED, *OTHER) for f in random_frames(name, n_per_type, rng)]
    order = rng.permutation(len(frames))
    out = []
    for k, i in enumerate(order):
        out.append(frames[i])
        if k % nmea_every == 0:
            out.append(nmea(rng) if k % (2 * nmea_every) == 0 else rtcm3(rng))
    return b"".join(out)


def oracle(data: bytes):
    """(checksum-valid UBX frames by pyubx2's framing, pyubx2's parsed messages by identity)."""
    n_good = 0
    for raw, _ in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0, parsing=PARSE_NONE):
        if raw is not None and raw[:2] == b"\xb5\x62" and calc_checksum(raw[2:-2]) == raw[-2:]:
            n_good += 1
    msgs: dict[str, list] = {}
    for raw, msg in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0):
        if raw is not None and msg is not None:
            msgs.setdefault(msg.identity, []).append(msg)
    return n_good, msgs


def random_chunks(data: bytes, rng: np.random.Generator, mean: int = 40) -> list[tuple[float, bytes]]:
    cuts = np.sort(rng.integers(0, len(data) + 1, size=max(1, len(data) // mean)))
    edges = np.concatenate([[0], cuts, [len(data)]])
    return [(0.01 * k, data[a:b]) for k, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]


def assert_fields_equal(res, msgs, name, where=""):
    ours, theirs = res.messages[name], msgs.get(name, [])
    assert len(ours) == len(theirs) > 0, (where, name)
    for col, (attr, factor) in FIELDS[name].items():
        expect = np.array([getattr(m, attr) for m in theirs], np.float64) * factor
        np.testing.assert_allclose(ours[col].to_numpy(np.float64), expect, rtol=1e-12, atol=1e-15,
                                   err_msg=f"{where} {name}.{col}")


# --------------------------------------------------------------------------- field by field
CHUNKINGS = ("whole", "random-chunks", "small-blocks", "byte-by-byte")


def _decode(data: bytes, chunking: str, rng):
    if chunking == "whole":
        return ubx.decode_ubx(data)
    if chunking == "random-chunks":
        return ubx.decode_ubx(random_chunks(data, rng))
    if chunking == "byte-by-byte":                 # a serial port read one byte at a time
        return ubx.decode_ubx([(1e-3 * i, data[i:i + 1]) for i in range(len(data))])
    return ubx.decode_ubx([(0.0, data)], block_bytes=61)


_STREAMS: dict = {}


def type_stream(name: str, chunking: str):
    """(decoded result, pyubx2 messages, frame offsets) of 40 random ``name`` frames with NMEA and
    NAV-DOP in between, decoded in one of the CHUNKINGS (built once per module)."""
    key = (name, chunking)
    if key not in _STREAMS:
        rng = np.random.default_rng(sum(map(ord, name + chunking)))
        parts = random_frames(name, 40, rng)
        data = b"".join(p + (nmea(rng) if k % 7 == 0 else b"") + random_frames("NAV-DOP", 1, rng)[0]
                        for k, p in enumerate(parts))
        _STREAMS[key] = (_decode(data, chunking, rng), oracle(data), [data.index(p) for p in parts])
    return _STREAMS[key]


@pytest.mark.parametrize("chunking", CHUNKINGS)
@pytest.mark.parametrize("name", sorted(DECODED))
def test_frames_and_offsets_equal_pyubx2(name, chunking):
    res, (n_good, msgs), offsets = type_stream(name, chunking)
    assert res.n_frames == n_good == 80 and len(msgs[name]) == 40
    np.testing.assert_array_equal(res.messages[name]["offset"], offsets)   # random payloads: unique
    assert res.counts == {name: 40, "NAV-DOP": 40} and res.problems["garbage_bytes"] == 0


@pytest.mark.parametrize("chunking", CHUNKINGS)
@pytest.mark.parametrize("name, column", [(n, c) for n in sorted(DECODED) for c in FIELDS[n]])
def test_every_field_equals_pyubx2(name, column, chunking):
    """One field of one message type (its offset, width, sign, scaling or bit position) on 40
    random payloads, each chunking of the stream."""
    res, (_, msgs), _ = type_stream(name, chunking)
    attr, factor = FIELDS[name][column]
    expect = np.array([getattr(m, attr) for m in msgs[name]], np.float64) * factor
    np.testing.assert_allclose(res.messages[name][column].to_numpy(np.float64), expect, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("seed", range(4))
def test_mixed_stream_every_decoded_type_equals_pyubx2(seed):
    rng = np.random.default_rng(100 + seed)
    data = mixed_stream(rng)
    res = ubx.decode_ubx(random_chunks(data, rng))
    n_good, msgs = oracle(data)
    assert res.n_frames == n_good
    for name in DECODED:
        assert_fields_equal(res, msgs, name, f"seed {seed}")
    assert {k: v for k, v in res.counts.items()} == {k: len(v) for k, v in msgs.items()}
    assert res.problems["bad_checksum"] == 0 and res.problems["garbage_bytes"] == 0


def test_84_byte_nav_pvt_of_protocol_14():
    """u-blox 7 sends the 84-byte NAV-PVT: pyubx2 reads it as well (its fields up to pDOP)."""
    rng = np.random.default_rng(84)
    frames = random_frames("NAV-PVT", 20, rng, length=84)
    data = b"".join(frames)
    res = ubx.decode_ubx(data)
    n_good, msgs = oracle(data)
    assert res.n_frames == n_good == 20 and res.problems["unexpected_length"] == 0
    out, theirs = res.messages["NAV-PVT"], msgs["NAV-PVT"]
    for col in ("iTOW", "lat", "lon", "height", "velN", "headMot", "headAcc", "pDOP", "numSV"):
        attr, factor = FIELDS["NAV-PVT"][col]
        np.testing.assert_allclose(out[col], np.array([getattr(m, attr) for m in theirs], float) * factor,
                                   rtol=1e-12, err_msg=col)
    assert out[["headVeh", "magDec", "magAcc"]].isna().all().all()


@pytest.mark.parametrize("name, length", [("NAV-POSLLH", 27), ("TIM-TP", 20), ("NAV-TIMEGPS", 12)])
def test_unexpected_payload_length_is_counted_not_decoded(name, length):
    rng = np.random.default_rng(length)
    good = random_frames(name, 3, rng)
    odd = random_frames(name, 2, rng, length=length)
    data = b"".join([good[0], odd[0], good[1], odd[1], good[2]])
    res = ubx.decode_ubx(data)
    n_good, _ = oracle(data)
    assert res.n_frames == n_good == 5                    # checksum-valid frames, all of them
    assert len(res.messages[name]) == 3 and res.problems["unexpected_length"] == 2


# -------------------------------------------------------------------- damaged streams (BAD logs)
def _damaged(kind: str, rng: np.random.Generator) -> tuple[bytes, dict]:
    """A stream with one kind of damage as pyubx2's pygpsdata-BAD*.log hold, and the problem
    counters it must produce (at least)."""
    pvt = random_frames("NAV-PVT", 6, rng)
    sol = random_frames("NAV-SOL", 6, rng)
    good = [f for pair in zip(pvt, sol) for f in pair]
    if kind == "bad-checksum":                      # BADCK: the checksum of two frames spoiled
        for k in (2, 7):
            good[k] = good[k][:-1] + bytes([good[k][-1] ^ 0x5A])
        return b"".join(good), {"bad_checksum": 2}
    if kind == "bad-header":                        # BADHDR: a sync byte of one frame spoiled
        good[3] = b"\xb5\x63" + good[3][2:]
        return b"".join(good), {"garbage_bytes": 1}
    if kind == "eof-in-payload":                    # BADEOF: the stream ends inside a frame
        return b"".join(good) + pvt[0][:50], {"truncated_bytes": 50}
    if kind == "eof-in-header":
        return b"".join(good) + pvt[0][:4], {"truncated_bytes": 4}
    if kind == "eof-in-checksum":
        return b"".join(good) + pvt[0][:-1], {"truncated_bytes": len(pvt[0]) - 1}
    if kind == "nmea-cut":                          # BADNMEAEOF: the stream ends inside an NMEA sentence
        return b"".join(good) + nmea(rng)[:30], {}
    if kind == "nmea-bad-checksum":                 # MIXED3BADCK: NMEA with a wrong checksum
        s = nmea(rng)
        s = s[:-4] + (b"00" if s[-4:-2] != b"00" else b"11") + b"\r\n"
        return b"".join(good[:3]) + s + b"".join(good[3:]), {}
    if kind == "rtcm3-bad-crc":                     # MIXED-RTCM3BADCRC
        r = rtcm3(rng)
        r = r[:-1] + bytes([r[-1] ^ 0xFF])
        return b"".join(good[:4]) + rtcm3(rng) + r + b"".join(good[4:]), {}
    if kind == "garbage-between":
        return b"".join(g + rng.bytes(int(rng.integers(1, 40))).replace(b"\xb5", b"\x00")
                        for g in good), {}
    if kind == "absurd-length":                     # a header claiming 65535 bytes, then good frames
        return b"\xb5\x62\x01\x07\xff\xff" + b"".join(good), {"bad_length": 1}
    raise AssertionError(kind)


DAMAGE = ("bad-checksum", "bad-header", "eof-in-payload", "eof-in-header", "eof-in-checksum", "nmea-cut",
          "nmea-bad-checksum", "rtcm3-bad-crc", "garbage-between", "absurd-length")


@pytest.mark.parametrize("chunking", CHUNKINGS)
@pytest.mark.parametrize("kind", DAMAGE)
def test_damaged_streams_lose_only_damaged_frames(kind, chunking):
    rng = np.random.default_rng(sum(map(ord, kind)))
    data, want = _damaged(kind, rng)
    res = _decode(data, chunking, rng)
    # pyubx2 believes an absurd length and reads on to the end: its oracle is the stream behind
    # the spurious header, which evade must recover by resynchronising
    n_good, msgs = oracle(data[6:] if kind == "absurd-length" else data)
    assert res.n_frames == n_good == sum(len(v) for v in msgs.values()) > 0
    for name in ("NAV-PVT", "NAV-SOL"):
        if msgs.get(name):
            assert_fields_equal(res, msgs, name, kind)
    for key, n in want.items():
        assert res.problems[key] >= n if key == "garbage_bytes" else res.problems[key] == n, (key, res.problems)
    assert res.problems["garbage_bytes"] >= 0 and res.problems["truncated_bytes"] >= 0
    assert res.n_bytes == len(data)


def test_problem_offsets_name_the_damaged_frames():
    rng = np.random.default_rng(5)
    frames = [f for name in ("NAV-PVT", "NAV-TIMEGPS", "NAV-DOP")
              for f in random_frames(name, 5, rng)]
    src = b"".join(frames)
    offsets = np.cumsum([0] + [len(f) for f in frames])[:-1]
    damaged = bytearray(src)
    for k in (3, 11):
        damaged[offsets[k] + 8] ^= 0xFF
    res = ubx.decode_ubx(bytes(damaged))
    assert res.problems["bad_checksum"] == 2
    assert ubx.problem_offsets(bytes(damaged), res)["bad_checksum"] == [offsets[3], offsets[11]]
    cut = src[:offsets[-1] + 20]
    assert ubx.problem_offsets(cut, ubx.decode_ubx(cut))["truncated_bytes"] == [offsets[-1]]
    assert ubx.problem_offsets(src, ubx.decode_ubx(src)) == {}


# ------------------------------------------------------------------------ stream mechanics
def test_t_avail_is_the_chunk_that_completes_the_frame():
    rng = np.random.default_rng(7)
    data = mixed_stream(rng)
    chunks = random_chunks(data, rng, mean=23)
    res = ubx.decode_ubx(chunks)
    ends = np.cumsum([len(c) for _, c in chunks])
    ts = np.array([t for t, _ in chunks])
    pvt = res.messages["NAV-PVT"]
    assert len(pvt) > 0
    for off, t in zip(pvt["offset"], pvt["t_avail"]):
        assert data[off:off + 4] == b"\xb5\x62\x01\x07"
        last = off + 8 + 92 - 1
        assert t == ts[int(np.searchsorted(ends, last, side="right"))]


@pytest.mark.parametrize("block_bytes", [1, 13, 97, 4096])
def test_block_boundaries_do_not_change_the_result(block_bytes):
    rng = np.random.default_rng(block_bytes)
    data, _ = _damaged("garbage-between", rng)
    data = mixed_stream(rng) + data + pvt_cut(rng)
    chunks = random_chunks(data, rng)
    a = ubx.decode_ubx(chunks)
    b = ubx.decode_ubx(chunks, block_bytes=block_bytes)
    assert a.counts == b.counts and a.problems == b.problems and a.other == b.other
    for name in DECODED:
        pd.testing.assert_frame_equal(a.messages[name], b.messages[name])


def pvt_cut(rng) -> bytes:
    return random_frames("NAV-PVT", 1, rng)[0][:37]


@pytest.mark.parametrize("mix", ["nmea", "rtcm3", "both"])
def test_interleaved_nmea_and_rtcm3_are_recognised_like_pyubx2(mix):
    rng = np.random.default_rng(len(mix))
    out = []
    for f in random_frames("NAV-PVT", 30, rng):
        out.append(f)
        if mix in ("nmea", "both"):
            out.append(nmea(rng))
        if mix in ("rtcm3", "both"):
            out.append(rtcm3(rng))
    data = b"".join(out)
    res = ubx.decode_ubx(random_chunks(data, rng))
    n = Counter()
    for raw, msg in UBXReader(io.BytesIO(data), protfilter=NMEA_PROTOCOL | RTCM3_PROTOCOL, quitonerror=0):
        if msg is not None:
            n["nmea" if raw[:1] == b"$" else "rtcm3"] += 1
    assert res.other["nmea_sentences"] == n["nmea"] == (30 if mix != "rtcm3" else 0)
    assert res.other["rtcm3_frames"] == n["rtcm3"] == (30 if mix != "nmea" else 0)
    assert res.problems["garbage_bytes"] == 0 and res.counts == {"NAV-PVT": 30}


def test_not_decoded_lists_the_other_types_with_counts():
    rng = np.random.default_rng(12)
    data = b"".join(random_frames("HNR-PVT", 12, rng) + random_frames("NAV-DOP", 3, rng)
                    + random_frames("NAV-PVT", 2, rng) + random_frames("ACK-ACK", 5, rng))
    res = ubx.decode_ubx(data)
    theirs = Counter(m.identity for _, m in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0)
                     if m is not None)
    want = {k: v for k, v in theirs.items() if k not in ubx.decoded_types()}
    assert ubx.not_decoded(res) == want == {"HNR-PVT": 12, "ACK-ACK": 5, "NAV-DOP": 3}
    assert list(ubx.not_decoded(res).values()) == [12, 5, 3]


# ------------------------------------------------------------------- a drive, physically meant
GPS_WEEK, LEAP_S = 2300, 18
TOW0_MS = 302_400_000


def _utc(tow_ms: int):
    t = pd.Timestamp("1980-01-06") + pd.Timedelta(days=7 * GPS_WEEK, milliseconds=tow_ms - 1000 * LEAP_S)
    return t


def pvt_drive(n: int = 25, *, with_pvt: bool = True, timegps: bool = True) -> tuple[bytes, list[int]]:
    """A 5 Hz receiver: NAV-PVT (or POSLLH + VELNED + SOL) with NAV-TIMEGPS, pyubx2-built from
    keyword values (scaled units as pyubx2 takes them: degrees, mm, mm/s)."""
    out, tows = [], []
    for k in range(n):
        tow = TOW0_MS + 200 * k
        tows.append(tow)
        u = _utc(tow)
        lat, lon = 50.78 + 1e-6 * k, 6.06 + 2e-6 * k
        if with_pvt:
            out.append(UBXMessage("NAV", "NAV-PVT", GET, iTOW=tow, year=u.year, month=u.month, day=u.day,
                                  hour=u.hour, min=u.minute, second=u.second, validDate=1, validTime=1,
                                  fullyResolved=1, fixType=3, gnssFixOk=1, numSV=9 + k % 3, lon=lon, lat=lat,
                                  height=181_250 + k, hMSL=133_000, hAcc=1500, vAcc=2500, velN=12_000 + k,
                                  velE=-3000, velD=10, gSpeed=12_400, headMot=345.5 + 0.01 * k, sAcc=120,
                                  headAcc=0.8, pDOP=1.3).serialize())
        else:
            out.append(UBXMessage("NAV", "NAV-POSLLH", GET, iTOW=tow, lon=lon, lat=lat, height=181_250 + k,
                                  hMSL=133_000, hAcc=1500, vAcc=2500).serialize())
            if k % 4 != 3:                                    # some epochs without velocity
                out.append(UBXMessage("NAV", "NAV-VELNED", GET, iTOW=tow, velN=1200 + k, velE=-300, velD=1,
                                      speed=1240, gSpeed=1236, heading=345.5, sAcc=12, cAcc=0.8).serialize())
            if k % 2 == 0:
                out.append(UBXMessage("NAV", "NAV-SOL", GET, iTOW=tow, week=GPS_WEEK, gpsFix=3, gpsfixOK=1,
                                      wknSet=1, towSet=1, numSV=7 + k % 5).serialize())
        if timegps:
            out.append(UBXMessage("NAV", "NAV-TIMEGPS", GET, iTOW=tow, week=GPS_WEEK, leapS=LEAP_S, towValid=1,
                                  weekValid=1, leapSValid=1, tAcc=20).serialize())
        if k % 5 == 0:
            out.append(nmea(np.random.default_rng(k)))
    return b"".join(out), tows


def test_gnss_table_from_nav_pvt():
    data, tows = pvt_drive()
    res = ubx.decode_ubx(data)
    g = ubx.gnss_table(res)
    _, msgs = oracle(data)
    pvt = msgs["NAV-PVT"]
    assert list(g.columns) == list(TABLES["gnss"]) and len(g) == len(pvt) == len(tows)
    assert g["t_valid"].isna().all()
    np.testing.assert_allclose(g["itow"], [m.iTOW * 1e-3 for m in pvt], rtol=1e-15)
    np.testing.assert_allclose(g["lat"], [m.lat * DEG for m in pvt], rtol=1e-14)
    np.testing.assert_allclose(g["lon"], [m.lon * DEG for m in pvt], rtol=1e-14)
    np.testing.assert_allclose(g["height"], [m.height * 1e-3 for m in pvt], rtol=1e-14)
    np.testing.assert_allclose(g["vel_n"], [m.velN * 1e-3 for m in pvt], rtol=1e-14)
    np.testing.assert_allclose(g["course"], [m.headMot * DEG for m in pvt], rtol=1e-14)
    np.testing.assert_allclose(g["course_acc"], [m.headAcc * DEG for m in pvt], rtol=1e-14)
    np.testing.assert_array_equal(g["num_sv"], [m.numSV for m in pvt])
    assert g["valid"].all() and (g["fix_type"] == 3).all()
    assert (g["week"] == GPS_WEEK).all()                # NAV-TIMEGPS and the UTC date agree on it


def test_gnss_week_from_the_utc_date_without_timegps():
    """A receiver sending NAV-PVT only: the GPS week from its UTC date and the leap seconds."""
    data, tows = pvt_drive(timegps=False)
    res = ubx.decode_ubx(data)
    assert len(res.messages["NAV-TIMEGPS"]) == 0
    g = ubx.gnss_table(res)
    assert len(g) == len(tows) and (g["week"] == GPS_WEEK).all()


def test_gnss_table_from_posllh_velned_sol():
    data, tows = pvt_drive(with_pvt=False)
    res = ubx.decode_ubx(data)
    g = ubx.gnss_table(res)
    _, msgs = oracle(data)
    vel = {m.iTOW: m for m in msgs["NAV-VELNED"]}
    sol = {m.iTOW: m for m in msgs["NAV-SOL"]}
    pos = {m.iTOW: m for m in msgs["NAV-POSLLH"]}
    both = sorted(set(pos) & set(vel))
    assert len(g) == len(both) == len(tows) - len(tows) // 4
    np.testing.assert_allclose(g["itow"], np.array(both) * 1e-3)
    for _, row in g.iterrows():
        key = int(round(row["itow"] * 1000))
        assert row["lat"] == pytest.approx(pos[key].lat * DEG, rel=1e-14)
        assert row["vel_n"] == pytest.approx(vel[key].velN * 1e-2, rel=1e-14)
        assert row["course"] == pytest.approx(vel[key].heading * DEG, rel=1e-14)
        assert row["s_acc"] == pytest.approx(vel[key].sAcc * 1e-2) and row["week"] == GPS_WEEK
        if key in sol:
            assert row["num_sv"] == sol[key].numSV and row["fix_type"] == sol[key].gpsFix


def timing_receiver(n: int = 60) -> bytes:
    """A timing receiver (as gpsd's u-blox-m8t-time.log): per second NAV-POSLLH, NAV-TIMEGPS,
    NAV-TIMEUTC and a TIM-TP announcing the next pulse in UTC."""
    out = []
    for k in range(n):
        tow = TOW0_MS + 1000 * k
        u = _utc(tow)
        out += [UBXMessage("TIM", "TIM-TP", GET, towMS=tow + 1000 - 1000 * LEAP_S, towSubMS=0, qErr=-1200 + k,
                           week=GPS_WEEK, timeBase=1, utc=1, timeRefGnss=0, utcStandard=3).serialize(),
                UBXMessage("NAV", "NAV-POSLLH", GET, iTOW=tow, lon=6.06, lat=50.78, height=181_000,
                           hMSL=133_000, hAcc=900, vAcc=1600).serialize(),
                UBXMessage("NAV", "NAV-TIMEGPS", GET, iTOW=tow, week=GPS_WEEK, leapS=LEAP_S, towValid=1,
                           weekValid=1, leapSValid=1, tAcc=15).serialize(),
                UBXMessage("NAV", "NAV-TIMEUTC", GET, iTOW=tow, tAcc=15, nano=0, year=u.year, month=u.month,
                           day=u.day, hour=u.hour, min=u.minute, sec=u.second, validTOW=1, validWKN=1,
                           validUTC=1, utcStandard=3).serialize()]
    return b"".join(out)


def test_one_huge_chunk_is_scanned_in_blocks():
    data = timing_receiver()
    a = ubx.decode_ubx([(5.0, data)])
    b = ubx.decode_ubx([(5.0, data)], block_bytes=1000)
    assert a.counts == b.counts == {"TIM-TP": 60, "NAV-POSLLH": 60, "NAV-TIMEGPS": 60, "NAV-TIMEUTC": 60}
    assert a.problems == b.problems
    for name in a.messages:
        pd.testing.assert_frame_equal(a.messages[name], b.messages[name])
    assert (b.messages["TIM-TP"]["t_avail"] == 5.0).all()
    _, msgs = oracle(data)
    for name in ("TIM-TP", "NAV-POSLLH", "NAV-TIMEGPS", "NAV-TIMEUTC"):
        assert_fields_equal(b, msgs, name)


def test_leap_seconds_and_utc_time_base_of_a_timing_receiver():
    """Sibling of test_timesync's real m8t capture: the leap seconds from NAV-TIMEUTC, pulses
    announced in UTC mapped to GPS time one second after the epoch."""
    res = ubx.decode_ubx(timing_receiver())
    leap, src = timesync.leap_seconds(res.messages, defaults(), RunLog())
    assert (leap, src) == (LEAP_S, "NAV-TIMEUTC")
    tp = res.messages["TIM-TP"]
    assert tp["timeBase"].all()
    tow, week, ok = timesync.announced_pulse_gps(tp, leap)
    assert ok.all()
    np.testing.assert_allclose(tow, res.messages["NAV-TIMEGPS"]["iTOW"].to_numpy() + 1.0, atol=1e-9)
    np.testing.assert_array_equal(week, GPS_WEEK)
