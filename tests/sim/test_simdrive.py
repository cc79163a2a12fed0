"""Round trip of a simulated drive: sensor streams -> write_drive -> MCAP -> the format decoders.

The drive is decoded with the format modules directly (DriveReader, decode_ubx + timesync,
parse_socketcan + decode through the attached DBCs, decode_ncom), independently of the writer's
own signal mapping, and cantools decodes the CAN frames as an oracle. Every signal the simulator
wrote comes back within its quantisation, the GNSS times within the time-pulse jitter, and the
truth attachment lines up with the sensors in time."""

from __future__ import annotations

import hashlib
import math
import types

import cantools
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import io
import pytest

from evade.formats import can as can_fmt
from evade.formats import mcap as mcap_fmt
from evade.formats import ncom as ncom_fmt
from evade.formats import ubx as ubx_fmt
from evade.formats.simdrive import dbc_text, si_to_signal, ubx_chunks, write_drive
from evade.profile import default_data, defaults, load_toml_text
from evade.runlog import RunLog
from evade.sim.sensors import SensorSuite, kinematic_circle_block
from evade import timesync

DEG = math.pi / 180.0


def simulate_streams(duration=40.0, seed=1):
    blk = kinematic_circle_block(duration, rate_hz=200.0, radius_m=50.0)
    suite = SensorSuite({}, None, np.random.default_rng(seed))
    parts: dict[str, list] = {}
    for i in range(0, len(blk), 1000):
        for k, v in suite.sample(blk.iloc[i:i + 1000]).items():
            parts.setdefault(k, []).append(v)
    streams = {k: pd.concat(v, ignore_index=True) for k, v in parts.items()}
    truth = blk.iloc[::2].rename(columns={"t_log": "t"}).reset_index(drop=True)
    return types.SimpleNamespace(streams=streams, truth=truth, seed=seed), blk


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    out, blk = simulate_streams()
    path = tmp_path_factory.mktemp("drive") / "sim.mcap"
    scen = types.SimpleNamespace(name="circle_test", profile=defaults(), sensors={})
    write_drive(out, scen, path)
    r = mcap_fmt.DriveReader(path)
    by_topic: dict[str, list] = {}
    enc = {}
    for ch, t_ns, data in r.iter_messages():
        by_topic.setdefault(ch.topic, []).append((t_ns * 1e-9, data))
        enc[ch.topic] = ch.message_encoding
    return types.SimpleNamespace(out=out, blk=blk, path=path, reader=r, msgs=by_topic, enc=enc)


def test_layout_attachments_and_metadata(drive):
    assert drive.enc == {"/gnss/ubx": "ubx", "/gnss/pps": "json", "/can/vehicle": "socketcan",
                         "/can/imu": "socketcan", "/can/testrig": "socketcan", "/oxts/ncom": "ncom"}
    att = drive.reader.attachments
    assert set(att) == {"vehicle.dbc", "imu.dbc", "testrig.dbc", "profile.toml", "truth.parquet"}
    for bus in ("vehicle", "imu", "testrig"):
        cantools.database.load_string(att[f"{bus}.dbc"].decode(), strict=True)
    # the attached profile is a complete, valid profile equal to the effective one
    prof = defaults().overlay(load_toml_text(att["profile.toml"].decode(), "profile.toml"), "profile.toml")
    expected = defaults().overlay({"signals": default_data()["signals"]}, "defaults").data
    assert prof.data == expected
    meta = drive.reader.metadata["evade.drive"]
    assert meta["simulated"] == "true" and meta["seed"] == "1" and meta["scenario"] == "circle_test"
    assert meta["date"] == "2026-01-07"
    # one socketcan message per 10 ms cycle on each bus
    for bus in ("vehicle", "imu", "testrig"):
        t = np.array([m[0] for m in drive.msgs[f"/can/{bus}"]])
        np.testing.assert_allclose(np.diff(t), 0.01 * (1 + 20e-6), atol=2e-9)
    assert all(m[1] == b"{}" for m in drive.msgs["/gnss/pps"])


