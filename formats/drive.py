"""A recorded drive, decoded: the MCAP of DRIVE-FORMAT.md -> canonical tables.

:func:`open_drive` streams the MCAP once and hands each channel's messages to its decoder from
the registry :mod:`evade.formats.decoders` (UBX, the time pulse, CAN through the bus' DBC, NCOM,
their ROS 2 forms); after the last message each decoder makes its tables: GNSS validity times
mapped onto the logger clock through the time pulse (without one, after every decoder, from a
constant delay: :mod:`evade.formats.gnss_delay`), the profile's ``[signals]`` as the canonical
``imu``, ``vehicle``, ``commands`` and ``correvit`` tables, the OxTS ``reference``. It reports
what it found and what it had to skip (``Drive.info``, ``Drive.log``). Only tables the drive
actually carries are returned: a UBX-only drive gives ``gnss`` (and ``pps``) and nothing fails.
Channels no decoder reads are listed and skipped, never an error.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from evade.errors import ConfigError, FormatError, ProfileError
from evade.formats import mcap as mcap_fmt
from evade.formats.decoders import REGISTRY, ChannelDecoder, DecodeContext, DecodedTables, Registry
from evade.formats.decoders.payloads import Payloads as _Payloads  # noqa: F401  (old private name)
from evade.formats.decoders.signals import signal_to_si as _signal_to_si  # noqa: F401  (old private name)
from evade.formats.decoders.socketcan import format_can_id as _format_can_id  # noqa: F401  (old private name)
from evade.formats.external import attach_external_tables
from evade.formats.gnss_delay import assign_constant_delay
from evade.formats.heap import return_free_memory
from evade.profile import Profile, load_profile
from evade.runlog import RunLog

STAGE = "formats.drive"
_TIME_COLUMN = {"gnss": "t_valid", "gnss_reference": "t_valid", "pps": "t_log"}  # the time column of a table (else "t")


@dataclass
class Drive:
    path: Path
    profile: Profile
    tables: dict[str, pd.DataFrame]
    truth: pd.DataFrame | None
    raw: dict[str, pd.DataFrame]
    info: dict[str, Any]
    log: RunLog
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    # GPS time <-> logger clock (evade.timesync.ClockMap) fitted from the time pulse; None without
    clock: Any = None


def read_profile_attachment(path: str | Path) -> str | None:
    """The drive's ``profile.toml`` attachment as text (None when it has none)."""
    reader = mcap_fmt.DriveReader(path)
    data = reader.attachments.get("profile.toml")
    return data.decode("utf-8") if data is not None else None


def _truncation_message(path: Path, size: int, p: Mapping[str, Any]) -> str:
    """One line on a file whose data section does not end (cut copy, logger that died): where the
    rest is missing, what was cut and what that means for the messages."""
    off = p.get("cut_offset", size - p.get("truncated_bytes", 0))
    rec = p.get("cut_record") or "record"
    head = f"{path}: truncated: the rest of the file is missing from offset {off}"
    if p.get("truncated_bytes"):
        head += (f" (the file ends at byte {size} inside the {rec} record there, "
                 f"{p.get('missing_bytes', 0)} bytes missing)")
    else:
        head += f" (the file ends at byte {size} between two records, before the end of its data section)"
    est = p.get("lost_messages_estimate")
    if rec == "CHUNK":
        lost = (f"about {est} messages lost in that chunk" if est else "the messages of that chunk lost")
        return f"{head}; {lost}, and an unknown number of messages after it"
    if rec == "MESSAGE":
        return f"{head}; 1 message lost there, and an unknown number of messages after it"
    what = f"attachment {p['cut_attachment']} lost; " if p.get("cut_attachment") else ""
    return (f"{head}; {what}every message before offset {off} read (no message lost before the cut), "
            "an unknown number of messages lost after it")


def _bad_chunk_text(details: list[dict[str, Any]], shown: int = 3) -> str:
    """': offset 36 (t 1000.000..1024.000 s; /gnss/ubx 428, /can/imu 2400 messages)' per chunk."""
    parts = []
    for d in details[:shown]:
        span = (f"t {d['start_s']:.3f}..{d['end_s']:.3f} s" if d["start_s"] is not None and d["end_s"] is not None
                else "time range unreadable")
        held = (", ".join(f"{t} {n}" for t, n in d["messages"].items()) + " messages" if d["messages"]
                else "messages per channel unknown (no message index)")
        parts.append(f"offset {d['offset']} ({span}; {held})")
    more = f"; +{len(details) - shown} more (evade --json info: container.bad_chunk_details)" if len(details) > shown else ""
    return ": " + "; ".join(parts) + more


