"""Bad input (section "Bad input" of "Decode real drives"): each case is ONE line on stderr that
names the file, channel, offset or key and what was expected, with exit code 1 (bad data) or 2
(bad configuration), never a traceback unless --debug; damaged but partly readable input is read
as far as it goes and reported, not refused."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from evade.errors import ConfigError, FormatError, ProfileError
from evade.formats.drive import open_drive


def assert_one_line_error(r, code: int, *needles: str) -> str:
    """The command failed with ``code`` and exactly one stderr line 'evade: error: ...' that contains
    every needle; nothing on stdout, no traceback, no 'internal error'."""
    assert r.code == code, (r.code, r.err)
    assert "Traceback" not in r.err and "internal error" not in r.err, r.err
    assert len(r.err_lines) == 1, r.err
    line = r.err_lines[0]
    assert line.startswith("evade: error: "), line
    for n in needles:
        assert n in line, (n, line)
    assert r.out == ""
    return line


# --------------------------------------------------------------------------------------------
# not an MCAP / truncated MCAP
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("content", [b"hello, not a drive\n", b"", b"\x89MCA"])
def test_not_an_mcap(evade, tmp_path, content):
    f = tmp_path / "drive.mcap"
    f.write_bytes(content)
    for cmd in (("info", f), ("import", f, "-o", tmp_path / "o")):
        line = assert_one_line_error(evade(*cmd), 1, str(f), "not an MCAP file", "offset 0", "magic")
    assert not (tmp_path / "o").exists()
    assert "expected magic" in line


def test_not_an_mcap_with_debug_raises(tmp_path):
    from evade.cli.main import main

    f = tmp_path / "x.mcap"
    f.write_text("plain text")
    with pytest.raises(FormatError, match="not an MCAP file"):
        main(["--debug", "info", str(f)])


def _cut(src, dst, fraction: float):
    data = src.read_bytes()
    dst.write_bytes(data[:int(len(data) * fraction)])
    return dst


@pytest.fixture(scope="module")
def chunked_drive(tmp_path_factory, builders):
    """The tiny drive in 8 kB chunks (a dozen chunks in log-time order)."""
    return builders.write_tiny_drive(tmp_path_factory.mktemp("chunked") / "chunked.mcap", chunk_size=8192)


def test_truncated_mcap_reads_what_is_readable(chunked_drive, evade, tmp_path):
    cut = _cut(chunked_drive.path, tmp_path / "cut.mcap", 0.6)
    r = evade("info", cut)
    assert r.code == 0, r.err
    warn = [ln for ln in r.err_lines if ln.startswith("[warning] formats.mcap:")]
    # + the UBX frame cut with it and the unknown CAN id of the drive
    assert len(warn) == 1 and len(r.err_lines) <= 3, r.err
    assert str(cut) in warn[0] and re.search(r"offset \d+", warn[0]) and "bytes missing" in warn[0]
    assert re.search(r"about [1-9]\d* messages lost", warn[0])
    d = open_drive(cut)
    full = open_drive(chunked_drive.path)
    assert set(d.tables) == set(full.tables)
    for name, df in d.tables.items():
        n = len(df)
        assert 0 < n < len(full.tables[name]), name
        # what was read is what was written: the leading rows are identical
        t = "t_log" if name == "pps" else ("t_avail" if name == "gnss" else "t")
        np.testing.assert_array_equal(df[t].to_numpy(), full.tables[name][t].to_numpy()[:n])
    assert d.info["container"]["truncated_bytes"] > 0 and d.info["container"]["lost_messages_estimate"] > 0
    # the import writes what was read, and warns
    r = evade("--json", "import", cut, "-o", tmp_path / "o")
    assert r.code == 0 and any("truncated" in ln for ln in r.err_lines)
    assert json.loads(r.out)["tables"]["imu"] == len(d.tables["imu"])


def _first_chunk_offset(data: bytes) -> int:
    """Offset of the first Chunk record (opcode 0x06) of an MCAP file."""
    import struct

    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            return pos
        pos += 9 + length
    raise AssertionError("no chunk")


def test_truncated_mcap_with_nothing_readable(tiny_drive, evade, tmp_path):
    # cut 100 bytes into the first chunk (after the attachments): no message is left
    data = tiny_drive.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:_first_chunk_offset(data) + 100])
    for cmd in (("info", cut), ("import", cut, "-o", tmp_path / "o")):
        line = assert_one_line_error(evade(*cmd), 1, str(cut), "truncated", "no message could be read")
        assert re.search(r"offset \d+", line) and re.search(r"ends at byte \d+", line)


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every Chunk record (opcode 0x06) before the summary."""
    import struct

    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x0F:                   # DataEnd
            break
        if op == 0x06:
            out.append((pos, length))
        pos += 9 + length
    return out


