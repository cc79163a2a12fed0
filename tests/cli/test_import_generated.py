"""`evade import` / `evade info` end to end on bare logs and bags built here with the libraries
users' loggers use: the siblings of the real-file tests of test_info_import.py, test_bad_input.py,
test_import_robustness.py and test_info_damaged.py, which skip without ../shared. UBX captures
from pyubx2's generator, CAN logs from python-can's writers, ROS 2 bags from mcap-ros2-support's
writer; the oracles are pyubx2, cantools on python-can's reader, and the mcap library."""

from __future__ import annotations

import gzip
import io
import json
import math
from pathlib import Path

import can as pycan
import cantools
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from mcap_ros2.writer import Writer
from pyubx2 import GET, UBX_PROTOCOL, UBXMessage, UBXReader

from evade.formats.drive import open_drive

DEG = math.pi / 180.0
GPS_WEEK, LEAP_S, TOW0_MS = 2300, 18, 302_400_000

DBC = """VERSION ""

BS_:

BU_: ECU

BO_ 340 M154: 8 ECU
 SG_ B0 : 0|8@1+ (1,0) [0|255] "km/h" ECU
 SG_ W12 : 8|16@1- (0.5,-3) [-16387|16380.5] "bar" ECU
 SG_ Raw7 : 56|8@1+ (1,0) [0|255] "" ECU

BO_ 2566844416 X18: 8 ECU
 SG_ S : 0|8@1+ (1,0) [0|255] "" ECU

BO_ 768 FD300: 64 ECU
 SG_ F0 : 0|16@1+ (0.1,0) [0|6553.5] "" ECU
 SG_ F60 : 480|16@1- (1,0) [-32768|32767] "" ECU
"""


def one_line_error(r, code: int, *needles: str) -> str:
    assert r.code == code, (r.code, r.err)
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    assert len(r.err_lines) == 1 and r.err_lines[0].startswith("evade: error: "), r.err
    for n in needles:
        assert n in r.err_lines[0], (n, r.err_lines[0])
    return r.err_lines[0]


# --------------------------------------------------------------------------------- CAN logs
WRITERS = {".blf": pycan.BLFWriter, ".asc": pycan.ASCWriter, ".log": pycan.CanutilsLogWriter,
           ".trc": pycan.TRCWriter, ".asc.gz": pycan.Logger, ".log.gz": pycan.Logger}


def bus_messages(n: int = 300, *, fd: bool = True, extra: bool = True, channels: int = 1) -> list[pycan.Message]:
    """A bus with the DBC's messages (M154 at 100 Hz, X18 extended, FD300 CAN FD), an id the DBC
    does not know, and error and remote frames."""
    rng = np.random.default_rng(n + channels)
    out = []
    for k in range(n):
        t = 50.0 + 0.01 * k
        ch = k % channels
        out.append(pycan.Message(timestamp=t, arbitration_id=0x154, is_extended_id=False, data=rng.bytes(8),
                                 channel=ch))
        if extra and k % 3 == 0:
            out.append(pycan.Message(timestamp=t + 0.001, arbitration_id=0x18FEF000, is_extended_id=True,
                                     data=rng.bytes(8), channel=ch))
        if fd and k % 5 == 0:
            out.append(pycan.Message(timestamp=t + 0.002, arbitration_id=0x300, is_extended_id=False, is_fd=True,
                                     bitrate_switch=True, data=rng.bytes(64), channel=ch))
        if extra and k % 7 == 0:
            out.append(pycan.Message(timestamp=t + 0.003, arbitration_id=0x7AB, is_extended_id=False,
                                     data=rng.bytes(4), channel=ch))
        if extra and k % 50 == 1:
            out.append(pycan.Message(timestamp=t + 0.004, arbitration_id=0, is_error_frame=True, is_extended_id=False,
                                     dlc=0, channel=ch))
            out.append(pycan.Message(timestamp=t + 0.005, arbitration_id=0x154, is_extended_id=False,
                                     is_remote_frame=True, dlc=8, channel=ch))
    return out


def write_log(path: Path, msgs) -> Path:
    suffix = "".join(path.suffixes[-2:]) if path.name.endswith(".gz") else path.suffix
    w = WRITERS[suffix](str(path))
    with w:
        for m in msgs:
            w.on_message_received(m)
    return path


