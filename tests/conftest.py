"""Shared fixtures. Real files written by others live in ../shared/data (relative to the repo);
tests that need them skip cleanly when that folder is absent (docs/dev/testing.md lists them
and the sibling tests that check the same decoder paths on input they build themselves).

A test parametrized over real files takes them from the marker ``shared_files`` instead of
``parametrize``: the files (a fixed list, or a function of the data folder that discovers them)
when ../shared/data is there, one skipped case when it is not (the test cannot know the files
without the folder)::

    @pytest.mark.shared_files("name", ["a.asc", "b.blf"])
    @pytest.mark.shared_files("src", lambda data: sorted(data.glob("ubx/*/*.log")), ids=str)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
ABSENT = f"{SHARED_DATA} not present (real third-party files are not part of the project)"


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "shared_files(argnames, values, **parametrize_kwargs): parametrize over real files "
                   "of ../shared/data (values: a list, or a function of the data folder); one skipped "
                   "case when the folder is absent")


def pytest_generate_tests(metafunc):
    marker = metafunc.definition.get_closest_marker("shared_files")
    if marker is None:
        return
    argnames, values = marker.args
    if SHARED_DATA.is_dir():
        metafunc.parametrize(argnames, values(SHARED_DATA) if callable(values) else values, **marker.kwargs)
        return
    names = [a.strip() for a in argnames.split(",")] if isinstance(argnames, str) else list(argnames)
    metafunc.parametrize(argnames, [pytest.param(*[None] * len(names), marks=pytest.mark.skip(reason=ABSENT),
                                                 id="shared-data-absent")])


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(ABSENT)
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


# --------------------------------------------------------------------------- ROS 2 bags of a sample drive
# A simulated drive (sample_logs, evade layout) written again as the ROS 2 bag a car's recorder
# would hold: sensor_msgs/Imu, NavSatFix + TwistWithCovarianceStamped, ublox_msgs/NavPVT, a UBX
# byte stream, can_msgs/Frame per bus and oxts_msgs/Ncom, with mcap-ros2-support's writer and the
# definitions of formats.mcap.ros2_msgs. Times move to a ROS epoch (ROS2_T0_S) as real bags have.
ROS2_T0_S = 1_700_000_000.0
ROS2_PARTS = ("imu", "navsatfix", "navpvt", "ubx", "can", "ncom")


class Ros2Sample:
    """What the bags are filled from: the decoded evade-layout drive and its raw payloads."""

    def __init__(self, path: Path) -> None:
        from evade.formats import mcap as fm
        from evade.formats.drive import open_drive

        self.path = path
        self.drive = open_drive(path, raw=True)
        self.payloads: dict[str, list[tuple[float, bytes]]] = {}
        reader = fm.DriveReader(path)
        for ch, t_ns, data in reader.iter_messages():
            self.payloads.setdefault(ch.topic, []).append((t_ns * 1e-9, bytes(data)))
        self.dbc_text = {n[:-4]: bytes(v).decode() for n, v in reader.attachments.items() if n.endswith(".dbc")}
        self.profile_text = bytes(reader.attachments["profile.toml"]).decode()


def _stamp(t_s: float) -> dict:
    ns = int(round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _header(t_s: float, frame: str) -> dict:
    return {"stamp": _stamp(t_s), "frame_id": frame}


def _zero9() -> list[float]:
    return [0.0] * 9


def _ros2_imu_messages(s: Ros2Sample, t0: float, latency: float):
    imu = s.drive.tables["imu"]
    for r in imu.itertuples():
        t = r.t + t0
        yield t + latency, {   # FRD -> FLU: y and z flip
            "header": _header(t, "imu_link"), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": {"x": r.w_x, "y": -r.w_y, "z": -r.w_z},
            "angular_velocity_covariance": [4e-6, 0, 0, 0, 4e-6, 0, 0, 0, 9e-6],
            "linear_acceleration": {"x": r.f_x, "y": -r.f_y, "z": -r.f_z},
            "linear_acceleration_covariance": _zero9()}


def _ros2_fix_messages(s: Ros2Sample, t0: float, latency: float):
    g = s.drive.tables["gnss"]
    for r in g.itertuples():
        t = r.t_avail + t0         # a ROS driver stamps a fix when it arrives
        fix = {"header": _header(t, "gnss"), "status": {"status": 0 if r.valid else -1, "service": 1},
               "latitude": float(np.rad2deg(r.lat)), "longitude": float(np.rad2deg(r.lon)), "altitude": r.height,
               "position_covariance": [r.h_acc ** 2, 0, 0, 0, r.h_acc ** 2, 0, 0, 0, r.v_acc ** 2],
               "position_covariance_type": 2}
        cov = [0.0] * 36
        cov[0] = cov[7] = cov[14] = r.s_acc ** 2
        vel = {"header": _header(t, "gnss"), "twist": {
            "twist": {"linear": {"x": r.vel_e, "y": r.vel_n, "z": -r.vel_d}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
            "covariance": cov}}
        yield t + latency, fix, vel


# UBX-NAV-PVT payload fields as the u-blox 8 receiver description lists them (the test's own
# reading of the frames the simulator wrote; ublox_msgs/NavPVT names, reserved1 = flags3 + 4 bytes)
_PVT_FORMAT = "<I H 6B I i 4B 4i 2I 5i 2I H 6s i h H"
_PVT_NAMES = ("i_tow year month day hour min sec valid t_acc nano fix_type flags flags2 num_sv lon lat height "
              "h_msl h_acc v_acc vel_n vel_e vel_d g_speed heading s_acc head_acc p_dop reserved1 head_veh "
              "mag_dec mag_acc").split()


def _ubx_frames(stream: bytes, cls: int, msg_id: int) -> list[bytes]:
    """The payloads of every (cls, id) frame of a clean UBX byte stream."""
    out, i = [], 0
    while True:
        i = stream.find(bytes([0xB5, 0x62, cls, msg_id]), i)
        if i < 0 or i + 6 > len(stream):
            return out
        n = stream[i + 4] | stream[i + 5] << 8
        out.append(stream[i + 6:i + 6 + n])
        i += 8 + n


def _ros2_navpvt_messages(s: Ros2Sample, t0: float):
    import struct

    stream = b"".join(d for _, d in s.payloads["/gnss/ubx"])
    payloads = _ubx_frames(stream, 0x01, 0x07)
    t_avail = s.drive.tables["gnss"]["t_avail"].to_numpy()
    assert len(payloads) == len(t_avail)
    for t, p in zip(t_avail, payloads):
        yield t + t0, dict(zip(_PVT_NAMES, struct.unpack(_PVT_FORMAT, p)))


def _can_frames(payload: bytes):
    """can_msgs/Frame dicts of the struct can_frame records of one socketcan payload."""
    import struct

    for k in range(0, len(payload) - 15, 16):
        can_id, dlc, _, _, _, data = struct.unpack_from("<IBBBB8s", payload, k)
        yield {"id": can_id & 0x1FFFFFFF if can_id & 0x80000000 else can_id & 0x7FF, "is_rtr": bool(can_id & 0x40000000),
               "is_extended": bool(can_id & 0x80000000), "is_error": bool(can_id & 0x20000000), "dlc": dlc, "data": data}


def write_ros2_bag(path: Path, s: Ros2Sample, parts=("imu", "navsatfix", "can", "ncom"), *, t0: float = ROS2_T0_S,
                   latency_s: float = 0.002, can_buses=("vehicle", "testrig"), topics: dict | None = None,
                   bad_imu: int = 0, zero_stamps: int = 0) -> Path:
    """The sample drive as a ROS 2 bag of ``parts`` (ROS2_PARTS). ``topics``: part -> topic name
    (defaults below); ``bad_imu``: that many undecodable Imu messages (cut cdr) among the good
    ones; ``zero_stamps``: that many Imu messages with a zero header.stamp."""
    from mcap_ros2.writer import Writer

    from evade.formats.mcap import ros2_msgs as rm

    names = {"imu": "/imu/data", "fix": "/gnss/fix", "vel": "/gnss/fix_velocity", "navpvt": "/ublox/navpvt",
             "ubx": "/ublox/ubx_raw", "ncom": "/ins/ncom", **(topics or {})}
    events = []   # (log_time_ns, order, topic, type, message)
    if "imu" in parts:
        for k, (t, m) in enumerate(_ros2_imu_messages(s, t0, latency_s)):
            if k < zero_stamps:
                m["header"]["stamp"] = {"sec": 0, "nanosec": 0}
            events.append((int(round(t * 1e9)), 0, names["imu"], rm.IMU, m))
    if "navsatfix" in parts:
        for t, fix, vel in _ros2_fix_messages(s, t0, 0.001):
            events.append((int(round(t * 1e9)), 1, names["fix"], rm.NAV_SAT_FIX, fix))
            events.append((int(round(t * 1e9)) + 1000, 2, names["vel"], rm.TWIST_WITH_COVARIANCE_STAMPED, vel))
    if "navpvt" in parts:
        events += [(int(round(t * 1e9)), 3, names["navpvt"], rm.NAV_PVT, m) for t, m in _ros2_navpvt_messages(s, t0)]
    if "ubx" in parts:
        events += [(int(round((t + t0) * 1e9)), 4, names["ubx"], rm.UINT8_MULTI_ARRAY,
                    {"layout": {"dim": [], "data_offset": 0}, "data": d}) for t, d in s.payloads["/gnss/ubx"]]
    if "can" in parts:
        for bus in can_buses:
            topic = names.get(f"can:{bus}", f"/can_rx/{bus}")
            for t, d in s.payloads[f"/can/{bus}"]:
                for fr in _can_frames(d):
                    events.append((int(round((t + t0) * 1e9)), 5, topic, rm.CAN_FRAME,
                                   {"header": _header(t + t0, bus), **fr}))
    if "ncom" in parts:
        for t, d in s.payloads["/oxts/ncom"]:
            for k in range(0, len(d), 72):   # char[72]: int8 to mcap-ros2-support
                raw = [b - 256 if b > 127 else b for b in d[k:k + 72]]
                events.append((int(round((t + t0) * 1e9)), 6, names["ncom"], rm.NCOM,
                               {"header": _header(t + t0, "oxts"), "raw_packet": raw}))
    events.sort(key=lambda e: (e[0], e[1]))
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=256 * 1024)
        schemas = {}
        for n, (t_ns, _, topic, typ, msg) in enumerate(events):
            if typ not in schemas:
                schemas[typ] = w.register_msgdef(typ, rm.definition(typ))
            w.write_message(topic, schemas[typ], msg, log_time=t_ns, publish_time=t_ns)
            if typ == rm.IMU and bad_imu and n % 50 == 7:
                bad_imu -= 1   # a cut message: the channel the writer registered, raw bytes (private API)
                w._writer.add_message(channel_id=w._channel_ids[topic], log_time=t_ns + 1, publish_time=t_ns + 1,
                                      sequence=0, data=b"\x00\x01\x00\x00\x05")
        w.finish()
    return Path(path)


@pytest.fixture(scope="session")
def ros2_sample(repo_root) -> Ros2Sample:
    return Ros2Sample(repo_root / "sample_logs" / "dlc_manual_1g.mcap")


@pytest.fixture(scope="session")
def ros2_bags():
    """``ros2_bags.write(path, sample, parts=..., ...)`` (write_ros2_bag) and its constants."""
    import types

    return types.SimpleNamespace(write=write_ros2_bag, T0=ROS2_T0_S, PARTS=ROS2_PARTS)


# --------------------------------------------------------------------------------------------
# a logger's raw files built from a simulated drive (evade pack's input; tests/formats/test_pack.py)
# --------------------------------------------------------------------------------------------
PACK_SAMPLE = REPO_ROOT / "sample_logs" / "dlc_manual_1g.mcap"
PACK_OFFSETS_S = {"drive.blf": 0.137, "testrig.asc": -0.061}   # what the CAN traces' clocks are off by


def build_raw_files(drive: Path, out: Path, offsets_s: dict[str, float] = PACK_OFFSETS_S) -> dict[str, Path]:
    """The drive's raw data as a logger without pulses would leave it: a bare .ubx (the chunks
    concatenated), a bare .ncom, a BLF (python-can BLFWriter, buses imu and vehicle on channels
    1 and 2) and an ASC (ASCWriter, bus testrig) whose timestamps are the logger times mapped to
    Unix UTC (through the drive's own GPS clock) plus ``offsets_s``; the DBCs and profile.toml."""
    import can
    import numpy as np

    from evade.formats.can import parse_socketcan
    from evade.formats.drive import open_drive
    from evade.formats.mcap import DriveReader
    from evade.timesync import GPS_EPOCH_UNIX_S, WEEK_S, leap_seconds_at_gps

    out.mkdir(parents=True, exist_ok=True)
    reader = DriveReader(drive)
    payloads: dict[str, list[tuple[float, bytes]]] = {}
    for ch, t_ns, data in reader.iter_messages():
        payloads.setdefault(ch.topic, []).append((t_ns * 1e-9, data))
    files = {"ubx": out / "gnss.ubx", "ncom": out / "rt3003.ncom", "blf": out / "drive.blf",
             "asc": out / "testrig.asc", "profile": out / "car.toml"}
    files["ubx"].write_bytes(b"".join(d for _, d in payloads["/gnss/ubx"]))
    files["ncom"].write_bytes(b"".join(d for _, d in payloads["/oxts/ncom"]))
    for name, data in reader.attachments.items():
        if name.endswith(".dbc"):
            files[name] = out / name
            files[name].write_bytes(data)
    files["profile"].write_bytes(reader.attachments["profile.toml"])
    # the drive's logger clock -> GPS seconds (its pulses fixed that map: t_valid of each epoch)
    g = open_drive(drive, tables=("gnss",)).tables["gnss"]
    gps = g["week"].to_numpy(np.float64) * WEEK_S + g["itow"].to_numpy(np.float64)
    x0, y0 = float(g["t_valid"].iloc[0]), float(gps[0])
    slope, icpt = np.polyfit(g["t_valid"].to_numpy() - x0, gps - y0, 1)

    def unix_of(t_log: np.ndarray, offset_s: float) -> np.ndarray:
        gps_rel = icpt + slope * (t_log - x0)
        leap = leap_seconds_at_gps(y0 + gps_rel)
        return (y0 + GPS_EPOCH_UNIX_S - leap) + gps_rel + offset_s

    def write(writer, buses: dict[str, int], offset_s: float) -> None:
        frames = [(bus, parse_socketcan(payloads[f"/can/{bus}"])) for bus in buses]
        msgs = []
        for bus, f in frames:
            t = unix_of(f.t, offset_s)
            for i in range(len(f)):
                msgs.append(can.Message(timestamp=float(t[i]), arbitration_id=int(f.can_id[i]),
                                        is_extended_id=bool(f.is_extended[i]), data=f.payload(i),
                                        channel=buses[bus], is_fd=bool(f.is_fd[i])))
        for m in sorted(msgs, key=lambda m: m.timestamp):
            writer.on_message_received(m)
        writer.stop()

    write(can.BLFWriter(str(files["blf"])), {"imu": 0, "vehicle": 1}, offsets_s["drive.blf"])
    write(can.ASCWriter(str(files["asc"])), {"testrig": 0}, offsets_s["testrig.asc"])
    return files


@pytest.fixture(scope="session")
def raw_drive_files(tmp_path_factory) -> dict[str, Path]:
    """build_raw_files of sample_logs/dlc_manual_1g.mcap; also "drive" (the original) and the
    introduced clock offsets under "offsets" (file name -> s)."""
    files: dict = build_raw_files(PACK_SAMPLE, tmp_path_factory.mktemp("raw_drive"))
    return {**files, "drive": PACK_SAMPLE, "offsets": dict(PACK_OFFSETS_S)}
