"""`evade info` and `evade import` end to end (section "Show" of "Decode real drives").

On the tiny drive of conftest.py (known content), a UBX-only drive, a short simulated drive, and
real third-party files: bare UBX captures (pyubx2 as the oracle) and bare CAN logs (python-can +
cantools as the oracle)."""

from __future__ import annotations

import json
import math

import cantools
import can as pycan
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evade.formats.drive import open_drive
from evade.schema import TABLES, TRUTH

DEG = math.pi / 180.0
CANONICAL = {"gnss", "pps", "imu", "vehicle", "commands", "correvit", "reference"}


def _table_lines(out: str) -> dict[str, tuple[int, float]]:
    """`evade info` text: the 'tables:' block -> {name: (rows, rate_hz)}."""
    lines = out.splitlines()
    i = lines.index("tables:")
    got = {}
    for ln in lines[i + 1:]:
        if not ln.startswith("  "):
            break
        parts = ln.split()
        got[parts[0]] = (int(parts[1]), float(parts[3]))
    return got


def test_info_text(tiny_drive, evade):
    r = evade("info", tiny_drive.path)
    assert r.code == 0, r.err
    # the one thing to warn about: the id the vehicle DBC does not know
    assert r.err_lines == ["[warning] formats.can: /can/vehicle: 30 frames with 1 ids not in the DBC skipped: 0x7FF"]
    tables = _table_lines(r.out)
    assert tables == {"gnss": (30, 10.0), "pps": (4, 1.0), "vehicle": (300, 100.0), "imu": (300, 100.0),
                      "commands": (300, 100.0), "correvit": (300, 100.0), "reference": (300, 100.0)}
    for topic in ("/gnss/ubx", "/gnss/pps", "/can/vehicle", "/can/imu", "/can/testrig", "/oxts/ncom"):
        assert any(ln.split()[0] == topic for ln in r.out.splitlines() if ln.startswith("  /")), topic
    assert "attachments: imu.dbc, profile.toml, testrig.dbc, vehicle.dbc" in r.out
    sync = next(ln for ln in r.out.splitlines() if ln.startswith("time sync:"))
    assert "mode=time pulse" in sync and "pulses_used=4" in sync and "drift_ppm=30" in sync
    assert "problems: ubx.garbage_bytes=10, can.unknown_id_frames=30" in r.out


def test_info_json_on_stdout_only(tiny_drive, evade):
    r = evade("--json", "info", tiny_drive.path)
    assert r.code == 0 and r.err == ""
    data = json.loads(r.out)
    assert set(data["tables"]) == CANONICAL
    assert data["tables"]["imu"]["rows"] == 300 and data["tables"]["imu"]["rate_hz"] == pytest.approx(100.0, abs=0.01)
    assert data["tables"]["gnss"]["start_s"] == pytest.approx(tiny_drive.gnss["t_valid"].iloc[0], abs=1e-6)
    assert data["time_sync"]["pulses_used"] == 4 and data["time_sync"]["leap_s"] == 18
    assert {c["topic"] for c in data["channels"]} >= {"/gnss/ubx", "/oxts/ncom"}
    assert data["metadata"]["evade.drive"]["scenario"] == "tiny"
    assert data["warnings"] == ["[warning] formats.can: /can/vehicle: 30 frames with 1 ids not in the DBC skipped: 0x7FF"]
    assert data["counters"] == {"can.unknown_id_frames": 30}


def test_info_json_in_a_fresh_process(builders, tmp_path):
    """stdout of a real process is exactly one JSON document; the warnings (a truncated file) go
    to stderr or into the document, never into stdout as text."""
    d = builders.write_tiny_drive(tmp_path / "d.mcap", chunk_size=8192)
    data = d.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * 0.7)])
    r = builders.run_subprocess("--json", "info", cut)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert any("truncated" in w for w in doc["warnings"])
    assert doc["container"]["truncated_bytes"] > 0