def cantools_oracle(src, dbc_text: str, name: str):
    """cantools on python-can's reader: (t, {signal: values}) of message ``name``."""
    msg = cantools.database.load_string(dbc_text).get_message_by_name(name)
    t, rows = [], []
    with pycan.LogReader(str(src)) as reader:
        for m in reader:
            if (m.arbitration_id == msg.frame_id and m.is_extended_id == msg.is_extended_frame
                    and not m.is_error_frame and not m.is_remote_frame and len(m.data) >= msg.length):
                t.append(m.timestamp)
                rows.append(msg.decode(bytes(m.data), decode_choices=False, scaling=True))
    return np.array(t), {s.name: np.array([r[s.name] for r in rows], float) for s in msg.signals}


@pytest.fixture
def dbc(tmp_path) -> Path:
    p = tmp_path / "bus.dbc"
    p.write_text(DBC, encoding="utf-8")
    return p


@pytest.mark.parametrize("ext", sorted(WRITERS))
def test_bare_can_log_of_every_writer_decodes_as_cantools(evade, tmp_path, dbc, ext):
    src = write_log(tmp_path / f"trace{ext}", bus_messages(fd=ext != ".trc"))
    out = tmp_path / "o"
    r = evade("--json", "import", src, "--dbc", f"bus={dbc}", "-o", out)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    names = [n for n in ("M154", "X18", "FD300") if len(cantools_oracle(src, DBC, n)[0])]
    assert set(doc["tables"]) == {f"can_bus_{n}" for n in names} and "M154" in names
    assert ("FD300" in names) == (ext != ".trc") and "X18" in names
    for n in names:
        df = pq.read_table(out / f"can_bus_{n}.parquet").to_pandas()
        t, sig = cantools_oracle(src, DBC, n)
        assert len(df) == len(t) == doc["tables"][f"can_bus_{n}"] > 0, n
        np.testing.assert_allclose(df["t"], t, atol=1e-6)
        for s, v in sig.items():
            np.testing.assert_allclose(df[s], v, atol=1e-9, err_msg=f"{ext}: {n}.{s}")
    # the unknown id is reported, error/remote frames are counted, never decoded
    assert any("0x7AB" in w for w in doc["warnings"]), doc["warnings"]


@pytest.mark.parametrize("ext", [".asc", ".blf", ".log"])
def test_bare_can_log_channels_as_in_the_file(evade, tmp_path, dbc, ext):
    src = write_log(tmp_path / f"two{ext}", bus_messages(120, fd=False, extra=False, channels=2))
    r = evade("--json", "import", src, "--dbc", f"bus={dbc}", "-o", tmp_path / "o")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    with pycan.LogReader(str(src)) as reader:
        chans = [m.channel for m in reader]
    offset = 1 if ext in (".asc", ".blf") else 0      # python-can counts .asc/.blf channels from 0
    want = {str(c + offset) if isinstance(c, int) else str(c) for c in chans}
    assert set(doc["channels"]) == want and sum(doc["channels"].values()) == len(chans)
    df = pq.read_table(tmp_path / "o" / "can_bus_M154.parquet").to_pandas()
    assert set(df["channel"]) == want


def test_bad_line_in_the_middle_is_skipped_and_the_rest_decodes(evade, tmp_path, dbc):
    clean = write_log(tmp_path / "clean.log", bus_messages(100, fd=False, extra=False))
    lines = clean.read_bytes().splitlines(keepends=True)
    bad = tmp_path / "x.log"
    bad.write_bytes(b"".join(lines[:50]) + b"garbage line here\n" + b"".join(lines[50:]))
    r = evade("import", bad, "--dbc", f"v={dbc}", "-o", tmp_path / "o")
    assert r.code == 0, r.err
    assert f"[warning] formats.can: {bad}: 1 unreadable line skipped: line 51 (first: 'garbage line here')" \
        in r.err_lines
    df = pq.read_table(tmp_path / "o" / "can_v_M154.parquet").to_pandas()
    t, sig = cantools_oracle(clean, DBC, "M154")
    assert len(df) == len(t) == 100
    np.testing.assert_allclose(df["t"], t)
    for s, v in sig.items():
        np.testing.assert_allclose(df[s], v, err_msg=s)
    r = evade("--json", "import", bad, "--dbc", f"v={dbc}", "-o", tmp_path / "o2")
    doc = json.loads(r.out)
    assert r.code == 0 and doc["counters"]["can.bad_lines"] == 1 and doc["channels"] == {"can0": 100}


