"""``pack_drive``: raw files -> one drive MCAP in evade's layout on a GPS time base."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from evade.errors import ConfigError
from evade.formats.pack import clocks
from evade.formats.pack.sources import (NS, BusAssignment, CanTrace, NcomLog, UbxCapture, check_dbc_matches,
                                        read_can_trace, read_ncom, read_ubx, sha256_of)
from evade.runlog import RunLog

STAGE = "formats.pack"


@dataclasses.dataclass(frozen=True)
class PackRequest:
    """What ``evade pack`` was asked: the raw files, the DBC per bus, the bus of CAN channels,
    the profile, offsets fixed by hand (source name -> s), a pulse log and the search range."""

    sources: tuple[Path, ...]
    output: Path
    dbcs: Mapping[str, Path] = dataclasses.field(default_factory=dict)
    buses: tuple[BusAssignment, ...] = ()
    profile: Path | None = None
    offsets: Mapping[str, float] = dataclasses.field(default_factory=dict)
    pps: Path | None = None
    pps_source: str | None = None
    formats: Mapping[str, str] = dataclasses.field(default_factory=dict)   # file name -> ubx|can|ncom
    max_lag_s: float = 2.0
    force: bool = False


@dataclasses.dataclass
class PackResult:
    output: Path
    gps_time_at_log_zero_s: int
    sources: list[dict[str, Any]]
    offsets: list[dict[str, Any]]
    channels: dict[str, int]
    log: RunLog

    def as_dict(self) -> dict[str, Any]:
        return {"output": str(self.output), "gps_time_at_log_zero_s": self.gps_time_at_log_zero_s,
                "sources": self.sources, "clock_offsets": self.offsets, "channels": self.channels,
                "warnings": [e.format() for e in self.log.warnings()]}


@dataclasses.dataclass
class _Inputs:
    ubx: list[UbxCapture] = dataclasses.field(default_factory=list)
    ncom: list[NcomLog] = dataclasses.field(default_factory=list)
    can: list[CanTrace] = dataclasses.field(default_factory=list)
    kinds: dict[Path, str] = dataclasses.field(default_factory=dict)


def _kind_of(path: Path, req: PackRequest) -> str:
    from evade.formats.sniff import sniff_format

    kind = req.formats.get(path.name) or req.formats.get(str(path)) or sniff_format(
        path, hint="give --format FILE=ubx|can|ncom")
    if kind == "mcap":
        raise ConfigError(f"{path}: an MCAP drive; evade pack assembles a drive from raw files (UBX capture .ubx, "
                          "CAN logs .blf/.asc/.trc/candump .log, OxTS .ncom); `evade replay` reads the MCAP itself")
    if kind not in ("ubx", "can", "ncom"):
        raise ConfigError(f"--format {path.name}={kind}: expected ubx, can or ncom")
    return kind


def _read_inputs(req: PackRequest) -> _Inputs:
    got = _Inputs()
    dbc_buses = sorted(req.dbcs)
    for path in req.sources:
        if not path.is_file():
            raise ConfigError(f"{path}: no such file")
        kind = got.kinds[path] = _kind_of(path, req)
        if kind == "ubx":
            got.ubx.append(read_ubx(path))
        elif kind == "ncom":
            got.ncom.append(read_ncom(path))
        else:
            got.can.append(read_can_trace(path, list(req.buses), dbc_buses))
    if not got.ubx and not got.ncom:
        raise ConfigError("evade pack needs a GPS-timed source for the time base: a UBX capture (.ubx) or an "
                          "OxTS NCOM log (.ncom)")
    for a in req.buses:
        if not any(path.name == Path(a.file).name for path in req.sources):
            raise ConfigError(f"--bus {a.file}{':' + a.channel if a.channel else ''}={a.bus}: {a.file} is not "
                              "one of the SOURCES")
    names = [p.name for p in req.sources]
    for name in req.offsets:
        if name not in names and name not in map(str, req.sources):
            raise ConfigError(f"--offset {name}=...: not one of the SOURCES ({', '.join(names)})")
    return got


def _load_dbcs(req: PackRequest, got: _Inputs) -> dict[str, Any]:
    from evade.formats.can import load_dbc

    dbcs = {}
    used = {bus for tr in got.can for bus in tr.buses}
    for bus, path in req.dbcs.items():
        if not Path(path).is_file():
            raise ConfigError(f"--dbc {bus}={path}: no such file (expected a DBC file)")
        if bus not in used:
            raise ConfigError(f"--dbc {bus}={path}: no CAN file channel is on bus {bus!r} "
                              f"(buses of the CAN files: {', '.join(sorted(used)) or 'none'}); see --bus")
        dbcs[bus] = load_dbc(Path(path).read_bytes(), name=str(path))
        check_dbc_matches(bus, str(path), dbcs[bus], {tr.name: tr.buses[bus] for tr in got.can if bus in tr.buses})
    return dbcs


def _profile(req: PackRequest):
    from evade.profile import load_profile

    return load_profile((req.profile,) if req.profile else ())


def _can_tables(trace: CanTrace, dbcs: Mapping[str, Any], profile: Any, log: RunLog) -> dict[str, Any]:
    """The canonical CAN-borne tables (imu, vehicle, ...) one trace gives through the profile."""
    from evade.formats.can import decode
    from evade.formats.decoders.signals import canonical_from_signals

    decoded = {bus: decode(dbcs[bus], frames, log, source=str(trace.path)) for bus, frames in trace.buses.items()}
    return canonical_from_signals(profile, decoded, {b: dbcs[b] for b in trace.buses}, log)


def _provisional_zero_s(got: _Inputs) -> float:
    firsts = [u.gps_ns[0] / NS for u in got.ubx] + [n.gps_ns[0] / NS for n in got.ncom]
    return float(np.floor(min(firsts) / 60.0) * 60.0)


def _utc_text(gps_s: float) -> str:
    import datetime

    from evade.timesync import GPS_EPOCH_UNIX_S, leap_seconds_at_gps

    unix = gps_s + GPS_EPOCH_UNIX_S - int(leap_seconds_at_gps(gps_s))
    return datetime.datetime.fromtimestamp(unix, datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S UTC")


def _check_overlap(trace: CanTrace, coarse_s: float, got: _Inputs, max_lag_s: float) -> None:
    """A trace whose clock puts it beside the GPS-timed sources cannot be cross-correlated: say so
    (a wrong logger clock or time zone, e.g. an .asc date in another zone than this machine's)."""
    t0 = trace.t0_unix() + coarse_s
    t1 = max(float(f.t.max()) for f in trace.buses.values() if len(f)) + coarse_s
    g0 = min([u.gps_ns[0] / NS for u in got.ubx] + [n.gps_ns[0] / NS for n in got.ncom])
    g1 = max([u.gps_ns[-1] / NS for u in got.ubx] + [n.gps_ns[-1] / NS for n in got.ncom])
    if t0 > g1 + max_lag_s or t1 < g0 - max_lag_s:
        raise ConfigError(f"{trace.name}: its clock puts it at {_utc_text(t0)} .. {_utc_text(t1)}, the GPS-timed "
                          f"sources are at {_utc_text(g0)} .. {_utc_text(g1)}: no overlap to align on (wrong "
                          f"logger clock or time zone?); give --offset {trace.name}=SECONDS")


def _source_offsets(req: PackRequest, got: _Inputs, dbcs: Mapping[str, Any], profile: Any,
                    log: RunLog) -> dict[str, clocks.SourceOffset]:
    """The offset of every CAN trace: by hand, from pulses, or estimated."""
    zero = _provisional_zero_s(got)
    refs = clocks.reference_series([(u.path.name, u.gnss) for u in got.ubx],
                                   [(n.path.name, n.reference) for n in got.ncom], zero)
    gps_names = [u.path.name for u in got.ubx] + [n.path.name for n in got.ncom]
    out = {}
    for tr in got.can:
        coarse = clocks.coarse_gps_minus_unix_s(tr.t0_unix())
        hand = req.offsets.get(tr.name, req.offsets.get(str(tr.path)))
        if hand is not None:
            out[tr.name] = clocks.SourceOffset(tr.name, float(hand), None, "set by hand", coarse)
            continue
        if req.pps is not None and (req.pps_source in (None, tr.name) and (req.pps_source or len(got.can) == 1)):
            off = clocks.offsets_from_pulses(clocks.read_pulse_log(req.pps), coarse, req.pps)
            out[tr.name] = clocks.SourceOffset(tr.name, off, None, "pulses", coarse)
            continue
        _check_overlap(tr, coarse, got, req.max_lag_s)
        series = clocks.can_series(tr.name, _can_tables(tr, dbcs, profile, log), coarse - zero)
        out[tr.name] = clocks.estimate_source_offset(tr.name, refs, series, coarse, req.max_lag_s, gps_names)
    return out


def _can_log_ns(trace: CanTrace, off: clocks.SourceOffset, zero_s: int) -> dict[str, np.ndarray]:
    """Log time [ns] of every frame of a trace, per bus: file time + coarse + offset - zero."""
    shift = off.coarse_gps_minus_file_s - zero_s + off.offset_s
    return {bus: np.rint((f.t + shift) * 1e9).astype(np.int64) for bus, f in trace.buses.items()}


def _zero_s(got: _Inputs, offsets: Mapping[str, clocks.SourceOffset]) -> int:
    """gps_time_at_log_zero_s: the whole GPS minute at or before the first sample of any source."""
    firsts = [u.gps_ns[0] / NS for u in got.ubx] + [n.gps_ns[0] / NS for n in got.ncom]
    for tr in got.can:
        o = offsets[tr.name]
        firsts.append(tr.t0_unix() + o.coarse_gps_minus_file_s + o.offset_s)
    return int(np.floor(min(firsts) / 60.0) * 60)


@dataclasses.dataclass(frozen=True)
class _Messages:
    """Every message to write: per stream its topic and payloads; in log-time order the log time
    [ns], the stream and the payload's index in it."""

    topics: list[str]
    payloads: list[list[bytes]]
    log_ns: np.ndarray
    stream: np.ndarray
    index: np.ndarray


def _messages(got: _Inputs, offsets: Mapping[str, clocks.SourceOffset], zero_s: int) -> _Messages:
    """Every message of every source, in log-time order (stable across sources)."""
    from evade.formats.can import Frames, to_socketcan

    topics: list[str] = []
    times: list[np.ndarray] = []
    payloads: list[list[bytes]] = []
    zero_ns = zero_s * NS
    for u in got.ubx:
        topics.append("/gnss/ubx")
        times.append(u.gps_ns - zero_ns)
        payloads.append(list(u.chunks))
    for n in got.ncom:
        topics.append("/oxts/ncom")
        times.append(n.gps_ns - zero_ns)
        payloads.append([p.tobytes() for p in n.packets])
    per_bus: dict[str, list[tuple[np.ndarray, Any]]] = {}
    for tr in got.can:
        for bus, t_ns in _can_log_ns(tr, offsets[tr.name], zero_s).items():
            per_bus.setdefault(bus, []).append((t_ns, tr.buses[bus]))
    for bus, parts in sorted(per_bus.items()):
        frames = Frames.concat([dataclasses.replace(f, t=t_ns.astype(np.float64), channel=None)
                                for t_ns, f in parts])
        recs = to_socketcan(frames)                 # one payload per distinct log time
        topics.append(f"/can/{bus}")
        times.append(np.array([int(t) for t, _ in recs], np.int64))
        payloads.append([b for _, b in recs])
    which = np.concatenate([np.full(len(t), i) for i, t in enumerate(times)])
    idx = np.concatenate([np.arange(len(t)) for t in times])
    t_all = np.concatenate(times)
    order = np.lexsort((idx, which, t_all))
    return _Messages(topics, payloads, t_all[order], which[order], idx[order])


def _metadata(req: PackRequest, got: _Inputs, offsets: Mapping[str, clocks.SourceOffset], zero_s: int,
              sources: list[dict[str, Any]]) -> dict[str, str]:
    return {"time_base": "gps", "gps_time_at_log_zero_s": f"{float(zero_s):.1f}", "gnss_arrival": "unknown",
            "packed": "true", "simulated": "false",
            "sources": json.dumps(sources, sort_keys=True),
            "clock_offsets": json.dumps([o.as_dict() for o in offsets.values()], sort_keys=True)}


def _source_list(req: PackRequest, got: _Inputs, dbcs: Mapping[str, Any]) -> list[dict[str, Any]]:
    out = []
    for path in req.sources:
        d: dict[str, Any] = {"file": path.name, "kind": got.kinds[path], "sha256": sha256_of(path)}
        tr = next((t for t in got.can if t.path == path), None)
        if tr is not None:
            d["buses"] = sorted(tr.buses)
        out.append(d)
    for bus, path in sorted(req.dbcs.items()):
        out.append({"file": Path(path).name, "kind": "dbc", "bus": bus, "sha256": sha256_of(Path(path))})
    if req.profile is not None:
        out.append({"file": req.profile.name, "kind": "profile", "sha256": sha256_of(req.profile)})
    if req.pps is not None:
        out.append({"file": req.pps.name, "kind": "pps", "sha256": sha256_of(req.pps)})
    return out


def _pulse_log_ns(req: PackRequest, got: _Inputs, offsets: Mapping[str, clocks.SourceOffset],
                  zero_s: int) -> np.ndarray | None:
    """The --pps edges on the drive's log time (on the named trace's clock, else the only trace's)."""
    if req.pps is None:
        return None
    name = req.pps_source or (got.can[0].name if len(got.can) == 1 else None)
    if name is None or name not in offsets:
        raise ConfigError(f"--pps {req.pps}: say on which CAN trace's clock the edges are (--pps FILE:SOURCE; "
                          f"traces: {', '.join(t.name for t in got.can) or 'none'})")
    o = offsets[name]
    edges = clocks.read_pulse_log(req.pps) + o.coarse_gps_minus_file_s + o.offset_s
    return np.rint((np.rint(edges) - zero_s) * 1e9).astype(np.int64)   # each edge is a whole GPS second


def pack_drive(req: PackRequest) -> PackResult:
    """Read, align and write (atomically: nothing is written when anything fails)."""
    from evade.formats.mcap import DriveWriter

    log = RunLog()
    if req.output.exists() and not req.force:
        raise ConfigError(f"{req.output}: exists; give --force to replace it")
    got = _read_inputs(req)
    dbcs = _load_dbcs(req, got)
    profile = _profile(req)
    offsets = _source_offsets(req, got, dbcs, profile, log)
    zero_s = _zero_s(got, offsets)
    sources = _source_list(req, got, dbcs)
    msgs = _messages(got, offsets, zero_s)
    pulses = _pulse_log_ns(req, got, offsets, zero_s)
    counts: dict[str, int] = {}
    req.output.parent.mkdir(parents=True, exist_ok=True)
    with DriveWriter(req.output) as w:
        cids = [w.channel(topic) for topic in msgs.topics]
        for t, i, j in zip(msgs.log_ns.tolist(), msgs.stream.tolist(), msgs.index.tolist()):
            w.write(cids[i], t, msgs.payloads[i][j])
        for i, topic in enumerate(msgs.topics):
            counts[topic] = counts.get(topic, 0) + len(msgs.payloads[i])
        if pulses is not None and len(pulses):
            cid = w.channel("/gnss/pps")
            for t in np.sort(pulses[pulses >= 0]).tolist():
                w.write(cid, t, b"{}")
            counts["/gnss/pps"] = int((pulses >= 0).sum())
        for bus, path in sorted(req.dbcs.items()):
            w.attach(f"{bus}.dbc", Path(path).read_bytes())
        if req.profile is not None:
            w.attach("profile.toml", req.profile.read_bytes())
        w.add_metadata("evade.drive", _metadata(req, got, offsets, zero_s, sources))
    for n in got.ncom:
        if n.dropped:
            log.warning(STAGE, f"{n.path}: {n.dropped} NCOM packets before the first GPS time dropped",
                        key="pack.ncom_untimed")
    return PackResult(req.output, zero_s, sources, [o.as_dict() for o in offsets.values()], counts, log)
