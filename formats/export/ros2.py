"""``evade export DRIVE --to ros2``: an evade drive as a ROS 2 bag (MCAP, ``cdr``, schema encoding
``ros2msg``, written with ``mcap_ros2.writer.Writer`` and the definitions of
:mod:`evade.formats.mcap.ros2_msgs`), with the topics real drivers publish:

====================== ========================================== ===============================
topic                  type                                       header.stamp / log_time
====================== ========================================== ===============================
``/imu/data``          sensor_msgs/msg/Imu (FLU, REP 103/145)     the sample time
``/ublox/fix``         sensor_msgs/msg/NavSatFix                  the ARRIVAL of the solution
``/ublox/fix_velocity`` geometry_msgs/msg/TwistWithCovarianceStamped (ENU)  the arrival
``/ublox/navpvt``      ublox_msgs/msg/NavPVT (no header)          log_time: the arrival
``/ublox/ubx``         std_msgs/msg/UInt8MultiArray (optional)    log_time: the chunk's arrival
``/can/<bus>``         can_msgs/msg/Frame, per bus                the frame's time
``/oxts/ncom``         oxts_msgs/msg/Ncom                         the packet's arrival
====================== ========================================== ===============================

Every time is on the ROS clock: UTC of the record's GPS time plus ``clock_offset_s``
(:mod:`.clock`). The u-blox ROS drivers stamp a fix when it is received, so the bag loses the
validity time of each GNSS solution: the GNSS delay becomes unknown to a reader (ch. 3.5.2). The
CAN bus that only carries the IMU is published as ``/imu/data`` instead of as frames. The DBCs,
``profile.toml`` and ``truth.parquet`` (``t`` re-timed onto the ROS clock) are attached unless
``attach`` is off; a metadata record ``evade.export`` says what was written. The fix is in the
bag twice (NavSatFix + Twist, NavPVT; and the UBX stream with ``with_ubx``) as u-blox drivers
publish it, and evade reads one source per table: the attached profile's ``[channels.topics]``
ignores all but ``gnss_from``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from evade.errors import ConfigError, DataError
from evade.formats.export import ros2_convert as rc
from evade.formats.export.clock import WallClock, wall_clock
from evade.formats.export.output import atomic_path, check_target
from evade.formats.export.raw import FORMAT_VERSION, ExportResult
from evade.formats.export.source import DrivePayloads, read_payloads
from evade.formats.mcap import ros2_msgs as rm

NCOM_PACKET_BYTES = 72
TOPICS = {"imu": "/imu/data", "fix": "/ublox/fix", "fix_velocity": "/ublox/fix_velocity",
          "navpvt": "/ublox/navpvt", "ubx": "/ublox/ubx", "ncom": "/oxts/ncom"}
FRAME_IDS = {"imu": "imu_link", "gnss": "gnss_link", "can": "can", "ncom": "oxts_link"}


GNSS_SOURCES = ("navpvt", "navsatfix", "ubx")
# the GNSS topics of each source; the attached profile maps the others to "ignore"
_GNSS_TOPICS = {"navpvt": ("navpvt",), "navsatfix": ("fix", "fix_velocity"), "ubx": ("ubx",)}


@dataclasses.dataclass(frozen=True)
class Ros2ExportOptions:
    clock_offset_s: float = 0.0     # ROS clock - UTC [s]
    with_ubx: bool = False          # also the raw UBX byte stream on /ublox/ubx
    gnss_from: str = "navpvt"       # the GNSS topics the attached profile feeds the gnss table from
    attach: bool = True             # DBCs, profile.toml, truth.parquet as MCAP attachments
    force: bool = False             # replace an existing OUT


@dataclasses.dataclass(frozen=True)
class _Msg:
    log_ns: int
    topic: str
    type_name: str
    message: dict[str, Any]


def imu_only_buses(profile: Any) -> set[str]:
    """The CAN buses whose mapped signals all feed the ``imu`` table (published as Imu instead)."""
    from evade.schema import CANONICAL_SIGNALS

    tables: dict[str, set[str]] = {}
    for name, spec in profile["signals"].items():
        if name in CANONICAL_SIGNALS:
            tables.setdefault(spec.get("bus", ""), set()).add(CANONICAL_SIGNALS[name][0])
    return {bus for bus, t in tables.items() if t == {"imu"}}


def _imu(drive: Any, clock: WallClock) -> Iterator[_Msg]:
    imu = drive.tables.get("imu")
    if imu is None or not len(imu):
        return
    ns = clock.utc_ns(imu["t"].to_numpy(np.float64))
    f = imu[["f_x", "f_y", "f_z"]].to_numpy(np.float64)
    w = imu[["w_x", "w_y", "w_z"]].to_numpy(np.float64)
    for k in range(len(imu)):
        yield _Msg(int(ns[k]), TOPICS["imu"], rm.IMU, rc.imu_message(int(ns[k]), f[k], w[k], FRAME_IDS["imu"]))


def _gnss(drive: Any, clock: WallClock) -> Iterator[_Msg]:
    gnss = drive.tables.get("gnss")
    if gnss is None or not len(gnss):
        return
    ns = clock.utc_ns(gnss["t_avail"].to_numpy(np.float64))
    for k, (_, row) in enumerate(gnss.iterrows()):
        t = int(ns[k])
        yield _Msg(t, TOPICS["fix"], rm.NAV_SAT_FIX, rc.nav_sat_fix_message(t, row, FRAME_IDS["gnss"]))
        yield _Msg(t, TOPICS["fix_velocity"], rm.TWIST_WITH_COVARIANCE_STAMPED,
                   rc.twist_message(t, row, FRAME_IDS["gnss"]))


def _nav_pvt(payloads: DrivePayloads, clock: WallClock) -> Iterator[_Msg]:
    from evade.formats import ubx as ubx_fmt

    if not payloads.ubx:
        return
    pvt = ubx_fmt.decode_ubx(payloads.ubx).messages["NAV-PVT"]
    if not len(pvt):
        return
    stream = b"".join(c for _, c in payloads.ubx)
    ns = clock.utc_ns(pvt["t_avail"].to_numpy(np.float64))
    for k, off in enumerate(pvt["offset"].to_numpy(np.int64)):
        start = int(off) + 6                                    # after sync, class, id, length
        length = int.from_bytes(stream[start - 2:start], "little")   # 92, or 84 (older firmware)
        payload = stream[start:start + min(length, rc.NAV_PVT_STRUCT.size)].ljust(rc.NAV_PVT_STRUCT.size, b"\0")
        yield _Msg(int(ns[k]), TOPICS["navpvt"], rm.NAV_PVT, rc.nav_pvt_message(payload))


def _ubx_stream(payloads: DrivePayloads, clock: WallClock) -> Iterator[_Msg]:
    if not payloads.ubx:
        return
    ns = clock.utc_ns(np.array([t for t, _ in payloads.ubx]))
    for k, (_, data) in enumerate(payloads.ubx):
        yield _Msg(int(ns[k]), TOPICS["ubx"], rm.UINT8_MULTI_ARRAY, rc.ubx_chunk_message(data))


def _can(payloads: DrivePayloads, clock: WallClock, skip: set[str], counts: dict[str, int]) -> Iterator[_Msg]:
    for bus, frames in sorted(payloads.can.items()):
        if bus in skip or not len(frames.t):
            continue
        ns = clock.utc_ns(frames.t)
        for i in range(len(frames.t)):
            if frames.is_fd[i]:  # can_msgs/Frame holds classic CAN only
                counts["can_fd_frames_skipped"] = counts.get("can_fd_frames_skipped", 0) + 1
                continue
            yield _Msg(int(ns[i]), f"/can/{bus}", rm.CAN_FRAME, rc.can_frame_message(int(ns[i]), frames, i, bus))


def _ncom(payloads: DrivePayloads, clock: WallClock) -> Iterator[_Msg]:
    if not payloads.ncom:
        return
    ns = clock.utc_ns(np.array([t for t, _ in payloads.ncom]))
    for k, (_, data) in enumerate(payloads.ncom):
        for a in range(0, len(data) - NCOM_PACKET_BYTES + 1, NCOM_PACKET_BYTES):
            yield _Msg(int(ns[k]), TOPICS["ncom"], rm.NCOM,
                       rc.ncom_message(int(ns[k]), data[a:a + NCOM_PACKET_BYTES], FRAME_IDS["ncom"]))


def _truth_bytes(truth: Any, clock: WallClock) -> bytes:
    """truth.parquet with ``t`` on the ROS clock [Unix s] and ``gps_time_s``."""
    import pyarrow as pa

    from evade.formats.parquet import table_bytes

    df = truth.copy()
    t = df["t"].to_numpy(np.float64)
    df["gps_time_s"] = clock.gps_seconds(t)
    df["t"] = clock.unix_s(t)
    return table_bytes(pa.Table.from_pandas(df, preserve_index=False))


def channel_mapping(profile_text: str, ignored: list[str]) -> str:
    """``profile_text`` with a ``[channels.topics]`` table that ignores the ``ignored`` GNSS topics
    (a u-blox driver publishes one fix several ways; evade reads one source per table). Unchanged
    when the profile maps topics itself or this evade has no [channels] section."""
    import tomllib

    from evade.profile import SECTIONS

    if "channels" not in SECTIONS or not ignored:
        return profile_text
    try:
        if "topics" in tomllib.loads(profile_text).get("channels", {}):
            return profile_text
    except tomllib.TOMLDecodeError:
        return profile_text      # open_drive names the damage when the bag is read
    lines = ["", "# evade export: the bag carries the GNSS fix several ways, as the u-blox ROS driver publishes",
             "# it; one source feeds the gnss table, the others are ignored", "[channels.topics]"]
    return profile_text.rstrip("\n") + "\n" + "\n".join(lines + [f'"{t}" = "ignore"' for t in ignored]) + "\n"


def _attachments(payloads: DrivePayloads, drive: Any, clock: WallClock, buses: set[str],
                 ignored: list[str]) -> dict[str, bytes]:
    out = {n: d for n, d in sorted(payloads.attachments.items())
           if n == "profile.toml" or (n.endswith(".dbc") and n[:-4] in buses)}
    if "profile.toml" in out:
        out["profile.toml"] = channel_mapping(out["profile.toml"].decode("utf-8"), ignored).encode("utf-8")
    if drive.truth is not None and len(drive.truth):
        out["truth.parquet"] = _truth_bytes(drive.truth, clock)
    return out


MEDIA = {".dbc": "text/x-dbc", ".toml": "application/toml", ".parquet": "application/vnd.apache.parquet"}


def _write_bag(tmp: Path, msgs: list[_Msg], attachments: dict[str, bytes], metadata: dict[str, dict[str, str]]) -> None:
    from mcap_ros2.writer import Writer

    with open(tmp, "wb") as f:
        w = Writer(f)
        schemas = {t: w.register_msgdef(t, rm.definition(t)) for t in sorted({m.type_name for m in msgs})}
        for m in msgs:
            w.write_message(m.topic, schemas[m.type_name], m.message, log_time=m.log_ns, publish_time=m.log_ns)
        t0 = msgs[0].log_ns if msgs else 0
        for name, data in attachments.items():
            w.add_attachment(create_time=0, log_time=t0, name=name, media_type=MEDIA.get(Path(name).suffix,
                             "application/octet-stream"), data=data)
        for name, rec in metadata.items():
            w.add_metadata(name, rec)
        w.finish()


def export_ros2(path: str | Path, out: str | Path, options: Ros2ExportOptions = Ros2ExportOptions()) -> ExportResult:
    """Write the evade drive ``path`` as the ROS 2 bag ``out`` (one .mcap file; module docstring),
    atomically; ConfigError when ``out`` exists without ``options.force``."""
    from evade.formats.drive import open_drive

    path, out = Path(path), Path(out)
    if options.gnss_from not in GNSS_SOURCES:
        raise ConfigError(f"GNSS source {options.gnss_from!r}: expected one of {', '.join(GNSS_SOURCES)}")
    with_ubx = options.with_ubx or options.gnss_from == "ubx"
    check_target(out, options.force)
    drive = open_drive(path)
    clock = wall_clock(drive, options.clock_offset_s)
    payloads = read_payloads(path)
    if drive.tables.get("imu") is None:
        raise DataError(f"{path}: no imu table (the profile's [signals] map no IMU on a CAN bus): nothing for /imu/data")
    skip = imu_only_buses(drive.profile)
    counts: dict[str, int] = {}
    parts = [_imu(drive, clock), _gnss(drive, clock), _nav_pvt(payloads, clock), _can(payloads, clock, skip, counts),
             _ncom(payloads, clock)]
    if with_ubx:
        parts.append(_ubx_stream(payloads, clock))
    msgs = sorted((m for part in parts for m in part), key=lambda m: m.log_ns)
    topics: dict[str, dict[str, Any]] = {}
    for m in msgs:
        topics.setdefault(m.topic, {"type": m.type_name, "messages": 0})["messages"] += 1
    buses = {b for b in payloads.can if b not in skip}
    ignored = [TOPICS[k] for src, keys in _GNSS_TOPICS.items() if src != options.gnss_from for k in keys
               if TOPICS[k] in topics]
    attachments = _attachments(payloads, drive, clock, buses, ignored) if options.attach else {}
    manifest = {"evade_export": FORMAT_VERSION, "to": "ros2", "source": str(path),
                "clock": {"offset_s": clock.offset_s, "leap_s": clock.leap_s,
                          "definition": "ROS time = UTC of the record's GPS time + offset_s; GNSS messages "
                                        "stamped at their arrival"},
                "topics": topics, "gnss_from": options.gnss_from, "gnss_topics_ignored": ignored,
                "can_buses_as_imu": sorted(skip & set(payloads.can)),
                "attachments": sorted(attachments), "skipped": counts}
    metadata = {"evade.export": {k: v if isinstance(v, str) else json.dumps(v) for k, v in manifest.items()}}
    if "evade.drive" in payloads.metadata:
        metadata["evade.drive"] = dict(payloads.metadata["evade.drive"])
    with atomic_path(out, options.force, directory=False) as tmp:
        _write_bag(tmp, msgs, attachments, metadata)
    return ExportResult(out=out, manifest=manifest)
