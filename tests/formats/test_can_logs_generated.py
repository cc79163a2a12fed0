"""read_can_log on CAN logs written here with python-can's own writers (BLFWriter, ASCWriter,
CanutilsLogWriter, TRCWriter, gzip through can.Logger): the siblings of test_can_logs.py and
test_can_robustness.py, which read real logs from ../shared. The oracle is python-can's reader
on the same file (frame by frame: time, id, flags, payload, length), and the messages written."""

from __future__ import annotations

import gzip

import can as pycan
import numpy as np
import pytest

from evade.formats import can
from evade.runlog import RunLog

WRITERS = {
    ".blf": pycan.BLFWriter, ".asc": pycan.ASCWriter, ".log": pycan.CanutilsLogWriter, ".trc": pycan.TRCWriter,
    ".asc.gz": pycan.Logger, ".log.gz": pycan.Logger,
}
# what each format can hold (python-can's TRC writer logs classic data frames only)
HOLDS = {".trc": {"classic"}}


def message_kind(m: pycan.Message) -> str:
    if m.is_error_frame:
        return "error"
    if m.is_remote_frame:
        return "remote"
    return "fd" if m.is_fd else "classic"


def messages(content: str, rng: np.random.Generator, n: int = 40) -> list[pycan.Message]:
    """Messages of one kind of bus traffic, on a 1 ms grid from t = 100 s."""
    out = []
    for k in range(n):
        t = 100.0 + 0.001 * k + 0.0005 * (k % 3)
        kind = content if content != "mixed" else ("classic", "extended", "fd", "error", "remote")[k % 5]
        ext = kind == "extended" or (kind in ("fd", "remote") and k % 2 == 1)
        ident = int(rng.integers(0, 0x20000000 if ext else 0x800))
        channel = int(k % 3) if content == "channels" else 0
        if kind == "error":
            out.append(pycan.Message(timestamp=t, arbitration_id=0, is_extended_id=False, is_error_frame=True,
                                     dlc=0, channel=channel))
        elif kind == "remote":
            out.append(pycan.Message(timestamp=t, arbitration_id=ident, is_extended_id=ext, is_remote_frame=True,
                                     dlc=int(rng.integers(0, 9)), channel=channel))
        elif kind == "fd":
            length = int(rng.choice([0, 5, 8, 12, 16, 20, 24, 32, 48, 64]))
            out.append(pycan.Message(timestamp=t, arbitration_id=ident, is_extended_id=ext, is_fd=True,
                                     bitrate_switch=bool(k % 2), error_state_indicator=bool(k % 4 == 0),
                                     data=rng.bytes(length), channel=channel))
        else:
            out.append(pycan.Message(timestamp=t, arbitration_id=ident, is_extended_id=ext,
                                     data=rng.bytes(int(rng.integers(0, 9))), channel=channel))
    return out


def write_log(path, msgs) -> None:
    suffix = "".join(path.suffixes[-2:]) if path.name.endswith(".gz") else path.suffix
    writer = WRITERS[suffix](str(path))
    with writer:
        for m in msgs:
            writer.on_message_received(m)


def oracle(path) -> list[pycan.Message]:
    with pycan.LogReader(str(path)) as r:
        return list(r)


CONTENTS = ("classic", "extended", "fd", "error", "remote", "channels", "mixed")


@pytest.mark.parametrize("content", CONTENTS)
@pytest.mark.parametrize("ext", sorted(WRITERS))
def test_generated_logs_read_as_python_can_reads_them(tmp_path, frames_equal, ext, content):
    rng = np.random.default_rng(len(ext) * 31 + CONTENTS.index(content))
    msgs = messages(content, rng)
    path = tmp_path / f"trace{ext}"
    write_log(path, msgs)
    frames = can.read_can_log(path)
    theirs = oracle(path)
    frames_equal(frames, theirs)
    assert frames.problems == {}
    # what the writer could hold is all there, with the flags as written
    holds = HOLDS.get(ext, {"classic", "fd", "error", "remote"})
    kept = [m for m in msgs if message_kind(m) in holds]
    assert len(frames) == len(kept) > 0 or (ext == ".trc" and content in ("fd", "error", "remote"))
    # data frames as written (python-can's own round trip of error frames and empty FD frames
    # changes their flags in some formats; there its reader is the oracle above)
    for i, m in enumerate(kept):
        if message_kind(m) in ("classic", "fd") and len(m.data) > 0:
            assert (frames.can_id[i], frames.is_extended[i], frames.is_fd[i]) == (
                m.arbitration_id, m.is_extended_id, m.is_fd)
            assert frames.payload(i) == bytes(m.data) and not frames.is_error[i] and not frames.is_remote[i]


