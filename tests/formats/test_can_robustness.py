"""read_can_log on damaged copies of real logs (built here from shared/data): a bad line is skipped
and counted with its line number and reading goes on; odd-length candump payloads and cut last
lines are never decoded; a cut BLF says how much is missing; channels are kept. The oracle is
python-can's own reader on the undamaged lines."""

from __future__ import annotations

import gzip

import can as pycan
import numpy as np
import pytest

from evade.errors import FormatError
from evade.formats import can
from evade.formats.can import candump
from evade.runlog import RunLog


def _oracle(path):
    with pycan.LogReader(str(path)) as r:
        return list(r)


def _insert(src, dst, at: dict[int, bytes], gz: bool = False):
    """Copy of src with extra lines inserted before (0-based) line indices; returns the clean copy too."""
    lines = src.read_bytes().splitlines(keepends=True)
    out = []
    for i, ln in enumerate(lines):
        if i in at:
            out.append(at[i])
        out.append(ln)
    data = b"".join(out)
    dst.write_bytes(gzip.compress(data) if gz else data)
    return dst


def test_candump_bad_line_in_the_middle_is_skipped_and_counted(shared_data, tmp_path, frames_equal):
    src = shared_data / "can/savvycan/candump.log"
    bad = _insert(src, tmp_path / "x.log", {50: b"garbage line here\n"})
    frames = can.read_can_log(bad)
    frames_equal(frames, _oracle(src))         # every frame of the file, none invented
    assert len(frames) == 12974
    assert frames.problems == {"bad_lines": 1}
    assert "line 51" in frames.details["bad_lines"] and "garbage line here" in frames.details["bad_lines"]
    log = RunLog()
    can.decode(can.load_dbc(shared_data / "can/savvycan/ThinkCity.dbc"), frames, log, source=str(bad))
    w = [e.message for e in log.warnings() if e.key == "can.bad_lines"]
    assert w == [f"{bad}: 1 unreadable line skipped: line 51 (first: 'garbage line here')"]
    assert "socketcan" not in " ".join(e.message for e in log.warnings())
    assert log.counters["can.bad_lines"] == 1


def test_candump_many_bad_lines_name_the_first_few(shared_data, tmp_path):
    src = shared_data / "can/savvycan/candump.log"
    at = {k: b"(12.0) can0 12G#zz\n" for k in range(100, 1100, 100)}
    frames = can.read_can_log(_insert(src, tmp_path / "m.log", at, gz=True).rename(tmp_path / "m.log.gz"))
    assert len(frames) == 12974 and frames.problems == {"bad_lines": 10}
    # line numbers in the damaged file: inserted before original line k -> line k + 1 + (inserted so far)
    assert frames.details["bad_lines"].startswith("lines 101, 202, 303, 404, 505, ... (first 5 of 10)")


def test_candump_odd_hex_payload_and_cut_last_line_are_not_decoded(shared_data, tmp_path, frames_equal):
    src = shared_data / "can/savvycan/candump.log"
    lines = src.read_bytes().splitlines(keepends=True)
    f = tmp_path / "odd.log"
    # an odd-length payload (a byte cut in half) in the middle; the last line cut without line end
    f.write_bytes(b"".join(lines[:10]) + b"(166.000000) vcan0 106#00200\n" + b"".join(lines[10:20])
                  + lines[20][:24])
    frames = can.read_can_log(f)
    frames_equal(frames, _oracle(src)[:20])
    assert frames.problems == {"odd_hex_payload": 1, "cut_last_line": 1}
    assert frames.details["odd_hex_payload"].startswith("line 11 ")
    assert frames.details["cut_last_line"].startswith("line 22 ")
    # python-can would have decoded the cut payload as 3 bytes with an invented one
    assert not ((frames.can_id == 0x106) & (frames.dlc == 3)).any()


def test_plain_candump_output_says_candump_L(tmp_path):
    f = tmp_path / "plain.log"
    f.write_bytes(b"  can0  4A0   [8]  00 01 02 03 04 05 06 07\n  can0  4A0   [2]  00 01\n")
    with pytest.raises(FormatError) as info:
        can.read_can_log(f)
    msg = str(info.value)
    assert str(f) in msg and "line 1" in msg and "candump -L" in msg and "\n" not in msg
    assert "unpack" not in msg


