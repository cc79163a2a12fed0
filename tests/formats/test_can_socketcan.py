"""Socketcan records: parse_socketcan / to_socketcan against python-can's own struct can_frame /
canfd_frame packing (can.interfaces.socketcan.build_can_frame), plus the record length rule and
damaged input."""

from __future__ import annotations

import struct

import can as pycan
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame
from hypothesis import given, settings
from hypothesis import strategies as st

from evade.formats import can
from evade.runlog import RunLog

FD_LENGTHS = [0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64]


def random_messages(rng, n: int) -> list[pycan.Message]:
    msgs = []
    for i in range(n):
        kind = rng.integers(0, 10)
        ext = bool(rng.integers(0, 2))
        arb = int(rng.integers(0, 2**29 if ext else 2**11))
        if kind == 0:
            msgs.append(pycan.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=True,
                                      dlc=int(rng.integers(0, 9))))
        elif kind == 1:
            msgs.append(pycan.Message(arbitration_id=arb, is_extended_id=False, is_error_frame=True,
                                      data=bytes(rng.integers(0, 256, 8, dtype=np.uint8))))
        elif kind < 5:
            size = int(rng.choice(FD_LENGTHS))
            msgs.append(pycan.Message(arbitration_id=arb, is_extended_id=ext, is_fd=True,
                                      data=bytes(rng.integers(0, 256, size, dtype=np.uint8))))
        else:
            size = int(rng.integers(0, 9))
            msgs.append(pycan.Message(arbitration_id=arb, is_extended_id=ext,
                                      data=bytes(rng.integers(0, 256, size, dtype=np.uint8))))
    return msgs


def assert_frames_equal_messages(frames: can.Frames, msgs, times) -> None:
    assert len(frames) == len(msgs)
    for i, m in enumerate(msgs):
        assert frames.t[i] == times[i]
        assert frames.is_error[i] == m.is_error_frame, i
        assert frames.is_remote[i] == m.is_remote_frame, i
        assert frames.is_fd[i] == m.is_fd, i
        if not m.is_error_frame:
            assert frames.is_extended[i] == m.is_extended_id, i
        assert frames.can_id[i] == m.arbitration_id, i
        assert frames.dlc[i] == (m.dlc if m.is_remote_frame else len(m.data)), i
        assert frames.payload(i) == (b"" if m.is_remote_frame else bytes(m.data)), i
        assert not frames.data[i, frames.dlc[i]:].any() or m.is_remote_frame


def test_parse_matches_python_can_packing():
    rng = np.random.default_rng(5)
    msgs = random_messages(rng, 3000)
    # group into payloads of 1..5 records, as a logger writes several frames into one message
    payloads, times, k = [], [], 0
    while k < len(msgs):
        group = msgs[k:k + int(rng.integers(1, 6))]
        t = 0.001 * len(payloads)
        payloads.append((t, b"".join(build_can_frame(m) for m in group)))
        times += [t] * len(group)
        k += len(group)
    frames = can.parse_socketcan(payloads)
    assert frames.problems == {"truncated_bytes": 0, "bad_length": 0, "bad_id": 0}
    assert_frames_equal_messages(frames, msgs, times)


def test_to_socketcan_round_trip_and_bytes_match_python_can():
    rng = np.random.default_rng(6)
    msgs = random_messages(rng, 500)
    t = np.repeat(np.arange(250) * 0.01, 2)               # two frames per time stamp
    ref = can.parse_socketcan([(float(ti), build_can_frame(m)) for ti, m in zip(t, msgs)])
    payloads = can.to_socketcan(ref)
    assert len(payloads) == 250
    assert [p[0] for p in payloads] == sorted(set(t.tolist()))
    back = can.parse_socketcan(payloads)
    assert_frames_equal_messages(back, msgs, t)
    # record bytes equal python-can's packing except byte 7 (len8_dlc of a can_frame, __res1 of a
    # canfd_frame), which python-can fills with the length; the kernel uses it only for DLC 9..15
    expected = b"".join(build_can_frame(m) for m in msgs[:2])
    got = payloads[0][1]
    assert len(got) == len(expected)
    offset = 0
    for m in msgs[:2]:
        size = 72 if m.is_fd else 16
        a, b = bytearray(got[offset:offset + size]), bytearray(expected[offset:offset + size])
        a[7] = b[7] = 0
        assert a == b
        offset += size


def test_to_socketcan_orders_by_time_and_keeps_frame_order_within_a_time():
    t = np.array([0.2, 0.1, 0.2, 0.1])
    data = np.zeros((4, 64), np.uint8)
    data[:, 0] = [1, 2, 3, 4]
    f = can.Frames(t, [10, 11, 12, 13], np.zeros(4, bool), np.zeros(4, bool), np.zeros(4, bool),
                   np.zeros(4, bool), np.ones(4), data)
    out = can.to_socketcan(f)
    assert [p[0] for p in out] == [0.1, 0.2]
    back = can.parse_socketcan(out)
    assert back.can_id.tolist() == [11, 13, 10, 12]
    assert back.data[:, 0].tolist() == [2, 4, 1, 3]


def classic(can_id: int, data: bytes, flags: int = 0) -> bytes:
    return struct.pack("<IBBBB8s", can_id, len(data), 0, 0, 0, data)


def fd(can_id: int, data: bytes, flags: int) -> bytes:
    return struct.pack("<IBBBB64s", can_id, len(data), flags, 0, 0, data)


