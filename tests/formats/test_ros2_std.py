"""ROS 2 standard messages as inputs of a drive (formats.decoders.ros2_imu, ros2_gnss,
ros2_ublox, channels): a simulated sample drive written again as a ROS 2 bag with
mcap-ros2-support's writer (tests/conftest.py: write_ros2_bag) decodes to the tables of the
evade-layout drive: FLU -> FRD signs, degrees -> radians, covariances -> accuracies, times on the
bag's clock (the bag's epoch T0 added), NavPVT and UBX streams through the UBX decoder exactly.
Also: damaged cdr counted, the [channels.topics] mapping and its errors, real rosbag2 files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade.errors import ConfigError
from evade.formats import mcap as fm
from evade.formats.decoders import channels as ch
from evade.formats.decoders.ros2_gnss import horizontal_vertical_sigma, nearest_within
from evade.formats.drive import open_drive

TOL_T = 1e-6     # a stamp of ~1.7e9 s in float64 (ulp 2.4e-7 s) after sec + nanosec * 1e-9


def _profile(tmp_path, text: str) -> str:
    p = tmp_path / "car.toml"
    p.write_text(text)
    return str(p)


@pytest.fixture(scope="module")
def bag(tmp_path_factory, ros2_sample, ros2_bags):
    """Imu, NavSatFix + velocity, CAN (vehicle, testrig) and NCOM."""
    return ros2_bags.write(tmp_path_factory.mktemp("ros2std") / "car.mcap", ros2_sample)


@pytest.fixture(scope="module")
def decoded(bag, ros2_sample):
    dbc = {}
    folder = bag.parent
    for bus, text in ros2_sample.dbc_text.items():
        (folder / f"{bus}.dbc").write_text(text)
        dbc[bus] = str(folder / f"{bus}.dbc")
    return open_drive(bag, dbc_overrides={b: dbc[b] for b in ("vehicle", "testrig")})


def test_imu_frd_from_flu_on_the_header_stamps(decoded, ros2_sample, ros2_bags):
    want, got = ros2_sample.drive.tables["imu"], decoded.tables["imu"]
    assert len(got) == len(want) == 2400
    np.testing.assert_allclose(got["t"] - ros2_bags.T0, want["t"], rtol=0, atol=TOL_T)
    for c in ("f_x", "f_y", "f_z", "w_x", "w_y", "w_z"):
        np.testing.assert_array_equal(got[c].to_numpy(), want[c].to_numpy(), err_msg=c)
    # at rest-like driving the specific force points up: -g along FRD z, +g along ROS z
    assert got["f_z"].mean() == pytest.approx(-9.8, abs=0.2)
    assert list(got.columns) == ["t", "f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]
    assert decoded.info["ros2"]["imu"]["topics"] == {"/imu/data": 2400}


def test_imu_on_log_time_and_zero_stamps(tmp_path, ros2_sample, ros2_bags):
    p = ros2_bags.write(tmp_path / "imu.mcap", ros2_sample, parts=("imu",), zero_stamps=5)
    want = ros2_sample.drive.tables["imu"]["t"].to_numpy() + ros2_bags.T0
    d = open_drive(p)
    t = d.tables["imu"]["t"].to_numpy()
    np.testing.assert_allclose(t[:5], want[:5] + 0.002, atol=TOL_T)      # zero stamp -> log_time
    np.testing.assert_allclose(t[5:], want[5:], atol=TOL_T)
    assert d.info["ros2"]["imu"]["stamp_zero"] == 5
    assert any("5 of 2400 Imu messages have a zero header.stamp" in w.message for w in d.log.warnings())
    d = open_drive(p, sets=["channels.time=log_time"])
    np.testing.assert_allclose(d.tables["imu"]["t"].to_numpy(), want + 0.002, atol=TOL_T)


def test_imu_covariance_columns_only_when_asked(tmp_path, ros2_sample, ros2_bags):
    p = ros2_bags.write(tmp_path / "imu.mcap", ros2_sample, parts=("imu",))
    assert "w_x_var" not in open_drive(p).tables["imu"]
    imu = open_drive(p, sets=["channels.imu_covariance=true"]).tables["imu"]
    np.testing.assert_array_equal(imu[["w_x_var", "w_y_var", "w_z_var"]].iloc[0], [4e-6, 4e-6, 9e-6])
    assert imu[["f_x_var", "f_y_var", "f_z_var"]].isna().all().all()       # all-zero covariance: unknown


def test_gnss_from_navsatfix_and_velocity(decoded, ros2_sample, ros2_bags):
    want, got = ros2_sample.drive.tables["gnss"], decoded.tables["gnss"]
    assert len(got) == len(want) == 120
    np.testing.assert_allclose(got["t_avail"] - ros2_bags.T0, want["t_avail"], atol=TOL_T)
    np.testing.assert_allclose(got["t_valid"], got["t_avail"] - 0.18, atol=1e-9)   # time.gnss_delay_fallback_s
    np.testing.assert_allclose(got["lat"], want["lat"], rtol=0, atol=1e-15)        # deg round trip
    np.testing.assert_allclose(got["lon"], want["lon"], rtol=0, atol=1e-15)
    for c in ("height", "vel_n", "vel_e", "vel_d"):
        np.testing.assert_array_equal(got[c], want[c], err_msg=c)
    for c in ("h_acc", "v_acc", "s_acc"):                                            # sqrt(sigma^2)
        np.testing.assert_allclose(got[c], want[c], rtol=1e-14, err_msg=c)
    # course from the ENU velocity (NavSatFix has none): the direction of the velocity, within the
    # simulated receiver's own heading-of-motion noise of its headMot
    np.testing.assert_allclose(got["course"], np.mod(np.arctan2(want["vel_e"], want["vel_n"]), 2 * np.pi), atol=1e-12)
    np.testing.assert_allclose(got["course"], want["course"], atol=0.05)
    assert (got["fix_type"] == 3).all() and got["valid"].all() and got["num_sv"].isna().all()
    assert got["itow"].isna().all() and (got["week"] == -1).all() and got["course_acc"].isna().all()
    assert decoded.info["ros2"]["gnss"]["velocity_joined"] == 120


def test_navsatfix_accuracy_formula_and_unknown_covariance():
    cov = np.array([[4.0, 0, 0, 0, 2.0, 0, 0, 0, 9.0], [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]])
    h, v = horizontal_vertical_sigma(cov, np.array([2, 0]))
    np.testing.assert_allclose(h[:1], [np.sqrt(3.0)])
    np.testing.assert_allclose(v[:1], [3.0])
    assert np.isnan(h[1]) and np.isnan(v[1])                                        # COVARIANCE_TYPE_UNKNOWN


def test_velocity_join_tolerance():
    t_src = np.array([0.0, 0.2, 0.4])
    np.testing.assert_array_equal(nearest_within(np.array([-0.01, 0.19, 0.33, 0.5]), t_src, 0.05), [0, 1, -1, -1])


def test_fix_without_velocity_topic(tmp_path, ros2_sample, ros2_bags):
    p = ros2_bags.write(tmp_path / "fix.mcap", ros2_sample, parts=("imu", "navsatfix"),
                        topics={"vel": "/other/velocity"})
    d = open_drive(p, sets=['channels.topics."/other/velocity"=ignore'])
    assert d.tables["gnss"][["vel_n", "vel_e", "vel_d"]].isna().all().all()
    assert any("no GNSS velocity topic" in w.message for w in d.log.warnings())
    assert {c["topic"]: c["feeds"] for c in d.info["channels"]}["/other/velocity"] == "ignored"


@pytest.mark.parametrize("part", ["navpvt", "ubx"])
def test_navpvt_and_ubx_stream_give_the_ubx_gnss_table(tmp_path, ros2_sample, ros2_bags, part):
    """The same columns and SI values as the drive's own UBX channel (the UBX decoder reads both);
    t_avail is the log_time, t_valid from the arrival (no pulses in a bag)."""
    p = ros2_bags.write(tmp_path / f"{part}.mcap", ros2_sample, parts=("imu", part))
    want, got = ros2_sample.drive.tables["gnss"], open_drive(p).tables["gnss"]
    assert len(got) == len(want)
    np.testing.assert_allclose(got["t_avail"] - ros2_bags.T0, want["t_avail"], atol=TOL_T)
    np.testing.assert_allclose(got["t_valid"], got["t_avail"] - 0.18, atol=1e-9)
    same = [c for c in want.columns if c not in ("t_valid", "t_avail", "utc")]
    pd.testing.assert_frame_equal(got[same].reset_index(drop=True), want[same].reset_index(drop=True))


def test_can_frames_through_the_dbc_and_ncom(decoded, ros2_sample, ros2_bags):
    for table in ("vehicle", "commands", "correvit", "reference"):
        want, got = ros2_sample.drive.tables[table], decoded.tables[table]
        assert len(got) == len(want), table
        np.testing.assert_allclose(got["t"] - ros2_bags.T0, want["t"], atol=TOL_T)
        cols = [c for c in want.columns if c not in ("t", "utc")]
        pd.testing.assert_frame_equal(got[cols].reset_index(drop=True), want[cols].reset_index(drop=True),
                                      check_exact=False, rtol=1e-12, obj=table)
    feeds = {c["topic"]: c["feeds"] for c in decoded.info["channels"]}
    assert feeds == {"/imu/data": "imu", "/gnss/fix": "gnss", "/gnss/fix_velocity": "gnss_velocity",
                     "/can_rx/vehicle": "can:vehicle", "/can_rx/testrig": "can:testrig", "/ins/ncom": "reference"}


def test_damaged_cdr_skipped_and_counted(tmp_path, ros2_sample, ros2_bags):
    p = ros2_bags.write(tmp_path / "bad.mcap", ros2_sample, parts=("imu",), bad_imu=3)
    d = open_drive(p)
    assert d.info["container"]["bad_cdr"] == 3
    assert len(d.tables["imu"]) == 2400
    assert any("3 ROS 2 (cdr) messages that do not decode" in w.message for w in d.log.warnings())


def test_two_imu_topics_name_both_and_the_key(tmp_path, ros2_sample, ros2_bags):
    a = ros2_bags.write(tmp_path / "a.mcap", ros2_sample, parts=("imu",))
    b = ros2_bags.write(tmp_path / "b.mcap", ros2_sample, parts=("imu",), topics={"imu": "/imu/data_raw"})
    two = tmp_path / "two.mcap"
    _merge(two, a, b)
    with pytest.raises(ConfigError) as exc:
        open_drive(two)
    msg = str(exc.value)
    assert "/imu/data and /imu/data_raw both feed the imu table" in msg
    assert 'channels.topics."/imu/data_raw" = "ignore"' in msg
    d = open_drive(two, sets=['channels.topics."/imu/data_raw"=ignore'])
    assert len(d.tables["imu"]) == 2400
    assert any("/imu/data_raw: 2400 messages skipped (channels.topics: ignore)" in e.message for e in d.log.events)


def test_imu_topic_beside_can_imu_signals(tmp_path, ros2_sample, ros2_bags):
    p = ros2_bags.write(tmp_path / "both.mcap", ros2_sample, parts=("imu", "can"), can_buses=("imu",))
    with pytest.raises(ConfigError, match=r"topic /imu/data and the profile's \[signals.imu_\*\] on /can_rx/imu"):
        open_drive(p)


def test_mapping_values_checked_against_the_message_type(tmp_path, ros2_sample, ros2_bags):
    p = ros2_bags.write(tmp_path / "m.mcap", ros2_sample, parts=("imu", "can"), can_buses=("vehicle",),
                        topics={"can:vehicle": "/car/bus0"})
    with pytest.raises(ConfigError, match=r'channels.topics."/imu/data" = \'gnss\': the topic carries '
                                          r'sensor_msgs/msg/Imu, which evade can read as imu or ignore'):
        open_drive(p, sets=['channels.topics."/imu/data"=gnss'])
    d = open_drive(p, sets=['channels.topics."/car/bus0"=can:vehicle', 'channels.topics."/no/such"=ignore'],
                   dbc_overrides={"vehicle": _dbc(tmp_path, ros2_sample, "vehicle")})
    assert len(d.tables["vehicle"]) == 2400
    assert any('channels.topics."/no/such": the drive has no such topic' in w.message for w in d.log.warnings())
    d = open_drive(p, dbc_overrides={"bus0": _dbc(tmp_path, ros2_sample, "vehicle")})   # default: last segment
    assert d.info["can"]["bus0"]["frames"] == 2400 * 3 and "vehicle" not in d.tables  # [signals] read bus vehicle


def test_bag_without_recognised_channels_is_listed(tmp_path, ros2_sample, ros2_bags):
    """A UInt8MultiArray whose topic does not say ubx feeds nothing (listed, skipped) unless mapped."""
    p = ros2_bags.write(tmp_path / "raw.mcap", ros2_sample, parts=("ubx",), topics={"ubx": "/gps/raw"})
    d = open_drive(p)
    assert "gnss" not in d.tables and d.info["channels"][0]["feeds"] == ""
    d = open_drive(p, sets=['channels.topics."/gps/raw"=ubx'])
    assert len(d.tables["gnss"]) == 120


def test_default_feeds_by_type():
    def chan(topic, schema, enc="cdr"):
        return fm.ChannelInfo(1, topic, enc, schema, "ros2msg", 1, source_encoding="cdr", supported=False)

    assert ch.default_feed(chan("/a/b/front_can", "can_msgs/msg/Frame", "socketcan")) == "can:front_can"
    assert ch.default_feed(chan("/ubx", "std_msgs/msg/UInt8MultiArray")) == "ubx"
    assert ch.default_feed(chan("/x", "std_msgs/msg/UInt8MultiArray")) == ""
    assert ch.default_feed(chan("/fix", "sensor_msgs/msg/NavSatFix")) == "gnss"
    assert ch.default_feed(chan("/s", "std_msgs/msg/String")) == ""


@pytest.mark.shared_files("name", ["cdr_test_0.mcap", "only_topics.mcap", "talker.mcap", "wbag_0.mcap"])
def test_real_rosbag2_channels_still_listed_and_skipped(shared_data, name):
    """rosbag2's own recordings (test_msgs, std_msgs, rcl_interfaces): no standard sensor type, so
    every channel is listed, feeds nothing and is skipped; no table is invented."""
    path = shared_data / "mcap" / "rosbag2" / name
    d = open_drive(path)
    assert d.tables == {}
    assert all(c["feeds"] == "" and not c["supported"] for c in d.info["channels"])
    assert {c["topic"] for c in d.info["channels"]} == {c.topic for c in fm.DriveReader(path).channels}


def _dbc(tmp_path, sample, bus) -> str:
    p = tmp_path / f"{bus}.dbc"
    p.write_text(sample.dbc_text[bus])
    return str(p)


def _merge(out, *bags) -> None:
    """One bag of the messages of several (the mcap library's reader and writer)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    msgs = []
    with open(out, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        ids: dict[tuple, int] = {}
        for b in bags:
            with open(b, "rb") as g:
                for schema, channel, m in make_reader(g).iter_messages():
                    key = (channel.topic,)
                    if key not in ids:
                        sid = w.register_schema(schema.name, schema.encoding, schema.data)
                        ids[key] = w.register_channel(channel.topic, channel.message_encoding, sid)
                    msgs.append((m.log_time, ids[key], m.data))
        for t, cid, data in sorted(msgs, key=lambda x: (x[0], x[1])):
            w.add_message(cid, log_time=t, data=data, publish_time=t)
        w.finish()


def test_imu_fast_path_equals_the_generic_decoder(tmp_path):
    """imu_from_cdr on every alignment of the doubles after frame_id (its length 0..11) gives what
    mcap-ros2-support's decoder gives; bytes in another layout are left to that decoder."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer

    from evade.formats.decoders.ros2_imu import Ros2ImuDecoder, imu_from_cdr
    from evade.formats.mcap import ros2_msgs as rm

    rng = np.random.default_rng(3)
    p = tmp_path / "imu.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        s = w.register_msgdef(rm.IMU, rm.definition(rm.IMU))
        for k in range(12):
            r = rng.normal(size=37).tolist()
            w.write_message("/imu", s, {
                "header": {"stamp": {"sec": 1_700_000_000 + k, "nanosec": 7 * k}, "frame_id": "f" * k},
                "orientation": dict(zip("xyzw", r[0:4])), "orientation_covariance": r[4:13],
                "angular_velocity": dict(zip("xyz", r[13:16])), "angular_velocity_covariance": r[16:25],
                "linear_acceleration": dict(zip("xyz", r[25:28])), "linear_acceleration_covariance": r[28:37]},
                log_time=k)
        w.finish()
    with open(p, "rb") as f:
        msgs = [(sc, m.data) for sc, _, m in make_reader(f).iter_messages()]
    decode = DecoderFactory().decoder_for("cdr", msgs[0][0])
    for _, data in msgs:
        fast = imu_from_cdr(data)
        assert fast is not None
        assert fast == Ros2ImuDecoder.convert(None, decode(data))
        assert imu_from_cdr(data[:-1]) is None and imu_from_cdr(data + b"\0" * 8) is None
        assert imu_from_cdr(b"\x00\x00" + data[2:]) is None            # big endian: the generic decoder


def test_navsatfix_beside_navpvt_takes_navpvt(tmp_path, ros2_sample, ros2_bags):
    """What the u-blox ROS driver records by default: /fix and /navpvt both carry the fix. By
    default the richer NavPVT feeds gnss and the run log says so; mapping both to gnss in the
    profile is the error that names the key."""
    p = ros2_bags.write(tmp_path / "ublox.mcap", ros2_sample, parts=("imu", "navsatfix", "navpvt"),
                        topics={"fix": "/zz/fix"})
    d = open_drive(p)
    assert d.tables["gnss"]["num_sv"].notna().all()                    # NavPVT's satellites: not NavSatFix
    chosen = [e.message for e in d.log.events if "several topics carry the GNSS fix" in e.message]
    assert chosen and "/ublox/navpvt (ublox_msgs/msg/NavPVT) feeds the gnss table, /gnss/fix_velocity, /zz/fix ignored" in chosen[0]
    with pytest.raises(ConfigError) as exc:
        open_drive(p, sets=['channels.topics."/zz/fix"=gnss'])
    assert ('topics /ublox/navpvt and /zz/fix both feed the gnss table; keep one with '
            'channels.topics."/zz/fix" = "ignore"') in str(exc.value)
    d = open_drive(p, sets=['channels.topics."/ublox/navpvt"=ignore'])
    assert d.tables["gnss"]["num_sv"].isna().all()                      # the user chose NavSatFix


def test_speed_sigma_and_frames():
    from evade.formats.decoders.ros2_gnss import course_of, enu_to_ned, speed_sigma
    from evade.formats.decoders.ros2_imu import flu_to_frd

    np.testing.assert_allclose(speed_sigma([0.04, 0.0, -1.0], [0.02, 0.0, -1.0]), [np.sqrt(0.03), np.nan, np.nan])
    np.testing.assert_array_equal(enu_to_ned(np.array([[1.0, 2.0, 3.0]])), [[2.0, 1.0, -3.0]])
    np.testing.assert_array_equal(flu_to_frd(np.array([[1.0, 2.0, 9.81]])), [[1.0, -2.0, -9.81]])
    np.testing.assert_allclose(course_of(np.array([0.0, -1.0]), np.array([-1.0, 0.0])), [1.5 * np.pi, np.pi])


@pytest.mark.parametrize("frame_id", ["", "c", "can0", "vehicle_can_bus"])
def test_can_and_ncom_fast_paths_equal_the_generic_converter(tmp_path, frame_id):
    """can_frame_from_cdr / ncom_from_cdr give what mcap-ros2-support's decode + conversion give,
    for every alignment after frame_id; a schema with other fields takes the generic path."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    from evade.formats.mcap import ros2_msgs as rm
    from evade.formats.mcap.ros2 import can_frame_from_cdr, cdr_converter, fast_reader, ncom_from_cdr

    p = tmp_path / "x.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        sc, sn = (w.register_msgdef(t, rm.definition(t)) for t in (rm.CAN_FRAME, rm.NCOM))
        hdr = {"stamp": {"sec": 5, "nanosec": 6}, "frame_id": frame_id}
        for k, (ext, rtr, err) in enumerate([(False, False, False), (True, False, False), (False, True, False),
                                             (True, False, True)]):
            w.write_message("/can", sc, {"header": hdr, "id": 0x1ABCDEF0 + k, "is_rtr": rtr, "is_extended": ext,
                                         "is_error": err, "dlc": 3 + k, "data": bytes(range(k, k + 8))}, log_time=k)
            w.write_message("/ncom", sn, {"header": hdr, "raw_packet": [(-1) ** i * (i + k) for i in range(72)]},
                            log_time=k)
        w.finish()
    with open(p, "rb") as f:
        msgs = [(s, m.data) for s, _, m in make_reader(f).iter_messages()]
    for schema, data in msgs:
        fast = {rm.CAN_FRAME: can_frame_from_cdr, rm.NCOM: ncom_from_cdr}[schema.name]
        assert fast(data) == cdr_converter(schema)(data)
        assert fast(data[:-1]) is None
        assert fast_reader(schema, {schema.name: fast}) is fast
    other = type(msgs[0][0])(id=9, name=rm.NCOM, encoding="ros2msg", data=b"std_msgs/Header header\nuint8[72] raw_packet\n")
    assert fast_reader(other, {rm.NCOM: ncom_from_cdr}) is None
