"""open_drive on a drive written from known values: every table comes back as written.

The tiny drive of tests/cli/conftest.py is built with the project's writers from values chosen
there (UBX byte stream with split/merged frames, NMEA and garbage; CAN through the sample DBCs;
NCOM; one time pulse per second on a logger clock 30 ppm fast). The oracle is what was written:
CAN signals within half their DBC resolution, GNSS fields within the UBX integer scaling, NCOM
fields within the NCOM scaling, and t_valid from the clock the drive was built on.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.formats.drive import open_drive
from evade.formats.simdrive import dbc_text


def _load_builders():
    name = "evade_tests_cli_conftest"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "cli" / "conftest.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


B = _load_builders()
DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return B.write_tiny_drive(tmp_path_factory.mktemp("rt") / "tiny.mcap")


@pytest.fixture(scope="module")
def drive(written):
    return open_drive(written.path)


def test_tables_present_profile_applied_nothing_skipped(drive, written):
    assert set(drive.tables) == {"gnss", "pps", "imu", "vehicle", "commands", "correvit", "reference"}
    assert drive.truth is None
    assert drive.profile["time"]["gnss_delay_fallback_s"] == 0.2            # from the attached profile.toml
    assert any("attachment" in s for s in drive.profile.sources)
    # the only warning: the id the vehicle DBC does not know (every 10th cycle), counted as --raw counts it
    assert [e.format() for e in drive.log.warnings()] == [
        "[warning] formats.can: /can/vehicle: 30 frames with 1 ids not in the DBC skipped: 0x7FF"]
    assert drive.log.counters["can.unknown_id_frames"] == 30
    assert drive.metadata["evade.drive"]["vehicle"] == "tiny test car"
    assert drive.info["attachments"] == ["imu.dbc", "profile.toml", "testrig.dbc", "vehicle.dbc"]
    assert drive.info["ubx"]["counts"] == {"NAV-PVT": 30, "TIM-TP": 4}
    # the only bytes the UBX decoder could not place are the garbage the builder mixed in
    assert drive.info["ubx"]["problems"]["garbage_bytes"] == written.extra["ubx_filler"]["garbage_bytes"] > 0
    assert drive.info["ubx"]["problems"]["bad_checksum"] == 0


def test_gnss_within_ubx_scaling(drive, written):
    g, want = drive.tables["gnss"], written.gnss
    assert len(g) == len(want) == 30
    np.testing.assert_allclose(g["itow"], want["itow"], rtol=0, atol=1e-9)            # ms
    np.testing.assert_allclose(g["t_avail"], want["t_avail"], rtol=0, atol=1e-9)      # chunk completing the frame
    for c in ("lat", "lon"):
        np.testing.assert_allclose(g[c], want[c], rtol=0, atol=0.5e-7 * DEG + 1e-15, err_msg=c)    # 1e-7 deg
    for c in ("height", "vel_n", "vel_e", "vel_d", "h_acc", "v_acc", "s_acc"):
        np.testing.assert_allclose(g[c], want[c], rtol=0, atol=0.5e-3 + 1e-12, err_msg=c)          # mm, mm/s
    for c in ("course", "course_acc"):
        np.testing.assert_allclose(g[c], want[c], rtol=0, atol=0.5e-5 * DEG + 1e-15, err_msg=c)    # 1e-5 deg
    for c in ("week", "fix_type", "num_sv", "valid"):
        assert (g[c].to_numpy() == want[c].to_numpy()).all(), c


def test_t_valid_through_the_time_pulse(drive, written):
    g = drive.tables["gnss"]
    # the pulses are exact, so the clock map is exact: far inside the 1 ms the estimators need
    err = np.abs(g["t_valid"].to_numpy() - written.gnss["t_valid"].to_numpy())
    assert err.max() < 1e-6, err.max()
    ts = drive.info["time_sync"]
    assert ts["pulses_used"] == 4 and ts["pulses_rejected"] == 0 and ts["edges_unpaired"] == 0
    assert ts["drift_ppm"] == pytest.approx(B.DRIFT * 1e6, abs=1e-3)
    assert ts["leap_s"] == B.LEAP_S and ts["leap_source"] == "NAV-PVT"
    delay = written.gnss["t_avail"] - written.gnss["t_valid"]
    assert ts["delay_mean_s"] == pytest.approx(delay.mean(), abs=1e-6)
    # utc: GPS time of the solution minus the leap seconds
    gps_ns = np.rint((B.GPS_WEEK * B.WEEK_S + g["itow"].to_numpy() - B.LEAP_S) * 1e9).astype(np.int64)
    want_utc = pd.Timestamp("1980-01-06", tz="UTC").value + gps_ns
    assert str(g["utc"].dtype) == "datetime64[ns, UTC]"
    assert np.abs(g["utc"].astype("int64").to_numpy() - want_utc).max() < 1000   # 1 us


def test_pps_table(drive, written):
    p, want = drive.tables["pps"], written.pps
    np.testing.assert_allclose(p["t_log"], want["t_log"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(p["tow_pulse"], want["tow_pulse"], rtol=0, atol=1e-9)
    assert (p["week"].to_numpy() == B.GPS_WEEK).all()


@pytest.mark.parametrize("table", ["imu", "vehicle", "commands", "correvit"])
def test_can_tables_within_dbc_quantisation(drive, written, table):
    got, want = drive.tables[table], written.tables[table]
    assert len(got) == len(want) == 300
    np.testing.assert_allclose(got["t"], want["t"], rtol=0, atol=1e-9)
    for c, q in written.quant[table].items():
        if want[c].dtype == bool:
            assert (got[c].to_numpy() == want[c].to_numpy()).all(), c
            assert got[c].dtype == bool
        else:
            np.testing.assert_allclose(got[c], want[c], rtol=0, atol=q + 1e-9, err_msg=f"{table}.{c}")
    # the steering angle goes through sign bit and lookup table: both signs present
    if table == "vehicle":
        assert (got["steer_angle"] > 0.05).any() and (got["steer_angle"] < -0.05).any()


def test_can_frame_counts(drive):
    can = drive.info["can"]
    assert can["imu"]["frames"] == 600 and can["testrig"]["frames"] == 600
    assert can["vehicle"]["frames"] == 900 + 30          # plus the unknown id 0x7FF every 10th cycle
    assert can["vehicle"]["messages"] == {"Bremse_3": 300, "Lenkhilfe_3": 300, "Bremse_5": 300}
    assert [can[b]["unknown_id_frames"] for b in ("vehicle", "imu", "testrig")] == [30, 0, 0]


def test_reference_within_ncom_scaling(drive, written):
    r, want = drive.tables["reference"], written.reference
    assert len(r) == len(want) == 300
    np.testing.assert_allclose(r["t"], want["t"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(r["gps_time_s"], want["gps_time_s"], rtol=0, atol=1e-6)
    for c in ("lat", "lon"):
        np.testing.assert_allclose(r[c], want[c], rtol=0, atol=1e-15)                       # float64
    np.testing.assert_allclose(r["height"], want["height"], rtol=1e-7)                         # float32
    tol = {"vel_n": 0.5e-4, "vel_e": 0.5e-4, "vel_d": 0.5e-4, "f_x": 0.5e-4, "f_y": 0.5e-4, "f_z": 0.5e-4,
           "w_x": 0.5e-5, "w_y": 0.5e-5, "w_z": 0.5e-5, "roll": 0.5e-6, "pitch": 0.5e-6, "heading": 0.5e-6}
    for c, atol in tol.items():
        np.testing.assert_allclose(r[c], want[c], rtol=0, atol=atol + 1e-12, err_msg=c)
    assert (r["nav_status"] == 4).all()
    # reference rows carry utc too: the GPS time of their logger time (clock map) minus the leap seconds
    utc_s = (r["utc"].astype("int64").to_numpy() - pd.Timestamp("1980-01-06", tz="UTC").value) * 1e-9
    gps_s = B.GPS_WEEK * B.WEEK_S + B.TOW0_S + (want["t"].to_numpy() - B.LOG0_S) / (1 + B.DRIFT)
    np.testing.assert_allclose(utc_s, gps_s - B.LEAP_S, rtol=0, atol=1e-6)


def test_raw_tables(written):
    d = open_drive(written.path, raw=True)
    pvt = d.raw["ubx_NAV_PVT"]
    np.testing.assert_allclose(pvt["iTOW"], written.pvt["iTOW"], atol=1e-9)
    np.testing.assert_allclose(pvt["numSV"], written.pvt["numSV"])
    assert len(d.raw["ubx_TIM_TP"]) == 4
    phys = written.extra["can_phys"]
    for bus, msgs in phys.items():
        for m, sigs in msgs.items():
            df = d.raw[f"can_{bus}_{m}"]
            for s, v in sigs.items():
                np.testing.assert_allclose(df[s], v, atol=1e-9, err_msg=f"{bus}.{m}.{s}")
    # canonical tables are the same with or without --raw
    for name, df in open_drive(written.path).tables.items():
        pd.testing.assert_frame_equal(d.tables[name], df, check_exact=True)


def test_dbc_override_and_profile_set(written, tmp_path):
    dbc = tmp_path / "my_vehicle.dbc"
    dbc.write_text(dbc_text("vehicle"), encoding="utf-8")
    d = open_drive(written.path, dbc_overrides={"vehicle": str(dbc)}, sets=("time.gnss_delay_fallback_s=0.3",),
                   tables=("vehicle", "gnss"))
    assert set(d.tables) == {"vehicle", "gnss"}
    assert d.profile["time"]["gnss_delay_fallback_s"] == 0.3
    assert any(str(dbc) in e.message for e in d.log.events)
    np.testing.assert_allclose(d.tables["vehicle"]["brake_pressure"], written.tables["vehicle"]["brake_pressure"],
                               atol=0.05e5 + 1e-9)


def test_without_pulses_constant_delay_from_the_profile(tmp_path):
    w = B.write_tiny_drive(tmp_path / "nopps.mcap", parts=("ubx",), dbc_attachments={})
    d = open_drive(w.path)
    assert set(d.tables) == {"gnss"}
    np.testing.assert_allclose(d.tables["gnss"]["t_valid"], w.gnss["t_avail"] - 0.2, atol=1e-9)
    assert "utc" not in d.tables["gnss"]          # no pulse: the logger clock is not on GPS time
    assert any(e.key == "gnss_delay_fallback" for e in d.log.warnings())


def test_ubx_only_drive(tmp_path):
    w = B.write_tiny_drive(tmp_path / "ubx.mcap", parts=("ubx", "pps"), dbc_attachments={}, profile_text=None)
    d = open_drive(w.path)
    assert set(d.tables) == {"gnss", "pps"}
    assert np.abs(d.tables["gnss"]["t_valid"] - w.gnss["t_valid"]).max() < 1e-6
    assert d.info["can"] == {}
    assert any("built-in defaults" in e.message for e in d.log.events)


def test_real_vw_pq_dbc_decodes_the_vehicle_bus_alike(written, shared_data):
    """The sample vehicle DBC has the VW PQ layouts of Bremse_3/Lenkhilfe_3/Bremse_5: opendbc's
    real vw_pq.dbc given with --dbc decodes the same vehicle table."""
    d = open_drive(written.path, dbc_overrides={"vehicle": str(shared_data / "dbc" / "opendbc" / "vw_pq.dbc")},
                   tables=("vehicle",))
    want = written.tables["vehicle"]
    for c, q in written.quant["vehicle"].items():
        np.testing.assert_allclose(d.tables["vehicle"][c], want[c], rtol=0, atol=q + 1e-9, err_msg=c)


# ROS 2 message definitions (ros-drivers/ros_canopen can_msgs/msg/Frame, oxts_ros2_driver
# oxts_msgs/msg/Ncom, std_msgs/Header, builtin_interfaces/Time)
_SEP = "=" * 80 + "\n"
_HDR = (_SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
        + _SEP + "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
_FRAME = "std_msgs/Header header\nuint32 id\nbool is_rtr\nbool is_extended\nbool is_error\nuint8 dlc\nuint8[8] data\n" + _HDR
_NCOM = "std_msgs/Header header\nuint8[72] raw_packet\n" + _HDR


def test_ros2_recording_with_dbcs_on_the_command_line(written, tmp_path):
    """A ROS 2 recording (cdr can_msgs/Frame on /can/<bus>, oxts_msgs/Ncom) without attachments:
    the DBCs come from --dbc, the profile from the defaults; the tables are the same."""
    mcap_ros2 = pytest.importorskip("mcap_ros2.writer")
    from evade.formats import can as can_fmt
    from evade.formats import ncom as ncom_fmt

    path = tmp_path / "ros2.mcap"
    msgs = []
    t_can = written.tables["imu"]["t"].to_numpy()       # cycle starts (IMU_Accel is first on its bus)
    for bus, m in written.extra["can_phys"].items():
        db = can_fmt.load_dbc(dbc_text(bus), name=bus)
        for name, sig in m.items():
            fr = can_fmt.encode(db, name, t_can + written.extra["can_offsets"][name], sig)
            for i in range(len(fr)):
                msgs.append((int(round(fr.t[i] * 1e9)), f"/can/{bus}", "can",
                             {"id": int(fr.can_id[i]), "is_rtr": False, "is_extended": bool(fr.is_extended[i]),
                              "is_error": False, "dlc": int(fr.dlc[i]), "data": bytes(fr.data[i, :8])}))
    ref = written.reference
    for t, pkt in zip(ref["t"].to_numpy(), ncom_fmt.encode_ncom(ref)):
        msgs.append((int(round(t * 1e9)), "/oxts/ncom", "ncom", {"raw_packet": pkt}))
    with open(path, "wb") as f:
        w = mcap_ros2.Writer(f)
        schema = {"can": w.register_msgdef("can_msgs/msg/Frame", _FRAME),
                  "ncom": w.register_msgdef("oxts_msgs/msg/Ncom", _NCOM)}
        hdr = {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "x"}
        for t_ns, topic, kind, body in sorted(msgs, key=lambda m: m[0]):
            w.write_message(topic, schema[kind], {"header": hdr, **body}, log_time=t_ns, publish_time=t_ns)
        w.finish()
    dbc_files = {}
    for bus in ("vehicle", "imu", "testrig"):
        p = tmp_path / f"{bus}.dbc"
        p.write_text(dbc_text(bus), encoding="utf-8")
        dbc_files[bus] = str(p)
    d = open_drive(path, dbc_overrides=dbc_files)
    assert set(d.tables) == {"imu", "vehicle", "commands", "correvit", "reference"}
    for table in ("imu", "vehicle", "commands", "correvit"):
        got, want = d.tables[table], written.tables[table]
        np.testing.assert_allclose(got["t"], want["t"], atol=1e-9)
        for c, q in written.quant[table].items():
            np.testing.assert_allclose(got[c].astype(float), want[c].astype(float), rtol=0, atol=q + 1e-9,
                                       err_msg=f"{table}.{c}")
    r = d.tables["reference"]
    np.testing.assert_allclose(r["vel_e"], ref["vel_e"], atol=0.5e-4 + 1e-12)
    np.testing.assert_allclose(r["t"], ref["t"], atol=1e-9)


@pytest.mark.parametrize("spacing_s", [0.0, 0.25e-3, 2.4e-3])        # up to 4.8 ms for a bus' 3rd message
def test_messages_of_one_cycle_arrive_apart(tmp_path, spacing_s):
    """On a real bus the messages of a cycle arrive one after the other (0.25 ms per 8-byte frame
    at 500 kbit/s, more with other traffic). Each canonical row takes the signals of its own cycle:
    none is dropped, none is taken from the previous cycle."""
    w = B.write_tiny_drive(tmp_path / "d.mcap", parts=("can",), frame_spacing_s=spacing_s, profile_text=None)
    d = open_drive(w.path)
    assert not [e for e in d.log.warnings() if e.key == "imu_incomplete"]
    for table in ("imu", "vehicle", "commands", "correvit"):
        got, want = d.tables[table], w.tables[table]
        assert len(got) == len(want) == 300, table
        for c, q in w.quant[table].items():
            np.testing.assert_allclose(got[c].astype(float), want[c].astype(float), rtol=0, atol=q + 1e-9,
                                       err_msg=f"{table}.{c} at {spacing_s * 1e3} ms spacing")


def test_slower_message_is_held(tmp_path):
    """A signal in a message sent at half the base rate is held until its next sample."""
    from evade.formats import mcap as mcap_fmt
    from evade.formats import can as can_fmt

    db = can_fmt.load_dbc(dbc_text("imu"), name="imu.dbc")
    t = 10.0 + np.arange(200) * 0.01
    acc = {"AccelX": np.round(np.sin(t) / 0.001) * 0.001, "AccelY": np.zeros(200), "AccelZ": np.full(200, -9.81)}
    rate = {"RateX": np.round(np.arange(100) * 0.1 / 0.01) * 0.01, "RateY": np.zeros(100), "RateZ": np.zeros(100)}
    frames = can_fmt.Frames.concat([can_fmt.encode(db, "IMU_Accel", t, acc),
                                    can_fmt.encode(db, "IMU_Rate", t[::2] + 0.3e-3, rate)])
    path = tmp_path / "slow.mcap"
    with mcap_fmt.DriveWriter(path) as wr:
        cid = wr.channel("/can/imu")
        for tt, data in can_fmt.to_socketcan(frames):
            wr.write(cid, int(round(tt * 1e9)), data)
        wr.attach("imu.dbc", dbc_text("imu").encode())
    imu = open_drive(path).tables["imu"]
    assert len(imu) == 200
    np.testing.assert_allclose(imu["w_x"].to_numpy(), np.repeat(rate["RateX"], 2) * DEG, atol=1e-9)


def test_t_valid_with_pulse_jitter_and_a_late_edge(tmp_path):
    """20 s with 20 us stamp jitter on every edge and one edge stamped 5 ms late (a busy logger):
    the late edge is rejected and t_valid stays within 1 ms (in fact within the jitter)."""
    w = B.write_tiny_drive(tmp_path / "j.mcap", duration_s=20.0, parts=("ubx", "pps"), dbc_attachments={},
                           pps_jitter_s=20e-6, pps_late=(7, 5e-3))
    d = open_drive(w.path)
    err = np.abs(d.tables["gnss"]["t_valid"].to_numpy() - w.gnss["t_valid"].to_numpy())
    assert err.max() < 1e-3
    assert err.max() < 5 * 20e-6 and err.max() > 0                       # the jitter averages, not vanishes
    ts = d.info["time_sync"]
    assert ts["pulses_rejected"] == 1 and ts["pulses_used"] == 20
    assert ts["drift_ppm"] == pytest.approx(B.DRIFT * 1e6, abs=5.0)
    p = d.tables["pps"]
    np.testing.assert_allclose(p["t_log"], np.sort(w.pps["t_log_stamped"]), atol=1e-9)
    assert np.isnan(p["tow_pulse"].iloc[7]) and p["tow_pulse"].drop(index=7).notna().all()
