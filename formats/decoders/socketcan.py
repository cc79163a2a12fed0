"""``socketcan``: Linux ``struct can_frame``/``canfd_frame`` records (``/can/<bus>``) -> every
bus' messages decoded through its DBC (the drive's ``<bus>.dbc`` attachment or ``--dbc``), then
the profile's ``[signals]`` -> the canonical ``imu``, ``vehicle``, ``commands``, ``correvit``.

Frames are decoded in blocks of :data:`CAN_BLOCK_FRAMES`, and without ``raw`` only the messages
and signals the profile maps are kept, so that a one-hour drive never holds its raw bytes, parsed
frames and decoded signals all at once. Frames with ids the DBC does not know are counted and
named; a bus without DBC is skipped with a warning (an error when the profile maps a signal on it).
"""

from __future__ import annotations

import difflib
from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.errors import ConfigError, FormatError
from evade.formats import can as can_fmt
from evade.formats.decoders.base import ChannelDecoder, DecodedTables, DecodeContext
from evade.formats.decoders.payloads import Payloads
from evade.formats.decoders.registry import register
from evade.formats.decoders.signals import canonical_from_signals
from evade.formats.heap import return_free_memory
from evade.formats.mcap import ChannelInfo
from evade.formats.mcap.batches import MessageBatch
from evade.frames import frame_of_pieces
from evade.runlog import Event, RunLog

STAGE = "formats.drive"
# Frames are decoded in blocks of this many (see the module docstring).
CAN_BLOCK_FRAMES = 100_000


def bus_of(topic: str) -> str:
    """The bus name of a CAN channel: ``/can/<bus>``, or the topic itself (ROS 2 bags)."""
    return topic.split("/", 2)[2] if topic.startswith("/can/") and len(topic) > 5 else topic.strip("/")


def format_can_id(key: int) -> str:
    """(id | IDE << 32) as a user reads it: 0x7FF standard, 0x18EBFF00 (ext) extended."""
    can_id, ext = key & 0xFFFFFFFF, key >> 32
    return f"0x{can_id:08X} (ext)" if ext else f"0x{can_id:03X}"


def merge_block_log(log: RunLog, block_log: RunLog) -> None:
    """The events of a bus decoded in several blocks, once per kind: the first block's message,
    saying how many blocks had it (the counters hold the totals)."""
    log.counters.update(block_log.counters)
    groups: dict[tuple, list[Event]] = {}
    for ev in block_log.events:
        groups.setdefault((ev.stage, ev.level, ev.key or ev.message), []).append(ev)
    for evs in groups.values():
        ev = evs[0]
        if len(evs) > 1:
            ev = Event(ev.stage, ev.level, f"{ev.message} (in the first of {len(evs)} decode blocks; "
                                           f"totals: counter {ev.key})", ev.t, ev.key)
        log.events.append(ev)


def load_dbcs(reader: Any, buses: set[str], overrides: Mapping[str, str], log: RunLog) -> dict[str, Any]:
    """bus -> DBC: from ``--dbc`` (overrides) or the drive's ``<bus>.dbc`` attachment."""
    dbcs: dict[str, Any] = {}
    for bus in sorted(buses | set(overrides)):
        if bus in overrides:
            p = Path(overrides[bus])
            if not p.is_file():
                raise ConfigError(f"--dbc {bus}={p}: " + ("not a file (expected a DBC file)" if p.exists() else "no such file"))
            dbcs[bus] = can_fmt.load_dbc(p.read_bytes(), name=str(p))   # bytes: load_dbc falls back to cp1252
            log.info(STAGE, f"bus '{bus}': DBC from {p} (command line)")
        elif f"{bus}.dbc" in reader.attachments:
            try:
                text = bytes(reader.attachments[f"{bus}.dbc"])
            except FormatError as exc:  # CRC mismatch or a damaged record
                raise FormatError(f"{exc}; give the DBC with --dbc {bus}=FILE") from None
            dbcs[bus] = can_fmt.load_dbc(text, name=f"{reader.path}:{bus}.dbc")
    return dbcs