def test_odd_hex_payload_is_skipped_not_completed(evade, tmp_path, dbc):
    clean = write_log(tmp_path / "clean.log", bus_messages(60, fd=False, extra=False))
    lines = clean.read_bytes().splitlines(keepends=True)
    f = tmp_path / "odd.log"
    f.write_bytes(b"".join(lines[:30]) + b"(166.000000) can0 154#00200\n" + b"".join(lines[30:]))
    r = evade("--json", "import", f, "--dbc", f"v={dbc}", "-o", tmp_path / "o")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["counters"]["can.odd_hex_payload"] == 1
    assert any("odd number of payload hex digits" in w and "line 31" in w for w in doc["warnings"])
    assert doc["tables"]["can_v_M154"] == len(cantools_oracle(clean, DBC, "M154")[0]) == 60


def test_cut_blf_is_counted(evade, tmp_path, dbc):
    src = write_log(tmp_path / "src.blf", bus_messages(2000, extra=False))
    data = src.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[:len(data) // 2])
    r = evade("--json", "import", cut, "--dbc", f"b={dbc}", "-o", tmp_path / "o")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert 0 < doc["tables"]["can_b_M154"] < 2000
    w = [w for w in doc["warnings"] if "truncated" in w]
    assert w and f"{len(data) // 2} bytes" in w[0] and str(len(data)) in w[0], doc["warnings"]


@pytest.mark.parametrize("value", ["0", "-5"])
def test_row_group_must_be_positive(evade, tmp_path, dbc, value):
    src = write_log(tmp_path / "t.asc", bus_messages(20))
    r = evade("import", src, "--dbc", f"v={dbc}", "-o", tmp_path / "o", "--row-group", value)
    assert r.code == 2 and "--row-group" in r.err and "internal error" not in r.err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args, needle", [
    (("--dbc", "../x={dbc}"), "bus name '../x'"),
    (("--dbc", "={dbc}"), "bus name ''"),
    (("--dbc", "a/b={dbc}"), "bus name 'a/b'"),
    (("--dbc", "v="), "no DBC file"),
    (("--dbc", "v={dbc}", "--dbc", "v={dbc}"), "given twice"),
    (("--dbc", "v={dbc}", "--profile", "{dbc}"), "--profile apply to MCAP drives"),
    (("--dbc", "v={dbc}", "--set", "nav.smoother=rts"), "--set apply to MCAP drives"),
])
def test_bad_options_for_a_bare_can_log(evade, tmp_path, dbc, args, needle):
    src = write_log(tmp_path / "t.asc", bus_messages(20))
    r = evade("import", src, *[a.format(dbc=dbc) for a in args], "-o", tmp_path / "o")
    assert r.code == 2, r.err
    assert needle in r.err and "internal error" not in r.err and "Traceback" not in r.err
    assert not (tmp_path / "o").exists()


def test_dbc_option_pointing_to_a_missing_file(evade, tmp_path):
    log = write_log(tmp_path / "t.asc", bus_messages(20))
    f = tmp_path / "nope.dbc"
    one_line_error(evade("import", log, "--dbc", f"rig={f}", "-o", tmp_path / "o"), 2, str(f), "no such file")
    one_line_error(evade("import", log, "-o", tmp_path / "o"), 2, str(log), "--dbc BUS=FILE")


@pytest.mark.parametrize("content", [
    b"garbage that is no DBC\n",
    bytes(np.random.default_rng(5).integers(0, 256, 300, dtype=np.uint8)),
    b'VERSION ""\n\nBS_:\n\nBU_: X\n',                                 # parses, but defines no message
])
def test_unreadable_dbc_for_a_bare_log(evade, tmp_path, content):
    log = write_log(tmp_path / "t.asc", bus_messages(20))
    f = tmp_path / "bad.dbc"
    f.write_bytes(content)
    line = one_line_error(evade("import", log, "--dbc", f"rig={f}", "-o", tmp_path / "o"), 1, str(f), "DBC")
    assert "\r" not in line