def test_gnss_round_trip_and_time_sync(drive):
    res = ubx_fmt.decode_ubx(drive.msgs["/gnss/ubx"])
    assert not any(res.problems.values()), res.problems
    pvt_in = drive.out.streams["gnss_pvt"]
    pvt = res.messages["NAV-PVT"]
    assert len(pvt) == len(pvt_in)
    # the chunk completing each frame carries t_avail
    np.testing.assert_allclose(pvt["t_avail"], pvt_in["t_avail"], atol=1e-9)
    np.testing.assert_allclose(pvt["iTOW"], pvt_in["iTOW"], atol=1e-9)
    np.testing.assert_allclose(pvt["lat"], pvt_in["lat"], atol=1e-7 * DEG)
    np.testing.assert_allclose(pvt["lon"], pvt_in["lon"], atol=1e-7 * DEG)
    for c in ("height", "velN", "velE", "velD", "hAcc", "sAcc"):
        np.testing.assert_allclose(pvt[c], pvt_in[c], atol=0.5e-3, err_msg=c)
    np.testing.assert_allclose(pvt["headMot"], pvt_in["headMot"], atol=1e-5 * DEG)
    assert (pvt["numSV"].to_numpy() == pvt_in["numSV"].to_numpy()).all()
    # several frames are split over chunks
    assert len(drive.msgs["/gnss/ubx"]) > 2 * (len(pvt) + len(res.messages["TIM-TP"]))
    # TIM-TP + pulses map GPS time onto the logger clock: t_valid within the pulse jitter
    log = RunLog()
    edges = np.array([m[0] for m in drive.msgs["/gnss/pps"]])
    clock = timesync.fit_clock(res.messages["TIM-TP"], edges, defaults(), log, messages=res.messages)
    assert clock is not None, [e.format() for e in log.events]
    gnss = timesync.assign_t_valid(ubx_fmt.gnss_table(res), clock, defaults(), log)
    np.testing.assert_allclose(gnss["t_valid"], pvt_in["t_valid"], atol=5e-6)
    assert (gnss["week"] == 2400).all()


def _decode_bus(drive, bus):
    db = can_fmt.load_dbc(drive.reader.attachments[f"{bus}.dbc"].decode(), name=f"{bus}.dbc")
    frames = can_fmt.parse_socketcan(drive.msgs[f"/can/{bus}"])
    return db, frames, can_fmt.decode(db, frames)


def test_can_round_trip_within_quantisation(drive):
    s = drive.out.streams
    db, frames, dec = _decode_bus(drive, "vehicle")
    veh = s["vehicle"]
    b3, lh3, b5 = dec["Bremse_3"], dec["Lenkhilfe_3"], dec["Bremse_5"]
    np.testing.assert_allclose(b3["t"], veh["t"], atol=1e-9)
    for w, sig in (("fl", "VL"), ("fr", "VR"), ("rl", "HL"), ("rr", "HR")):
        np.testing.assert_allclose(b3[f"Radgeschw__{sig}_4_1"], veh[f"wheel_speed_{w}_kph"], atol=1e-6)
    bevel = np.where(lh3["LH3_BLWSign"] > 0.5, -1.0, 1.0) * lh3["LH3_BLW"]
    np.testing.assert_allclose(bevel, veh["steer_bevel_deg"], atol=1e-6)
    assert (lh3["LH3_BLWValid"] == 1).all() and (bevel < 0).all()
    np.testing.assert_allclose(b5["BR5_Bremsdruck"], veh["brake_pressure_bar"], atol=1e-6)
    # cantools decodes the same bytes to the same values (oracle for the packing)
    cdb = cantools.database.load_string(dbc_text("vehicle"))
    for i in range(0, len(frames), 97):
        m = cdb.get_message_by_frame_id(int(frames.can_id[i]))
        phys = cdb.decode_message(m.frame_id, bytes(frames.data[i, :frames.dlc[i]]), decode_choices=False)
        row = dec[m.name].iloc[np.searchsorted(dec[m.name]["t"].to_numpy(), frames.t[i])]
        for k, v in phys.items():
            assert row[k] == pytest.approx(v, abs=1e-9), (m.name, k)

    _, _, dec = _decode_bus(drive, "imu")
    imu = s["imu"]
    acc, rate = dec["IMU_Accel"], dec["IMU_Rate"]
    for ax in "XYZ":
        np.testing.assert_allclose(acc[f"Accel{ax}"], imu[f"f_{ax.lower()}"], atol=1e-9)
        np.testing.assert_allclose(rate[f"Rate{ax}"] * DEG, imu[f"w_{ax.lower()}"], atol=1e-9)

    _, _, dec = _decode_bus(drive, "testrig")
    cmd, cor = dec["Testrig_Cmd"], dec["Correvit"]
    np.testing.assert_allclose(cmd["SteerAngleRef"] * DEG, s["commands"]["steer_angle_ref"], atol=1e-9)
    np.testing.assert_allclose(cmd["AccelRef"], s["commands"]["accel_ref"], atol=1e-9)
    assert ((cmd["ManeuverActive"] > 0.5).to_numpy() == s["commands"]["maneuver_active"].to_numpy()).all()
    np.testing.assert_allclose(cor["VLong"], s["correvit"]["v_long"], atol=1e-9)
    np.testing.assert_allclose(cor["VLat"], s["correvit"]["v_lat"], atol=1e-9)