def test_asc_bad_line_in_the_middle(shared_data, tmp_path, frames_equal):
    src = shared_data / "can/python-can/issue_1256.asc"
    # a frame line python-can fails on (a data byte that is not hex)
    bad = _insert(src, tmp_path / "x.asc", {60: b"   0.329990 1  64              Rx   d 4 ZZ 01 00 00\n"})
    with pytest.raises(ValueError):
        _oracle(bad)                                    # python-can alone stops here
    frames = can.read_can_log(bad)
    frames_equal(frames, _oracle(src))
    assert frames.problems == {"bad_lines": 1} and frames.details["bad_lines"].startswith("line 61 ")
    assert (frames.channel == "1").all()              # the file's channel number (python-can: 0)


def test_trc_bad_line_in_the_middle(shared_data, tmp_path, frames_equal):
    src = shared_data / "can/python-can/test_CanMessage_V2_1.trc"
    bad = _insert(src, tmp_path / "x.trc", {22: b"      4     17873.800 DT 1  0000ZZ00 Tx -  8    00 00 00 00 00 00 00 00\n"})
    frames = can.read_can_log(bad)
    frames_equal(frames, _oracle(src))
    assert frames.problems == {"bad_lines": 1} and frames.details["bad_lines"].startswith("line 23 ")


def test_cut_blf_counts_the_missing_part(shared_data, tmp_path, frames_equal):
    src = shared_data / "can/python-can/issue_1905.blf"
    cut = tmp_path / "cut.blf"
    cut.write_bytes(src.read_bytes()[:300])
    frames = can.read_can_log(cut)
    msgs = _oracle(src)
    frames_equal(frames, msgs[:len(frames)])
    assert 0 < len(frames) < 22
    assert frames.problems["truncated_file_bytes"] >= 524 - 300
    d = frames.details["truncated_file_bytes"]
    assert "300 bytes" in d and "524" in d and "22 objects" in d
    log = RunLog()
    db = can.load_dbc('VERSION ""\nBS_:\nBU_: E\nBO_ 1705 M: 64 E\n SG_ S : 0|8@1+ (1,0) [0|255] "" E\n')
    can.decode(db, frames, log)
    assert [e.message for e in log.warnings() if e.key == "can.truncated_file_bytes"][0].startswith(
        "file truncated or damaged")
    # the whole file: no problem
    assert can.read_can_log(src).problems == {}


@pytest.mark.shared_files("name", ["logfile.asc", "test_CanMessage_V2_1.trc", "test_CanFdMessage.blf"])
def test_channels_as_the_file_numbers_them(shared_data, name):
    src = shared_data / "can/python-can" / name
    frames = can.read_can_log(src)
    msgs = _oracle(src)
    offset = 0 if name.endswith(".trc") else 1        # python-can counts .asc/.blf channels from 0
    want = ["" if m.channel is None else str(m.channel + offset if isinstance(m.channel, int) else m.channel)
            for m in msgs]
    assert list(frames.channel) == want
    if name == "logfile.asc":
        assert len(frames.channels()) > 1 and "0" not in frames.channels()


def test_candump_two_channels_are_kept_apart(tmp_path):
    f = tmp_path / "two.log"
    f.write_bytes(b"(1.0) can0 4A0#0001020304050607\n(1.1) can1 4A0#0001020304050608\n"
                  b"(1.2) can0 4A0#0001020304050609\n")
    frames = can.read_can_log(f)
    assert list(frames.channel) == [m.channel for m in _oracle(f)] == ["can0", "can1", "can0"]
    assert frames.channels() == {"can0": 2, "can1": 1}
    db = can.load_dbc('VERSION ""\nBS_:\nBU_: E\nBO_ 1184 M: 8 E\n SG_ S : 56|8@1+ (1,0) [0|255] "" E\n')
    df = can.decode(db, frames)["M"]
    assert list(df["channel"]) == ["can0", "can1", "can0"] and list(df["S"]) == [7, 8, 9]
    # one channel: no channel column (nothing to tell apart)
    df1 = can.decode(db, frames.take(frames.channel == "can0"))["M"]
    assert "channel" not in df1


def test_empty_and_blank_logs_have_no_frames(tmp_path):
    f = tmp_path / "empty.log"
    f.write_bytes(b"")
    assert len(can.read_can_log(f)) == 0
    f.write_bytes(b"\n\n")
    assert len(can.read_can_log(f)) == 0