def test_record_length_rule():
    # (a) a payload that is a multiple of 72 and not of 16 is CAN FD, FDF flag or not
    p = fd(0x100, b"\x01\x02", 0) + fd(0x101, b"\x03", 0) + fd(0x102, bytes(8), 0)
    assert len(p) == 216
    f = can.parse_socketcan([(1.0, p)])
    assert f.is_fd.all() and f.can_id.tolist() == [0x100, 0x101, 0x102]
    assert f.dlc.tolist() == [2, 1, 8]
    # (b) len > 8 and (c) CANFD_FDF mark FD records inside a mixed payload
    p = classic(0x1, b"ab") + fd(0x2, bytes(range(12)), 0) + classic(0x3, b"") + \
        fd(0x4, b"xyz", can.CANFD_FDF) + classic(0x5 | can.CAN_EFF_FLAG, b"12345678")
    f = can.parse_socketcan([(2.0, p)])
    assert f.can_id.tolist() == [1, 2, 3, 4, 5]
    assert f.is_fd.tolist() == [False, True, False, True, False]
    assert f.is_extended.tolist() == [False, False, False, False, True]
    assert f.payload(1) == bytes(range(12)) and f.payload(3) == b"xyz"
    assert sum(f.problems.values()) == 0
    # ambiguous by length (144 = 2 x 72 = 9 x 16) and no FDF/len > 8: read as 9 classic
    # records, as documented (here one of them has an impossible id and is counted)
    p = fd(0x7, b"ab", 0) + fd(0x8, b"cd", 0)
    f = can.parse_socketcan([(3.0, p)])
    assert not f.is_fd.any() and len(f) + f.problems["bad_id"] == 9 and f.can_id[0] == 7
    # the same frames with CANFD_FDF set (as the kernel, python-can and to_socketcan write them)
    p = fd(0x7, b"ab", can.CANFD_FDF) + fd(0x8, b"cd", can.CANFD_FDF | can.CANFD_BRS)
    f = can.parse_socketcan([(3.0, p)])
    assert f.is_fd.all() and f.can_id.tolist() == [7, 8] and f.payload(1) == b"cd"


def test_damaged_records_are_counted_and_skipped():
    p = classic(0x10, b"ok") + b"\x01\x02\x03"             # 3 trailing bytes
    f = can.parse_socketcan([(0.0, p)])
    assert len(f) == 1 and f.problems["truncated_bytes"] == 3
    p = classic(0x10, b"ok") + fd(0x11, bytes(10), 0)[:40]  # FD record cut short
    f = can.parse_socketcan([(0.0, p)])
    assert len(f) == 1 and f.problems["truncated_bytes"] == 40
    bad_len = bytearray(fd(0x12, bytes(64), can.CANFD_FDF))
    bad_len[4] = 70
    bad_id = classic(0x1234, b"x")                           # 0x1234 does not fit 11 bits
    f = can.parse_socketcan([(0.0, bytes(bad_len)), (0.1, bad_id), (0.2, classic(0x13, b"y"))])
    assert f.can_id.tolist() == [0x13]
    assert f.problems == {"truncated_bytes": 0, "bad_length": 1, "bad_id": 1}
    log = RunLog()
    can.decode(_tiny_db(), f, log, source="/can/test")
    assert log.counters["can.bad_length"] == 1 and log.counters["can.bad_id"] == 1


def test_error_and_remote_flags():
    p = classic(0x20 | can.CAN_ERR_FLAG, bytes(8)) + classic(0x21 | can.CAN_RTR_FLAG, b"") + \
        classic(0x1ABCDEF | can.CAN_EFF_FLAG | can.CAN_RTR_FLAG, b"")
    f = can.parse_socketcan([(0.5, p)])
    assert f.is_error.tolist() == [True, False, False]
    assert f.is_remote.tolist() == [False, True, True]
    assert f.can_id.tolist() == [0x20, 0x21, 0x1ABCDEF]
    log = RunLog()
    assert can.decode(_tiny_db(), f, log) == {}
    assert log.counters["can.error_frames"] == 1 and log.counters["can.remote_frames"] == 2


def _tiny_db():
    return can.load_dbc('VERSION ""\n\nBU_: X\n\nBO_ 19 Tiny: 1 X\n SG_ a : 0|8@1+ (1,0) [0|0] "" X\n',
                       name="tiny.dbc")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=8))
def test_random_payload_bytes_never_raise(chunks):
    frames = can.parse_socketcan([(0.01 * i, c) for i, c in enumerate(chunks)])
    assert frames.data.shape == (len(frames), 64)
    assert (frames.dlc <= 64).all()
    assert (frames.can_id <= can.CAN_EFF_MASK).all()
    consumed = 72 * int(frames.is_fd.sum()) + 16 * int((~frames.is_fd).sum())
    skipped = frames.problems["truncated_bytes"] + 72 * frames.problems["bad_length"]
    assert consumed + skipped <= sum(len(c) for c in chunks)
    can.decode(_tiny_db(), frames, RunLog())   # decoding whatever came out never raises either


def test_empty_input():
    f = can.parse_socketcan([])
    assert len(f) == 0 and f.data.shape == (0, 64)
    assert can.to_socketcan(f) == []
    assert can.decode(_tiny_db(), f, RunLog()) == {}


def test_frames_rejects_inconsistent_columns():
    with pytest.raises(ValueError, match="dlc"):
        can.Frames([0.0, 1.0], [1, 2], [0, 0], [0, 0], [0, 0], [0, 0], [1], np.zeros((2, 8)))
