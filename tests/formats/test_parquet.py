"""Parquet tables: units in the Arrow field metadata, utc as timestamp[ns, UTC], atomic writes."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evade.errors import FormatError
from evade.formats import parquet as fp
from evade.schema import TABLES


def gnss_frame(n: int = 20) -> pd.DataFrame:
    rng = np.random.default_rng(2)
    return pd.DataFrame({
        "t_valid": np.arange(n) * 0.1, "t_avail": np.arange(n) * 0.1 + 0.05,
        "lat": rng.uniform(0.8, 0.9, n), "lon": rng.uniform(0.1, 0.2, n), "height": rng.normal(200, 1, n),
        "fix_type": rng.integers(0, 4, n).astype(np.int8), "valid": rng.integers(0, 2, n).astype(bool),
        "utc": 1_400_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000,
        "note": ["x"] * n,
    })


def test_round_trip_values_units_and_utc_type(tmp_path):
    df = gnss_frame()
    f = fp.write_table(df, tmp_path / "gnss.parquet", table="gnss", extra_meta={"source": "drive.mcap", "seed": 3})
    schema = pq.read_schema(f)  # independent reader: pyarrow itself
    assert schema.field("utc").type == pa.timestamp("ns", tz="UTC")
    for col in ("lat", "height", "t_valid", "valid"):
        meta = schema.field(col).metadata
        want = TABLES["gnss"][col]
        assert meta[b"unit"].decode() == want.unit and meta[b"frame"].decode() == want.frame
        assert meta[b"description"].decode() == want.description
    assert schema.field("note").metadata is None  # outside the contract: no invented unit
    assert schema.metadata[b"evade.table"] == b"gnss" and schema.metadata[b"seed"] == b"3"
    back = fp.read_table(f)
    assert back["utc"].dt.tz is not None
    assert (back["utc"].astype("int64").to_numpy() == df["utc"].to_numpy()).all()
    pd.testing.assert_frame_equal(back.drop(columns=["utc", "note"]), df.drop(columns=["utc", "note"]))
    assert list(back["note"]) == list(df["note"])
    assert fp.read_column_meta(f)["lat"]["unit"] == "rad"
    assert fp.read_table_meta(f)["source"] == "drive.mcap"


def test_utc_from_datetimes_naive_and_aware(tmp_path):
    ts = pd.date_range("2014-05-06 10:00", periods=3, freq="100ms")
    for utc in (ts, ts.tz_localize("Europe/Berlin")):
        f = fp.write_table(pd.DataFrame({"t": [0.0, 0.1, 0.2], "utc": utc}), tmp_path / "imu.parquet", table="imu")
        back = fp.read_table(f)["utc"]
        assert str(back.dt.tz) == "UTC"
        np.testing.assert_array_equal(back.dt.tz_convert(None).to_numpy(),
                                      pd.DatetimeIndex(utc).tz_localize(None).to_numpy()
                                      if utc.tz is None else utc.tz_convert("UTC").tz_localize(None).to_numpy())


def test_columns_meta_for_tables_outside_the_schema(tmp_path):
    f = fp.write_table(pd.DataFrame({"t": [0.0], "sigma_lat": [1e-7]}), tmp_path / "nav.parquet", table="nav",
                       columns_meta={"sigma_lat": {"unit": "rad", "frame": "WGS84", "description": "1-sigma latitude"}})
    assert fp.read_column_meta(f)["sigma_lat"] == {"unit": "rad", "frame": "WGS84", "description": "1-sigma latitude"}


def test_write_is_atomic(tmp_path):
    target = tmp_path / "gnss.parquet"
    fp.write_table(gnss_frame(5), target, table="gnss")
    before = target.read_bytes()
    bad = pd.DataFrame({"t": [0.0, 1.0], "obj": [object(), object()]})  # not convertible to Arrow
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError, TypeError)):
        fp.write_table(bad, target, table="gnss")
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gnss.parquet"]


def test_table_writer_streams_row_groups(tmp_path):
    target = tmp_path / "imu.parquet"
    with fp.TableWriter(target, "imu") as w:
        for k in range(4):
            w.write(pd.DataFrame({"t": k * 10 + np.arange(10.0), "f_x": np.full(10, float(k))}))
            assert not target.exists()
    pf = pq.ParquetFile(target)
    assert pf.num_row_groups == 4 and pf.metadata.num_rows == 40
    assert pf.schema_arrow.field("f_x").metadata[b"unit"] == b"m/s^2"
    np.testing.assert_array_equal(fp.read_table(target)["t"], np.arange(40.0))
    with pytest.raises(ValueError, match="differ"):
        with fp.TableWriter(tmp_path / "x.parquet", "imu") as w:
            w.write(pd.DataFrame({"t": [0.0]}))
            w.write(pd.DataFrame({"f_y": [0.0]}))
    assert not (tmp_path / "x.parquet").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["imu.parquet"]


def test_reading_something_else_names_the_file(tmp_path):
    bad = tmp_path / "nav.parquet"
    bad.write_bytes(b"not parquet at all")
    with pytest.raises(FormatError, match="nav.parquet"):
        fp.read_table(bad)
    with pytest.raises(FormatError, match="missing.parquet"):
        fp.read_table(tmp_path / "missing.parquet")


def test_floats_are_written_without_dictionary_other_columns_with(tmp_path):
    """write_table leaves Parquet's dictionary encoding to the non-float columns (issue 19: it
    doubled the writing time of float tables), and the table reads back unchanged."""
    df = pd.DataFrame({"t": np.linspace(0.0, 1.0, 500), "x_m": np.random.default_rng(1).normal(size=500),
                       "mode": ["init", "ins"] * 250, "gnss_update": [True, False] * 250})
    path = fp.write_table(df, tmp_path / "nav.parquet", table="nav")
    meta = pq.ParquetFile(path).metadata.row_group(0)
    encodings = {meta.column(i).path_in_schema: set(meta.column(i).encodings) for i in range(meta.num_columns)}
    assert not {"PLAIN_DICTIONARY", "RLE_DICTIONARY"} & encodings["x_m"]
    assert {"PLAIN_DICTIONARY", "RLE_DICTIONARY"} & encodings["mode"]
    pd.testing.assert_frame_equal(fp.read_table(path), df, check_dtype=False)


def _encodings(source) -> dict[str, set[str]]:
    meta = pq.ParquetFile(source).metadata
    out: dict[str, set[str]] = {}
    for g in range(meta.num_row_groups):
        for i in range(meta.num_columns):
            c = meta.row_group(g).column(i)
            out.setdefault(c.path_in_schema, set()).update(c.encodings)
    return out


DICTIONARY = {"PLAIN_DICTIONARY", "RLE_DICTIONARY"}


def test_attachments_encode_floats_without_dictionary_streamed_tables_with(tmp_path):
    """table_bytes (a drive's truth.parquet attachment) leaves the dictionary to the non-float
    columns: a one-hour truth attachment read 2-3x slower with dictionaries on its floats. The
    TableWriter of evade import keeps them on every column: its tables are quantised CAN signals
    that repeat (issue 19)."""
    rng = np.random.default_rng(2)
    df = pd.DataFrame({"t": np.linspace(0.0, 1.0, 500), "x_m": rng.normal(size=500),
                       "mode": ["init", "ins"] * 250, "maneuver_active": [True, False] * 250})
    attached = _encodings(pa.BufferReader(fp.table_bytes(pa.Table.from_pandas(df, preserve_index=False))))
    assert not DICTIONARY & attached["t"] and not DICTIONARY & attached["x_m"]
    assert DICTIONARY & attached["mode"]                # (Parquet never makes one for booleans)
    assert pq.read_table(pa.BufferReader(fp.table_bytes(pa.Table.from_pandas(df, preserve_index=False)))).to_pandas().equals(df)
    quantised = pd.DataFrame({"t": np.linspace(0.0, 1.0, 500), "a_y": np.round(rng.normal(size=500), 2)})
    with fp.TableWriter(tmp_path / "imu.parquet", table="imu") as w:
        w.write(quantised.iloc[:200])
        w.write(quantised.iloc[200:])
    assert DICTIONARY & _encodings(tmp_path / "imu.parquet")["a_y"]
    pd.testing.assert_frame_equal(fp.read_table(tmp_path / "imu.parquet"), quantised, check_dtype=False)