def _check_parquet(path, table: str, rows: int):
    f = pq.ParquetFile(path)
    schema = f.schema_arrow
    assert f.metadata.num_rows == rows
    cols = TRUTH if table == "truth" else TABLES[table]
    for name, col in cols.items():
        if name not in schema.names:
            continue
        meta = schema.field(name).metadata
        assert meta is not None, f"{path.name}: column {name} has no field metadata"
        assert meta[b"unit"].decode() == col.unit and meta[b"frame"].decode() == col.frame, (path.name, name)
    if "utc" in schema.names:
        assert schema.field("utc").type == pa.timestamp("ns", tz="UTC")
    return f.read().to_pandas()


def test_import_writes_canonical_parquet(tiny_drive, evade, tmp_path):
    out = tmp_path / "tables"
    r = evade("import", tiny_drive.path, "-o", out)
    assert r.code == 0, r.err
    assert {p.stem for p in out.glob("*.parquet")} == CANONICAL
    assert not list(out.glob(".*"))                       # no temporary files left behind
    ref = open_drive(tiny_drive.path).tables
    for name in CANONICAL:
        df = _check_parquet(out / f"{name}.parquet", name, len(ref[name]))
        assert list(df.columns) == list(ref[name].columns)
        for c in df.columns:
            if c == "utc":
                assert (df[c].astype("int64").to_numpy() == ref[name][c].astype("int64").to_numpy()).all()
            else:
                np.testing.assert_array_equal(df[c].to_numpy(), ref[name][c].to_numpy(), err_msg=f"{name}.{c}")
    for ln in r.out.splitlines():
        assert ln.endswith(" rows")


def test_import_json_and_row_groups(tiny_drive, evade, tmp_path):
    out = tmp_path / "t"
    r = evade("--json", "import", tiny_drive.path, "-o", out, "--row-group", "64")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["tables"] == {"gnss": 30, "pps": 4, "vehicle": 300, "imu": 300, "commands": 300,
                             "correvit": 300, "reference": 300}
    assert pq.ParquetFile(out / "imu.parquet").metadata.num_row_groups == 5      # 300 rows / 64


def test_import_raw_writes_per_message_tables(tiny_drive, evade, tmp_path):
    out = tmp_path / "raw"
    r = evade("import", tiny_drive.path, "-o", out, "--raw")
    assert r.code == 0, r.err
    names = {p.stem for p in out.glob("*.parquet")}
    assert CANONICAL <= names
    assert "ubx_NAV_POSLLH" not in names                    # no empty tables for types the drive lacks
    assert {"ubx_NAV_PVT", "ubx_TIM_TP", "can_vehicle_Bremse_3", "can_vehicle_Lenkhilfe_3", "can_vehicle_Bremse_5",
            "can_imu_IMU_Accel", "can_imu_IMU_Rate", "can_testrig_Testrig_Cmd", "can_testrig_Correvit"} <= names
    pvt = pq.read_table(out / "ubx_NAV_PVT.parquet").to_pandas()
    np.testing.assert_allclose(pvt["lat"], tiny_drive.pvt["lat"], atol=0.5e-7 * DEG)
    np.testing.assert_allclose(pvt["t_avail"], tiny_drive.pvt["t_avail"], atol=1e-9)
    tp = pq.read_table(out / "ubx_TIM_TP.parquet").to_pandas()
    np.testing.assert_allclose(tp["towMS"], tiny_drive.pps["tow_pulse"], atol=1e-9)
    b3 = pq.read_table(out / "can_vehicle_Bremse_3.parquet").to_pandas()
    np.testing.assert_allclose(b3["Radgeschw__HR_4_1"],
                               tiny_drive.extra["can_phys"]["vehicle"]["Bremse_3"]["Radgeschw__HR_4_1"], atol=1e-9)
    # the id the DBC does not know is reported, once, on stderr
    assert [ln for ln in r.err_lines if "0x7FF" in ln] and len(r.err_lines) == 1


