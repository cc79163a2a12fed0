"""evade pack on real u-blox captures of ../shared/data (gpsd's test logs of NEO-M8N, ZED-F9P and
LEA-M8F receivers, written by real receivers): the packed drive's gnss table on the GPS time
base against pyubx2, the independent oracle, reading the same capture. The sibling on input the
tests build is tests/formats/test_pack.py (a simulated drive's capture)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pyubx2 import UBXReader

from evade.formats.drive import open_drive
from evade.formats.pack import PackRequest, pack_drive

CAPTURES = ["ubx/gpsd/ublox-neo-m8n.log", "ubx/gpsd/ublox-zed-f9p-rtk.log", "ubx/gpsd/ublox-lea-m8f.log",
            "ubx/gpsd/ublox-neo-m8p.log"]
GPS_EPOCH_TO_UNIX_S = 315964800


def _pyubx2_nav_pvt(path: Path) -> list:
    with open(path, "rb") as f:
        return [m for _, m in UBXReader(f, protfilter=2, quitonerror=0) if m is not None and m.identity == "NAV-PVT"]


@pytest.mark.shared_files("name", CAPTURES)
def test_packed_real_capture_is_on_gps_time(tmp_path, shared_data, name):
    src = tmp_path / "capture.ubx"          # evade pack takes .ubx by its name: a copy in the test's folder
    src.write_bytes((shared_data / name).read_bytes())
    res = pack_drive(PackRequest(sources=(src,), output=tmp_path / "drive.mcap"))
    drive = open_drive(res.output)
    gnss = drive.tables["gnss"]
    pvt = _pyubx2_nav_pvt(src)
    assert len(gnss) == len(pvt) > 0
    np.testing.assert_allclose(np.degrees(gnss["lat"].to_numpy()), [m.lat for m in pvt], atol=1e-7)
    np.testing.assert_allclose(np.degrees(gnss["lon"].to_numpy()), [m.lon for m in pvt], atol=1e-7)
    np.testing.assert_allclose(gnss["itow"].to_numpy(), [m.iTOW / 1000.0 for m in pvt], atol=1e-9)
    assert drive.info["time_sync"]["mode"] == "gps time base"
    # t_valid is the epoch's GPS time on the drive's time base: iTOW + week * 604800 - log zero
    gps_s = gnss["week"].to_numpy(np.float64) * 604800.0 + gnss["itow"].to_numpy()
    np.testing.assert_allclose(gnss["t_valid"].to_numpy(), gps_s - res.gps_time_at_log_zero_s, atol=1e-6)
    # utc from the receiver's own date and time fields (valid ones) equals the time base's utc
    ok = [bool(m.validDate and m.validTime and m.fullyResolved) for m in pvt]
    if any(ok):
        want = np.array([np.datetime64(f"{m.year:04d}-{m.month:02d}-{m.day:02d}T{m.hour:02d}:{m.min:02d}:{m.second:02d}", "ns")
                         + np.timedelta64(int(m.nano), "ns") for m in pvt])[ok]
        got = gnss["utc"].dt.tz_convert(None).to_numpy().astype("datetime64[ns]")[ok]
        assert np.max(np.abs((got - want).astype(np.int64))) < 2_000_000   # within 2 ms (NAV-PVT's nano rounding)
