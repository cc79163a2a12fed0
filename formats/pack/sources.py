"""The raw files ``evade pack`` reads, each on its own clock: a u-blox capture (GPS time from
NAV-PVT iTOW/week), an OxTS NCOM log (GPS time from its packets), CAN traces (the logger's
absolute clock, usually its UTC wall clock) with the bus of each channel."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.errors import ConfigError, FormatError
from evade.timesync import WEEK_S

NS = 1_000_000_000


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# UBX capture
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class UbxCapture:
    """A bare UBX byte stream cut at UBX frame boundaries into one chunk per navigation epoch;
    ``gps_ns``: the epoch's validity time (NAV-PVT iTOW/week) as GPS ns since 1980-01-06."""

    path: Path
    chunks: tuple[bytes, ...]
    gps_ns: np.ndarray            # int64, one per chunk, nondecreasing
    gnss: pd.DataFrame            # the canonical gnss table + gps_s (GPS seconds of each epoch)
    counts: dict[str, int]
    problems: dict[str, int]


def _weeks_filled(itow: np.ndarray, week: np.ndarray, path: Path) -> np.ndarray:
    """Weeks of the NAV-PVT epochs; epochs without one get the week that puts them nearest the
    epochs with one (a capture without any week is an error)."""
    known = week >= 0
    if not known.any():
        raise FormatError(f"{path}: no GPS week in the capture (NAV-PVT without valid date, no NAV-TIMEGPS or "
                          "NAV-SOL): the epochs cannot be put on GPS time; enable NAV-TIMEGPS on the receiver")
    ref = float(np.median(week[known] * WEEK_S + itow[known]))
    return np.where(known, week, np.rint((ref - itow) / WEEK_S).astype(np.int64))


def _epoch_cuts(pvt_offsets: np.ndarray, n_bytes: int) -> np.ndarray:
    """Byte offsets where the chunks start and the end: a chunk per NAV-PVT frame, from it to the
    next one (frames after a NAV-PVT belong to its epoch; bytes before the first to the first)."""
    cuts = pvt_offsets.astype(np.int64).copy()
    cuts[0] = 0
    return np.r_[cuts, n_bytes]


def read_ubx(path: Path) -> UbxCapture:
    from evade.formats import ubx

    data = path.read_bytes()
    res = ubx.decode_ubx(data)
    pvt = res.messages.get("NAV-PVT")
    if pvt is None or pvt.empty:
        seen = ", ".join(f"{k} x{v}" for k, v in sorted(res.counts.items(), key=lambda kv: -kv[1])[:5]) or "none"
        raise FormatError(f"{path}: no NAV-PVT frame in {len(data)} bytes (UBX frames seen: {seen}); evade pack needs "
                          "NAV-PVT for the GPS time of each epoch")
    gnss = ubx.gnss_table(res)
    itow = gnss["itow"].to_numpy(np.float64)
    week = _weeks_filled(itow, gnss["week"].to_numpy(np.int64), path)
    gps_ns_pvt = week * (int(WEEK_S) * NS) + np.rint(itow * 1e9).astype(np.int64)
    gnss = gnss.assign(week=week, gps_s=gps_ns_pvt / 1e9)
    offsets = pvt["offset"].to_numpy(np.int64)
    order = np.argsort(offsets, kind="stable")
    cuts = _epoch_cuts(offsets[order], len(data))
    chunk_ns = np.maximum.accumulate(gps_ns_pvt[order])   # a repeated/late epoch never goes back in time
    chunks = tuple(data[a:b] for a, b in zip(cuts[:-1], cuts[1:]))
    return UbxCapture(path, chunks, chunk_ns, gnss, dict(res.counts), dict(res.problems))


# --------------------------------------------------------------------------------------------
# NCOM
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class NcomLog:
    """A bare NCOM file as its 72-byte packets, each at its GPS time (packets without a data row,
    e.g. status-only ones, at the time of the packet before); packets before the first GPS time
    are dropped (``dropped``)."""

    path: Path
    packets: np.ndarray           # (N, 72) uint8
    gps_ns: np.ndarray            # int64, one per packet
    reference: pd.DataFrame       # the canonical reference table, gps_time_s
    dropped: int
    problems: dict[str, int]


def read_ncom(path: Path) -> NcomLog:
    from evade.formats import ncom

    data = path.read_bytes()
    buf = np.frombuffer(data, np.uint8)
    starts = ncom.packet_starts(buf)
    if starts.size == 0:
        raise FormatError(f"{path}: no NCOM packet in {len(data)} bytes (expected 72-byte packets with sync 0xE7)")
    # one "chunk" ending at each packet's end, stamped with the packet's start (in ns, so the
    # decoder sees a continuous stream, no logger gap): a row's t is then the packet's offset
    ends = np.unique(np.r_[starts + ncom.PACKET_LENGTH, buf.size])
    dec = ncom.NcomDecoder()
    dec.feed_buffer(buf, ends, np.r_[starts, buf.size].astype(np.float64)[: ends.size] * 1e-9)
    res = dec.finish()
    table = res.table
    row_start = np.rint(table["t"].to_numpy(np.float64) * 1e9).astype(np.int64)
    gps_s = table["gps_time_s"].to_numpy(np.float64)
    ok = np.isfinite(gps_s)
    idx = np.searchsorted(starts, row_start[ok])
    t_pkt = np.full(starts.size, -1, np.int64)
    t_pkt[idx] = np.rint(gps_s[ok] * 1e9).astype(np.int64)
    have = t_pkt >= 0
    if not have.any():
        raise FormatError(f"{path}: {starts.size} NCOM packets but none with a GPS time (no status channel 0 "
                          "with the GPS minute): the log cannot be put on GPS time")
    first = int(np.argmax(have))
    filled = np.maximum.accumulate(np.where(have, t_pkt, np.iinfo(np.int64).min))[first:]
    packets = buf[starts[first:, None] + np.arange(ncom.PACKET_LENGTH)]
    ref = table.loc[ok].reset_index(drop=True)
    return NcomLog(path, packets, filled, ref, first, dict(res.problems))


