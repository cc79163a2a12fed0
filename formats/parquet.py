"""Parquet tables with their units: what evade writes into run directories and decoded drives.

Every column of a canonical table (evade.schema) carries its unit, frame and description in the
Arrow field metadata (keys ``unit``, ``frame``, ``description``), so PlotJuggler, pandas, polars
and duckdb users see them; ``utc`` is stored as ``timestamp[ns, tz=UTC]``. The table name goes
into the schema metadata (``evade.table``) together with ``extra_meta``. Files are written
atomically: a temporary file in the same folder, renamed when complete.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any, Mapping

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from evade.errors import FormatError
from evade.schema import Col, column_meta

UTC_TYPE = pa.timestamp("ns", tz="UTC")
TABLE_KEY = b"evade.table"


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def _utc_array(s: pd.Series) -> pa.Array:
    """The utc column as timestamp[ns, UTC]: int64 ns since the epoch, naive datetimes (taken as
    UTC) or tz-aware datetimes (converted)."""
    if pd.api.types.is_integer_dtype(s.dtype) or pd.api.types.is_float_dtype(s.dtype):
        ts = pd.to_datetime(s, unit="ns", utc=True)
    else:
        ts = pd.to_datetime(s, utc=True)
    return pa.array(ts, type=UTC_TYPE)


def _field_meta(table: str, column: str, columns_meta: Mapping[str, Any] | None) -> dict[bytes, bytes] | None:
    meta = None
    if columns_meta and column in columns_meta:
        meta = columns_meta[column]
    if meta is None:
        meta = column_meta(table, column)
    if meta is None:
        return None
    if isinstance(meta, Col):
        meta = meta._asdict()
    return {k.encode(): str(v).encode() for k, v in dict(meta).items() if v is not None}


def to_arrow(df: pd.DataFrame, table: str, extra_meta: Mapping[str, Any] | None = None,
             columns_meta: Mapping[str, Any] | None = None) -> pa.Table:
    """DataFrame -> Arrow table with the unit/frame/description field metadata of `table`."""
    df = df.reset_index(drop=True)
    arrays, fields = [], []
    for col in df.columns:
        name = str(col)
        if name == "utc" and not pd.api.types.is_bool_dtype(df[col].dtype):
            arr = _utc_array(df[col])
        else:
            arr = pa.Array.from_pandas(df[col])
        arrays.append(arr)
        fields.append(pa.field(name, arr.type, metadata=_field_meta(table, name, columns_meta)))
    meta = {TABLE_KEY: table.encode()}
    for k, v in (extra_meta or {}).items():
        meta[str(k).encode()] = (v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)).encode()
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=meta))


def dictionary_columns(t: pa.Table | pa.Schema) -> list[str]:
    """The columns worth Parquet's dictionary encoding: all but the floating-point ones. A float
    column of estimates or of a simulated plant has few repeated values, so the writer's attempt
    at a dictionary (its default for every column) is wasted: on a one-hour run's nav table (360 k
    rows, 58 columns) it doubled the writing time and made the file 10 % larger; a one-hour truth
    attachment read 2-3x slower for it and was 10 % larger (issue 19). Not for decoded CAN
    signals, quantised floats that repeat (TableWriter)."""
    schema = t if isinstance(t, pa.Schema) else t.schema
    return [f.name for f in schema if not pa.types.is_floating(f.type)]


def table_bytes(t: pa.Table) -> bytes:
    """``t`` as the bytes of a Parquet file (an attachment such as a drive's truth.parquet):
    zstd, dictionaries for the columns of :func:`dictionary_columns` only."""
    buf = io.BytesIO()
    pq.write_table(t, buf, compression="zstd", use_dictionary=dictionary_columns(t))
    return buf.getvalue()


def write_table(df: pd.DataFrame, path: str | os.PathLike, table: str = "gnss",
                extra_meta: Mapping[str, Any] | None = None,
                columns_meta: Mapping[str, Any] | None = None) -> Path:
    """Write one table atomically. `columns_meta` may give unit/frame/description for columns
    outside evade.schema (dict of column -> Col or mapping)."""
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        t = to_arrow(df, table, extra_meta, columns_meta)
        pq.write_table(t, tmp, compression="zstd", use_dictionary=dictionary_columns(t))
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class TableWriter:
    """Streams row groups into one Parquet file; the file appears (renamed) on close()."""

    def __init__(self, path: str | os.PathLike, table: str, extra_meta: Mapping[str, Any] | None = None,
                 columns_meta: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.table = table
        self._tmp = _tmp_path(self.path)
        self._extra = extra_meta
        self._columns_meta = columns_meta
        self._writer: pq.ParquetWriter | None = None
        self._schema: pa.Schema | None = None
        self._closed = False
        self.rows = 0

    def write(self, df: pd.DataFrame) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer already closed")
        t = to_arrow(df, self.table, self._extra, self._columns_meta)
        if self._writer is None:
            self._schema = t.schema
            # dictionaries on every column: evade import's tables are decoded CAN signals, quantised
            # floats that repeat (without them the one-hour drive's imu.parquet was 34 % larger)
            self._writer = pq.ParquetWriter(self._tmp, self._schema, compression="zstd")
        elif t.schema.names != self._schema.names:
            raise ValueError(f"{self.path}: row group columns {t.schema.names} differ from the first "
                             f"row group's {self._schema.names}")
        else:
            t = t.cast(self._schema)
        self._writer.write_table(t)
        self.rows += t.num_rows

    def close(self) -> Path:
        if self._closed:
            return self.path
        if self._writer is None:
            raise ValueError(f"{self.path}: nothing written (a Parquet file needs at least one row group)")
        self._writer.close()
        _fsync(self._tmp)
        os.replace(self._tmp, self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        if self._writer is not None and not self._closed:
            self._writer.close()
        self._tmp.unlink(missing_ok=True)
        self._closed = True

    def __enter__(self) -> "TableWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None and self._writer is not None:
            self.close()
        else:
            self.abort()


# evade's tables are small (a drive's canonical tables, a run directory): they are read on the
# calling thread. Arrow's reader threads still alive at interpreter exit can abort the process
# with "terminate called without an active exception" (apache/arrow#34314, seen once here after
# `evade info`); without them there is nothing to outlive Python.
SINGLE_THREADED = {"use_threads": False, "pre_buffer": False}


def _open(path: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except FileNotFoundError:
        raise FormatError(f"{path}: no such file") from None
    except (pa.ArrowInvalid, OSError) as e:
        raise FormatError(f"{path}: not a readable Parquet file ({e})") from None


def read_table(path: str | os.PathLike, columns: list[str] | None = None) -> pd.DataFrame:
    """A Parquet table as a DataFrame (utc as datetime64[ns, UTC])."""
    path = Path(path)
    pf = _open(path)
    try:
        return pf.read(columns=columns, use_threads=False).to_pandas()
    except (pa.ArrowInvalid, KeyError) as e:
        raise FormatError(f"{path}: cannot read columns {columns}: {e}") from None


def read_column_meta(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """unit/frame/description of each column that has them."""
    schema = _open(Path(path)).schema_arrow
    return {f.name: {k.decode(): v.decode() for k, v in f.metadata.items()}
            for f in schema if f.metadata}


def read_table_meta(path: str | os.PathLike) -> dict[str, str]:
    """Schema-level metadata (evade.table and the extra_meta given on writing)."""
    meta = _open(Path(path)).schema_arrow.metadata or {}
    return {k.decode(): v.decode() for k, v in meta.items() if k != b"pandas"}


__all__ = ["write_table", "read_table", "TableWriter", "read_column_meta", "read_table_meta", "to_arrow",
           "SINGLE_THREADED"]