def test_damaged_chunk_is_skipped_and_reported(chunked_drive, evade, tmp_path):
    """One flipped byte in the middle of a chunk: that chunk is lost (its CRC fails), the rest is
    read, exit 0, and the loss is a warning naming the file, not only a counter in the JSON."""
    data = bytearray(chunked_drive.path.read_bytes())
    pos, length = _chunks(bytes(data))[3]
    data[pos + 9 + length // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = evade("info", bad)
    assert r.code == 0, r.err
    assert [ln for ln in r.err_lines if ln.startswith("[warning] formats.mcap:") and str(bad) in ln
            and "1 damaged chunks" in ln]
    d, full = open_drive(bad), open_drive(chunked_drive.path)
    assert d.info["container"]["bad_chunks"] == 1
    for name in ("imu", "vehicle", "reference"):
        assert 0.8 * len(full.tables[name]) < len(d.tables[name]) < len(full.tables[name])


def test_truncated_mcap_that_lost_its_dbcs(builders, evade, tmp_path):
    """A logger that attaches at the end and was cut: the DBCs are gone; the error says which
    channel needs one and how to give it, and with --dbc the readable part decodes."""
    d = builders.write_tiny_drive(tmp_path / "late.mcap", chunk_size=8192, attachments_last=True)
    cut = _cut(d.path, tmp_path / "cut.mcap", 0.5)
    assert_one_line_error(evade("info", cut), 2, str(cut), "/can/", "--dbc")
    dbcs = []
    for bus in ("vehicle", "imu", "testrig"):
        f = tmp_path / f"{bus}.dbc"
        f.write_text(builders.dbc_text(bus), encoding="utf-8")
        dbcs += ["--dbc", f"{bus}={f}"]
    r = evade("--json", "info", *dbcs, cut)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["tables"]["imu"]["rows"] > 0 and any("truncated" in w for w in doc["warnings"])


# --------------------------------------------------------------------------------------------
# channels and DBCs
# --------------------------------------------------------------------------------------------
def test_unknown_encoding_is_listed_and_skipped(builders, evade, tmp_path):
    d = builders.write_tiny_drive(tmp_path / "enc.mcap", extra_channels=(("/camera/front", "protobuf"),
                                                                         ("/diag", "json")), unknown_can_frames=False)
    r = evade("info", d.path)
    assert r.code == 0 and r.err_lines == [], r.err
    listed = {ln.split()[0]: ln for ln in r.out.splitlines() if ln.startswith("  /")}
    for topic in ("/camera/front", "/diag"):
        assert "skipped" in listed[topic] and "5 msgs" in listed[topic]
    assert "skipped" not in listed["/can/vehicle"]
    doc = json.loads(evade("--json", "info", d.path).out)
    assert {c["topic"]: c["supported"] for c in doc["channels"]}["/camera/front"] is False
    assert len(doc["tables"]) == 7
    r = evade("-v", "import", d.path, "-o", tmp_path / "o")
    assert r.code == 0
    assert any("/camera/front" in ln and "skipped" in ln for ln in r.err_lines)


def test_mapped_bus_without_dbc(builders, evade, tmp_path):
    d = builders.write_tiny_drive(tmp_path / "nodbc.mcap", dbc_attachments={
        "imu": builders.dbc_text("imu"), "testrig": builders.dbc_text("testrig")})
    for cmd in (("info", d.path), ("import", d.path, "-o", tmp_path / "o")):
        assert_one_line_error(evade(*cmd), 2, str(d.path), "/can/vehicle", "--dbc vehicle=")
    with pytest.raises(ConfigError):
        open_drive(d.path)
    dbc = tmp_path / "v.dbc"
    dbc.write_text(builders.dbc_text("vehicle"), encoding="utf-8")
    r = evade("info", "--dbc", f"vehicle={dbc}", d.path)
    assert r.code == 0, r.err


def test_unmapped_bus_without_dbc_is_a_warning(builders, evade, tmp_path):
    d = builders.write_tiny_drive(tmp_path / "extra.mcap", extra_channels=(("/can/chassis", "socketcan"),))
    r = evade("info", d.path)
    assert r.code == 0
    assert [ln for ln in r.err_lines if "/can/chassis" in ln and "no DBC" in ln]


@pytest.mark.parametrize("profile, key, hint", [
    ('[signals.wheel_speed_fl]\nsignal = "Radgeschw__VL_4"\n', "signals.wheel_speed_fl", "Radgeschw__VL_4_1"),
    ('[signals.brake_pressure]\nmessage = "Bremse5"\n', "signals.brake_pressure", "Bremse_5"),
    ('[signals.steer_angle]\nsign_signal = "LH3_BLW_Sign"\n', "signals.steer_angle", "LH3_BLWSign"),
])
def test_profile_signal_missing_from_its_dbc(builders, evade, tmp_path, profile, key, hint):
    # in the drive's profile attachment ...
    d = builders.write_tiny_drive(tmp_path / "sig.mcap", profile_text=profile)
    line = assert_one_line_error(evade("info", d.path), 2, key, f"did you mean '{hint}'")
    assert "bus 'vehicle'" in line
    # ... and in an override profile given on the command line
    f = tmp_path / "override.toml"
    f.write_text(profile, encoding="utf-8")
    plain = builders.write_tiny_drive(tmp_path / "plain.mcap")
    assert_one_line_error(evade("import", "--profile", f, plain.path, "-o", tmp_path / "o"), 2, key, hint)
    with pytest.raises(ProfileError, match=re.escape(key)):
        open_drive(plain.path, profiles=[str(f)])


def test_profile_signal_override_by_set(tiny_drive, evade):
    assert_one_line_error(evade("info", "--set", "signals.imu_w_z.message=IMU_Rat", tiny_drive.path), 2,
                          "signals.imu_w_z", "IMU_Rate")


def test_profile_key_misspelled(builders, evade, tmp_path, tiny_drive):
    bad = "[time]\ngnss_delay_fallbak_s = 0.2\n"
    d = builders.write_tiny_drive(tmp_path / "key.mcap", profile_text=bad)
    assert_one_line_error(evade("info", d.path), 2, str(d.path), "profile.toml", "time.gnss_delay_fallbak_s",
                          "did you mean 'time.gnss_delay_fallback_s'")
    f = tmp_path / "mine.toml"
    f.write_text(bad, encoding="utf-8")
    assert_one_line_error(evade("info", "--profile", f, tiny_drive.path), 2, str(f), "gnss_delay_fallbak_s",
                          "did you mean 'time.gnss_delay_fallback_s'")
    assert_one_line_error(evade("info", "--set", "tim.gnss_delay_fallback_s=0.1", tiny_drive.path), 2,
                          "tim", "did you mean 'time'")
    assert_one_line_error(evade("info", "--set", "signals.wheel_speed_fl.sigal=X", tiny_drive.path), 2,
                          "signals.wheel_speed_fl.sigal", "did you mean 'signal'")
    # a profile that is not TOML at all: the line and column
    f.write_text("[time\n", encoding="utf-8")
    assert_one_line_error(evade("info", "--profile", f, tiny_drive.path), 2, str(f), "not valid TOML", "line 1")


def test_profile_file_missing(tiny_drive, evade, tmp_path):
    f = tmp_path / "nope.toml"
    assert_one_line_error(evade("info", "--profile", f, tiny_drive.path), 2, str(f), "cannot read profile")


def test_dbc_option_pointing_to_a_missing_file(tiny_drive, evade, tmp_path, shared_data):
    f = tmp_path / "nope.dbc"
    assert_one_line_error(evade("info", "--dbc", f"vehicle={f}", tiny_drive.path), 2,
                          f"--dbc vehicle={f}", "no such file")
    assert_one_line_error(evade("import", "--dbc", f"vehicle={f}", tiny_drive.path, "-o", tmp_path / "o"), 2,
                          f"--dbc vehicle={f}", "no such file")
    # a bare CAN log
    log = shared_data / "can" / "python-can" / "issue_1256.asc"
    assert_one_line_error(evade("import", log, "--dbc", f"rig={f}", "-o", tmp_path / "o"), 2, str(f), "no such file")
    assert_one_line_error(evade("import", log, "-o", tmp_path / "o"), 2, str(log), "--dbc BUS=FILE")
    # a directory is not a DBC file either
    assert_one_line_error(evade("info", "--dbc", f"vehicle={tmp_path}", tiny_drive.path), 2, str(tmp_path))


@pytest.mark.parametrize("content", [
    b"garbage that is no DBC\n",
    bytes(np.random.default_rng(5).integers(0, 256, 300, dtype=np.uint8)),
    b'VERSION ""\n\nBS_:\n\nBU_: X\n',                                 # parses, but defines no message
])
def test_unreadable_dbc(tiny_drive, evade, tmp_path, shared_data, content):
    f = tmp_path / "bad.dbc"
    f.write_bytes(content)
    line = assert_one_line_error(evade("info", "--dbc", f"vehicle={f}", tiny_drive.path), 1, str(f), "DBC")
    assert "\r" not in line
    log = shared_data / "can" / "python-can" / "issue_1256.asc"
    assert_one_line_error(evade("import", log, "--dbc", f"rig={f}", "-o", tmp_path / "o"), 1, str(f), "DBC")


def test_unreadable_dbc_attachment(builders, evade, tmp_path):
    d = builders.write_tiny_drive(tmp_path / "baddbc.mcap", dbc_attachments={
        "vehicle": "BO_ garbage here\n", "imu": builders.dbc_text("imu"), "testrig": builders.dbc_text("testrig")})
    assert_one_line_error(evade("info", d.path), 1, f"{d.path}:vehicle.dbc", "not a valid DBC")


def test_bare_file_of_unknown_format(evade, tmp_path, shared_data):
    src = shared_data / "ubx" / "pyubx2" / "pygpsdata-NMEA.log"       # NMEA only: no UBX frame
    assert_one_line_error(evade("import", src, "-o", tmp_path / "o"), 2, str(src), "--format")


# --------------------------------------------------------------------------------------------
# bare logs that hold nothing to decode
# --------------------------------------------------------------------------------------------
def test_bare_ubx_without_frames(evade, tmp_path, shared_data):
    empty = tmp_path / "empty.ubx"
    empty.write_bytes(b"")
    assert_one_line_error(evade("import", empty, "-o", tmp_path / "o"), 1, str(empty), "no UBX frame in 0 bytes")
    assert not (tmp_path / "o").exists()
    # configuration traffic only (CFG-VALGET/ACK): frames, but none of the decoded types
    cfg = shared_data / "ubx" / "pyubx2" / "2023-4-17_82912_serial-COM3.ubx"
    assert_one_line_error(evade("import", cfg, "-o", tmp_path / "o"), 1, str(cfg), "CFG-VALGET x70", "NAV-PVT")


def test_bare_can_log_without_frames_or_matching_ids(evade, tmp_path, shared_data, builders):
    junk = tmp_path / "junk.asc"
    junk.write_text("this is\nnot a trace\n")
    dbc = tmp_path / "v.dbc"
    dbc.write_text(builders.dbc_text("vehicle"), encoding="utf-8")
    assert_one_line_error(evade("import", junk, "--dbc", f"v={dbc}", "-o", tmp_path / "o"), 1, str(junk),
                          "no CAN frame")
    log = shared_data / "can" / "python-can" / "issue_1256.asc"
    assert_one_line_error(evade("import", log, "--dbc", f"v={dbc}", "-o", tmp_path / "o"), 1, str(log),
                          "none of the 1457 frames", "0x64", str(dbc))


def test_dbc_in_cp1252(evade, tmp_path, shared_data):
    """Vector tools write DBCs in Windows-1252 (umlauts in comments): they load."""
    dbc = tmp_path / "cp.dbc"
    dbc.write_bytes(b'VERSION ""\n\nBS_:\n\nBU_: ECU\n\nBO_ 100 Counter100: 4 ECU\n'
                    b' SG_ Count : 0|16@1+ (1,0) [0|65535] "" ECU\n\n'
                    b'CM_ SG_ 100 Count "Z\xe4hler f\xfcr Pr\xfcfstand";\n')
    log = shared_data / "can" / "python-can" / "issue_1256.asc"
    r = evade("--json", "import", log, "--dbc", f"rig={dbc}", "-o", tmp_path / "o")
    assert r.code == 0, r.err
    assert json.loads(r.out)["tables"] == {"can_rig_Counter100": 795}


# --------------------------------------------------------------------------------------------
# bugs in components owned by others (strict xfail: they fail today; fix, then drop the mark)
# --------------------------------------------------------------------------------------------
def test_candump_log_with_a_cut_last_line_reads_the_rest(shared_data, tmp_path):
    from evade.formats.can import read_can_log

    src = shared_data / "can" / "savvycan" / "candump.log"
    lines = src.read_bytes().splitlines(keepends=True)
    cut = tmp_path / "cut.log"
    cut.write_bytes(b"".join(lines[:100]) + lines[100][:5])
    frames = read_can_log(cut)
    assert len(frames) == 100 and sum(frames.problems.values()) >= 1


def test_parquet_keeps_a_boolean_utc_field(tmp_path):
    import pandas as pd

    from evade.formats.parquet import read_table, write_table

    df = pd.DataFrame({"towMS": [1.0, 2.0], "utc": [True, False]})
    write_table(df, tmp_path / "tp.parquet", table="ubx")
    assert read_table(tmp_path / "tp.parquet")["utc"].tolist() == [True, False]


def test_profile_bus_misspelled(builders, evade, tmp_path):
    """A [signals] bus the drive does not have: a warning with the close match (a typo), the
    tables of the other buses decode; a bus that is simply absent (no test rig) is only info."""
    d = builders.write_tiny_drive(tmp_path / "bus.mcap", unknown_can_frames=False, profile_text=(
        '[signals.imu_f_x]\nbus = "imu_"\n'))
    r = evade("info", d.path)
    assert r.code == 0, r.err
    assert r.err_lines == ["[warning] formats.drive: signals.imu_f_x: bus 'imu_' is not in the drive (CAN channels: "
                           "/can/imu, /can/testrig, /can/vehicle); did you mean bus = 'imu'?"]
    doc = json.loads(evade("--json", "info", d.path).out)
    assert "f_x" not in [c for c in open_drive(d.path).tables["imu"].columns]
    assert doc["tables"]["vehicle"]["rows"] == 300
    # no test rig on this drive: commands and correvit are absent, and that is no warning
    d = builders.write_tiny_drive(tmp_path / "norig.mcap", unknown_can_frames=False, can_buses=("vehicle", "imu"),
                                  dbc_attachments={b: builders.dbc_text(b) for b in ("vehicle", "imu")})
    r = evade("-v", "info", d.path)
    assert r.code == 0 and not [ln for ln in r.err_lines if ln.startswith("[warning]")], r.err
    assert [ln for ln in r.err_lines if "bus 'testrig' is not in the drive" in ln]


def test_truncated_in_the_index_loses_no_message(tiny_drive, evade, tmp_path):
    """Cut after the data (in the message indexes / summary): every message is read, and the
    warning says that nothing was lost."""
    data = tiny_drive.path.read_bytes()
    pos, length = _chunks(data)[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:pos + 9 + length + 40])
    r = evade("--json", "info", cut)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert any("no message lost" in w for w in doc["warnings"])
    full = json.loads(evade("--json", "info", tiny_drive.path).out)
    assert doc["tables"] == full["tables"]


