"""What every channel decoder is and gets: the per-drive context it shares with the other
decoders, and the tables and info it adds its results to."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, ClassVar

import pandas as pd

from evade.formats.decoders.channels import ChannelMap, channel_map
from evade.formats.mcap import ChannelInfo, DriveReader
from evade.formats.mcap.batches import MessageBatch
from evade.profile import Profile
from evade.runlog import RunLog


@dataclasses.dataclass
class DecodeContext:
    """One drive being read: where its decoders log, the profile, whether raw tables are wanted,
    and the decoders of this drive by name (``peer``: one decoder may feed another, as the ROS 2
    CAN decoder feeds socketcan)."""

    path: Path
    reader: DriveReader
    profile: Profile
    log: RunLog
    raw: bool = False
    channels: list[ChannelInfo] = dataclasses.field(default_factory=list)
    dbc_overrides: dict[str, str] = dataclasses.field(default_factory=dict)  # --dbc BUS=FILE
    decoders: dict[str, "ChannelDecoder"] = dataclasses.field(default_factory=dict)
    # messages skipped per topic (reported as "not part of the drive layout or no decoder")
    skipped: dict[str, int] = dataclasses.field(default_factory=dict)
    # container problems a decoder found (e.g. bad_cdr), added to the reader's
    problems: dict[str, int] = dataclasses.field(default_factory=dict)

    @functools.cached_property
    def feeds(self) -> ChannelMap:
        """Which topic feeds which table ([channels.topics] over the defaults by message type);
        built on first use, a ConfigError for a bad mapping or two sources of one table."""
        return channel_map(self.channels, self.profile, str(self.path), self.log)

    def peer(self, name: str) -> "ChannelDecoder":
        return self.decoders[name]

    def skip(self, topic: str, n: int = 1) -> None:
        self.skipped[topic] = self.skipped.get(topic, 0) + n


@dataclasses.dataclass
class DecodedTables:
    """What the decoders of one drive produce: canonical tables, raw tables (with ``raw``), the
    ``info`` sections (``ubx``, ``can``, ``ncom``...) and the GNSS clock (None without pulses)."""

    tables: dict[str, pd.DataFrame] = dataclasses.field(default_factory=dict)
    raw: dict[str, pd.DataFrame] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)
    clock: Any = None


class ChannelDecoder:
    """One decoder per encoding. :func:`~evade.formats.drive.open_drive` makes one instance of
    every registered decoder per drive (``__init__`` may check the profile and options and raise
    a ConfigError before any message is read), hands it the messages of the channels it reads
    (:meth:`accepts`, :meth:`add`), calls :meth:`end_of_messages` after the last one, and then
    :meth:`finish` in ``order`` to add its tables. A decoder counts what it has to skip, with a
    reason, in ``ctx.log`` (or its info section), and catches the errors it expects, never
    ``Exception``."""

    name: ClassVar[str] = ""
    order: ClassVar[int] = 100  # finish order: lower first (GNSS, whose clock the others use, first)

    def __init__(self, ctx: DecodeContext) -> None:
        self.ctx = ctx

    def accepts(self, channel: ChannelInfo) -> bool:
        """False: the channel's messages are skipped and counted (e.g. a CAN bus without DBC)."""
        return True

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        """One message of ``channel`` at logger time ``t`` [s]."""
        raise NotImplementedError

    def add_batch(self, channel: ChannelInfo, batch: MessageBatch) -> None:
        """The messages of one chunk of ``channel`` (:class:`~evade.formats.mcap.batches.MessageBatch`,
        in log-time order). By default :meth:`add` per message, at logger time
        ``log_time_ns * 1e-9``; a decoder of many small messages adds them at once instead."""
        for lt, data in batch.messages():
            self.add(channel, lt * 1e-9, data)

    def end_of_messages(self) -> None:
        """The last message has been added (flush what is buffered)."""

    def finish(self, out: DecodedTables) -> None:
        """Add this decoder's tables, raw tables and info to ``out``."""