@pytest.mark.parametrize("ext", [".asc", ".blf", ".log", ".trc"])
def test_channels_as_the_file_numbers_them(tmp_path, ext):
    msgs = messages("channels", np.random.default_rng(3))
    path = tmp_path / f"ch{ext}"
    write_log(path, msgs)
    frames = can.read_can_log(path)
    theirs = oracle(path)
    offset = 0 if ext in (".trc", ".log") else 1      # python-can counts .asc/.blf channels from 0
    want = ["" if m.channel is None else str(m.channel + offset if isinstance(m.channel, int) else m.channel)
            for m in theirs]
    assert list(frames.channel) == want and len(frames.channels()) == 3


# ------------------------------------------------------------------------------ damaged copies
BAD_LINES = {
    ".log": b"garbage line here\n",
    ".asc": b"   0.329990 1  64              Rx   d 4 ZZ 01 00 00\n",
    ".trc": b"      4     17873.800 DT 1  0000ZZ00 Tx -  8    00 00 00 00 00 00 00 00\n",
}


def _with_line(path, at: int, line: bytes, dst) -> int:
    """Copy of path with ``line`` inserted before the ``at``-th frame line; returns its line number."""
    lines = path.read_bytes().splitlines(keepends=True)
    header = 0 if path.suffix == ".log" else next(i for i, ln in enumerate(lines) if ln.strip()[:1].isdigit()
                                                  and not ln.lstrip().startswith(b";"))
    k = header + at
    dst.write_bytes(b"".join(lines[:k]) + line + b"".join(lines[k:]))
    return k + 1


@pytest.mark.parametrize("gz", [False, True], ids=["plain", "gzip"])
@pytest.mark.parametrize("where", [0, 17, 39])
@pytest.mark.parametrize("ext", sorted(BAD_LINES))
def test_a_bad_line_is_skipped_and_counted(tmp_path, frames_equal, ext, where, gz):
    content = "classic" if ext == ".trc" else "mixed"
    src = tmp_path / f"src{ext}"
    write_log(src, messages(content, np.random.default_rng(where)))
    bad = tmp_path / f"bad{ext}"
    line_no = _with_line(src, where, BAD_LINES[ext], bad)
    if gz:
        packed = bad.with_name(bad.name + ".gz")
        packed.write_bytes(gzip.compress(bad.read_bytes()))
        bad = packed
    frames = can.read_can_log(bad)
    frames_equal(frames, oracle(src))                 # every frame of the file, none invented
    assert frames.problems == {"bad_lines": 1}
    assert frames.details["bad_lines"].startswith(f"line {line_no} ")


def test_candump_odd_hex_payload_and_cut_last_line_are_not_decoded(tmp_path, frames_equal):
    src = tmp_path / "src.log"
    write_log(src, messages("classic", np.random.default_rng(8), n=30))
    lines = src.read_bytes().splitlines(keepends=True)
    f = tmp_path / "odd.log"
    f.write_bytes(b"".join(lines[:10]) + b"(166.000000) can0 106#00200\n" + b"".join(lines[10:20])
                  + lines[20][:24])
    frames = can.read_can_log(f)
    frames_equal(frames, oracle(src)[:20])
    assert frames.problems == {"odd_hex_payload": 1, "cut_last_line": 1}
    assert frames.details["odd_hex_payload"].startswith("line 11 ")
    assert frames.details["cut_last_line"].startswith("line 22 ")


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.9])
def test_cut_blf_counts_the_missing_part(tmp_path, frames_equal, keep):
    src = tmp_path / "src.blf"
    write_log(src, messages("mixed", np.random.default_rng(9), n=400))
    data = src.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[:int(len(data) * keep)])
    frames = can.read_can_log(cut)
    msgs = oracle(src)
    assert 0 <= len(frames) < len(msgs)
    frames_equal(frames, msgs[:len(frames)])
    assert frames.problems["truncated_file_bytes"] > 0
    assert f"{len(data)}" in frames.details["truncated_file_bytes"]
    log = RunLog()
    can.decode(can.load_dbc('VERSION ""\nBS_:\nBU_: E\nBO_ 1705 M: 64 E\n SG_ S : 0|8@1+ (1,0) [0|255] "" E\n'),
               frames, log)
    assert log.counters["can.truncated_file_bytes"] == frames.problems["truncated_file_bytes"]