def test_profile_unit_contradicting_the_dbc(builders, evade, tmp_path):
    """signals.<name>.unit is the DBC signal's unit: one that contradicts the DBC is a warning
    naming both (the drive still decodes, as the profile says)."""
    d = builders.write_tiny_drive(tmp_path / "unit.mcap", unknown_can_frames=False,
                                  profile_text='[signals.imu_w_z]\nunit = "rad/s"\n')
    r = evade("info", d.path)
    assert r.code == 0, r.err
    assert r.err_lines == ["[warning] formats.drive: signals.imu_w_z.unit = 'rad/s' but the DBC of bus 'imu' gives "
                           "'deg/s' for IMU_Rate.RateZ; converted as 'rad/s' (fix the one that is wrong)"]
    w_z = open_drive(d.path).tables["imu"]["w_z"].to_numpy()
    np.testing.assert_allclose(w_z * math.pi / 180.0, d.tables["imu"]["w_z"], atol=0.005 * math.pi / 180 + 1e-9)


@pytest.mark.shared_files("name", ["cdr_test_0.mcap", "talker.mcap", "wbag_0.mcap"])
def test_foreign_rosbag2_recordings(shared_data, evade, tmp_path, name):
    """Real ROS 2 recordings with only foreign channels: info lists each as skipped (exit 0), import
    says in one line that nothing decodes."""
    src = shared_data / "mcap" / "rosbag2" / name
    r = evade("--json", "info", src)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["channels"] and not any(c["supported"] for c in doc["channels"]) and doc["tables"] == {}
    assert doc["container"]["foreign_messages_skipped"] > 0
    assert_one_line_error(evade("import", src, "-o", tmp_path / "o"), 2, str(src), "nothing decodable")


def test_mapped_message_never_sent(builders, evade, tmp_path, tiny_drive):
    """A signal mapped to a DBC message the drive never carries: a warning naming the signal, the
    message and the channel; the column is absent, the rest of the table decodes."""
    dbc = tmp_path / "vehicle_plus.dbc"
    dbc.write_text(builders.dbc_text("vehicle") + '\nBO_ 1440 Bremse_2: 8 Bremse\n'
                   ' SG_ BR2_Druck : 16|12@1+ (0.1,0) [0|409.5] "bar" Logger\n', encoding="utf-8")
    prof = tmp_path / "p.toml"
    prof.write_text('[signals.brake_pressure]\nmessage = "Bremse_2"\nsignal = "BR2_Druck"\n', encoding="utf-8")
    r = evade("--json", "info", "--dbc", f"vehicle={dbc}", "--profile", prof, tiny_drive.path)
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert [w for w in doc["warnings"] if "signals.brake_pressure" in w and "Bremse_2" in w and "/can/vehicle" in w]
    d = open_drive(tiny_drive.path, dbc_overrides={"vehicle": str(dbc)}, profiles=[str(prof)])
    assert "brake_pressure" not in d.tables["vehicle"] and len(d.tables["vehicle"]) == 300
