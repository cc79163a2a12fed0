"""The streaming drive reader (DRIVE-FORMAT.md).

:class:`DriveReader` never holds more than one chunk of the file in memory. With a summary
section it reads channels, counts, attachments and metadata through the summary's indexes and
seeks to the chunks it needs (:mod:`.chunks`); without one (a logger that died, a truncated copy)
it scans the records from the start and keeps what is readable (:mod:`.salvage`): a chunk cut by
the end of the file is decompressed as far as its bytes go, and the bytes and an estimate of the
messages that are lost go into :attr:`DriveReader.problems`, never an exception. A file that does
not start with the MCAP magic raises :class:`~evade.errors.FormatError`.

Channels outside the drive layout (ROS 2 bags, other tools) are listed with ``supported=False``
and skipped by :meth:`DriveReader.iter_messages`. ROS 2 ``cdr`` channels of ``can_msgs/msg/Frame``
and ``oxts_msgs/msg/Ncom`` are decoded with mcap-ros2-support (:mod:`.ros2`) and yielded in the
drive's own encodings: Linux ``struct can_frame`` bytes (``socketcan``) and the raw 72-byte packet
(``ncom``).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from mcap.opcode import Opcode
from mcap.records import Metadata, Schema

from evade.errors import FormatError
from evade.formats.bounded import open_bounded
from evade.formats.mcap.attachments import Attachments, FileWindow, attachment_data_range, read_attachment, record_at
from evade.formats.mcap.catalog import Catalog
from evade.formats.mcap.batches import MessageBatch, batches_of_messages
from evade.formats.mcap.chunks import ChunkIndexReader, Message
from evade.formats.mcap.index import read_summary, summary_fits
from evade.formats.mcap.layout import AttachmentInfo, ChannelInfo, yielded_encoding
from evade.formats.mcap.records import MAGIC
from evade.formats.mcap.ros2 import CdrChannels
from evade.formats.mcap.salvage import RecordScan

# what iter_messages does with a channel's messages
_PASS, _CONVERT, _FOREIGN, _NOT_WANTED = range(4)


class DriveReader:
    """Streaming reader of one drive (see the module docstring)."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            size = self.path.stat().st_size
            with open_bounded(self.path) as f:
                magic = f.read(len(MAGIC))
        except OSError as e:
            raise FormatError(f"{self.path}: cannot read ({e.strerror or e})") from None
        if magic != MAGIC:
            raise FormatError(f"{self.path}: not an MCAP file (offset 0: expected magic {MAGIC!r}, "
                              f"found {magic!r})")
        self.size = size
        self._catalog = Catalog()
        self._problems = self._catalog.problems
        self._schemas = self._catalog.schemas
        self._channels = self._catalog.channels
        self._summary: Any = None
        self._index: ChunkIndexReader | None = None  # with a summary that has chunk indexes
        self._scanned = False
        self._counts: dict[int, int] = {}
        self._counts_known = False
        self._first: dict[int, int] = {}
        self._last: dict[int, int] = {}
        self._metadata: dict[str, dict[str, str]] | None = None
        self._attachments: Attachments | None = None
        self._cdr = CdrChannels()
        self.read_counts: dict[int, int] = {}  # messages iter_messages read per channel id (last pass)
        self._load_summary()

    # ---------------------------------------------------------------- index / summary
    def _load_summary(self) -> None:
        summary = read_summary(self.path)
        if summary is not None and not summary_fits(summary, self.size):
            self._problems["bad_summary"] = True  # indexes point outside the file: scan instead
            summary = None
        if summary is None or not summary.chunk_indexes and summary.statistics is None:
            self._problems["no_summary"] = True
            return
        self._summary = summary
        # messages outside chunks have no index: they are read by scanning
        if summary.chunk_indexes:
            self._index = ChunkIndexReader(self.path, self.size, self._catalog, summary.chunk_indexes)
        self._schemas.update(summary.schemas)
        self._channels.update(summary.channels)
        if summary.statistics is not None:
            self._counts = dict(summary.statistics.channel_message_counts)
            self._counts_known = True
        self._catalog.attachment_info[:] = [AttachmentInfo(a.name, a.media_type, a.data_size, a.log_time, a.offset)
                                            for a in summary.attachment_indexes]

    def _scan(self) -> None:
        """One pass over the records (no usable summary): channels, counts, times, attachments,
        metadata and the damage at the end of the file."""
        if self._scanned:
            return
        self._scanned = True
        counts: dict[int, int] = {}
        metadata: dict[str, dict[str, str]] = {}
        scan = RecordScan(self.path, self.size, self._catalog, list_attachments=self._summary is None)
        for kind, item in scan.records():
            if kind == "messages":
                for cid, log_time, _ in item:
                    counts[cid] = counts.get(cid, 0) + 1
                    if cid not in self._first or log_time < self._first[cid]:
                        self._first[cid] = log_time
                    if cid not in self._last or log_time > self._last[cid]:
                        self._last[cid] = log_time
            elif kind == "metadata":
                metadata[item.name] = dict(item.metadata)
        self._counts = counts
        self._counts_known = True
        self._metadata = metadata

    # ---------------------------------------------------------------- public properties
    @property
    def has_summary(self) -> bool:
        return self._summary is not None

    @property
    def channels(self) -> list[ChannelInfo]:
        if self._summary is None:
            self._scan()
        elif not self._first and self._index is not None:
            try:  # cheap with message indexes; without them the times stay unknown here
                for cid, (lo, hi) in self._index.times_from_message_indexes().items():
                    self._first[cid], self._last[cid] = lo, hi
            except (OSError, ValueError, struct.error):
                pass
        return [self._info(cid) for cid in sorted(self._channels)]

    def _info(self, cid: int) -> ChannelInfo:
        ch = self._channels[cid]
        sc = self._schemas.get(ch.schema_id)
        schema_name = sc.name if sc else ""
        schema_enc = sc.encoding if sc else ""
        out_enc, supported = yielded_encoding(ch.message_encoding, schema_name)
        return ChannelInfo(id=cid, topic=ch.topic, message_encoding=out_enc, schema_name=schema_name,
                           schema_encoding=schema_enc, count=self._counts.get(cid, 0 if self._counts_known else -1),
                           source_encoding=ch.message_encoding, supported=supported,
                           first_log_time_ns=self._first.get(cid), last_log_time_ns=self._last.get(cid))

    def schema(self, channel_id: int) -> Schema | None:
        """The Schema record of a channel (None when it has none or it is unknown)."""
        ch = self._channels.get(channel_id)
        return self._schemas.get(ch.schema_id) if ch is not None else None

    @property
    def problems(self) -> dict[str, Any]:
        """Damage found so far (complete after `channels` or a full `iter_messages`)."""
        if self._summary is None:
            self._scan()
        return dict(self._problems)

    def message_count_estimate(self) -> int | None:
        if self._summary is not None and self._summary.statistics is not None:
            return int(self._summary.statistics.message_count)
        if self._scanned:
            return int(sum(self._counts.values()))
        return None

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        if self._metadata is None:
            if self._summary is None:
                self._scan()
            else:
                self._metadata = {}
                with open_bounded(self.path) as f:
                    for mi in self._summary.metadata_indexes:
                        try:
                            rec = record_at(f, self.path, self.size, mi.offset, Opcode.METADATA, Metadata)
                        except (FormatError, OSError, ValueError):
                            rec = None
                        if rec is None:
                            self._catalog.count_problem("bad_records")
                        else:
                            self._metadata[rec.name] = dict(rec.metadata)
        return dict(self._metadata or {})

    @property
    def attachment_info(self) -> list[AttachmentInfo]:
        if self._summary is None:
            self._scan()
        return list(self._catalog.attachment_info)

    @property
    def attachments(self) -> Attachments:
        """All attachments by name: a read-only mapping that reads each one from the file when it
        is first looked up (a drive's truth.parquet can be large)."""
        if self._attachments is None:
            self._attachments = Attachments(self)
        return self._attachments

    def read_attachment(self, name: str) -> bytes:
        """The data of attachment ``name``; see :func:`.attachments.read_attachment`."""
        return read_attachment(self.path, self.size, self.attachment_info, name)

    def open_attachment(self, name: str) -> FileWindow:
        """The data of attachment ``name`` as a seekable file over its bytes in the drive (CRC
        checked first, in blocks; the same errors as :meth:`read_attachment`): for a large one
        that a reader reads in parts (the truth's Parquet file)."""
        offset, length = attachment_data_range(self.path, self.size, self.attachment_info, name)
        return FileWindow(self.path, offset, length)

    @property
    def bad_chunk_details(self) -> list[dict[str, Any]]:
        """The damaged chunks found so far: offset, start_ns/end_ns (None when unreadable) and
        messages {channel id: count} as its message indexes list them (empty when unknown)."""
        return [dict(d, messages=dict(d["messages"])) for _, d in sorted(self._catalog.bad_chunk_details.items())]

    @property
    def counts_from_summary(self) -> bool:
        """True when channel counts come from the file's statistics (what the logger wrote), False
        when they are what a scan could read."""
        return self._summary is not None and self._summary.statistics is not None

    # ---------------------------------------------------------------- messages
    def iter_messages(self, topics: Iterable[str] | None = None,
                      include_foreign: bool | Callable[[ChannelInfo], bool] = False,
                      log_time_order: bool = True, convert_cdr: bool = True) -> Iterator[tuple[ChannelInfo, int, bytes]]:
        """(channel, log_time_ns, data) in log-time order (with a summary; without one, in file
        order with each chunk sorted). cdr CAN frames/NCOM are converted (unless ``convert_cdr``
        is False: then their cdr bytes are yielded as they are); foreign channels are skipped
        (counted in problems["foreign_messages_skipped"]) unless ``include_foreign`` is True, or
        a predicate that accepts the channel.

        ``log_time_order=False`` yields in file order, each chunk sorted by log time, also with a
        summary: no merge across chunks, so at most one chunk's messages are held (the merge of
        a file whose chunks overlap in time holds every message of the overlapping chunks;
        a drive written one channel after the other overlaps all of them). A channel's messages
        still come in log-time order whenever the writer did not interleave its chunks."""
        topic_set = set([topics] if isinstance(topics, str) else topics) if topics is not None else None
        self._problems["foreign_messages_skipped"] = 0
        plan: dict[int, tuple[ChannelInfo, int]] = {}

        def plan_for(cid: int) -> tuple[ChannelInfo, int] | None:
            if cid not in self._channels:
                return None
            ci = self._info(cid)
            plan[cid] = (ci, self._action(ci, topic_set, include_foreign, convert_cdr))
            return plan[cid]

        get = plan.get
        read = self.read_counts = {}
        for cid, log_time, data in self._message_source(topic_set, log_time_order):
            read[cid] = read.get(cid, 0) + 1
            entry = get(cid) or plan_for(cid)
            if entry is None:  # its Channel record was in a damaged chunk
                self._catalog.count_problem("unknown_channel_messages")
                continue
            ci, action = entry
            if action == _PASS:
                yield ci, log_time, data
            elif action == _CONVERT:
                out = self._cdr.convert(cid, self.schema(cid), data)
                if out is None:
                    self._problems["bad_cdr"] += 1
                else:
                    yield ci, log_time, out
            elif action == _FOREIGN:
                self._problems["foreign_messages_skipped"] += 1

    def iter_batches(self, include_foreign: bool | Callable[[ChannelInfo], bool] = False,
                     convert_cdr: bool = True) -> Iterator[tuple[ChannelInfo, MessageBatch]]:
        """The messages of ``iter_messages(log_time_order=False)``, chunk by chunk as one
        :class:`~.batches.MessageBatch` per channel (each channel's messages of a chunk in
        log-time order; the channels of a chunk one after the other). The same messages, counts
        and problems, without a Python object per message: at most one chunk is held."""
        self._problems["foreign_messages_skipped"] = 0
        plan: dict[int, tuple[ChannelInfo, int] | None] = {}

        def plan_for(cid: int) -> tuple[ChannelInfo, int] | None:
            if cid not in self._channels:
                return None   # its Channel record was in a damaged chunk (not remembered: it may come later)
            ci = self._info(cid)
            plan[cid] = (ci, self._action(ci, None, include_foreign, convert_cdr))
            return plan[cid]

        read = self.read_counts = {}
        for batches in self._batch_source():
            for batch in batches:
                cid, n = batch.channel_id, len(batch)
                read[cid] = read.get(cid, 0) + n
                entry = plan.get(cid) or plan_for(cid)
                if entry is None:
                    self._catalog.count_problem("unknown_channel_messages", n)
                    continue
                ci, action = entry
                if action == _PASS:
                    yield ci, batch
                elif action == _CONVERT:
                    out = self._converted(ci, batch)
                    if out is not None:
                        yield ci, out
                elif action == _FOREIGN:
                    self._problems["foreign_messages_skipped"] += n

    @staticmethod
    def _action(ci: ChannelInfo, topic_set, include_foreign, convert_cdr: bool) -> int:
        """What the readers do with a channel's messages: not wanted (outside ``topic_set``), passed
        on, converted from cdr, or skipped as foreign (unless ``include_foreign`` accepts it)."""
        if topic_set is not None and ci.topic not in topic_set:
            return _NOT_WANTED
        if not ci.supported:
            wanted = include_foreign(ci) if callable(include_foreign) else include_foreign
            return _PASS if wanted else _FOREIGN
        return _CONVERT if ci.source_encoding == "cdr" and convert_cdr else _PASS

    def _converted(self, ci: ChannelInfo, batch: MessageBatch) -> MessageBatch | None:
        """A batch of cdr messages in the drive's own encoding (those that do not decode counted)."""
        kept = []
        for lt, data in batch.messages():
            out = self._cdr.convert(ci.id, self.schema(ci.id), data)
            if out is None:
                self._problems["bad_cdr"] += 1
            else:
                kept.append((ci.id, lt, out))
        return batches_of_messages(kept)[0] if kept else None

    def _batch_source(self) -> Iterator[list[MessageBatch]]:
        if self._summary is not None and self._index is not None:
            return self._index.file_order_batches(None)
        scan = RecordScan(self.path, self.size, self._catalog)
        return (batches_of_messages(item) for kind, item in scan.records() if kind == "messages")

    def _message_source(self, topic_set: set[str] | None, log_time_order: bool) -> Iterator[Message]:
        if self._summary is not None and self._index is not None:
            wanted = None
            if topic_set is not None:
                wanted = {cid for cid, ch in self._channels.items() if ch.topic in topic_set}
            return self._index.log_time_order(wanted) if log_time_order else self._index.file_order(wanted)
        scan = RecordScan(self.path, self.size, self._catalog)
        return (m for kind, item in scan.records() if kind == "messages" for m in item)

    # ---------------------------------------------------------------- per-channel times
    def log_time_range(self) -> tuple[int, int] | None:
        """First and last message log_time of the file [ns]: from the statistics, else the chunk
        indexes, else the per-channel ranges; None when there is no message."""
        st = self._summary.statistics if self._summary is not None else None
        if st is not None and st.message_count:
            return int(st.message_start_time), int(st.message_end_time)
        if self._summary is not None and self._summary.chunk_indexes:
            cis = self._summary.chunk_indexes
            return min(c.message_start_time for c in cis), max(c.message_end_time for c in cis)
        ranges = self.channel_time_ranges()
        if not ranges:
            return None
        return min(r[0] for r in ranges.values()), max(r[1] for r in ranges.values())

    def channel_time_ranges(self) -> dict[int, tuple[int, int]]:
        """First and last log_time per channel id: from the message indexes when the file has
        them (no decompression), else from a scan."""
        if self._summary is None or self._index is None:
            self._scan()
            return {cid: (self._first[cid], self._last[cid]) for cid in self._first}
        try:
            return self._index.times_from_message_indexes()
        except (OSError, ValueError, struct.error):  # damaged index: read the messages instead
            return self._index.times_by_reading()