def _check_buses(ctx: DecodeContext, bus_topic: Mapping[str, str], dbcs: Mapping[str, Any]) -> None:
    """A bus the profile maps but the drive lacks (legitimate: no test rig; or a typo), and a bus
    of the drive without DBC (an error when the profile maps a signal on it)."""
    buses, profile, log = set(bus_topic), ctx.profile, ctx.log
    mapped_buses = {spec["bus"] for spec in profile["signals"].values()}
    if buses:
        for bus in sorted(mapped_buses - buses - set(ctx.dbc_overrides)):
            names = sorted(n for n, spec in profile["signals"].items() if spec["bus"] == bus)
            close = difflib.get_close_matches(bus, sorted(buses), n=1, cutoff=0.6)
            msg = (f"signals.{names[0]}{f' (+{len(names) - 1} more)' if len(names) > 1 else ''}: bus '{bus}' is not "
                   f"in the drive (CAN channels: {', '.join(bus_topic[b] for b in sorted(buses))})")
            if close:
                log.warning(STAGE, f"{msg}; did you mean bus = '{close[0]}'?", key="signal_bus_absent")
            else:
                log.info(STAGE, msg, key="signal_bus_absent")
    for bus in sorted(buses):
        if bus not in dbcs:
            if bus in mapped_buses:
                raise ConfigError(f"{ctx.path}: channel {bus_topic[bus]} has no DBC (no attachment '{bus}.dbc');"
                                  f" give one with --dbc {bus}=FILE")
            log.warning(STAGE, f"channel {bus_topic[bus]}: no DBC attached and no profile signal on it; skipped",
                        key="bus_without_dbc")


def _mapped(profile: Any, dbcs: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], set[str]]]:
    """Per bus the frame ids of the messages the profile maps, and per (bus, message) the
    signals it must keep (without raw the others are dropped per block)."""
    needed_ids: dict[str, np.ndarray] = {}
    needed_signals: dict[tuple[str, str], set[str]] = defaultdict(lambda: {"t"})
    for _name, spec in profile["signals"].items():
        needed_signals[spec["bus"], spec["message"]].update(s for s in (spec["signal"], spec["sign_signal"]) if s)
        db = dbcs.get(spec["bus"])
        if db is None:
            continue
        try:
            fid = db.get_message_by_name(spec["message"]).frame_id
        except KeyError:
            continue  # reported with the signal's name in canonical_from_signals
        needed_ids[spec["bus"]] = np.union1d(needed_ids.get(spec["bus"], np.empty(0, np.uint32)),
                                             np.array([fid], np.uint32))
    return needed_ids, needed_signals


