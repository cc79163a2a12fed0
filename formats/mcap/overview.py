"""What ``evade info`` shows about a drive file without decoding any payload."""

from __future__ import annotations

import os
from typing import Any

from evade.formats.mcap.reader import DriveReader


def summary(path: str | os.PathLike) -> dict[str, Any]:
    """What `evade info` shows about a drive file: channels (count, first/last log_time, rate),
    attachments, metadata and damage, without decoding any payload."""
    r = DriveReader(path)
    chans = r.channels
    ranges = r.channel_time_ranges()
    out_ch = []
    for c in chans:
        first, last = ranges.get(c.id, (None, None))
        span = (last - first) * 1e-9 if first is not None else 0.0
        rate = (c.count - 1) / span if span > 0 and c.count > 1 else 0.0
        out_ch.append({"id": c.id, "topic": c.topic, "message_encoding": c.message_encoding,
                       "source_encoding": c.source_encoding, "schema": c.schema_name, "count": c.count,
                       "supported": c.supported,
                       "first_s": first * 1e-9 if first is not None else None,
                       "last_s": last * 1e-9 if last is not None else None, "rate_hz": rate})
    starts = [c["first_s"] for c in out_ch if c["first_s"] is not None]
    ends = [c["last_s"] for c in out_ch if c["last_s"] is not None]
    return {
        "file": str(r.path), "size_bytes": r.size, "indexed": r.has_summary,
        "messages": sum(max(c.count, 0) for c in chans),
        "start_s": min(starts) if starts else None, "end_s": max(ends) if ends else None,
        "duration_s": (max(ends) - min(starts)) if starts else 0.0,
        "channels": out_ch,
        "attachments": [{"name": a.name, "media_type": a.media_type, "size": a.size} for a in r.attachment_info],
        "metadata": r.metadata,
        "problems": r.problems,
    }