def test_ncom_round_trip(drive):
    res = ncom_fmt.decode_ncom(drive.msgs["/oxts/ncom"])
    ref_in = drive.out.streams["reference"]
    ref = res.table
    assert len(ref) == len(ref_in)
    np.testing.assert_allclose(ref["t"], ref_in["t"], atol=1e-9)
    np.testing.assert_allclose(ref["gps_time_s"], ref_in["gps_time_s"], atol=1e-6)
    np.testing.assert_allclose(ref["lat"], ref_in["lat"], atol=1e-12)
    for c, tol in (("vel_n", 1e-4), ("vel_e", 1e-4), ("vel_d", 1e-4), ("roll", 1e-6), ("pitch", 1e-6),
                   ("heading", 1e-6), ("f_x", 1e-4), ("f_y", 1e-4), ("w_z", 1e-5)):
        d = ref[c].to_numpy() - ref_in[c].to_numpy()
        if c == "heading":
            d = (d + math.pi) % (2 * math.pi) - math.pi
        assert np.abs(d).max() <= tol, c
    # the RT3003's accuracy estimates in the status channels
    acc = res.status[3]
    from evade.sim.sensors import sensor_config

    np.testing.assert_allclose(acc["acc_n"].dropna(), sensor_config()["oxts"]["pos_sigma_h_m"], atol=1e-3)
    np.testing.assert_allclose(res.status[5]["acc_heading"].dropna(), 0.1 * DEG, atol=1e-5)


def test_truth_lines_up_with_the_sensors(drive):
    truth = pq.read_table(io.BytesIO(drive.reader.attachments["truth.parquet"])).to_pandas()
    assert {"t", "lat", "yaw", "bias_f_x", "bias_w_z"} <= set(truth.columns)
    # float columns without Parquet's dictionary (read 3-4x faster)
    meta = pq.ParquetFile(io.BytesIO(drive.reader.attachments["truth.parquet"])).metadata.row_group(0)
    dictionary = {meta.column(i).path_in_schema: bool({"PLAIN_DICTIONARY", "RLE_DICTIONARY"} & set(meta.column(i).encodings))
                  for i in range(meta.num_columns)}
    assert not any(dictionary[c] for c in truth.columns if truth[c].dtype == np.float64)
    # brake pressure steps (10 bar for 2 s every 10 s) on CAN and in the truth at the same logger time
    _, _, dec = _decode_bus(drive, "vehicle")
    p_can = dec["Bremse_5"]["BR5_Bremsdruck"].to_numpy() * 1e5
    t_can = dec["Bremse_5"]["t"].to_numpy()
    edges_can = t_can[1:][np.diff(p_can > 5e5) != 0]
    tt, pt = truth["t"].to_numpy(), truth["brake_pressure"].to_numpy()
    edges_truth = tt[1:][np.diff(pt > 5e5) != 0]
    assert len(edges_can) == len(edges_truth) >= 6
    assert np.abs(edges_can - edges_truth).max() <= 0.0101      # one CAN cycle
    # IMU bias columns: the IMU rate minus the truth bias is the true rate
    _, _, dec = _decode_bus(drive, "imu")
    r = dec["IMU_Rate"]
    bias = np.interp(r["t"], tt, truth["bias_w_z"])
    assert abs(np.mean(r["RateZ"] * DEG - bias) - 15.0 / 50.0) < 1e-3


def test_same_seed_same_bytes(tmp_path):
    out, _ = simulate_streams(duration=8.0, seed=4)
    scen = types.SimpleNamespace(name="s", profile=defaults(), sensors={})
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_drive(out, scen, a)
    out2, _ = simulate_streams(duration=8.0, seed=4)
    write_drive(out2, scen, b)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
    out3, _ = simulate_streams(duration=8.0, seed=5)
    write_drive(out3, scen, b)
    assert a.read_bytes() != b.read_bytes()


def test_si_to_signal_inverts_the_decoder_mapping():
    from evade.formats.drive import _signal_to_si
    spec = defaults().overlay({"signals": default_data()["signals"]}, "defaults")["signals"]["steer_angle"]
    delta = np.linspace(-0.6, 0.6, 41)
    value, sign = si_to_signal(delta, spec)
    assert (value >= 0).all()
    np.testing.assert_allclose(_signal_to_si(value, sign, spec), delta, atol=1e-12)


def test_ubx_chunks_stamp_frame_ends_with_t_avail():
    pvt = pd.DataFrame({"iTOW": [1.0, 1.2], "lat": [0.9, 0.9], "lon": [0.1, 0.1], "height": [1.0, 1.0],
                        "velN": [0.0, 0.0], "velE": [0.0, 0.0], "velD": [0.0, 0.0], "t_avail": [5.0, 5.2]})
    chunks = ubx_chunks(pvt, pd.DataFrame(), 115200.0, np.random.default_rng(0))
    assert b"".join(c for _, c in chunks) == b"".join(ubx_fmt.encode_nav_pvt(pvt))
    t = np.array([c[0] for c in chunks])
    assert np.all(np.diff(t) > 0) and all(CH <= 64 for CH in map(len, (c for _, c in chunks)))
    ends = np.cumsum([len(c) for _, c in chunks])
    assert t[ends == 100][0] == 5.0 and t[ends == 200][0] == 5.2
