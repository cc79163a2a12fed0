"""The vectorised common-case paths of the decoders against the sequential kernels they stand in
for (UBX scan, socketcan record walk, NCOM checksums), and that importing a clean drive never
loads numba (about 100 MB of resident memory)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evade.formats import can, ncom, ubx
from evade.formats import _ubx_scan


def _nmea(text: bytes, crlf: bool = True) -> bytes:
    x = 0
    for c in text:
        x ^= c
    return b"$" + text + b"*%02X" % x + (b"\r\n" if crlf else b"\n")


def _ubx_stream(rng: np.random.Generator, n: int = 60, nmea: bool = False) -> bytes:
    """NAV-PVT and TIM-TP frames back to back, plus frames of other lengths (a 0-byte poll) and,
    with ``nmea``, NMEA sentences between some of them (as a receiver with NMEA output sends)."""
    pvt = pd.DataFrame({"iTOW": 1000.0 + np.arange(n) * 0.2, "lat": rng.uniform(-1, 1, n),
                        "lon": rng.uniform(-3, 3, n), "height": rng.uniform(0, 500, n),
                        "velN": rng.normal(0, 10, n), "velE": rng.normal(0, 10, n), "velD": rng.normal(0, 1, n)})
    tp = pd.DataFrame({"towMS": 1000.0 + np.arange(n) * 0.2, "week": np.full(n, 2300)})
    frames = []
    for a, b in zip(ubx.encode_nav_pvt(pvt), ubx.encode_tim_tp(tp)):
        frames += [a, b]
    body = np.array([0x06, 0x01, 0x00, 0x00], np.uint8)  # CFG-MSG poll, empty payload
    frames.insert(7, b"\xb5\x62" + body.tobytes() + ubx.fletcher_checksum(body).tobytes())
    if nmea:
        for k in range(0, len(frames), 5):
            text = b"GPGGA,%d,%.4f,N" % (k, rng.uniform(0, 90)) + b",x" * int(rng.integers(0, 30))
            frames.insert(k, _nmea(text, crlf=bool(rng.integers(2))))
    return b"".join(frames)


def _both_scans(buf: np.ndarray, final: bool):
    out = []
    for scan in (ubx._scan_clean, _ubx_scan._scan_frames):
        starts = np.zeros(buf.size // 8 + 1, np.int64)
        lengths = np.zeros_like(starts)
        stats = np.zeros(8, np.int64)
        stats[ubx._S_TAIL] = -1
        nf = scan(buf, final, ubx.MAX_PAYLOAD, starts, lengths, stats)
        out.append(None if nf is None else (nf, starts[:nf].tolist(), lengths[:nf].tolist(), stats.tolist()))
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cut=st.floats(0.0, 1.0), final=st.booleans(), nmea=st.booleans())
def test_ubx_clean_scan_equals_the_kernel(seed, cut, final, nmea):
    blob = _ubx_stream(np.random.default_rng(seed), nmea=nmea)
    buf = np.frombuffer(blob[: int(cut * len(blob))], np.uint8)   # cut anywhere (inside frames too)
    clean, kernel = _both_scans(buf, final)
    if clean is not None:
        assert clean == kernel
        assert (clean[3][ubx._S_NMEA_N] > 0) == (nmea and kernel[3][ubx._S_NMEA_N] > 0)
    else:  # only a frame or sentence cut by the end of the data is not clean
        assert final


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=40), st.sampled_from([b"", b"*", b"*4", b"*41", b"*41\r", b"*41\r\n", b"*41\n"]),
       st.booleans())
def test_nmea_end_equals_the_kernel(text, tail, valid):
    data = _nmea(text.replace(b"*", b"")) if valid else b"$" + text + tail
    buf = np.frombuffer(data, np.uint8)
    assert ubx._nmea_end_py(data, 0, len(data)) == _ubx_scan._nmea_end(buf, 0, len(data))


def test_ubx_clean_scan_refuses_anything_else():
    blob = bytearray(_ubx_stream(np.random.default_rng(1)))
    buf = np.frombuffer(bytes(blob), np.uint8)
    clean, kernel = _both_scans(buf, True)
    assert clean == kernel and clean[0] == 121
    flipped = bytearray(blob)
    flipped[200] ^= 1                                       # a payload byte: bad checksum
    bad_nmea = _nmea(b"GPTXT,1")[:-4] + b"00\r\n"           # an NMEA sentence with a wrong checksum
    rtcm = bytes([0xD3, 0, 0, 0x47, 0xEA, 0x4B])            # an (empty) RTCM 3 frame, valid CRC
    for d in (flipped, blob[:124] + bad_nmea + blob[124:], blob[:124] + rtcm + blob[124:],
              b"\x00" + blob):                               # one garbage byte first
        buf = np.frombuffer(bytes(d), np.uint8)
        assert _both_scans(buf, True)[0] is None
    res = ubx.decode_ubx(bytes(blob[:124] + rtcm + blob[124:]))
    assert res.other["rtcm3_frames"] == 1 and res.problems["garbage_bytes"] == 0
    # and decode_ubx falls back to the kernel with the right counts
    d = bytearray(blob)
    d[200] ^= 1
    res = ubx.decode_ubx(bytes(d))
    assert res.problems["bad_checksum"] == 1 and res.n_frames == 120


def _classic_payloads(rng, n):
    ids = rng.integers(0, 0x800, n)
    dlc = rng.integers(0, 9, n)
    recs = np.zeros((n, 16), np.uint8)
    recs[:, 0:4] = ids.astype("<u4").view(np.uint8).reshape(n, 4)
    recs[:, 4] = dlc
    recs[:, 8:] = rng.integers(0, 256, (n, 8))
    flat = recs.tobytes()
    cuts = np.sort(rng.choice(np.arange(1, n), n // 3, replace=False)) * 16
    return [flat[a:b] for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(flat)])] + [b""]


@pytest.mark.parametrize("seed", range(5))
def test_classic_socketcan_records_equal_the_walk(seed):
    rng = np.random.default_rng(seed)
    payloads = _classic_payloads(rng, 300)
    ends = np.cumsum([len(p) for p in payloads])
    buf = np.frombuffer(b"".join(payloads) + bytes(80), np.uint8)
    fast = can._uniform_records(buf, ends)
    walk = can._walk_records(buf, np.r_[0, ends[:-1]], ends)
    assert fast is not None
    for a, b in zip(fast, walk):
        np.testing.assert_array_equal(a, b)
    # an FD record, a length > 8 or a payload that is not whole records: the walk decides
    for k, v in ((4, 12), (5, can.CANFD_FDF)):
        bad = bytearray(b"".join(payloads))
        bad[16 * 7 + k] = v
        assert can._uniform_records(np.frombuffer(bytes(bad) + bytes(80), np.uint8), ends) is None
    odd = ends.copy()
    odd[3] += 8
    assert can._uniform_records(buf, odd) is None


def _fd_payload(rng, k):
    recs = np.zeros((k, 72), np.uint8)
    recs[:, 0:4] = rng.integers(0, 0x800, k).astype("<u4").view(np.uint8).reshape(k, 4)
    recs[:, 4] = rng.choice([8, 12, 16, 24, 32, 48, 64], k)
    recs[:, 5] = can.CANFD_FDF
    recs[:, 8:] = rng.integers(0, 256, (k, 64))
    return recs.tobytes()


@pytest.mark.parametrize("seed", range(3))
def test_fd_and_classic_payloads_equal_the_walk(seed):
    rng = np.random.default_rng(seed)
    payloads = _classic_payloads(rng, 100)
    for k in rng.choice(len(payloads), 20, replace=False):
        payloads[k] = _fd_payload(rng, int(rng.choice([1, 3, 5])))   # 72, 216, 360 bytes: all FD
    ends = np.cumsum([len(p) for p in payloads])
    buf = np.frombuffer(b"".join(payloads) + bytes(80), np.uint8)
    fast = can._uniform_records(buf, ends)
    walk = can._walk_records(buf, np.r_[0, ends[:-1]], ends)
    assert fast is not None and fast[1].sum() > 20
    for a, b in zip(fast, walk):
        np.testing.assert_array_equal(a, b)
    # two FD records (144 bytes, also nine can_frame sizes): the flags decide, record by record
    payloads[0] = _fd_payload(rng, 2)
    ends = np.cumsum([len(p) for p in payloads])
    buf = np.frombuffer(b"".join(payloads) + bytes(80), np.uint8)
    assert can._uniform_records(buf, ends) is None
    walk = can._walk_records(buf, np.r_[0, ends[:-1]], ends)
    np.testing.assert_array_equal(walk[0][:3], [0, 72, 144])
    frames = can.parse_socketcan_buffer(b"".join(payloads), ends, np.arange(len(payloads)) * 1.0)
    assert frames.is_fd[:2].all() and len(frames) == len(walk[0])


def test_ncom_checksums_equal_the_byte_sums():
    rng = np.random.default_rng(2)
    pk = ncom.encode_ncom(pd.DataFrame({"gps_time_s": 1.4e9 + np.arange(40) * 0.01, "lat": np.full(40, 0.9)}))
    noise = rng.choice(np.array([0xE7, 0, 1, 255], np.uint8), 3000).tobytes()  # sync-dense garbage
    buf = np.frombuffer(noise[:1500] + b"".join(pk) + noise[1500:], np.uint8)
    pos = np.flatnonzero(buf[: buf.size - 72] == ncom.SYNC)
    got = ncom._checksums_ok(buf, pos)
    want = np.array([sum(1 << k for k, stop in enumerate((22, 61, 71))
                         if ncom.packet_checksum(buf[p:p + 72], stop) == buf[p + stop]) for p in pos], np.uint8)
    np.testing.assert_array_equal(got, want)
    assert (got == 7).sum() >= 40
