"""``evade info DRIVE``: the pre-flight check a user runs before anything else."""

from __future__ import annotations

import click

from evade.cli.common import Ctx, drive_options, emit, parse_dbc_overrides, pass_ctx, progress, show_runlog


@click.command("info")
@click.argument("drive", type=click.Path(dir_okay=False))
@drive_options
@pass_ctx
def info(ctx: Ctx, drive: str, dbcs: tuple[str, ...], profiles: tuple[str, ...], sets: tuple[str, ...]) -> None:
    """Show what DRIVE (an MCAP recording) holds and whether it is sane.

    \b
    Lists channels with what each feeds (imu, gnss, can:<bus>, ...: the profile's
    [channels.topics] over the defaults by ROS 2 message type; "ignored" when mapped so) and the
    messages read (and, where they differ, the count the file's summary
    gives; "total unknown" when a damaged file has no summary), the canonical tables that decode
    from them with rates and time spans, attachments (DBCs, profile, truth; damaged ones flagged),
    the GNSS time-sync quality (pulses used, residuals, clock drift, GNSS delay) and every decode
    problem: damaged frames, unknown ids, a damaged chunk (its offset, time range and the
    messages it held), a truncated file (the offset from which the rest is missing).
    Exit code 1 when the file cannot be read at all, 2 for a bad option (e.g. --dbc for a bus
    the drive does not have).

    \b
    Example:
      evade info sample_logs/dlc_manual_1g.mcap
      evade --json info drive.mcap | jq .time_sync
      evade info bag.mcap --set 'channels.topics."/imu/data_raw"=ignore'
    """
    from evade.formats.drive import open_drive

    with progress(ctx, "decoding") as bar:
        d = open_drive(drive, profiles=profiles, sets=sets, dbc_overrides=parse_dbc_overrides(dbcs), progress=bar)
    data = dict(d.info)
    data["warnings"] = [e.format() for e in d.log.warnings()]
    data["counters"] = dict(d.log.counters)
    emit(ctx, data, _text(data))
    if not ctx.json:
        show_runlog(ctx, d.log)


_PACKED_JSON = ("sources", "clock_offsets")   # evade pack's JSON metadata (docs/drive-format.md)


def _packed_lines(packed: dict) -> list[str]:
    """The source files and clock offsets of a packed drive, one line each (JSON in the metadata)."""
    import json

    lines = []
    try:
        if "sources" in packed:
            lines.append("  sources: " + ", ".join(f"{s['file']} ({s['kind']}, sha256 {s['sha256'][:12]})"
                                                   for s in json.loads(packed["sources"])))
        if "clock_offsets" in packed:
            used = ", ".join(f"{o['source']} {o['offset_s']:+.4f} s ({o['method']}"
                             + (f", sigma {o['sigma_s'] * 1e3:.2f} ms" if o.get("sigma_s") is not None else "") + ")"
                             for o in json.loads(packed["clock_offsets"]))
            lines.append("  clock offsets: " + (used or "none (no CAN trace)"))
    except (ValueError, KeyError, TypeError):     # not evade pack's JSON: shown as it is
        lines = [f"  {k}: {v}" for k, v in packed.items()]
    return lines


def _text(i: dict) -> str:
    lines = [f"{i['file']}  ({i['size_bytes'] / 1e6:.2f} MB, {i['duration_s']:.1f} s)"]
    md = i.get("metadata", {}).get("evade.drive")
    if md:
        packed = {k: md[k] for k in _PACKED_JSON if k in md}
        lines.append("  drive: " + ", ".join(f"{k}={v}" for k, v in md.items() if k not in packed))
        lines.extend(_packed_lines(packed))
    lines.append("channels:")
    chans = i["channels"]
    enc = [c["encoding"] + (f"->{c['decoded_as']}" if c.get("decoded_as") not in (None, c["encoding"]) else "")
           for c in chans]
    w_topic = max([22] + [len(c["topic"]) for c in chans])
    w_enc = max([10] + [len(e) for e in enc])
    w_schema = max([24] + [len(c.get("schema") or "") for c in chans])
    w_feed = max([6] + [len(_feed(c)) for c in chans])
    for c, e in zip(chans, enc):
        skipped = "" if c.get("supported", True) else "  (skipped: no decoder)"
        if c.get("feeds") == "ignored":
            skipped = "  (skipped: channels.topics)"
        lines.append(f"  {c['topic']:<{w_topic}} {e:<{w_enc}} {c.get('schema') or '':<{w_schema}} "
                     f"{_feed(c):<{w_feed}} {_count(c)}{skipped}")
    lines.append("tables:")
    for name, t in i["tables"].items():
        span = f"{t['start_s']:.2f}..{t['end_s']:.2f} s" if t["start_s"] is not None else "-"
        lines.append(f"  {name:<10} {t['rows']:>9} rows  {t['rate_hz']:>7.2f} Hz  {span}")
    lines.append("attachments: " + (", ".join(i["attachments"]) or "none"))
    for a in i.get("attachments_damaged") or []:
        where = f" at offset {a['offset']}" if a.get("offset") is not None else ""
        lines.append(f"  damaged: {a['name']}{where} ({a['reason']})")
    ts = i.get("time_sync")
    if ts and ts.get("mode") == "gps time base":
        lines.append("time base: GPS time (packed)" + (
            f"; GNSS arrival times unknown: t_avail = t_valid + {ts['delay_s']:g} s (time.gnss_delay_fallback_s)"
            if ts.get("gnss_arrival") == "unknown" else ""))
    if ts:
        lines.append("time sync: " + ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in ts.items()))
    probs = {}
    for src in ("ubx", "ncom"):
        for k, v in (i.get(src, {}) or {}).get("problems", {}).items():
            if v:
                probs[f"{src}.{k}"] = v
    for k, v in (i.get("container") or {}).items():
        if v and k != "bad_chunk_details":   # the details are in the warning line
            probs[f"mcap.{k}"] = v
    for k, v in i.get("counters", {}).items():
        probs[k] = v
    lines.append("problems: " + (", ".join(f"{k}={v}" for k, v in probs.items()) if probs else "none"))
    return "\n".join(lines)


def _feed(c: dict) -> str:
    """'-> imu', '-> can:vehicle', '-> ignored' (the [channels.topics] mapping), '-' for nothing."""
    return f"-> {c['feeds']}" if c.get("feeds") else "-"


def _count(c: dict) -> str:
    """'2401 msgs', '1067 of 2400 msgs read' (the summary says 2400), '51 msgs read, total unknown'."""
    read, expected = c.get("messages_read"), c.get("messages")
    if read is None:
        return f"{expected:>9} msgs"
    if expected is None:
        return f"{read:>9} msgs read, total unknown (no summary)"
    if read == expected:
        return f"{read:>9} msgs"
    return f"{read:>9} of {expected} msgs read"
