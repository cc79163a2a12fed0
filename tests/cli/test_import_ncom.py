"""`evade import` of a bare OxTS NCOM file: the packets of a drive's /oxts/ncom channel written to a
file give the same reference table as the drive (t NaN: no logger clock), with utc from the GPS
time; found by its sync byte and checksums without the .ncom suffix; damage skipped and counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.formats import ncom
from evade.formats.mcap import DriveReader
from evade.formats.parquet import read_table

ROOT = Path(__file__).resolve().parents[2]
DRIVE = ROOT / "sample_logs" / "dlc_manual_1g.mcap"


@pytest.fixture(scope="module")
def ncom_bytes() -> bytes:
    reader = DriveReader(DRIVE)
    return b"".join(m[-1] if isinstance(m, tuple) else m.data
                    for m in reader.iter_messages(topics=["/oxts/ncom"]))


@pytest.fixture(scope="module")
def drive_reference(tmp_path_factory) -> pd.DataFrame:
    from evade.cli.main import main

    out = tmp_path_factory.mktemp("drive")
    assert main(["import", str(DRIVE), "-o", str(out)]) == 0
    return read_table(out / "reference.parquet")


def test_bare_ncom_gives_the_drives_reference_table(ncom_bytes, drive_reference, tmp_path, evade):
    src = tmp_path / "rt3003.ncom"
    src.write_bytes(ncom_bytes)
    r = evade("--json", "import", src, "-o", tmp_path / "out")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["tables"] == {"reference": len(drive_reference)}
    got = read_table(tmp_path / "out" / "reference.parquet")
    assert got["t"].isna().all()
    for col in drive_reference.columns.drop(["t", "utc"], errors="ignore"):
        np.testing.assert_array_equal(got[col].to_numpy(), drive_reference[col].to_numpy(), err_msg=col)
    # utc from the packets' GPS time and the leap seconds agrees with the drive's, which comes
    # from the logger clock mapped through the time pulse (to its residual, well under 1 ms)
    d_ns = (got["utc"] - drive_reference["utc"]).dt.total_seconds().abs()
    assert d_ns.max() < 1e-3


def test_ncom_is_recognised_without_its_suffix(ncom_bytes, tmp_path, evade):
    src = tmp_path / "capture.bin"
    src.write_bytes(ncom_bytes[5:])          # starting inside a packet, as a cut capture does
    r = evade("--json", "import", src, "-o", tmp_path / "out")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["ncom"]["problems"]["garbage_bytes"] == 67
    assert any("67 bytes outside packets skipped" in w for w in doc["warnings"])


def test_damaged_packets_are_skipped_and_counted(ncom_bytes, tmp_path, evade):
    n = len(ncom_bytes) // ncom.PACKET_LENGTH
    damaged = bytearray(ncom_bytes)
    damaged[100 * 72 + 10] ^= 0xFF                                  # batch A of packet 100
    damaged = bytes(damaged[:200 * 72]) + b"\x00garbage" + bytes(damaged[200 * 72:-30])
    src = tmp_path / "damaged.ncom"
    src.write_bytes(damaged)
    r = evade("--json", "import", src, "-o", tmp_path / "out")
    assert r.code == 0, r.err
    problems = json.loads(r.out)["ncom"]["problems"]
    assert problems["garbage_bytes"] >= 8 and problems["truncated_bytes"] == 72 - 30
    got = read_table(tmp_path / "out" / "reference.parquet")
    # the flipped packet and the cut last one are lost (status-only packets give no row either)
    whole = ncom.decode_ncom([(0.0, ncom_bytes)]).table
    assert len(whole) - 2 <= len(got) < len(whole) <= n


def test_random_bytes_and_ubx_are_not_taken_for_ncom():
    rng = np.random.default_rng(0)
    assert not any(ncom.looks_like_ncom(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()) for _ in range(300))
    ubx_head = (ROOT / "sample_logs" / "dlc_manual_1g.mcap").read_bytes()[:4096]
    assert not ncom.looks_like_ncom(ubx_head)


@pytest.mark.parametrize("args, needle", [
    (("--dbc", "vehicle=x.dbc"), "--dbc applies to CAN logs and MCAP drives; this is NCOM input"),
    (("--set", "nav.smoother=rts"), "apply to MCAP drives"),
])
def test_options_that_do_not_apply_are_usage_errors(ncom_bytes, tmp_path, evade, args, needle):
    src = tmp_path / "rt3003.ncom"
    src.write_bytes(ncom_bytes)
    r = evade("import", src, "-o", tmp_path / "out", *args)
    assert r.code == 2 and needle in r.err
    assert not (tmp_path / "out").exists()


def test_a_file_without_packets_says_so(tmp_path, evade):
    src = tmp_path / "empty.ncom"
    src.write_bytes(bytes(500))
    r = evade("import", src, "-o", tmp_path / "out")
    assert r.code != 0 and "no NCOM packet in 500 bytes" in r.err


def test_leap_seconds_at_gps_time_match_the_simulators_table():
    """evade.timesync derives the leap seconds from their UTC dates; the simulator keeps its own
    table of GPS instants: the two agree on every step and between them. They differ only inside
    the inserted second itself (23:59:60 UTC), where GPS - UTC is n - 1 going on n: the simulator
    counts the new second from its start, evade from its end."""
    from evade.sim.sensors.gps_time import GPS_UTC_LEAPS
    from evade.timesync import leap_seconds_at_gps

    for start, n in GPS_UTC_LEAPS[1:]:
        assert leap_seconds_at_gps(start - 1e-3) == n - 1 and leap_seconds_at_gps(start + 1.001) == n
    assert leap_seconds_at_gps(0.0) == 0 and leap_seconds_at_gps(1.5e9) == 18
