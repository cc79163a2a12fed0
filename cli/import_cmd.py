"""``evade import``: a drive (or a bare UBX / CAN log) -> one Parquet file per table."""

from __future__ import annotations

from pathlib import Path

import click

from evade.cli.common import Ctx, drive_options, emit, parse_dbc_overrides, pass_ctx, progress, show_runlog
from evade.errors import ConfigError, DataError, FormatError


def _sniff(path: Path) -> str:
    ext = path.suffix.lower()
    if ext == ".mcap":
        return "mcap"
    if ext in (".ubx",):
        return "ubx"
    if ext in (".asc", ".blf", ".trc") or path.name.endswith(".asc.gz"):
        return "can"
    head = path.read_bytes()[:4096]
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if head.lstrip().startswith(b"(") or b"can0" in head or b"vcan" in head:
        return "can"
    if b"\xb5\x62" in head:
        return "ubx"
    raise ConfigError(f"{path}: cannot tell the format (not MCAP, UBX or a CAN log); give --format")


def _raw_utc_column(name: str, df, log):
    """formats.parquet writes any column named ``utc`` as timestamp[ns, UTC]; in a raw message table
    ``utc`` is a field of the message (TIM-TP's flags bit "UTC available", or a DBC signal), so it
    is written as ``utc_flag`` instead of failing the import."""
    if "utc" not in df.columns:
        return df
    import pandas as pd

    if pd.api.types.is_datetime64_any_dtype(df["utc"].dtype):
        return df
    log.info("import", f"{name}: message field 'utc' written as column 'utc_flag' (the name utc is the "
             "timestamp column of evade tables)", key="raw_utc_renamed")
    return df.rename(columns={"utc": "utc_flag"})


@click.command("import")
@click.argument("source", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Directory for the Parquet files (created).")
@click.option("--raw", is_flag=True, help="Also write every decoded UBX message type and CAN message as its own table.")
@click.option("--format", "fmt", type=click.Choice(["auto", "mcap", "ubx", "can"]), default="auto", show_default=True,
              help="Input format; auto looks at the extension and the first bytes.")
@click.option("--row-group", default=65536, show_default=True, help="Rows per Parquet row group.")
@drive_options
@pass_ctx
def import_cmd(ctx: Ctx, source: str, out_dir: str, raw: bool, fmt: str, row_group: int, dbcs: tuple[str, ...],
               profiles: tuple[str, ...], sets: tuple[str, ...]) -> None:
    """Decode SOURCE into tidy Parquet tables in OUTPUT.

    \b
    From an MCAP drive: one file per canonical table the drive has (gnss, pps, imu, vehicle,
    commands, reference, correvit; truth for simulated drives), SI units, logger-clock times
    plus a `utc` column, units and frames in the Arrow field metadata. A UBX-only drive gives
    gnss and nothing fails. With --raw, also ubx_<CLASS_ID>.parquet and can_<bus>_<message>.parquet.

    \b
    From a bare log: a UBX capture gives gnss and the raw message tables; a CAN log (candump
    .log, Vector .asc/.blf, PCAN .trc) with --dbc BUS=FILE gives one table per DBC message.

    \b
    Examples:
      evade import sample_logs/dlc_manual_1g.mcap -o tables/
      evade import trace.asc --dbc vehicle=vw_pq.dbc -o tables/
    """
    from evade.formats import parquet as pq_fmt

    src = Path(source)
    out = Path(out_dir)
    kind = _sniff(src) if fmt == "auto" else fmt
    written: dict[str, int] = {}
    if kind == "mcap":
        from evade.formats.drive import open_drive

        with progress(ctx, "decoding") as bar:
            d = open_drive(src, profiles=profiles, sets=sets, dbc_overrides=parse_dbc_overrides(dbcs), raw=raw, progress=bar)
        tables = dict(d.tables)
        if d.truth is not None:
            tables["truth"] = d.truth
        tables.update({k: v for k, v in d.raw.items() if len(v)})   # raw: the message types the drive has
        log = d.log
    elif kind == "ubx":
        from evade.formats import ubx
        from evade.runlog import RunLog

        log = RunLog()
        res = ubx.decode_ubx(src.read_bytes())        # one bytes object: no logger clock, t_avail NaN
        if res.n_frames == 0:
            raise FormatError(f"{src}: no UBX frame in {res.n_bytes} bytes ({res.other.get('nmea_sentences', 0)} "
                              f"NMEA sentences, {res.problems.get('garbage_bytes', 0)} unrecognised bytes)")
        tables = {}
        gnss = ubx.gnss_table(res)
        if len(gnss):
            tables["gnss"] = gnss
            log.info("import", "bare UBX file: no logger clock; t_avail and t_valid are NaN, use itow")
        for msg, df in res.messages.items():
            if len(df):
                tables[f"ubx_{msg.replace('-', '_')}"] = df
        if not tables:
            seen = ", ".join(f"{k} x{v}" for k, v in sorted(res.counts.items(), key=lambda kv: -kv[1])[:5])
            raise DataError(f"{src}: {res.n_frames} UBX frames ({seen}) but none of the types evade decodes "
                            f"({', '.join(res.messages)})")
        for k, v in res.problems.items():
            if v:
                log.warning("formats.ubx", f"{src}: {v} {k.replace('_', ' ')}")
    else:
        import numpy as np

        from evade.formats import can
        from evade.runlog import RunLog

        over = parse_dbc_overrides(dbcs)
        if len(over) != 1:
            raise ConfigError(f"{src}: a CAN log needs exactly one --dbc BUS=FILE (got {len(over)})")
        (bus, dbc_path), = over.items()
        if not Path(dbc_path).is_file():
            raise ConfigError(f"--dbc {bus}={dbc_path}: " + ("not a file (expected a DBC file)"
                                                             if Path(dbc_path).exists() else "no such file"))
        log = RunLog()
        db = can.load_dbc(Path(dbc_path).read_bytes(), name=dbc_path)   # bytes: load_dbc falls back to cp1252
        frames = can.read_can_log(src)
        if len(frames) == 0:
            raise FormatError(f"{src}: no CAN frame in the file (expected candump -L .log, Vector .asc/.blf "
                              "or PCAN .trc lines)")
        tables = {f"can_{bus}_{m}": df for m, df in can.decode(db, frames, log).items()}
        if not tables:
            ids = ", ".join(f"0x{i:X}" for i in np.unique(frames.can_id)[:8])
            raise DataError(f"{src}: none of the {len(frames)} frames (ids {ids}"
                            f"{', ...' if len(np.unique(frames.can_id)) > 8 else ''}) is a message of {dbc_path}")
    if not tables:
        raise ConfigError(f"{src}: nothing decodable (no known channel, message or mapped signal); run `evade info`")
    out.mkdir(parents=True, exist_ok=True)
    for name, df in tables.items():
        schema_name = name.split("_")[0] if name.startswith(("ubx_", "can_")) else name
        if schema_name in ("ubx", "can"):
            df = _raw_utc_column(name, df, log)
        if len(df) == 0:
            pq_fmt.write_table(df, out / f"{name}.parquet", table=schema_name)
        else:
            with pq_fmt.TableWriter(out / f"{name}.parquet", table=schema_name) as w:
                for i in range(0, len(df), row_group):
                    w.write(df.iloc[i:i + row_group])
        written[name] = len(df)
    emit(ctx, {"output": str(out), "tables": written},
         "\n".join(f"{out / (n + '.parquet')}  {r} rows" for n, r in written.items()))
    show_runlog(ctx, log)