def test_cut_gzip_log_keeps_what_was_read(shared_data, tmp_path, frames_equal):
    src = shared_data / "can/savvycan/candump.log"
    packed = gzip.compress(src.read_bytes())
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(packed[:len(packed) // 2])
    frames = can.read_can_log(cut)
    msgs = _oracle(src)
    assert 0 < len(frames) < len(msgs)
    frames_equal(frames, msgs[:len(frames)])
    assert frames.problems.get("truncated_gzip") == 1
    assert "ends early" in frames.details["truncated_gzip"]


@pytest.mark.shared_files("name, kind", [("can/savvycan/candump.log", ".log"),
                                        ("can/python-can/issue_1256.asc", ".asc"),
                                        ("can/python-can/logfile.asc", ".asc"),
                                        ("can/python-can/test_CanMessage_V2_1.trc", ".trc"),
                                        ("can/python-can/test_CanMessage_V1_1.trc", ".trc"),
                                        ("can/python-can/issue_1905.blf", ".blf"),
                                        ("ubx/gpsd/ublox-neo-m8n.log", None),
                                        ("ubx/gpsd/neo-m8n.log", None)])
def test_sniff_log_kind_and_reading_any_name(shared_data, tmp_path, name, kind, frames_equal):
    src = shared_data / name
    head = src.read_bytes()[:4096]
    assert can.sniff_log_kind(head) == kind
    if kind is not None:   # the same file under a foreign name reads as python-can reads the original
        other = tmp_path / "trace.txt"
        other.write_bytes(src.read_bytes())
        frames_equal(can.read_can_log(other, kind=kind), _oracle(src))


def test_text_mentioning_can0_is_no_can_log():
    assert can.sniff_log_kind(b"we logged can0 and vcan0 today\n(see the other file)\n") is None


# --------------------------------------------------------------------------------------------
# the bulk candump -L path against python-can on generated logs
# --------------------------------------------------------------------------------------------
from hypothesis import given, settings, strategies as st  # noqa: E402

_hex = st.text("0123456789abcdefABCDEF", min_size=0, max_size=16)
_classic = st.tuples(st.integers(0, 2**40).map(lambda us: f"{us // 10**6}.{us % 10**6:06d}"),
                     st.sampled_from(["can0", "vcan0", "can1", "0", "7", "slcan0"]),
                     st.one_of(st.integers(0, 0x7FF).map(lambda i: f"{i:03X}"),
                               st.integers(0, 0x1FFFFFFF).map(lambda i: f"{i:08x}")),
                     _hex.filter(lambda h: len(h) % 2 == 0),
                     st.sampled_from(["", " R", " T", "\t", " \r"]))
_other = st.sampled_from(["(1.5) can0 123#R", "(1.5) can0 123#R4", "(2.0) can0 12345678##1" + "11" * 12,
                          "(2.0) can0 20000080#0000000000000000", "(3.25) can1 7FF#", "(4.) can0 1#00"])


def _write_lines(path, lines):
    path.write_bytes(("\n".join(lines) + "\n").encode())
    return path


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(_classic.map(lambda c: f"({c[0]}) {c[1]} {c[2]}#{c[3]}{c[4]}"), _other),
                min_size=1, max_size=40))
def test_candump_bulk_path_reads_as_python_can(tmp_path_factory, frames_equal, lines):
    f = _write_lines(tmp_path_factory.mktemp("c") / "g.log", lines)
    frames = can.read_can_log(f)
    msgs = _oracle(f)
    frames_equal(frames, msgs)
    assert list(frames.channel) == ["" if m.channel is None else str(m.channel) for m in msgs]
    assert frames.problems == {}


def test_candump_bulk_and_line_paths_across_blocks(shared_data, tmp_path, monkeypatch, frames_equal):
    """Blocks of a few lines: clean blocks take the bulk path, the block with a bad line python-can;
    the frames, their order and the line numbers are those of the whole file."""
    monkeypatch.setattr(candump, "_CANDUMP_BLOCK", 700)
    src = shared_data / "can/savvycan/candump.log"
    bad = _insert(src, tmp_path / "x.log", {500: b"garbage line here\n", 1200: b"(1.0) can0 12#R\n"})
    frames = can.read_can_log(bad)
    msgs = _oracle(src)
    remote_at = 1200                                          # 1200 frames precede it
    frames_equal(frames.take(np.r_[0:remote_at, remote_at + 1:len(frames)]), msgs)
    assert frames.is_remote[remote_at] and frames.can_id[remote_at] == 0x12
    assert frames.problems == {"bad_lines": 1} and frames.details["bad_lines"].startswith("line 501 ")