def _rate_hz(t: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return float((len(t) - 1) / (t[-1] - t[0])) if t[-1] > t[0] else 0.0


def _profile_of(path: Path, reader: mcap_fmt.DriveReader, profiles: Any, sets: Any, log: RunLog) -> Profile:
    """The effective profile: built-in defaults, the drive's profile.toml, ``profiles``, ``sets``."""
    attach = reader.attachments
    prof_text = attach["profile.toml"].decode("utf-8", errors="replace") if "profile.toml" in attach else None
    if prof_text is not None:
        try:  # an error in the attachment names the drive it came from
            load_profile(attachment=prof_text)
        except ProfileError as exc:
            raise ProfileError(f"{path}: {exc}") from None
    profile = load_profile(profiles, attachment=prof_text, sets=sets)
    if prof_text is None:
        log.info(STAGE, "the drive has no profile.toml attachment; using the built-in defaults")
    return profile


def _read_messages(ctx: DecodeContext, registry: Registry, progress: Callable[..., None] | None) -> int:
    """The one pass over the file, chunk by chunk: each channel's messages of a chunk to the
    decoder of the channel (chosen once per channel) as one batch, the others counted as skipped.
    Returns the number of messages read."""
    reader = ctx.reader
    route: dict[int, ChannelDecoder | None] = {}  # channel id -> the decoder that reads it

    def decoder_of(ch: mcap_fmt.ChannelInfo) -> ChannelDecoder | None:
        name = registry.lookup(ch) if not ctx.feeds.ignored(ch.topic) else None   # channels.topics: ignore
        dec: ChannelDecoder | None = ctx.decoders.get(name) if name is not None else None
        route[ch.id] = dec if dec is not None and dec.accepts(ch) else None
        return route[ch.id]

    total = reader.message_count_estimate()
    n = 0
    # file order: no merge of chunks across channels (every channel is decoded on its own; a
    # channel whose messages come out of log-time order is sorted by its decoder)
    for ch, batch in reader.iter_batches(convert_cdr=False, include_foreign=lambda c: registry.lookup(c) is not None):
        k = len(batch)
        if progress is not None and (n + k) // 20000 > n // 20000:
            progress(n + k, total, "reading")
        n += k
        dec = route[ch.id] if ch.id in route else decoder_of(ch)
        if dec is None:
            ctx.skip(ch.topic, k)
        else:
            dec.add_batch(ch, batch)
    return n


def _decode(ctx: DecodeContext, registry: Registry, progress: Callable[..., None] | None) -> DecodedTables:
    """Every registered decoder over the drive's messages, then each one's tables in order."""
    classes = registry.classes()
    for cls in classes:  # a decoder may check the options (e.g. --dbc) before any message is read
        ctx.decoders[cls.name] = cls(ctx)
    n = _read_messages(ctx, registry, progress)
    for cls in classes:
        ctx.decoders[cls.name].end_of_messages()
    return_free_memory()
    cut = ctx.reader.problems
    if n == 0 and cut.get("truncated_bytes"):
        size = ctx.path.stat().st_size
        raise FormatError(f"{ctx.path}: truncated: the file ends at byte {size} inside the record at offset "
                          f"{size - cut['truncated_bytes']} ({cut.get('missing_bytes', 0)} bytes missing) and no "
                          "message could be read")
    out = DecodedTables(info={"file": str(ctx.path), "size_bytes": ctx.path.stat().st_size})
    for cls in classes:
        ctx.decoders[cls.name].finish(out)
    # GNSS known only by arrival (no pulse, no GPS time base; any decoder): t_valid = t_avail - d
    assign_constant_delay(out.tables, out.info, ctx.profile, ctx.log)
    if out.clock is not None:
        for name, df in out.tables.items():
            tcol = _TIME_COLUMN.get(name, "t")
            if tcol in df and len(df):
                # int64 ns viewed as datetime64 (pandas parses a plain int64 array element by element)
                ns = np.asarray(out.clock.utc_ns(df[tcol].to_numpy(np.float64)), np.int64)
                df["utc"] = pd.to_datetime(ns.view("M8[ns]"), utc=True)
    return out


def _truth(reader: mcap_fmt.DriveReader, path: Path, log: RunLog) -> tuple[pd.DataFrame | None, list[dict[str, Any]]]:
    """The simulator's truth.parquet attachment (None when absent or damaged: then listed)."""
    if "truth.parquet" not in reader.attachments:
        return None, []
    import pyarrow as pa
    import pyarrow.parquet as pq

    t_off = next((a.offset for a in reversed(reader.attachment_info) if a.name == "truth.parquet"), None)
    where = f" at offset {t_off}" if t_off is not None else ""
    try:
        with reader.open_attachment("truth.parquet") as f:
            return _truth_frame(pq.ParquetFile(f, pre_buffer=False)), []
    except FormatError as exc:  # the record is damaged or its CRC fails
        reason = "crc mismatch" if "crc mismatch" in str(exc) else "damaged record"
        log.warning(STAGE, f"{path}: attachment truth.parquet{where} damaged ({reason}), skipped "
                    "(no truth table; the drive itself is read)", key="attachment_damaged")
        return None, [{"name": "truth.parquet", "offset": t_off, "reason": reason}]
    # CRC fine (or not computed) but not a readable Parquet file: pyarrow's ArrowInvalid (a
    # ValueError), ArrowIOError (an OSError) or another ArrowException; KeyError/IndexError from
    # a footer whose schema points nowhere
    except (pa.ArrowException, ValueError, OSError, KeyError, IndexError, TypeError) as exc:
        log.warning(STAGE, f"{path}: attachment truth.parquet{where} damaged (not a readable Parquet file: "
                    f"{type(exc).__name__}: {exc}), skipped (no truth table)", key="attachment_damaged")
        return None, [{"name": "truth.parquet", "offset": t_off, "reason": "not a readable Parquet file"}]


def _truth_frame(pf: Any) -> pd.DataFrame:
    """The truth's Parquet file (read in parts from the drive) as a DataFrame, column by column:
    a four-hour drive's truth is 500 MB of float64, and reading it whole held the compressed
    pages, the Arrow table and the pandas frame at once (the Arrow pool keeps what it freed)."""
    names = pf.schema_arrow.names
    index = (pf.schema_arrow.pandas_metadata or {}).get("index_columns", [])
    if not names or any(not isinstance(c, dict) for c in index):   # a stored index: as pandas wrote it
        return pf.read(use_threads=False).to_pandas(self_destruct=True, split_blocks=True)
    # one block per column, as read: no concatenation copying them into one block
    return pd.DataFrame({n: pf.read(columns=[n], use_threads=False).to_pandas()[n] for n in names}, copy=False)


def _channels_info(reader: mcap_fmt.DriveReader, channels: list[mcap_fmt.ChannelInfo],
                   registry: Registry, feeds: Mapping[str, str] | None = None) -> list[dict[str, Any]]:
    """Per channel: encodings, schema, the messages the file should hold (None when damage makes
    it unknown), the messages read, whether a decoder reads it and what it feeds (``feeds``:
    topic -> imu, gnss, can:<bus>, ..., "ignored", "" for nothing)."""
    problems = reader.problems
    data_complete = bool(problems.get("data_end_seen")) or not problems.get("no_summary")
    lost_unknown = bool(problems.get("unterminated")) or bool(problems.get("bad_chunks"))
    read_counts = reader.read_counts
    out = []
    for c in channels:
        if reader.counts_from_summary:
            expected: int | None = c.count          # what the logger wrote (statistics)
        elif data_complete and not lost_unknown:
            expected = c.count                      # a scan of the whole data section
        else:
            expected = None                         # no summary and damage: unknown
        out.append({
            "topic": c.topic, "encoding": c.source_encoding or c.message_encoding,
            "decoded_as": c.message_encoding, "schema": c.schema_name, "messages": expected,
            "messages_read": int(read_counts.get(c.id, 0)), "supported": _decoded(c, registry),
            "feeds": (feeds or {}).get(c.topic, "")})
    return out


def _decoded(c: mcap_fmt.ChannelInfo, registry: Registry) -> bool:
    return bool(getattr(c, "supported", True)) or registry.lookup(c) is not None


def _tables_info(tables: Mapping[str, pd.DataFrame]) -> dict[str, dict[str, Any]]:
    out = {}
    for name, df in tables.items():
        t = df[_TIME_COLUMN.get(name, "t")]
        out[name] = {"rows": len(df), "rate_hz": round(_rate_hz(t.to_numpy()), 2),
                     "start_s": float(t.min()) if len(df) else None, "end_s": float(t.max()) if len(df) else None}
    return out


def _duration_s(reader: mcap_fmt.DriveReader, tables_info: Mapping[str, dict[str, Any]]) -> float:
    """The messages' log times in the file (every channel, decoded or not), else the tables."""
    span = reader.log_time_range()
    if span is not None:
        return (span[1] - span[0]) * 1e-9
    times = [v for tinfo in tables_info.values() for v in (tinfo["start_s"], tinfo["end_s"]) if v is not None]
    return (max(times) - min(times)) if times else 0.0


def _container_info(reader: mcap_fmt.DriveReader, channels: list[mcap_fmt.ChannelInfo],
                    problems: Mapping[str, Any]) -> dict[str, Any]:
    """The container's problems, with the damaged chunks by offset, time range and topic."""
    topic_of = {c.id: c.topic for c in channels}
    container = dict(problems)
    details = reader.bad_chunk_details
    if details:
        container["bad_chunk_details"] = [
            {"offset": d["offset"], "start_s": d["start_ns"] * 1e-9 if d["start_ns"] is not None else None,
             "end_s": d["end_ns"] * 1e-9 if d["end_ns"] is not None else None,
             "messages": {topic_of.get(cid, f"channel id {cid}"): n for cid, n in sorted(d["messages"].items())}
             or None}
            for d in details]
    return container


_DAMAGE = {"bad_chunks": "damaged chunks (CRC, size or compression) skipped with their messages",
           "bad_records": "malformed records skipped", "bad_cdr": "ROS 2 (cdr) messages that do not decode skipped",
           "unknown_channel_messages": "messages of channels whose Channel record was in a damaged chunk "
                                       "skipped (no summary to name them)",
           "bad_summary": "summary section inconsistent with the file (read by scanning instead)"}


def _report_skipped_and_damage(ctx: DecodeContext, info: Mapping[str, Any], registry: Registry) -> None:
    """The run log's lines on skipped channels and container damage."""
    log, path, container = ctx.log, ctx.path, info["container"]
    for topic, k in ctx.skipped.items():
        why = ("channels.topics: ignore" if ctx.feeds.ignored(topic)
               else "not part of the drive layout or no decoder")
        log.info(STAGE, f"channel {topic}: {k} messages skipped ({why})", key="foreign_channel")
    if container.get("unterminated"):
        log.warning("formats.mcap", _truncation_message(path, info["size_bytes"], container), key="mcap_truncated")
    for k, what in _DAMAGE.items():
        if container.get(k):
            v = container[k]
            extra = _bad_chunk_text(container["bad_chunk_details"]) if k == "bad_chunks" and "bad_chunk_details" in container else ""
            log.warning("formats.mcap", f"{path}: {'' if v is True else f'{v} '}{what}{extra}", key=f"mcap_{k}")
    for c in ctx.channels:
        if not _decoded(c, registry):
            log.info(STAGE, f"channel {c.topic} ({c.message_encoding or 'no encoding'}"
                     f"{', ' + c.schema_name if c.schema_name else ''}): no decoder, skipped", key="foreign_channel")


def open_drive(path: str | Path, profiles: tuple[str, ...] | list[str] = (), sets: tuple[str, ...] | list[str] = (),
               dbc_overrides: Mapping[str, str] | None = None, raw: bool = False,
               progress: Callable[..., None] | None = None, tables: tuple[str, ...] | None = None,
               registry: Registry | None = None) -> Drive:
    """Decode the drive at ``path`` into canonical tables (see the module docstring); ``registry``:
    the channel decoders to use (default: every registered one)."""
    path = Path(path)
    registry = registry or REGISTRY
    log = RunLog()
    if not path.exists():
        raise ConfigError(f"{path}: no such file")
    reader = mcap_fmt.DriveReader(path)
    profile = _profile_of(path, reader, profiles, sets, log)
    ctx = DecodeContext(path=path, reader=reader, profile=profile, log=log, raw=raw, channels=reader.channels,
                        dbc_overrides=dict(dbc_overrides or {}))
    feeds = ctx.feeds   # which topic feeds which table: a bad [channels.topics] fails before any decoding
    out = _decode(ctx, registry, progress)
    truth, damaged_attachments = _truth(reader, path, log)
    out_tables = {k: v for k, v in out.tables.items() if k in tables} if tables is not None else out.tables
    attach_external_tables(out_tables, profile, path, log)   # replay.navigation/reference = "external"
    info = out.info
    problems = reader.problems
    for k, v in ctx.problems.items():  # what the decoders found (e.g. cdr that does not decode)
        problems[k] = problems.get(k, 0) + v
    info["channels"] = _channels_info(reader, ctx.channels, registry, feeds.as_info())
    info["tables"] = _tables_info(out_tables)
    info["duration_s"] = _duration_s(reader, info["tables"])
    info["attachments"] = sorted(reader.attachments)
    info["metadata"] = reader.metadata
    if problems.get("cut_attachment"):
        damaged_attachments.append({"name": problems["cut_attachment"], "offset": problems.get("cut_offset"),
                                    "reason": "cut by the end of the file"})
    info["attachments_damaged"] = damaged_attachments
    info["container"] = _container_info(reader, ctx.channels, problems)
    _report_skipped_and_damage(ctx, info, registry)
    info["profile"] = {"sources": list(profile.sources), "hash": profile.hash()}
    return Drive(path=path, profile=profile, tables=out_tables, truth=truth, raw=out.raw, info=info,
                 log=log, metadata=reader.metadata, clock=out.clock)