def test_ubx_only_drive(ubx_only_drive, evade, tmp_path):
    r = evade("info", ubx_only_drive.path)
    assert r.code == 0, r.err
    assert set(_table_lines(r.out)) == {"gnss", "pps"}
    r = evade("import", ubx_only_drive.path, "-o", tmp_path / "u")
    assert r.code == 0, r.err
    assert {p.stem for p in (tmp_path / "u").glob("*.parquet")} == {"gnss", "pps"}
    g = _check_parquet(tmp_path / "u" / "gnss.parquet", "gnss", 30)
    assert np.abs(g["t_valid"] - ubx_only_drive.gnss["t_valid"]).max() < 1e-6


def test_simulated_drive_info_and_import(sim_drive, evade, tmp_path):
    r = evade("--json", "info", sim_drive)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert set(doc["tables"]) == CANONICAL
    assert "truth.parquet" in doc["attachments"] and doc["metadata"]["evade.drive"]["simulated"] == "true"
    assert doc["tables"]["imu"]["rate_hz"] >= 99.0 and doc["tables"]["gnss"]["rate_hz"] >= 4.9
    assert doc["time_sync"]["mode"] == "time pulse" and doc["time_sync"]["pulses_rejected"] == 0
    r = evade("import", sim_drive, "-o", tmp_path / "s")
    assert r.code == 0, r.err
    truth = _check_parquet(tmp_path / "s" / "truth.parquet", "truth", len(open_drive(sim_drive).truth))
    assert {"t", "lat", "lon", "yaw", "v_x"} <= set(truth.columns)


