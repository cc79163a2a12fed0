"""formats.export on a simulated sample drive, checked with the libraries users' tools are built
on: python-can's readers read every CAN frame back (id, flags, data, time on the logger's wall
clock), pyubx2 parses gnss.ubx (NAV-PVT equal to the decoded gnss table), formats.ncom decodes
rt3003.ncom to the drive's reference table, mcap + mcap_ros2's decoder read every message of the
ROS 2 bag. The clock itself is checked against what the simulation knows independently of the
export: the time pulse leaves on the whole GPS second (so its edges are on whole UTC seconds plus
the offset) and every NCOM packet carries its own GPS time."""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from pyubx2 import UBX_PROTOCOL, UBXReader

from evade.errors import ConfigError, DataError
from evade.formats import mcap as mcap_fmt
from evade.formats import ncom as ncom_fmt
from evade.formats.drive import open_drive
from evade.formats.export import RawExportOptions, Ros2ExportOptions, export_raw, export_ros2
from evade.formats.export.source import read_payloads
from evade.timesync import GPS_EPOCH_UNIX_S, WEEK_S

OFFSET_S = 0.037           # the CAN logger PC's clock error the tests introduce
DRIVE = "sample_logs/dlc_manual_1g.mcap"
READERS = {".blf": lambda p: can.BLFReader(str(p)), ".asc": lambda p: can.ASCReader(str(p), relative_timestamp=False),
           ".trc": lambda p: can.TRCReader(str(p)), ".log": lambda p: can.CanutilsLogReader(str(p))}
# time resolution each format keeps: BLF ns (then float), the text formats µs
TIME_TOL_S = {".blf": 1e-6, ".asc": 1.5e-6, ".trc": 1.5e-6, ".log": 1.5e-6}


@pytest.fixture(scope="module")
def drive_path(repo_root) -> Path:
    return repo_root / DRIVE


@pytest.fixture(scope="module")
def drive(drive_path):
    return open_drive(drive_path)


@pytest.fixture(scope="module")
def payloads(drive_path):
    return read_payloads(drive_path)