@pytest.mark.parametrize("ext", [".log.gz", ".asc.gz"])
def test_cut_gzip_log_keeps_what_was_read(tmp_path, frames_equal, ext):
    src = tmp_path / f"src{ext}"
    write_log(src, messages("classic", np.random.default_rng(10), n=3000))
    packed = src.read_bytes()
    assert gzip.decompress(packed)
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(packed[:len(packed) // 2])
    frames = can.read_can_log(cut)
    msgs = oracle(src)
    assert 0 < len(frames) < len(msgs)
    frames_equal(frames, msgs[:len(frames)])
    assert frames.problems.get("truncated_gzip") == 1 and "ends early" in frames.details["truncated_gzip"]


@pytest.mark.parametrize("ext, kind", [(".log", ".log"), (".asc", ".asc"), (".trc", ".trc"), (".blf", ".blf")])
def test_sniff_log_kind_and_reading_any_name(tmp_path, frames_equal, ext, kind):
    src = tmp_path / f"src{ext}"
    write_log(src, messages("classic" if ext == ".trc" else "mixed", np.random.default_rng(11)))
    assert can.sniff_log_kind(src.read_bytes()[:4096]) == kind
    other = tmp_path / "trace.txt"
    other.write_bytes(src.read_bytes())
    frames_equal(can.read_can_log(other, kind=kind), oracle(src))


def test_a_ubx_capture_is_no_can_log():
    from pyubx2 import GET, UBXMessage

    data = b"".join(UBXMessage("NAV", "NAV-PVT", GET, iTOW=k).serialize() for k in range(30))
    assert can.sniff_log_kind(data[:4096]) is None


@pytest.mark.parametrize("content", CONTENTS)
@pytest.mark.parametrize("ext", sorted(WRITERS))
def test_socketcan_round_trip_of_a_log_is_lossless(tmp_path, ext, content):
    """What a logger converting the file to the drive's socketcan channel keeps: every frame,
    its flags and payload (the sibling of the real candump capture's round trip)."""
    path = tmp_path / f"trace{ext}"
    write_log(path, messages(content, np.random.default_rng(7 + CONTENTS.index(content))))
    frames = can.read_can_log(path)
    back = can.parse_socketcan(can.to_socketcan(frames))
    order = np.argsort(frames.t, kind="stable")
    assert back.problems.get("bad_length", 0) == 0 and len(back) == len(frames)
    for col in ("t", "can_id", "is_extended", "is_fd", "is_error", "is_remote", "dlc"):
        np.testing.assert_array_equal(getattr(back, col), getattr(frames, col)[order], err_msg=col)
    data = ~(frames.is_remote[order])                   # a remote frame carries no payload
    np.testing.assert_array_equal(back.data[data], frames.data[order][data])


DBC = """VERSION ""

BS_:

BU_: ECU

BO_ 291 Std123: 8 ECU
 SG_ A : 0|12@1+ (0.25,-100) [-100|923.75] "" ECU
 SG_ B : 12|4@1+ (1,0) [0|15] "" ECU
 SG_ C : 23|16@0- (0.01,0) [-327.68|327.67] "" ECU
 SG_ D : 48|16@1- (1,0) [-32768|32767] "" ECU

BO_ 2147484484 Ext344: 6 ECU
 SG_ E : 0|32@1+ (1,0) [0|4294967295] "" ECU
 SG_ F : 39|8@0+ (0.5,0) [0|127.5] "" ECU

BO_ 1792 Fd700: 48 ECU
 SG_ G : 0|8@1+ (1,0) [0|255] "" ECU
 SG_ H : 300|20@1- (0.001,0) [-524.288|524.287] "" ECU
 SG_ I : 376|8@1+ (1,0) [0|255] "" ECU
"""


def bus_for_dbc(db, rng, n=200) -> list[pycan.Message]:
    out = []
    for k in range(n):
        t = 10.0 + 0.005 * k
        m = db.messages[k % 3]
        out.append(pycan.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=m.is_extended_frame,
                                 is_fd=m.length > 8, data=rng.bytes(m.length)))
        if k % 10 == 0:                                # shorter than the DBC: counted, not decoded
            out.append(pycan.Message(timestamp=t + 1e-4, arbitration_id=db.messages[0].frame_id,
                                     is_extended_id=False, data=rng.bytes(5)))
    return out


@pytest.mark.parametrize("message", ["Std123", "Ext344", "Fd700"])
@pytest.mark.parametrize("ext", [".blf", ".asc", ".log", ".asc.gz", ".log.gz"])
def test_logs_decoded_through_a_dbc_equal_cantools(tmp_path, ext, message):
    """Sibling of the SavvyCAN candump + ThinkCity DBC test: every frame of a message decoded
    as cantools decodes python-can's frame."""
    import cantools

    oracle_db = cantools.database.load_string(DBC)
    path = tmp_path / f"bus{ext}"
    write_log(path, bus_for_dbc(oracle_db, np.random.default_rng(len(ext))))
    log = RunLog()
    tables = can.decode(can.load_dbc(DBC, name="bus.dbc"), can.read_can_log(path), log)
    msg = oracle_db.get_message_by_name(message)
    rows = [msg.decode(bytes(m.data), decode_choices=False) for m in oracle(path)
            if m.arbitration_id == msg.frame_id and m.is_extended_id == msg.is_extended_frame
            and len(m.data) >= msg.length]
    table = tables[message]
    assert len(table) == len(rows) > 0
    for s in msg.signals:
        np.testing.assert_array_equal(table[s.name].to_numpy(), [r[s.name] for r in rows], err_msg=s.name)
    assert log.counters["can.short_frames"] == 20
