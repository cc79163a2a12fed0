"""formats/external.py: an external navigation table (CSV, Parquet) read, checked and put on the
drive's logger clock; every bad table is one ConfigError naming the file, the column and the unit."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade.errors import ConfigError
from evade.formats.external import load_external, read_external_table
from evade.runlog import RunLog


@pytest.fixture(scope="module")
def oxts(sample_drive):
    return sample_drive.tables["reference"]


@pytest.fixture(scope="module")
def external_table(to_external):
    return to_external


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_table_read_in_si_radians(tmp_path, oxts, suffix, external_table):
    path = tmp_path / f"ins{suffix}"
    ext = external_table(oxts)
    ext.to_csv(path, index=False) if suffix == ".csv" else ext.to_parquet(path)
    df = read_external_table(path)
    assert df.attrs["source"] == path.name
    for c in ("lat", "lon", "roll", "pitch", "heading", "w_x", "w_y", "w_z", "height", "vel_n", "f_z"):
        np.testing.assert_allclose(df[c].to_numpy(), oxts[c].to_numpy(), rtol=1e-12, atol=1e-12, err_msg=c)


def test_gps_time_and_utc_map_onto_the_logger_clock(tmp_path, sample_drive, oxts, external_table):
    """The same rows timed in GPS seconds and in UTC land on the OxTS' own logger times (the clock
    fitted from the drive's tables), within a microsecond."""
    tables = sample_drive.tables
    for col, suffix in (("gps_time_s", ".parquet"), ("utc", ".parquet"), ("utc", ".csv")):   # CSV: ISO 8601 text
        ext = external_table(oxts, time=col)
        path = tmp_path / f"ins_{col}{suffix}"
        ext.to_parquet(path) if suffix == ".parquet" else ext.to_csv(path, index=False)
        df = load_external(path, tables, navigation=True, log=RunLog())
        assert np.max(np.abs(df["t"].to_numpy() - oxts["t"].to_numpy())) < 1e-6, (col, suffix)


def _broken(tmp_path, oxts, change) -> str:
    from evade.nav.external import INS_COLUMNS  # noqa: F401  (the canonical names the table maps onto)
    ext = _EXTERNAL[0](oxts)
    ext = change(ext)
    path = tmp_path / "bad.csv"
    ext.to_csv(path, index=False)
    with pytest.raises(ConfigError) as exc:
        load_external(path, {"imu": oxts[["t"]]}, navigation=True, log=RunLog())
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg
    return msg


_EXTERNAL: list = []


@pytest.fixture(autouse=True)
def _keep_external(to_external):
    _EXTERNAL[:] = [to_external]


def test_missing_column_names_file_column_and_unit(tmp_path, oxts):
    msg = _broken(tmp_path, oxts, lambda e: e.drop(columns=["w_z_deg_s"]))
    assert "missing column w_z" in msg and "rad/s" in msg and "deg/s" in msg


def test_column_without_unit_is_refused(tmp_path, oxts):
    msg = _broken(tmp_path, oxts, lambda e: e.rename(columns={"lat_deg": "lat"}))
    assert "missing column lat (column 'lat' does not say its unit)" in msg and "lat_deg [deg]" in msg


@pytest.mark.parametrize("column,new,expect", [
    ("lat_deg", "lat_rad", "lat_rad"),                 # degrees in a radian column
    ("w_z_deg_s", "w_z_rad_s", "look like deg/s"),
    ("heading_deg", "heading_rad", "look like degrees"),
])
def test_wrong_unit_is_refused(tmp_path, oxts, column, new, expect):
    msg = _broken(tmp_path, oxts, lambda e: e.assign(**({column: e[column] * 0 + 57.0} if column != "lat_deg" else {}))
                  .rename(columns={column: new}))
    assert expect in msg and new in msg


def test_specific_force_in_the_wrong_axes_is_refused(tmp_path, oxts):
    msg = _broken(tmp_path, oxts, lambda e: e.assign(f_z=-e["f_z"]))     # z up (FLU)
    assert "f_z" in msg and "-9.81" in msg and "forward-right-down" in msg


def test_times_outside_the_drive_are_refused(tmp_path, oxts, external_table):
    ext = external_table(oxts, time="gps_time_s").rename(columns={"gps_time_s": "t"})   # GPS seconds given as t
    path = tmp_path / "late.parquet"
    ext.to_parquet(path)
    with pytest.raises(ConfigError) as exc:
        load_external(path, {"imu": oxts[["t"]]}, navigation=True, log=RunLog())
    assert "lie outside the drive" in str(exc.value) and str(path) in str(exc.value)


def test_no_time_column_and_unknown_format(tmp_path, oxts, external_table):
    path = tmp_path / "x.csv"
    external_table(oxts).drop(columns=["gps_time_s"]).to_csv(path, index=False)
    with pytest.raises(ConfigError, match="missing time column; expected t"):
        read_external_table(path)
    other = tmp_path / "x.xlsx"
    other.write_bytes(b"")
    with pytest.raises(ConfigError, match="unknown table format"):
        read_external_table(other)


def test_gps_time_without_a_clock_in_the_drive(tmp_path, oxts, external_table):
    path = tmp_path / "g.parquet"
    external_table(oxts).to_parquet(path)
    with pytest.raises(ConfigError, match="carries no such time"):
        load_external(path, {"imu": pd.DataFrame({"t": oxts["t"]})}, navigation=True, log=RunLog())