def test_bare_can_log_without_frames_or_matching_ids(evade, tmp_path, builders):
    other = tmp_path / "v.dbc"
    other.write_text(builders.dbc_text("vehicle"), encoding="utf-8")
    msgs = bus_messages(40, fd=False, extra=False)
    log = write_log(tmp_path / "t.asc", msgs)
    one_line_error(evade("import", log, "--dbc", f"v={other}", "-o", tmp_path / "o"), 1, str(log),
                   f"none of the {len(msgs)} frames", "0x154", str(other))


def test_dbc_in_cp1252(evade, tmp_path):
    dbc = tmp_path / "cp.dbc"
    dbc.write_bytes(DBC.encode("cp1252") + 'CM_ SG_ 340 B0 "Zähler für Prüfstand";\n'.encode("cp1252"))
    log = write_log(tmp_path / "t.asc", bus_messages(40, fd=False, extra=False))
    r = evade("--json", "import", log, "--dbc", f"rig={dbc}", "-o", tmp_path / "o")
    assert r.code == 0, r.err
    assert json.loads(r.out)["tables"] == {"can_rig_M154": 40}


def test_candump_log_with_a_cut_last_line_reads_the_rest(tmp_path):
    from evade.formats.can import read_can_log

    src = write_log(tmp_path / "src.log", bus_messages(150, fd=False, extra=False))
    lines = src.read_bytes().splitlines(keepends=True)
    cut = tmp_path / "cut.log"
    cut.write_bytes(b"".join(lines[:100]) + lines[100][:5])
    frames = read_can_log(cut)
    assert len(frames) == 100 and sum(frames.problems.values()) >= 1


@pytest.mark.parametrize("name", ["c.log.gz", "t.trc.gz", "b.blf.gz", "a.asc.gz"])
def test_compressed_logs_by_their_double_suffix(evade, tmp_path, dbc, name):
    inner = write_log(tmp_path / ("inner" + Path(name[:-3]).suffix), bus_messages(60, fd=False))
    f = tmp_path / name
    f.write_bytes(gzip.compress(inner.read_bytes()))
    r = evade("--json", "import", f, "--dbc", f"v={dbc}", "-o", tmp_path / "o")
    assert "cannot tell the format" not in r.err and "internal error" not in r.err, r.err
    assert r.code == 0, r.err
    assert json.loads(r.out)["tables"]["can_v_M154"] == len(cantools_oracle(inner, DBC, "M154")[0]) == 60


@pytest.mark.parametrize("ext", [".log", ".asc", ".trc"])
def test_a_log_under_a_foreign_name_with_format_can(evade, tmp_path, dbc, ext):
    src = write_log(tmp_path / f"src{ext}", bus_messages(50, fd=False))
    txt = tmp_path / "trace.txt"
    txt.write_bytes(src.read_bytes())
    r = evade("--json", "import", txt, "--format", "can", "--dbc", f"v={dbc}", "-o", tmp_path / "t")
    assert r.code == 0, r.err
    assert json.loads(r.out)["tables"]["can_v_M154"] == len(cantools_oracle(src, DBC, "M154")[0]) == 50


# ---------------------------------------------------------------------------- UBX captures
def _utc(tow_ms):
    return pd.Timestamp("1980-01-06") + pd.Timedelta(days=7 * GPS_WEEK, milliseconds=tow_ms - 1000 * LEAP_S)


def nav_pvt_capture(n: int = 24) -> bytes:
    out = []
    for k in range(n):
        tow = TOW0_MS + 1000 * k
        u = _utc(tow)
        out.append(UBXMessage("NAV", "NAV-PVT", GET, iTOW=tow, year=u.year, month=u.month, day=u.day, hour=u.hour,
                              min=u.minute, second=u.second, validDate=1, validTime=1, fullyResolved=1, fixType=3,
                              gnssFixOk=1, numSV=10, lon=6.06 + 1e-5 * k, lat=50.78 + 1e-5 * k, height=181_000 + k,
                              hMSL=133_000, hAcc=1500, vAcc=2500, velN=1000, velE=-500, velD=3, gSpeed=1118,
                              headMot=333.4, sAcc=100, headAcc=1.5, pDOP=1.2).serialize())
        out.append(UBXMessage("NAV", "NAV-SAT", GET, iTOW=tow, version=1, numSvs=0).serialize())
    return b"".join(out)