# --------------------------------------------------------------------------------------------
# CAN traces
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BusAssignment:
    """``--bus FILE[:CHANNEL]=BUS``: the frames of a CAN file (one channel of it) belong to BUS."""

    file: str
    channel: str | None
    bus: str


def parse_bus_option(item: str) -> BusAssignment:
    if "=" not in item:
        raise ConfigError(f"--bus {item}: expected FILE[:CHANNEL]=BUS, e.g. trace.blf:1=vehicle")
    left, bus = item.rsplit("=", 1)
    file, channel = (left.rsplit(":", 1) + [None])[:2] if ":" in left else (left, None)
    if not bus.strip() or not file.strip():
        raise ConfigError(f"--bus {item}: expected FILE[:CHANNEL]=BUS, e.g. trace.blf:1=vehicle")
    return BusAssignment(file.strip(), channel.strip() if channel else None, bus.strip())


@dataclasses.dataclass(frozen=True)
class CanTrace:
    """One CAN log file: its frames per bus, timestamps on the file's absolute clock [s, Unix]."""

    path: Path
    kind: str
    buses: dict[str, Any]         # bus -> Frames
    problems: dict[str, int]

    @property
    def name(self) -> str:
        return self.path.name

    def t0_unix(self) -> float:
        return float(min(float(f.t.min()) for f in self.buses.values() if len(f)))


def _matches_file(given: str, path: Path) -> bool:
    g = Path(given)
    return g.name == path.name if len(g.parts) == 1 else g.resolve() == path.resolve()


def _bus_of_channel(path: Path, channel: str, n_channels: int, assignments: list[BusAssignment],
                    dbc_buses: list[str]) -> str | None:
    """The bus of one channel of a CAN file: --bus FILE:CHANNEL, then --bus FILE, then the file's
    stem when it names a bus (vehicle.blf), then the only --dbc bus for a one-channel file."""
    for a in assignments:
        if _matches_file(a.file, path) and a.channel is not None and a.channel == channel:
            return a.bus
    for a in assignments:
        if _matches_file(a.file, path) and a.channel is None:
            return a.bus
    if n_channels <= 1 and path.name.split(".")[0] in dbc_buses:
        return path.name.split(".")[0]
    if n_channels <= 1 and len(dbc_buses) == 1:
        return dbc_buses[0]
    return None


def read_can_trace(path: Path, assignments: list[BusAssignment], dbc_buses: list[str]) -> CanTrace:
    from evade.formats.can import read_can_log
    from evade.formats.sniff import can_log_kind

    kind = can_log_kind(path)
    frames = read_can_log(path, kind=kind, absolute_time=True)
    if len(frames) == 0:
        raise FormatError(f"{path}: no CAN frame in the file")
    seen = frames.channels() or {"": len(frames)}
    for a in assignments:
        if _matches_file(a.file, path) and a.channel is not None and a.channel not in seen:
            raise ConfigError(f"--bus {a.file}:{a.channel}={a.bus}: {path} has no channel {a.channel!r} (it has "
                              f"{', '.join(repr(c) for c in seen)})")
    buses: dict[str, list[np.ndarray]] = {}
    chan = frames.channel.astype(str) if frames.channel is not None else np.full(len(frames), "", object)
    for ch, n in seen.items():
        bus = _bus_of_channel(path, ch, len(seen), assignments, dbc_buses)
        if bus is None:
            what = f"channel {ch!r}" if ch else "the file"
            raise ConfigError(f"{path}: CAN {what} ({n} frames) has no bus: give --bus {path.name}"
                              f"{':' + ch if ch else ''}=BUS (buses with a DBC: {', '.join(dbc_buses) or 'none'})")
        if bus not in dbc_buses:
            raise ConfigError(f"{path}: bus {bus!r} has no DBC: give --dbc {bus}=FILE")
        buses.setdefault(bus, []).append(np.flatnonzero(chan == ch) if ch else np.arange(len(frames)))
    by_bus = {bus: frames.take(np.sort(np.concatenate(ix))) for bus, ix in buses.items()}
    return CanTrace(path, kind, by_bus, dict(frames.problems))


def check_dbc_matches(bus: str, dbc_name: str, db: Any, frames_by_source: Mapping[str, Any]) -> None:
    """A DBC must describe at least one frame id seen on its bus (else it is the wrong DBC)."""
    ids: set[int] = set()
    for frames in frames_by_source.values():
        ids.update(int(i) for i in np.unique(frames.can_id))
    known = {int(m.frame_id) for m in db.messages}
    if ids and not ids & known:
        shown = ", ".join(f"0x{i:X}" for i in sorted(ids)[:8]) + (", ..." if len(ids) > 8 else "")
        raise ConfigError(f"--dbc {bus}={dbc_name}: the DBC describes none of the {len(ids)} frame ids seen on bus "
                          f"{bus!r} ({shown}); wrong DBC or wrong --bus?")