# --------------------------------------------------------------------------------------------
# bare logs (real third-party files)
# --------------------------------------------------------------------------------------------
def test_bare_ubx_capture_nav_pvt(shared_data, evade, tmp_path):
    pyubx2 = pytest.importorskip("pyubx2")
    src = shared_data / "ubx" / "gpsd" / "ublox-neo-m8n.log"
    r = evade("import", src, "-o", tmp_path / "u")
    assert r.code == 0, r.err
    g = _check_parquet(tmp_path / "u" / "gnss.parquet", "gnss", 24)
    with open(src, "rb") as f:
        oracle = [m for _, m in pyubx2.UBXReader(f, protfilter=pyubx2.UBX_PROTOCOL, quitonerror=0)
                  if m is not None and m.identity == "NAV-PVT"]
    assert len(oracle) == len(g) == 24
    np.testing.assert_allclose(g["lat"], [m.lat * DEG for m in oracle], atol=1e-9)
    np.testing.assert_allclose(g["lon"], [m.lon * DEG for m in oracle], atol=1e-9)
    np.testing.assert_allclose(g["height"], [m.height * 1e-3 for m in oracle], atol=1e-6)
    np.testing.assert_allclose(g["itow"], [m.iTOW * 1e-3 for m in oracle], atol=1e-9)
    # a bare capture has no logger clock: no time is invented
    assert g["t_valid"].isna().all() and g["t_avail"].isna().all()
    # the GPS week from the NAV-PVT UTC date (oracle: pyubx2's date fields; GPS - UTC = 18 s in 2017)
    import pandas as pd
    m = oracle[0]
    utc = pd.Timestamp(year=m.year, month=m.month, day=m.day, hour=m.hour, minute=m.min, second=m.second)
    assert g["week"].iloc[0] == int(((utc - pd.Timestamp("1980-01-06")).total_seconds() + 18) // 604800)


def test_bare_ubx_capture_timing_receiver(shared_data, evade, tmp_path):
    """POSLLH-based gnss and TIM-TP (whose 'utc' flag bit must not collide with the utc column)."""
    src = shared_data / "ubx" / "gpsd" / "u-blox-m8t-time.log"
    r = evade("--json", "import", src, "-o", tmp_path / "t")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["tables"]["gnss"] == 151 and doc["tables"]["ubx_TIM_TP"] == 152
    tp = pq.read_table(tmp_path / "t" / "ubx_TIM_TP.parquet").to_pandas()
    assert "utc_flag" in tp and set(tp["utc_flag"].unique()) <= {False, True}
    # only the message types the capture holds (it has no NAV-PVT)
    assert set(doc["tables"]) == {"gnss", "ubx_NAV_POSLLH", "ubx_NAV_STATUS", "ubx_NAV_TIMEUTC", "ubx_NAV_TIMEGPS",
                                  "ubx_TIM_TP"}


ISSUE_1256_DBC = """VERSION ""

BS_:

BU_: ECU

BO_ 100 Counter100: 4 ECU
 SG_ Count : 0|16@1+ (1,0) [0|65535] "" ECU
 SG_ High : 16|16@1+ (0.5,-10) [-10|32757] "" ECU

BO_ 17 Status17: 8 ECU
 SG_ A : 0|16@1+ (1,0) [0|65535] "" ECU
 SG_ B : 16|16@1- (0.01,0) [-327.68|327.67] "V" ECU
"""


def _cantools_oracle(src, dbc, name):
    """cantools on python-can's reader: (t, {signal: values}) of message ``name``."""
    msg = dbc.get_message_by_name(name)
    t, rows = [], []
    with pycan.LogReader(str(src)) as reader:
        for m in reader:
            if m.arbitration_id == msg.frame_id and not m.is_error_frame and not m.is_remote_frame:
                t.append(m.timestamp)
                rows.append(msg.decode(bytes(m.data), decode_choices=False, scaling=True))
    return np.array(t), {s.name: np.array([r[s.name] for r in rows], float) for s in msg.signals}


def test_bare_asc_log_with_a_dbc(shared_data, evade, tmp_path):
    src = shared_data / "can" / "python-can" / "issue_1256.asc"
    dbc = tmp_path / "issue_1256.dbc"
    dbc.write_text(ISSUE_1256_DBC, encoding="utf-8")
    out = tmp_path / "c"
    r = evade("import", src, "--dbc", f"rig={dbc}", "-o", out)
    assert r.code == 0, r.err
    assert {p.stem for p in out.glob("*.parquet")} == {"can_rig_Counter100", "can_rig_Status17"}
    db = cantools.database.load_string(ISSUE_1256_DBC)
    for name, n in (("Counter100", 795), ("Status17", 265)):
        df = pq.read_table(out / f"can_rig_{name}.parquet").to_pandas()
        t, sig = _cantools_oracle(src, db, name)
        assert len(df) == len(t) == n
        np.testing.assert_allclose(df["t"], t, atol=1e-9)
        for s, v in sig.items():
            np.testing.assert_allclose(df[s], v, atol=1e-9, err_msg=f"{name}.{s}")


def test_bare_candump_log_with_thinkcity_dbc(shared_data, evade, tmp_path):
    src = shared_data / "can" / "savvycan" / "candump.log"
    dbc = shared_data / "can" / "savvycan" / "ThinkCity.dbc"
    out = tmp_path / "sv"
    r = evade("--json", "import", src, "--dbc", f"bus={dbc}", "-o", out)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["tables"] and all(n.startswith("can_bus_") for n in doc["tables"])
    db = cantools.database.load_file(str(dbc), strict=False)
    # one decoded message checked against cantools on python-can's reader
    name = max(doc["tables"], key=doc["tables"].get)[len("can_bus_"):]
    df = pq.read_table(out / f"can_bus_{name}.parquet").to_pandas()
    t, sig = _cantools_oracle(src, db, name)
    assert len(df) == len(t) == doc["tables"][f"can_bus_{name}"] > 0
    for s, v in sig.items():
        np.testing.assert_allclose(df[s], v, atol=1e-9, err_msg=f"{name}.{s}")
    # messages shorter than their DBC length are reported, one line each, as warnings
    assert all(ln.startswith("[warning] formats.can:") for ln in r.err_lines)


def _dbc_for_ids(src) -> tuple[str, dict[str, tuple[int, bool]]]:
    """A DBC with one message per (id, IDE) of a log (python-can reads the ids): a byte signal at
    byte 0 and a 16-bit little-endian signed one at bytes 1-2 when the frames are long enough."""
    seen: dict[tuple[int, bool], int] = {}
    with pycan.LogReader(str(src)) as reader:
        for m in reader:
            if m.is_error_frame or m.is_remote_frame or len(m.data) == 0:
                continue
            key = (m.arbitration_id, m.is_extended_id)
            seen[key] = min(seen.get(key, 64), len(m.data))
    lines = ['VERSION ""', "", "BS_:", "", "BU_: ECU", ""]
    names = {}
    for (i, ext), n in sorted(seen.items()):
        name = f"M_{i:X}{'x' if ext else ''}"
        names[name] = (i, ext)
        length = min(n, 8)
        lines.append(f"BO_ {i | (0x80000000 if ext else 0)} {name}: {length} ECU")
        lines.append(' SG_ B0 : 0|8@1+ (1,0) [0|255] "" ECU')
        if length >= 3:
            lines.append(' SG_ W12 : 8|16@1- (0.5,-3) [-16387|16380.5] "" ECU')
        lines.append("")
    return "\n".join(lines) + "\n", names


@pytest.mark.shared_files("name", ["issue_1256.asc", "logfile.asc", "test_CanFdMessage.asc", "test_CanMessage.trc",
                                  "test_CanMessage_V2_1.trc", "issue_1905.blf",
                                  "test_CanMessage.asc.gz", "test_CanFdMessage64.asc"])
def test_bare_can_logs_of_every_reader(shared_data, evade, tmp_path, name):
    """Vector .asc/.blf, PCAN .trc, gzip: each message decodes as cantools decodes python-can's
    frames (extended ids, CAN FD, error and remote frames skipped)."""
    src = shared_data / "can" / "python-can" / name
    text, names = _dbc_for_ids(src)
    dbc = tmp_path / "ids.dbc"
    dbc.write_text(text, encoding="utf-8")
    out = tmp_path / "o"
    r = evade("--json", "import", src, "--dbc", f"log={dbc}", "-o", out)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert set(doc["tables"]) == {f"can_log_{n}" for n in names}
    db = cantools.database.load_string(text)
    for n in names:
        df = pq.read_table(out / f"can_log_{n}.parquet").to_pandas()
        t, sig = _cantools_oracle(src, db, n)
        assert len(df) == len(t) > 0, n
        np.testing.assert_allclose(df["t"], t, atol=1e-6)
        for s, v in sig.items():
            np.testing.assert_allclose(df[s], v, atol=1e-9, err_msg=f"{name}: {n}.{s}")


def _ubx_files():
    from pathlib import Path

    base = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ubx"
    return sorted(p for p in base.glob("*/*") if p.is_file() and p.name not in ("LICENSE", "COPYING"))


@pytest.mark.parametrize("src", _ubx_files(), ids=lambda p: p.name)
def test_every_shared_ubx_capture_imports_or_says_why(shared_data, evade, tmp_path, src):
    """Every real capture (damaged ones included): exit 0 with gnss rows equal to pyubx2's NAV-PVT
    count (when it has NAV-PVT), or one line saying what the file holds; never a crash."""
    pyubx2 = pytest.importorskip("pyubx2")
    r = evade("--json", "import", src, "-o", tmp_path / "o")
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    if r.code != 0:
        errors = [ln for ln in r.err_lines if ln.startswith("evade: error:")]
        assert r.code in (1, 2) and len(errors) == 1 and str(src) in errors[0], r.err
        return
    doc = json.loads(r.out)
    with open(src, "rb") as f:
        n_pvt = sum(1 for _, m in pyubx2.UBXReader(f, protfilter=pyubx2.UBX_PROTOCOL, quitonerror=0)
                    if m is not None and m.identity == "NAV-PVT")
    if n_pvt:
        assert doc["tables"]["gnss"] == doc["tables"]["ubx_NAV_PVT"] == n_pvt
    assert all(n > 0 for n in doc["tables"].values())