def timing_capture(n: int = 30) -> bytes:
    out = []
    for k in range(n):
        tow = TOW0_MS + 1000 * k
        u = _utc(tow)
        out += [UBXMessage("TIM", "TIM-TP", GET, towMS=tow + 1000 - 1000 * LEAP_S, week=GPS_WEEK, timeBase=1,
                           utc=1).serialize(),
                UBXMessage("NAV", "NAV-POSLLH", GET, iTOW=tow, lon=6.06, lat=50.78, height=181_000, hMSL=133_000,
                           hAcc=900, vAcc=1600).serialize(),
                UBXMessage("NAV", "NAV-STATUS", GET, iTOW=tow, gpsFix=3, gpsFixOk=1, wknSet=1, towSet=1).serialize(),
                UBXMessage("NAV", "NAV-TIMEGPS", GET, iTOW=tow, week=GPS_WEEK, leapS=LEAP_S, towValid=1,
                           weekValid=1, leapSValid=1).serialize(),
                UBXMessage("NAV", "NAV-TIMEUTC", GET, iTOW=tow, year=u.year, month=u.month, day=u.day, hour=u.hour,
                           min=u.minute, sec=u.second, validTOW=1, validWKN=1, validUTC=1).serialize()]
    return b"".join(out)


def pyubx2_messages(data: bytes, identity: str) -> list:
    return [m for _, m in UBXReader(io.BytesIO(data), protfilter=UBX_PROTOCOL, quitonerror=0)
            if m is not None and m.identity == identity]


