"""What a reader has learned about one file so far: schemas, channels, attachments, per-channel
counts and times, and the damage it found (``problems``, the damaged chunks)."""

from __future__ import annotations

import dataclasses
from typing import Any

from mcap.records import Channel, Schema

from evade.formats.mcap.layout import AttachmentInfo
from evade.formats.mcap.records import ChunkRecords


def fresh_problems() -> dict[str, Any]:
    return {"no_summary": False, "truncated_bytes": 0, "missing_bytes": 0, "lost_messages_estimate": 0,
            "unterminated": False, "bad_chunks": 0, "bad_cdr": 0, "foreign_messages_skipped": 0}


@dataclasses.dataclass
class Catalog:
    schemas: dict[int, Schema] = dataclasses.field(default_factory=dict)
    channels: dict[int, Channel] = dataclasses.field(default_factory=dict)
    attachment_info: list[AttachmentInfo] = dataclasses.field(default_factory=list)
    problems: dict[str, Any] = dataclasses.field(default_factory=fresh_problems)
    # offset -> {"offset", "start_ns", "end_ns", "messages": {channel id: count}}
    bad_chunk_details: dict[int, dict[str, Any]] = dataclasses.field(default_factory=dict)

    def register(self, recs: ChunkRecords) -> None:
        """The schemas and channels of a chunk (the first record of an id wins)."""
        for sc in recs.schemas:
            self.schemas.setdefault(sc.id, sc)
        for ch in recs.channels:
            self.channels.setdefault(ch.id, ch)

    def bad_chunk(self, offset: int, start_ns: int | None, end_ns: int | None) -> dict[str, Any]:
        """Record a damaged chunk: its offset, time range (from its index or its own header) and,
        filled in by the caller, the messages per channel id its message indexes list."""
        detail = {"offset": int(offset), "start_ns": start_ns, "end_ns": end_ns, "messages": {}}
        self.bad_chunk_details[int(offset)] = detail
        return detail

    def count_problem(self, key: str, n: int = 1) -> None:
        self.problems[key] = self.problems.get(key, 0) + n


def select(messages: list[tuple[int, int, bytes]], wanted: set[int] | None) -> list[tuple[int, int, bytes]]:
    """The messages of the wanted channels, sorted by log time (stable: equal times keep file order)."""
    if wanted is not None:
        messages = [m for m in messages if m[0] in wanted]
    times = [m[1] for m in messages]
    if any(b < a for a, b in zip(times, times[1:])):
        messages.sort(key=lambda m: m[1])
    return messages