class SocketcanDecoder(ChannelDecoder):
    name = "socketcan"
    order = 20

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        # the bus of a CAN channel as add() names it: /can/<bus>, else the topic
        self.bus_topic = {self.bus(c.topic): c.topic for c in ctx.channels
                          if c.message_encoding == "socketcan" and not ctx.feeds.ignored(c.topic)}
        buses = set(self.bus_topic)
        for bus in sorted(set(ctx.dbc_overrides) - buses):
            close = difflib.get_close_matches(bus, sorted(buses), n=1, cutoff=0.6)
            raise ConfigError(f"--dbc {bus}={ctx.dbc_overrides[bus]}: {ctx.path} has no CAN bus '{bus}' (its buses: "
                              + (", ".join(sorted(buses)) if buses else "none") + ")"
                              + (f"; did you mean --dbc {close[0]}=...?" if close else ""))
        self.dbcs = load_dbcs(ctx.reader, buses, ctx.dbc_overrides, ctx.log)
        _check_buses(ctx, self.bus_topic, self.dbcs)
        self.needed_ids, self.needed_signals = _mapped(ctx.profile, self.dbcs)
        # (id | IDE << 32) of every DBC message per bus, and what the mapped-only decode skips unseen
        self.dbc_keys = {bus: np.array(sorted(int(m.frame_id) | (int(bool(m.is_extended_frame)) << 32)
                                              for m in db.messages), np.int64) for bus, db in self.dbcs.items()}
        self.blocks: dict[str, Payloads] = defaultdict(Payloads)
        self.frames_in_block: dict[str, int] = defaultdict(int)
        self.parts: dict[str, dict[str, list[pd.DataFrame]]] = defaultdict(lambda: defaultdict(list))
        self.frame_counts: dict[str, int] = defaultdict(int)
        self.unknown_frames: dict[str, int] = defaultdict(int)
        self.unknown_ids: dict[str, set[int]] = defaultdict(set)
        self.bus_logs: dict[str, RunLog] = defaultdict(RunLog)  # per bus, merged once all blocks are decoded

    def bus(self, topic: str) -> str:
        """The bus of a CAN topic: the channel map's can:<bus> (channels.topics, or a ROS 2
        topic's last segment), else :func:`bus_of`."""
        return self.ctx.feeds.bus(topic) or bus_of(topic)

    def accepts(self, channel: ChannelInfo) -> bool:
        return self.bus(channel.topic) in self.dbcs

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        bus = self.bus(channel.topic)
        self.blocks[bus].append(t, data)
        self.frames_in_block[bus] += max(1, len(data) // 16)
        if self.frames_in_block[bus] >= CAN_BLOCK_FRAMES:
            self._flush(bus)

    def add_batch(self, channel: ChannelInfo, batch: MessageBatch) -> None:
        """:meth:`add` of each message, with the blocks flushed after the same messages."""
        bus = self.bus(channel.topic)
        frames = np.maximum(1, (batch.ends - batch.starts) // 16)
        done, n = 0, len(batch)
        while done < n:
            room = CAN_BLOCK_FRAMES - self.frames_in_block[bus]
            cum = np.cumsum(frames[done:])
            k = int(np.searchsorted(cum, room, side="left"))   # the message that fills the block
            stop = min(n, done + k + 1)
            self.blocks[bus].extend(batch, done, stop)
            self.frames_in_block[bus] += int(cum[stop - done - 1])
            done = stop
            if self.frames_in_block[bus] >= CAN_BLOCK_FRAMES:
                self._flush(bus)

    def _flush(self, bus: str) -> None:
        chunk = self.blocks.pop(bus, None)
        self.frames_in_block[bus] = 0
        if chunk is None or not len(chunk) or bus not in self.dbcs:
            return
        frames = can_fmt.parse_socketcan_buffer(*chunk.arrays())
        del chunk
        self.frame_counts[bus] += len(frames.t)
        raw = self.ctx.raw
        if not raw:  # only the messages the profile maps: a one-hour drive stays within memory
            # ids the DBC does not know are counted here, as decode() counts them with raw
            key = frames.can_id.astype(np.int64) | (frames.is_extended.astype(np.int64) << 32)
            unk = ~np.isin(key, self.dbc_keys[bus]) & ~frames.is_error & ~frames.is_remote
            if unk.any():
                self.unknown_frames[bus] += int(unk.sum())
                self.unknown_ids[bus].update(np.unique(key[unk]).tolist())
            frames = frames.take(np.isin(frames.can_id, self.needed_ids.get(bus, np.empty(0, np.uint32))))
        source = self.bus_topic.get(bus, f"/can/{bus}")
        for msg, df in can_fmt.decode(self.dbcs[bus], frames, self.bus_logs[bus], source=source).items():
            if not raw:
                keep = self.needed_signals[bus, msg]
                attrs = dict(df.attrs)
                df = pd.DataFrame({c: df[c].to_numpy() for c in df.columns if c in keep}, copy=False)
                df.attrs.update(attrs)
            self.parts[bus][msg].append(df)

    def end_of_messages(self) -> None:
        for bus in list(self.blocks):
            self._flush(bus)
        for bus_log in self.bus_logs.values():
            merge_block_log(self.ctx.log, bus_log)

    def finish(self, out: DecodedTables) -> None:
        log = self.ctx.log
        decoded: dict[str, dict[str, pd.DataFrame]] = {}
        for bus, msgs in self.parts.items():
            decoded[bus] = {}
            for m in list(msgs):
                decoded[bus][m] = concat_parts(msgs.pop(m))   # the blocks go as the message is joined
            if self.ctx.raw:
                for m, df in decoded[bus].items():
                    out.raw[f"can_{bus}_{m}"] = df
        self.parts.clear()
        for bus, n_unk in sorted(self.unknown_frames.items()):
            ids = sorted(self.unknown_ids[bus])
            shown = ", ".join(format_can_id(k) for k in ids[:8])
            log.count("can.unknown_id_frames", n_unk)
            log.warning("formats.can", f"{self.bus_topic.get(bus, '/can/' + bus)}: {n_unk} frames with {len(ids)} ids "
                        f"not in the DBC skipped: {shown}{f' (+{len(ids) - 8} more)' if len(ids) > 8 else ''}",
                        key="can.unknown_id_frames")
        messages = {bus: {m: len(df) for m, df in msgs.items()} for bus, msgs in decoded.items()}
        # each signal goes once converted, each message once its last table is built (not with
        # raw: out.raw holds the same frames)
        out.tables.update(canonical_from_signals(self.ctx.profile, decoded, self.dbcs, log, consume=not self.ctx.raw))
        out.info["can"] = {bus: {"frames": self.frame_counts[bus],
                                 "messages": messages.get(bus, {}),
                                 "unknown_id_frames": self.unknown_frames.get(bus, 0)}
                           for bus in sorted(self.bus_topic)}
        del decoded  # the canonical tables hold what is needed (raw tables the rest with raw)
        return_free_memory()


def concat_parts(parts: list[pd.DataFrame]) -> pd.DataFrame:
    """The decoded blocks of one CAN message as one table, in log-time order, built column by
    column so that the blocks are freed as their columns are joined (pd.concat would hold all
    blocks and the result at once)."""
    attrs = dict(parts[0].attrs)
    # the heap trimmed after each column: the blocks' small holes cannot hold the next one
    df = frame_of_pieces(parts, joined=return_free_memory)
    df.attrs.update(attrs)
    t = df["t"].to_numpy()
    if len(t) > 1 and (np.diff(t) < 0).any():  # the file had this bus out of log-time order
        attrs = dict(df.attrs)
        df = df.iloc[np.argsort(t, kind="stable")].reset_index(drop=True)
        df.attrs.update(attrs)
    return df


register(SocketcanDecoder, encodings=("socketcan",))