def test_bare_ubx_capture_nav_pvt(evade, tmp_path):
    src = tmp_path / "m8n.ubx"
    src.write_bytes(nav_pvt_capture())
    r = evade("import", src, "-o", tmp_path / "u")
    assert r.code == 0, r.err
    g = pq.read_table(tmp_path / "u" / "gnss.parquet").to_pandas()
    oracle = pyubx2_messages(src.read_bytes(), "NAV-PVT")
    assert len(oracle) == len(g) == 24
    np.testing.assert_allclose(g["lat"], [m.lat * DEG for m in oracle], atol=1e-12)
    np.testing.assert_allclose(g["lon"], [m.lon * DEG for m in oracle], atol=1e-12)
    np.testing.assert_allclose(g["height"], [m.height * 1e-3 for m in oracle], atol=1e-9)
    np.testing.assert_allclose(g["itow"], [m.iTOW * 1e-3 for m in oracle], atol=1e-9)
    assert g["t_valid"].isna().all() and g["t_avail"].isna().all()      # no logger clock: none invented
    m = oracle[0]
    utc = pd.Timestamp(year=m.year, month=m.month, day=m.day, hour=m.hour, minute=m.min, second=m.second)
    assert g["week"].iloc[0] == int(((utc - pd.Timestamp("1980-01-06")).total_seconds() + LEAP_S) // 604800) \
        == GPS_WEEK


def test_bare_ubx_capture_timing_receiver(evade, tmp_path):
    src = tmp_path / "m8t.ubx"
    src.write_bytes(timing_capture())
    r = evade("--json", "import", src, "-o", tmp_path / "t")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["tables"]["gnss"] == 30 and doc["tables"]["ubx_TIM_TP"] == 30
    tp = pq.read_table(tmp_path / "t" / "ubx_TIM_TP.parquet").to_pandas()
    assert "utc_flag" in tp and set(tp["utc_flag"].unique()) == {True}
    assert set(doc["tables"]) == {"gnss", "ubx_NAV_POSLLH", "ubx_NAV_STATUS", "ubx_NAV_TIMEUTC", "ubx_NAV_TIMEGPS",
                                  "ubx_TIM_TP"}


def _damaged_captures() -> dict[str, bytes]:
    good = nav_pvt_capture(10)
    pvt = pyubx2_messages(good, "NAV-PVT")
    one = pvt[0].serialize()
    return {
        "clean": good,
        "bad-checksum": good[:-1] + bytes([good[-1] ^ 0x55]),
        "eof-in-frame": good + one[:50],
        "garbage-in-front": bytes(range(256)) * 3 + good,
        "nmea-mixed": b"".join(m.serialize() + b"$GPGGA,120000.00,5047.0,N,00603.6,E,1,08,1.0,181.0,M,47.0,M,,*4B\r\n"
                               for m in pvt),
        "cut-in-half": good[:len(good) // 2],
        "first-frame-only": good[:100],
    }


DAMAGED = _damaged_captures()


@pytest.mark.parametrize("kind", sorted(DAMAGED))
def test_every_generated_ubx_capture_imports_or_says_why(evade, tmp_path, kind):
    """Sibling of the test over every shared UBX capture: exit 0 with gnss rows equal to pyubx2's
    NAV-PVT count, or one line naming the file; never a crash."""
    src = tmp_path / f"{kind}.ubx"
    src.write_bytes(DAMAGED[kind])
    r = evade("--json", "import", src, "-o", tmp_path / "o")
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    n_pvt = len(pyubx2_messages(DAMAGED[kind], "NAV-PVT"))
    if r.code != 0:
        errors = [ln for ln in r.err_lines if ln.startswith("evade: error:")]
        assert r.code in (1, 2) and len(errors) == 1 and str(src) in errors[0] and n_pvt == 0, r.err
        return
    doc = json.loads(r.out)
    assert doc["tables"]["gnss"] == doc["tables"]["ubx_NAV_PVT"] == n_pvt > 0
    assert all(n > 0 for n in doc["tables"].values())


def test_bare_file_of_unknown_format_nmea_only(evade, tmp_path):
    src = tmp_path / "nmea.log"
    src.write_bytes(b"$GPGGA,120000.00,5047.0,N,00603.6,E,1,08,1.0,181.0,M,47.0,M,,*4B\r\n" * 20)
    one_line_error(evade("import", src, "-o", tmp_path / "o"), 2, str(src), "--format")


def test_bare_ubx_with_configuration_traffic_only(evade, tmp_path):
    cfg = tmp_path / "cfg.ubx"
    cfg.write_bytes(b"".join(UBXMessage("ACK", "ACK-ACK", GET, clsID=6, msgID=0x8B).serialize() for _ in range(7))
                    + b"".join(UBXMessage("MON", "MON-HW", GET).serialize() for _ in range(3)))
    one_line_error(evade("import", cfg, "-o", tmp_path / "o"), 1, str(cfg), "ACK-ACK x7", "NAV-PVT")
    assert not (tmp_path / "o").exists()


def test_profile_rejected_for_a_bare_ubx(evade, tmp_path):
    src = tmp_path / "m8n.ubx"
    src.write_bytes(nav_pvt_capture(5))
    r = evade("import", src, "--set", "nav.smoother=rts", "-o", tmp_path / "o")
    assert r.code == 2 and "--set apply to MCAP drives" in r.err


# -------------------------------------------------------------------------- ROS 2 bags
_STRING = "string data\n"
_LOG = ("builtin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\nstring file\nstring function\n"
        "uint32 line\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")


def ros2_bag(path: Path, n: int = 10) -> Path:
    with open(path, "wb") as f:
        w = Writer(f)
        s_str = w.register_msgdef("std_msgs/msg/String", _STRING)
        s_log = w.register_msgdef("rcl_interfaces/msg/Log", _LOG)
        for k in range(n):
            t = 1_700_000_000_000_000_000 + k * 500_000_000
            w.write_message("/topic", s_str, {"data": f"Hello World: {k}"}, log_time=t, publish_time=t)
            w.write_message("/rosout", s_log, {"stamp": {"sec": 1_700_000_000 + k // 2, "nanosec": 0}, "level": 20,
                                               "name": "talker", "msg": f"Publishing {k}", "file": "t.cpp",
                                               "function": "f", "line": 1}, log_time=t + 1000, publish_time=t)
        w.finish()
    return path


@pytest.mark.parametrize("n", [1, 10])
def test_foreign_ros2_bag_info_and_import(evade, tmp_path, n):
    src = ros2_bag(tmp_path / "talker.mcap", n)
    r = evade("--json", "info", src)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert {c["topic"] for c in doc["channels"]} == {"/topic", "/rosout"}
    assert not any(c["supported"] for c in doc["channels"]) and doc["tables"] == {}
    assert doc["container"]["foreign_messages_skipped"] == 2 * n
    one_line_error(evade("import", src, "-o", tmp_path / "o"), 2, str(src), "nothing decodable")


def test_duration_of_a_foreign_recording(evade, tmp_path):
    src = ros2_bag(tmp_path / "talker.mcap", 10)
    r = evade("info", src)
    assert r.code == 0, r.err
    assert open_drive(src).info["duration_s"] == pytest.approx(4.5 + 1e-6, abs=1e-9)
    line = next(ln for ln in r.out.splitlines() if "duration" in ln)
    assert "4.5" in line


# ------------------------------------------------------------- a VW-PQ-like DBC for a drive
def test_vw_pq_like_dbc_decodes_the_vehicle_bus_alike(tiny_drive, builders, tmp_path):
    """Sibling of the real vw_pq.dbc given with --dbc: a DBC with the VW PQ layouts of Bremse_3,
    Lenkhilfe_3 and Bremse_5 plus messages the drive does not carry decodes the same table."""
    extra = ("\nBO_ 1440 Bremse_2: 8 Bremse\n SG_ Multiplex_Code_Bremse_2 M : 0|1@1+ (1,0) [0|1] \"\" Logger\n"
             " SG_ Querbeschleunigung m0 : 8|8@1+ (0.01,-1.27) [-1.27|1.28] \"g\" Logger\n"
             " SG_ Timer m1 : 8|16@1+ (0.04,0) [0|2621.4] \"s\" Logger\n"
             "\nBO_ 428 Bremse_8: 8 Bremse\n"
             " SG_ BR8_Laengsbeschl : 16|10@1+ (0.03125,-16) [-16|15.96875] \"m/s2\" Logger\n")
    text = builders.dbc_text("vehicle")
    at = text.index("\nCM_ SG_")
    dbc = tmp_path / "vw_pq_like.dbc"
    dbc.write_bytes((text[:at] + extra + text[at:]).encode("cp1252"))
    d = open_drive(tiny_drive.path, dbc_overrides={"vehicle": str(dbc)}, tables=("vehicle",))
    want = tiny_drive.tables["vehicle"]
    for c, q in tiny_drive.quant["vehicle"].items():
        np.testing.assert_allclose(d.tables["vehicle"][c], want[c], rtol=0, atol=q + 1e-9, err_msg=c)


# ------------------------------------------------- metadata, damage reports, refused options
def test_units_in_the_field_metadata_of_raw_tables(evade, tmp_path, dbc):
    src = write_log(tmp_path / "t.log", bus_messages(50, fd=False, extra=False))
    r = evade("import", src, "--dbc", f"v={dbc}", "-o", tmp_path / "c")
    assert r.code == 0, r.err
    schema = pq.read_schema(tmp_path / "c" / "can_v_M154.parquet")
    assert schema.field("t").metadata[b"unit"] == b"s"
    for s in cantools.database.load_string(DBC).get_message_by_name("M154").signals:
        meta = schema.field(s.name).metadata
        assert meta is not None and meta[b"unit"].decode() == (s.unit or ""), s.name
    src = tmp_path / "m8t.ubx"
    src.write_bytes(timing_capture(5))
    r = evade("import", src, "-o", tmp_path / "u")
    assert r.code == 0, r.err
    tp = pq.read_schema(tmp_path / "u" / "ubx_TIM_TP.parquet")
    assert tp.field("towMS").metadata[b"unit"] == b"s" and b"ms" in tp.field("towMS").metadata[b"description"]
    assert tp.field("qErr").metadata[b"unit"] == b"s" and tp.field("utc_flag").metadata is not None
    pos = pq.read_schema(tmp_path / "u" / "ubx_NAV_POSLLH.parquet")
    assert pos.field("lat").metadata[b"unit"] == b"rad" and pos.field("hAcc").metadata[b"unit"] == b"m"
    for f in tmp_path.glob("u/ubx_*.parquet"):
        s = pq.read_schema(f)
        assert all(s.field(n).metadata for n in s.names), f.name


def test_ubx_damage_with_byte_offsets_and_types_not_decoded(evade, tmp_path):
    from pyubx2.ubxhelpers import calc_checksum

    frames = [UBXMessage("NAV", "NAV-PVT", GET, iTOW=TOW0_MS + 1000 * k, lat=50.0, lon=6.0).serialize()
              for k in range(8)]
    offsets = np.cumsum([0] + [len(f) for f in frames])[:-1]
    data = bytearray(b"".join(frames))
    for k in (2, 5):
        data[offsets[k] + 10] ^= 0xFF
    src = tmp_path / "badck.ubx"
    src.write_bytes(bytes(data))
    r = evade("--json", "import", src, "-o", tmp_path / "o")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    w = [w for w in doc["warnings"] if "bad checksum skipped" in w]
    assert w and "byte offset" in w[0]
    named = [int(x) for x in w[0].split("byte offsets ")[1].split(",")[:2] if x.strip().isdigit()]
    assert named == [offsets[2], offsets[5]]
    for p in named:                     # pyubx2's checksum of the frame at that offset disagrees
        n = data[p + 4] | data[p + 5] << 8
        assert calc_checksum(bytes(data[p + 2:p + 6 + n])) != bytes(data[p + 6 + n:p + 8 + n])
    assert doc["counters"]["ubx.bad_checksum"] == 2
    cut = tmp_path / "cut.ubx"
    cut.write_bytes(b"".join(frames) + frames[0][:5])
    doc = json.loads(evade("--json", "import", cut, "-o", tmp_path / "c").out)
    w = [w for w in doc["warnings"] if "truncated bytes" in w]
    assert w and f"from byte offset {len(cut.read_bytes()) - 5}" in w[0]
    hnr = tmp_path / "hnr.ubx"
    hnr.write_bytes(b"".join(frames) + b"".join(UBXMessage("HNR", "HNR-PVT", GET).serialize() for _ in range(12))
                    + UBXMessage("ESF", "ESF-INS", GET, payload=bytes(16)).serialize())
    doc = json.loads(evade("--json", "import", hnr, "-o", tmp_path / "h").out)
    assert doc["ubx_not_decoded"] == {"HNR-PVT": 12, "ESF-INS": 1}
    r = evade("-v", "import", hnr, "-o", tmp_path / "h2")
    assert [ln for ln in r.err_lines if "present but not decoded" in ln and "HNR-PVT x12" in ln]


def test_options_that_do_not_apply_are_refused(evade, tmp_path, tiny_drive, dbc):
    src = tmp_path / "m8n.ubx"
    src.write_bytes(nav_pvt_capture(5))
    r = evade("import", src, "--dbc", f"v={dbc}", "-o", tmp_path / "o")
    assert r.code == 2 and "--dbc applies to CAN logs and MCAP drives" in r.err
    r = evade("import", tiny_drive.path, "--channel", "can0", "-o", tmp_path / "o")
    assert r.code == 2 and "--channel" in r.err and "MCAP" in r.err
    assert not (tmp_path / "o").exists()


def test_many_bad_lines_name_the_first_few(tmp_path):
    from evade.formats.can import read_can_log

    src = write_log(tmp_path / "src.log", bus_messages(1200, fd=False, extra=False))
    lines = src.read_bytes().splitlines(keepends=True)
    out = []
    for i, ln in enumerate(lines):
        if i and i % 100 == 0 and i <= 1000:
            out.append(b"(12.0) can0 12G#zz\n")
        out.append(ln)
    bad = tmp_path / "m.log.gz"
    bad.write_bytes(gzip.compress(b"".join(out)))
    frames = read_can_log(bad)
    assert len(frames) == 1200 and frames.problems == {"bad_lines": 10}
    assert frames.details["bad_lines"].startswith("lines 101, 202, 303, 404, 505, ... (first 5 of 10)")