@pytest.fixture(scope="module")
def raw_dir(drive_path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("raw") / "car"
    export_raw(drive_path, out, RawExportOptions(clock_offset_s=OFFSET_S, with_pps=True, can_layout="per-bus"))
    return out


def wall_s(drive, t_log) -> np.ndarray:
    """The expected wall-clock time [Unix s] of drive logger times: UTC of their GPS time + offset."""
    return drive.clock.utc_ns(np.asarray(t_log, np.float64)) * 1e-9 + OFFSET_S


# ------------------------------------------------------------------------------------ raw export
def test_raw_directory_holds_every_file_export_json_names(raw_dir):
    manifest = json.loads((raw_dir / "export.json").read_text())
    names = {p.name for p in raw_dir.iterdir()}
    assert names == set(manifest["files"]) | {"export.json"}
    assert {"gnss.ubx", "vehicle.blf", "imu.blf", "testrig.blf", "rt3003.ncom", "vehicle.dbc", "imu.dbc",
            "testrig.dbc", "profile.toml", "truth.parquet", "pps.txt"} <= names
    assert manifest["clock"]["offset_s"] == OFFSET_S and manifest["clock"]["leap_s"] == 16
    assert manifest["files"]["vehicle.blf"]["buses"] == {"vehicle": {"channel": "1", "frames": 7200,
                                                                    "dbc": "vehicle.dbc"}}
    assert not [p for p in raw_dir.parent.iterdir() if p.name.startswith(".")]   # no temporary left
    assert manifest["pack_command"] == [
        "evade", "pack", "gnss.ubx", "rt3003.ncom", "imu.blf", "testrig.blf", "vehicle.blf", "-o", "drive.mcap",
        "--dbc", "imu=imu.dbc", "--dbc", "testrig=testrig.dbc", "--dbc", "vehicle=vehicle.dbc",
        "--profile", "profile.toml", "--pps", "pps.txt:imu.blf"]


def test_pps_edges_on_whole_utc_seconds_plus_the_offset(raw_dir, payloads):
    """The receiver's pulse leaves on the whole GPS second; GPS - UTC is a whole number of seconds,
    so on the CAN logger clock every edge is a whole UTC second + the offset (independent of how the
    export computed it; the fit's residual is below a µs)."""
    lines = [ln for ln in (raw_dir / "pps.txt").read_text().splitlines() if not ln.startswith("#")]
    t = np.array([float(ln) for ln in lines]) - OFFSET_S
    assert len(t) == len(payloads.pps_t) == 25
    assert np.abs(t - np.rint(t)).max() < 5e-6
    assert pd.Timestamp(np.rint(t[0]), unit="s") == pd.Timestamp("2013-10-02 11:59:44")  # NAV-PVT's UTC date


def test_ncom_times_agree_with_the_packets_gps_time(drive):
    """The NCOM packets carry GPS time; the export's clock puts their logger times on it."""
    from evade.formats.export import wall_clock

    ref = drive.tables["reference"]
    clock = wall_clock(drive, OFFSET_S)
    gps = clock.gps_seconds(ref["t"].to_numpy())
    assert np.abs(gps - ref["gps_time_s"].to_numpy()).max() < 5e-6
    utc = clock.unix_s(ref["t"].to_numpy()) - OFFSET_S
    assert np.abs(utc - (ref["gps_time_s"].to_numpy() + GPS_EPOCH_UNIX_S - 16)).max() < 5e-6


@pytest.mark.parametrize("bus", ["vehicle", "imu", "testrig"])
def test_blf_per_bus_read_back_by_python_can(raw_dir, drive, payloads, bus):
    frames = payloads.can[bus]
    msgs = list(can.BLFReader(str(raw_dir / f"{bus}.blf")))
    assert len(msgs) == len(frames.t) > 0
    want_t = wall_s(drive, frames.t)
    for i, m in enumerate(msgs):
        assert m.arbitration_id == frames.can_id[i] and m.is_extended_id == frames.is_extended[i]
        assert bytes(m.data) == frames.payload(i) and m.channel == 0
        assert not m.is_fd and not m.is_remote_frame and not m.is_error_frame
    assert np.abs(np.array([m.timestamp for m in msgs]) - want_t).max() < TIME_TOL_S[".blf"]


@pytest.mark.parametrize("kind", [".asc", ".trc", ".log", ".blf"])
def test_single_multichannel_trace_every_format(drive_path, drive, payloads, tmp_path, kind):
    out = tmp_path / "car"
    res = export_raw(drive_path, out, RawExportOptions(clock_offset_s=OFFSET_S, can_format=kind))   # single: default
    info = res.files[f"can{kind}"]
    buses = sorted(payloads.can)
    assert list(info["buses"]) == buses
    msgs = list(READERS[kind](out / f"can{kind}"))
    assert len(msgs) == sum(len(payloads.can[b].t) for b in buses)
    by_channel: dict = {}
    for m in msgs:
        by_channel.setdefault(m.channel, []).append(m)
    for k, bus in enumerate(buses):
        label = info["buses"][bus]["channel"]
        assert label == (f"can{k}" if kind == ".log" else str(k + 1))
        # python-can hands back BLF/ASC channels 0-based, TRC as written (1-based), candump by name
        got = by_channel[{".trc": k + 1, ".log": f"can{k}"}.get(kind, k)]
        frames = payloads.can[bus]
        assert [m.arbitration_id for m in got] == frames.can_id.tolist()
        assert [bytes(m.data) for m in got] == [frames.payload(i) for i in range(len(frames.t))]
        t = np.array([m.timestamp for m in got])
        assert np.abs(t - wall_s(drive, frames.t)).max() < TIME_TOL_S[kind]
    assert all(a.timestamp <= b.timestamp for a, b in zip(msgs, msgs[1:]))   # one time-ordered trace
    head = (out / f"can{kind}").read_bytes()[:2000]
    assert b".tmp" not in head                          # nothing of the temporary directory
    if kind == ".trc":
        assert str((out / "can.trc").absolute()).encode() in head and b"\r\n" in head
    if kind == ".asc":    # dated with its measurement (local time, as CANoe), not with the time of writing
        import datetime

        start = datetime.datetime.fromtimestamp(math.floor(msgs[0].timestamp))
        assert head.startswith(f"date {start:%a %b %d %H:%M:%S}.000 {start:%Y}\n".encode())


def test_same_drive_same_bytes(drive_path, tmp_path):
    for kind in (".blf", ".asc", ".log"):
        a, b = tmp_path / f"a{kind}", tmp_path / f"b{kind}"
        for out in (a, b):
            export_raw(drive_path, out, RawExportOptions(clock_offset_s=OFFSET_S, can_format=kind, with_pps=True))
        for name in (f"can{kind}", "gnss.ubx", "rt3003.ncom", "pps.txt", "export.json"):
            assert (a / name).read_bytes() == (b / name).read_bytes().replace(str(b).encode(), str(a).encode()), name


def test_gnss_ubx_parsed_by_pyubx2_equals_the_gnss_table(raw_dir, drive, payloads):
    data = (raw_dir / "gnss.ubx").read_bytes()
    assert data == b"".join(c for _, c in payloads.ubx)
    with open(raw_dir / "gnss.ubx", "rb") as f:
        parsed = [m for _, m in UBXReader(f, protfilter=UBX_PROTOCOL, quitonerror=2)]
    pvt = [m for m in parsed if m.identity == "NAV-PVT"]
    assert {m.identity for m in parsed} == {"NAV-PVT", "TIM-TP"}
    gnss = drive.tables["gnss"]
    assert len(pvt) == len(gnss) == 120
    np.testing.assert_allclose([m.iTOW * 1e-3 for m in pvt], gnss["itow"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.radians([m.lat for m in pvt]), gnss["lat"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.radians([m.lon for m in pvt]), gnss["lon"], rtol=0, atol=1e-12)
    np.testing.assert_allclose([m.height * 1e-3 for m in pvt], gnss["height"], rtol=0, atol=1e-9)
    for name, col in (("velN", "vel_n"), ("velE", "vel_e"), ("velD", "vel_d")):
        np.testing.assert_allclose([getattr(m, name) * 1e-3 for m in pvt], gnss[col], rtol=0, atol=1e-9)


def test_ncom_file_decodes_to_the_reference_table(raw_dir, drive):
    res = ncom_fmt.decode_ncom([(0.0, (raw_dir / "rt3003.ncom").read_bytes())])
    ref = drive.tables["reference"]
    assert not any(res.problems.values())
    cols = [c for c in ref.columns if c not in ("t", "utc")]
    pd.testing.assert_frame_equal(res.table[cols].reset_index(drop=True), ref[cols].reset_index(drop=True))


def test_attachments_copied_and_truth_retimed(raw_dir, payloads, drive):
    for name in ("vehicle.dbc", "imu.dbc", "testrig.dbc", "profile.toml"):
        assert (raw_dir / name).read_bytes() == payloads.attachments[name]
    truth = pd.read_parquet(raw_dir / "truth.parquet")
    np.testing.assert_array_equal(truth["t"], drive.truth["t"])
    # the simulator's own GPS time of week (week 1760) against the export's clock
    np.testing.assert_allclose(truth["gps_time_s"], 1760 * WEEK_S + drive.truth["t_gps"], rtol=0, atol=5e-6)


def test_clock_offset_shifts_every_can_time_and_nothing_else(drive_path, raw_dir, tmp_path):
    out = tmp_path / "car0"
    export_raw(drive_path, out, RawExportOptions(clock_offset_s=0.0, can_layout="per-bus"))
    a = np.array([m.timestamp for m in can.BLFReader(str(out / "vehicle.blf"))])
    b = np.array([m.timestamp for m in can.BLFReader(str(raw_dir / "vehicle.blf"))])
    assert np.abs(b - a - OFFSET_S).max() < 1e-6
    assert (out / "gnss.ubx").read_bytes() == (raw_dir / "gnss.ubx").read_bytes()
    assert (out / "rt3003.ncom").read_bytes() == (raw_dir / "rt3003.ncom").read_bytes()
    assert not (out / "pps.txt").exists()


def test_existing_output_refused_then_replaced_with_force(drive_path, tmp_path):
    out = tmp_path / "car"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(ConfigError, match="exists; give --force"):
        export_raw(drive_path, out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    export_raw(drive_path, out, RawExportOptions(force=True))
    assert not (out / "keep.txt").exists() and (out / "export.json").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["car"]


def test_drive_without_time_pulse_is_refused_and_nothing_written(drive_path, tmp_path):
    """Without /gnss/pps the drive's logger clock has no GPS time: no wall clock to stamp with."""
    src = mcap_fmt.DriveReader(drive_path)
    cut = tmp_path / "no_pps.mcap"
    with mcap_fmt.DriveWriter(cut) as w:
        for ch, t, data in src.iter_messages():
            if ch.topic != "/gnss/pps":
                w.write(w.channel(ch.topic), t, data)
        for name, data in src.attachments.items():
            w.attach(name, bytes(data))
    for fn, out in ((export_raw, tmp_path / "car"), (export_ros2, tmp_path / "bag.mcap")):
        with pytest.raises(DataError, match="no GPS time on the logger clock"):
            fn(cut, out)
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["no_pps.mcap"]


def test_bad_can_format_is_a_usage_error(drive_path, tmp_path):
    with pytest.raises(ConfigError, match="expected one of blf, asc, trc, log"):
        export_raw(drive_path, tmp_path / "car", RawExportOptions(can_format=".mf4"))
    assert not (tmp_path / "car").exists()


# ----------------------------------------------------------------------------------- ROS 2 export
@pytest.fixture(scope="module")
def bag(drive_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("ros2") / "drive.mcap"
    res = export_ros2(drive_path, out, Ros2ExportOptions(clock_offset_s=OFFSET_S, with_ubx=True))
    msgs: dict[str, list] = {}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            msgs.setdefault(channel.topic, []).append((message, decoded, schema.name))
        summary = reader.get_summary()
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return {"path": out, "result": res, "msgs": msgs, "profile": header.profile, "summary": summary,
            "attachments": attachments, "metadata": metadata}


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_bag_topics_types_and_counts(bag, drive):
    types = {t: {s for _, _, s in v} for t, v in bag["msgs"].items()}
    assert bag["profile"] == "ros2"
    assert types == {"/imu/data": {"sensor_msgs/msg/Imu"}, "/ublox/fix": {"sensor_msgs/msg/NavSatFix"},
                     "/ublox/fix_velocity": {"geometry_msgs/msg/TwistWithCovarianceStamped"},
                     "/ublox/navpvt": {"ublox_msgs/msg/NavPVT"}, "/ublox/ubx": {"std_msgs/msg/UInt8MultiArray"},
                     "/can/vehicle": {"can_msgs/msg/Frame"}, "/can/testrig": {"can_msgs/msg/Frame"},
                     "/oxts/ncom": {"oxts_msgs/msg/Ncom"}}   # /can/imu is published as /imu/data
    assert len(bag["msgs"]["/imu/data"]) == len(drive.tables["imu"])
    assert {t: len(v) for t, v in bag["msgs"].items()} == {
        t: v["messages"] for t, v in bag["result"].manifest["topics"].items()}
    assert bag["result"].manifest["can_buses_as_imu"] == ["imu"]


def test_imu_in_flu_per_rep_103_145_stamped_at_the_sample(bag, drive):
    imu = drive.tables["imu"]
    got = bag["msgs"]["/imu/data"]
    acc = np.array([[d.linear_acceleration.x, d.linear_acceleration.y, d.linear_acceleration.z] for _, d, _ in got])
    rate = np.array([[d.angular_velocity.x, d.angular_velocity.y, d.angular_velocity.z] for _, d, _ in got])
    np.testing.assert_array_equal(acc, imu[["f_x", "f_y", "f_z"]].to_numpy() * [1, -1, -1])
    np.testing.assert_array_equal(rate, imu[["w_x", "w_y", "w_z"]].to_numpy() * [1, -1, -1])
    assert 9.6 < acc[:, 2].mean() < 10.0          # REP 145: specific force, +g up on a level car
    stamps = np.array([_ns(d.header.stamp) for _, d, _ in got])
    assert all(m.log_time == s for (m, _, _), s in zip(got, stamps))
    assert np.abs(stamps * 1e-9 - wall_s(drive, imu["t"])).max() < 1e-6
    assert all(d.orientation_covariance[0] == -1.0 for _, d, _ in got)   # no orientation


def test_navsatfix_and_twist_stamped_at_arrival_so_the_delay_is_hidden(bag, drive):
    gnss = drive.tables["gnss"]
    fix = bag["msgs"]["/ublox/fix"]
    vel = bag["msgs"]["/ublox/fix_velocity"]
    np.testing.assert_allclose([d.latitude for _, d, _ in fix], np.degrees(gnss["lat"]), rtol=0, atol=1e-12)
    np.testing.assert_allclose([d.longitude for _, d, _ in fix], np.degrees(gnss["lon"]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal([d.altitude for _, d, _ in fix], gnss["height"])
    np.testing.assert_allclose([d.position_covariance[0] for _, d, _ in fix], gnss["h_acc"] ** 2)
    assert {d.status.status for _, d, _ in fix} == {0} and {d.position_covariance_type for _, d, _ in fix} == {2}
    lin = np.array([[d.twist.twist.linear.x, d.twist.twist.linear.y, d.twist.twist.linear.z] for _, d, _ in vel])
    np.testing.assert_array_equal(lin, np.c_[gnss["vel_e"], gnss["vel_n"], -gnss["vel_d"]])    # ENU
    stamps = np.array([_ns(d.header.stamp) for _, d, _ in fix]) * 1e-9 - OFFSET_S
    # the solution's validity time is its GPS time of week; the stamp is its arrival 0.17..0.20 s later
    valid_utc = 1760 * WEEK_S + gnss["itow"].to_numpy() + GPS_EPOCH_UNIX_S - 16
    delay = stamps - valid_utc
    assert 0.17 < delay.min() and delay.max() < 0.20
    np.testing.assert_allclose(delay, gnss["t_avail"] - gnss["t_valid"], rtol=0, atol=5e-6)


def test_navpvt_carries_the_receivers_integers(bag, raw_dir):
    with open(raw_dir / "gnss.ubx", "rb") as f:
        pvt = [m for _, m in UBXReader(f, protfilter=UBX_PROTOCOL) if m.identity == "NAV-PVT"]
    got = [d for _, d, _ in bag["msgs"]["/ublox/navpvt"]]
    assert len(got) == len(pvt)
    for d, m in zip(got, pvt):
        assert d.i_tow == m.iTOW and d.height == m.height and d.vel_n == m.velN and d.num_sv == m.numSV
        assert d.lat == round(m.lat * 1e7) and d.lon == round(m.lon * 1e7) and d.fix_type == m.fixType
        assert (d.year, d.month, d.day, d.hour, d.min, d.sec) == (m.year, m.month, m.day, m.hour, m.min, m.second)


def test_bag_can_frames_ncom_and_ubx_bytes(bag, drive, payloads):
    for bus in ("vehicle", "testrig"):
        got = bag["msgs"][f"/can/{bus}"]
        fr = payloads.can[bus]
        assert [d.id for _, d, _ in got] == fr.can_id.tolist()
        assert [bytes(d.data)[:d.dlc] for _, d, _ in got] == [fr.payload(i) for i in range(len(fr.t))]
        stamps = np.array([m.log_time for m, _, _ in got]) * 1e-9
        assert np.abs(stamps - wall_s(drive, fr.t)).max() < 1e-6
    packets = [bytes(b % 256 for b in d.raw_packet) for _, d, _ in bag["msgs"]["/oxts/ncom"]]
    assert b"".join(packets) == b"".join(c for _, c in payloads.ncom)
    assert b"".join(bytes(d.data) for _, d, _ in bag["msgs"]["/ublox/ubx"]) == b"".join(c for _, c in payloads.ubx)


def test_bag_attachments_metadata_and_evade_reads_its_can_and_ncom(bag, drive, payloads):
    assert sorted(bag["attachments"]) == ["profile.toml", "testrig.dbc", "truth.parquet", "vehicle.dbc"]
    # the drive's profile, plus (with [channels]) the mapping to one GNSS source
    assert bag["attachments"]["profile.toml"].startswith(payloads.attachments["profile.toml"].rstrip(b"\n"))
    assert json.loads(bag["metadata"]["evade.export"]["clock"])["offset_s"] == OFFSET_S
    truth = pd.read_parquet(__import__("io").BytesIO(bag["attachments"]["truth.parquet"]))
    assert np.abs(truth["t"] - wall_s(drive, drive.truth["t"])).max() < 1e-6
    # evade's own decoders of can_msgs/Frame and oxts Ncom give the same tables on the ROS clock
    back = open_drive(bag["path"])
    for name in ("vehicle", "reference"):
        a, b = back.tables[name], drive.tables[name]
        cols = [c for c in b.columns if c not in ("t", "utc")]
        pd.testing.assert_frame_equal(a[cols].reset_index(drop=True), b[cols].reset_index(drop=True))
        assert np.abs(a["t"].to_numpy() - wall_s(drive, b["t"])).max() < 1e-6


def test_bag_without_attachments_and_refusals(drive_path, tmp_path):
    out = tmp_path / "bare.mcap"
    res = export_ros2(drive_path, out, Ros2ExportOptions(attach=False))
    with open(out, "rb") as f:
        assert list(make_reader(f).iter_attachments()) == []
    assert "/ublox/ubx" not in res.manifest["topics"]
    before = out.read_bytes()
    with pytest.raises(ConfigError, match="exists"):
        export_ros2(drive_path, out)
    assert out.read_bytes() == before
    assert math.isclose(res.manifest["clock"]["offset_s"], 0.0)


def test_attached_profile_names_one_gnss_source(drive_path, tmp_path):
    """The bag carries the fix as NavSatFix + Twist and as NavPVT; evade reads one source per
    table, so the attached profile ignores the others (when this evade has [channels])."""
    import tomllib

    from evade.formats.export.ros2 import channel_mapping
    from evade.profile import SECTIONS

    text = "[vehicle]\nmass_kg = 1500.0\n"
    mapped = channel_mapping(text, ["/ublox/fix", "/ublox/fix_velocity"])
    if "channels" not in SECTIONS:
        assert mapped == text
        return
    assert tomllib.loads(mapped)["channels"]["topics"] == {"/ublox/fix": "ignore", "/ublox/fix_velocity": "ignore"}
    assert tomllib.loads(mapped)["vehicle"] == {"mass_kg": 1500.0}
    own = '[channels.topics]\n"/ublox/navpvt" = "ignore"\n'
    assert channel_mapping(own, ["/ublox/fix"]) == own          # the profile's own mapping is kept
    res = export_ros2(drive_path, tmp_path / "b.mcap", Ros2ExportOptions(gnss_from="navsatfix", with_ubx=True))
    assert res.manifest["gnss_topics_ignored"] == ["/ublox/navpvt", "/ublox/ubx"]
    with pytest.raises(ConfigError, match="expected one of navpvt, navsatfix, ubx"):
        export_ros2(drive_path, tmp_path / "c.mcap", Ros2ExportOptions(gnss_from="nmea"))
    assert not (tmp_path / "c.mcap").exists()
