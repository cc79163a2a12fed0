"""Sensor models against the data sheets (Tables 2.2, 2.3) and closed-form kinematics.

The plant is replaced by :func:`kinematic_circle_block`, a rigid body on a circle whose specific
force, rates and velocities at every mounting point are known in closed form, so the lever arms,
the noise, bias and delay statistics are checked against independent values. Statistical checks
use the configured values with 10 % tolerance on long drives."""

from __future__ import annotations

import math

import cantools
import numpy as np
import pandas as pd
import pytest
import scipy.linalg
from importlib import resources

from evade.errors import ConfigError
from evade.profile import defaults
from evade.sim import sensors as S
from evade.sim.sensors import SensorSuite, kinematic_circle_block, sensor_config

DEG = math.pi / 180.0
V, RADIUS = 15.0, 50.0
YAW_RATE = V / RADIUS  # FRD w_z, turning right


def run(block: pd.DataFrame, cfg=None, seed=1, chunk=4000) -> dict[str, pd.DataFrame]:
    suite = SensorSuite(cfg or {}, None, np.random.default_rng(seed))
    parts: dict[str, list[pd.DataFrame]] = {}
    for i in range(0, len(block), chunk):
        for k, df in suite.sample(block.iloc[i:i + chunk]).items():
            parts.setdefault(k, []).append(df)
    return {k: pd.concat(v, ignore_index=True) for k, v in parts.items()}


@pytest.fixture(scope="module")
def long_drive():
    """40 min on a 50 m circle at 15 m/s, plant at 200 Hz; GNSS/OxTS error correlation times
    shortened so that 40 min hold hundreds of independent samples."""
    blk = kinematic_circle_block(2400.0, rate_hz=200.0, speed_mps=V, radius_m=RADIUS)
    cfg = {"gnss": {"pos_tau_s": 2.0, "jump_rate_per_s": 0.0},
           "oxts": {"att_rate_sigma_dps": 0.1},
           "imu": {"accel_bias_walk_mps2_rts": 0.0, "gyro_bias_walk_dps_rts": 0.0}}
    return blk, run(blk, cfg)


def mounting():
    m = defaults()["mounting"]
    r_cg = np.array(m["r_imu_cg_b_m"])
    return {k: np.array(m[f"r_imu_{k}_b_m"]) - r_cg for k in ("antenna", "oxts", "correvit")} | {"imu": -r_cg}


def within(value, expected, rel=0.10):
    assert abs(value - expected) <= rel * abs(expected), f"{value} not within {rel:.0%} of {expected}"


def truth_at(blk: pd.DataFrame, t_log: np.ndarray, col: str) -> np.ndarray:
    return np.interp(t_log, blk["t_log"].to_numpy(), blk[col].to_numpy())


# ---------------------------------------------------------------- configuration
def test_unknown_key_names_it_and_suggests():
    with pytest.raises(ConfigError, match=r"sensors\.gnss\.pos_sigma_hm.*did you mean 'pos_sigma_h_m'"):
        sensor_config({"gnss": {"pos_sigma_hm": 3.0}})
    with pytest.raises(ConfigError, match=r"sensors\.gnns.*did you mean 'gnss'"):
        sensor_config({"gnns": {}})
    with pytest.raises(ConfigError, match="must be a number"):
        sensor_config({"imu": {"accel_noise_mps2": "high"}})
    with pytest.raises(ConfigError, match="delay_min_s"):
        sensor_config({"gnss": {"delay_min_s": 0.3}})
    assert sensor_config({"gnss": {"pos_sigma_h_m": 4}})["gnss"]["pos_sigma_h_m"] == 4.0


def test_every_key_documented_with_unit_and_data_sheet_defaults():
    docs = S.sensor_key_docs()
    assert set(docs) == {f"{d}.{k}" for d, keys in S.SENSOR_SCHEMA.items() for k in keys}
    for key, doc in docs.items():
        assert doc.endswith("]") and "[" in doc, f"{key}: comment must end with the unit in brackets"
    c = sensor_config()
    assert c["gnss"]["pos_sigma_h_m"] * 2 == pytest.approx(4.1)       # Table 2.2, 2 sigma
    assert c["gnss"]["vel_noise_mps"] == 0.1 and c["gnss"]["course_noise_deg"] == 0.5
    assert (c["gnss"]["delay_min_s"] + c["gnss"]["delay_max_s"]) / 2 == pytest.approx(0.185, abs=0.006)
    assert c["imu"]["accel_noise_mps2"] == 0.02 and c["imu"]["gyro_noise_dps"] == 0.2   # Table 2.3
    assert c["imu"]["accel_bias_mps2"] == 0.01 and c["imu"]["gyro_bias_dps"] == 0.01
    # Table 2.3's horizontal accuracies are circle radii (ch. 2.2.1.2): 0.04 m holds 95.4 % of the
    # 2-D errors, 0.05 m/s holds 68.3 %; per axis sigma = radius / sqrt(-2 ln(1 - p))
    circle = lambda p: math.sqrt(-2.0 * math.log(1.0 - p))  # noqa: E731
    assert c["oxts"]["pos_sigma_h_m"] * circle(0.954) == pytest.approx(0.04, rel=0.01)
    assert c["oxts"]["vel_noise_mps"] * circle(0.683) == pytest.approx(0.05, rel=0.01)
    assert c["oxts"]["heading_noise_deg"] == 0.1


def test_resolutions_are_the_dbc_scales():
    def sig(dbc, msg, name):
        db = cantools.database.load_string(
            resources.files("evade.formats").joinpath("dbc", dbc).read_text(), strict=True)
        return db.get_message_by_name(msg).get_signal_by_name(name)
    assert sig("evade_imu.dbc", "IMU_Accel", "AccelY").scale == S.LSB["accel_mps2"]
    assert sig("evade_imu.dbc", "IMU_Rate", "RateZ").scale == S.LSB["rate_dps"]
    assert sig("evade_vehicle.dbc", "Bremse_3", "Radgeschw__HR_4_1").scale == S.LSB["wheel_speed_kph"]
    assert sig("evade_vehicle.dbc", "Lenkhilfe_3", "LH3_BLW").scale == S.LSB["bevel_deg"]
    assert sig("evade_vehicle.dbc", "Bremse_5", "BR5_Bremsdruck").scale == S.LSB["brake_bar"]
    assert sig("evade_testrig.dbc", "Testrig_Cmd", "SteerAngleRef").scale == S.LSB["steer_ref_deg"]
    assert sig("evade_testrig.dbc", "Correvit", "VLong").scale == S.LSB["v_long_mps"]
    assert sig("evade_testrig.dbc", "Correvit", "VLat").scale == S.LSB["v_lat_mps"]


# ---------------------------------------------------------------- kinematics
def test_lever_arm_matches_finite_difference_of_the_point_trajectory():
    """f_P = f_CG + wdot x d + w x (w x d) against the second difference of the position of a
    point on a body with a time-varying rotation rate (gravity-free, 2-D rotation about z)."""
    t = np.linspace(0.0, 2.0, 20001)
    psi = 0.3 * t + 0.4 * t**2               # yaw angle, w_z = 0.3 + 0.8 t, wdot_z = 0.8
    d = np.array([1.2, -0.7, 0.3])
    p_cg = np.stack([3 * t**2, np.sin(t), 0 * t], axis=1)
    R = S.dcm_b_to_n(0 * t, 0 * t, psi)
    p = p_cg + np.einsum("nij,j->ni", R, d)
    h = t[1] - t[0]
    a_n = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
    a_cg_n = (p_cg[2:] - 2 * p_cg[1:-1] + p_cg[:-2]) / h**2
    Rm = R[1:-1]
    a_b = np.einsum("nji,nj->ni", Rm, a_n)
    a_cg_b = np.einsum("nji,nj->ni", Rm, a_cg_n)
    w = np.stack([0 * t, 0 * t, 0.3 + 0.8 * t], axis=1)[1:-1]
    wdot = np.tile([0.0, 0.0, 0.8], (len(w), 1))
    np.testing.assert_allclose(S.specific_force_at_point_b(a_cg_b, w, wdot, d), a_b, atol=1e-4)
    v_n = (p[2:] - p[:-2]) / (2 * h)
    v_cg_n = (p_cg[2:] - p_cg[:-2]) / (2 * h)
    np.testing.assert_allclose(S.velocity_at_point_n(v_cg_n, Rm, w, d), v_n, atol=1e-5)


def test_imu_mean_is_lever_arm_specific_force_and_noise_is_table_2_3(long_drive):
    blk, out = long_drive
    imu, bias = out["imu"], out["imu_bias"]
    d = mounting()["imu"]
    # closed form on the circle: w = (0, 0, r) constant, f_CG = (0, V r, -g), f_IMU = f_CG - r^2 d_h
    r = YAW_RATE
    f_true = np.array([-r**2 * d[0], V * r - r**2 * d[1], -9.81])
    for i, ax in enumerate("xyz"):
        e = imu[f"f_{ax}"].to_numpy() - f_true[i] - bias[f"bias_f_{ax}"].to_numpy()
        assert abs(e.mean()) < 5e-4
        within(e.std(), 0.02)
        w_true = [0.0, 0.0, r][i]
        e = imu[f"w_{ax}"].to_numpy() - w_true - bias[f"bias_w_{ax}"].to_numpy()
        assert abs(e.mean()) < 2e-4
        within(e.std() / DEG, 0.2)
    # quantised to the DBC resolution
    q = imu["f_y"].to_numpy() / S.LSB["accel_mps2"]
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    assert np.all(np.diff(imu["t"].to_numpy()) > 0)
    within(1.0 / np.median(np.diff(imu["t"])), 100.0, rel=0.001)


def test_imu_turn_on_bias_spread_is_table_2_3():
    blk = kinematic_circle_block(0.1, rate_hz=100.0)
    b = np.array([SensorSuite({}, None, np.random.default_rng(s)).sample(blk)["imu_bias"].iloc[0].to_numpy()[2:]
                  for s in range(300)])
    within(b[:, :3].std(), 0.01)
    within(b[:, 3:].std() / DEG, 0.01)


def test_imu_bias_random_walk_grows_as_configured():
    blk = kinematic_circle_block(600.0, rate_hz=100.0)
    out = run(blk, {"imu": {"accel_bias_walk_mps2_rts": 0.01, "gyro_bias_walk_dps_rts": 0.05}})
    b = out["imu_bias"]
    dt = 0.01
    within(np.diff(b[["bias_f_x", "bias_f_y", "bias_f_z"]].to_numpy(), axis=0).std(), 0.01 * math.sqrt(dt))
    within(np.diff(b[["bias_w_x", "bias_w_y", "bias_w_z"]].to_numpy(), axis=0).std() / DEG, 0.05 * math.sqrt(dt))


# ---------------------------------------------------------------- GNSS
def _ned_error(lat, lon, h, lat_t, lon_t, h_t):
    R_M, R_N = S.wgs84_radii(lat_t)
    return np.stack([(lat - lat_t) * (R_M + h_t), (lon - lon_t) * (R_N + h_t) * np.cos(lat_t), -(h - h_t)], axis=1)


def _antenna_truth(blk, t_log, key="antenna"):
    d = mounting()[key]
    st = {c: truth_at(blk, t_log, c) for c in ("lat", "lon", "height", "yaw", "vel_n", "vel_e")}
    # yaw of the circle is r*t, unwrap-safe via the sim time
    t_sim = truth_at(blk, t_log, "t_sim")
    yaw = YAW_RATE * t_sim
    R = S.dcm_b_to_n(0 * yaw, 0 * yaw, yaw)
    lat, lon, h = S.offset_llh(st["lat"], st["lon"], st["height"], np.einsum("nij,j->ni", R, d))
    v = np.stack([V * np.cos(yaw), V * np.sin(yaw), 0 * yaw], axis=1) + \
        np.einsum("nij,nj->ni", R, np.cross([0.0, 0.0, YAW_RATE], d)[None, :].repeat(len(yaw), 0))
    return lat, lon, h, v, yaw


def test_gnss_position_error_is_gauss_markov_with_table_2_2_sigma(long_drive):
    blk, out = long_drive
    p = out["gnss_pvt"]
    lat, lon, h, v, _ = _antenna_truth(blk, p["t_valid"].to_numpy())
    e = _ned_error(p["lat"].to_numpy(), p["lon"].to_numpy(), p["height"].to_numpy(), lat, lon, h)
    within(e[:, 0].std(), 2.05)
    within(e[:, 1].std(), 2.05)
    within(e[:, 2].std(), 3.5)
    # correlation between epochs 0.2 s apart: exp(-0.2 / tau)
    for k in range(3):
        x = e[:, k] - e[:, k].mean()
        within(np.dot(x[1:], x[:-1]) / np.dot(x, x), math.exp(-0.2 / 2.0), rel=0.03)


def test_gauss_markov_default_correlation_time():
    """Default tau = 120 s at 5 Hz: stationary sigma and the autocorrelation at one tau."""
    n, dt, tau = 600_000, 0.2, 120.0
    w = np.random.default_rng(3).normal(size=(n, 4))
    x = S.gauss_markov(w, np.random.default_rng(4).normal(size=4), dt, tau, 2.05)
    within(x.std(), 2.05)
    lag = int(tau / dt)
    x0 = x - x.mean(axis=0)
    rho = np.mean([np.dot(x0[lag:, k], x0[:-lag, k]) / np.dot(x0[:, k], x0[:, k]) for k in range(4)])
    within(rho, math.exp(-1.0))
    # state carried across calls: two halves equal one call
    y = np.vstack([S.gauss_markov(w[:1000], x[0] * 0 + 0.5, dt, tau, 2.05),
                   S.gauss_markov(w[1000:2000], S.gauss_markov(w[:1000], x[0] * 0 + 0.5, dt, tau, 2.05)[-1], dt, tau, 2.05)])
    np.testing.assert_allclose(y, S.gauss_markov(w[:2000], x[0] * 0 + 0.5, dt, tau, 2.05), rtol=1e-12, atol=1e-12)


def test_gnss_velocity_course_and_delay_statistics(long_drive):
    blk, out = long_drive
    p = out["gnss_pvt"]
    _, _, _, v, _ = _antenna_truth(blk, p["t_valid"].to_numpy())
    ev = p[["velN", "velE", "velD"]].to_numpy() - v
    within(ev[:, 0].std(), 0.1)
    within(ev[:, 1].std(), 0.1)
    within(ev[:, 2].std(), 0.15)
    course_true = np.arctan2(v[:, 1], v[:, 0])
    ec = S.wrap_pi(p["headMot"].to_numpy() - course_true)
    within(ec.std() / DEG, 0.5)
    delay = (p["t_avail"] - p["t_valid"]).to_numpy()
    assert delay.min() >= 0.17 - 1e-9 and delay.max() <= 0.20 + 1e-9
    within(delay.mean(), 0.185, rel=0.01)
    within(delay.std(), 0.03 / math.sqrt(12))
    # 5 Hz on GPS time, iTOW in whole milliseconds, validity on the logger clock (20 ppm drift)
    itow = p["iTOW"].to_numpy()
    np.testing.assert_allclose(np.diff(itow), 0.2, atol=1e-9)
    np.testing.assert_allclose(p["t_valid"].to_numpy(), truth_at(blk, p["t_valid"].to_numpy(), "t_log"))
    tow_true = np.interp(p["t_valid"], blk["t_log"], blk["t_gps"])
    np.testing.assert_allclose(itow, tow_true, atol=1e-6)
    within(p["hAcc"].mean(), 2.05, rel=0.02)
    assert p["numSV"].between(6, 12).all() and (p["fixType"] == 3).all()


def test_course_noise_grows_below_reference_speed():
    blk = kinematic_circle_block(2000.0, rate_hz=50.0, speed_mps=2.0, radius_m=50.0)
    out = run(blk, {"gnss": {"pos_tau_s": 2.0}})
    p = out["gnss_pvt"]
    t_sim = np.interp(p["t_valid"], blk["t_log"], blk["t_sim"])
    d = mounting()["antenna"]
    r = 2.0 / 50.0
    yaw = r * t_sim
    # antenna velocity on the circle: V forward plus w x d, rotated by yaw
    vb = np.array([2.0 - r * d[1], r * d[0], 0.0])
    course_true = yaw + math.atan2(vb[1], vb[0])
    ec = S.wrap_pi(p["headMot"].to_numpy() - course_true)
    speed = math.hypot(vb[0], vb[1])
    within(ec.std() / DEG, 0.5 * 5.0 / speed)
    np.testing.assert_allclose(p["headAcc"], 0.5 * 5.0 / speed * DEG, rtol=1e-9)


def test_gnss_position_jumps_have_configured_size():
    blk = kinematic_circle_block(600.0, rate_hz=50.0, speed_mps=V, radius_m=RADIUS)
    out = run(blk, {"gnss": {"pos_sigma_h_m": 0.0, "pos_sigma_v_m": 0.0, "jump_rate_per_s": 0.5,
                             "pos_tau_s": 1e9}})
    p = out["gnss_pvt"]
    lat, lon, h, _, _ = _antenna_truth(blk, p["t_valid"].to_numpy())
    e = _ned_error(p["lat"].to_numpy(), p["lon"].to_numpy(), p["height"].to_numpy(), lat, lon, h)
    step = np.hypot(*np.diff(e[:, :2], axis=0).T)
    jumps = step[step > 0.01]
    assert 0.5 * 600 * 0.8 < len(jumps) < 0.5 * 600 * 1.2   # Poisson, 300 expected
    assert jumps.min() >= 0.1 - 2e-3 and jumps.max() <= 0.5 + 2e-3
    within(jumps.mean(), 0.3, rel=0.05)


def test_time_pulse_edges_and_tim_tp(long_drive):
    blk, out = long_drive
    pps, tp, p = out["pps"], out["tim_tp"], out["gnss_pvt"]
    # edges at whole GPS seconds, on the logger clock t_log = 12.345 + (1 + 20e-6) t_sim
    t_expected = 12.345 + (1 + 20e-6) * (pps["tow_pulse"].to_numpy() - 300000.0)
    np.testing.assert_allclose(pps["t_log"].to_numpy(), t_expected, atol=5e-6)
    np.testing.assert_allclose(np.diff(pps["tow_pulse"]), 1.0)
    # TIM-TP after the NAV-PVT of each whole second, announcing the next pulse
    whole = p[np.abs(p["iTOW"] - np.round(p["iTOW"])) < 1e-6]
    np.testing.assert_allclose(tp["towMS"].to_numpy(), np.round(whole["iTOW"].to_numpy()) + 1.0)
    assert np.all(tp["t_avail"].to_numpy() > whole["t_avail"].to_numpy())
    assert np.all(tp["t_avail"].to_numpy() < t_expected[np.searchsorted(pps["tow_pulse"], tp["towMS"])])
    assert tp["qErr"].abs().max() < 1e-7


# ---------------------------------------------------------------- CAN sensors and references
def test_vehicle_signals_quantised_and_bevel_lut_inverted(long_drive):
    blk, out = long_drive
    veh = out["vehicle"]
    kph = veh["wheel_speed_fl_kph"].to_numpy()
    np.testing.assert_allclose(kph / 0.01, np.round(kph / 0.01), atol=1e-6)
    within(kph.mean(), V * 3.6, rel=1e-3)
    within((kph / 3.6 - V).std(), 0.01, rel=0.15)    # 0.01 m/s noise + 0.01 km/h steps
    # bevel angle: inverse of the lookup table; the canonical steer angle inverts it back
    sig = defaults()["signals"]["steer_angle"]
    bevel_true = np.interp(-0.02, sig["lut_out"], sig["lut_in"]) / DEG
    bevel = veh["steer_bevel_deg"].to_numpy()
    np.testing.assert_allclose(bevel / 0.15, np.round(bevel / 0.15), atol=1e-6)
    assert abs(bevel.mean() - bevel_true) < 0.01
    suite = SensorSuite({}, None, np.random.default_rng(0))
    can = suite.canonical(out)["vehicle"]
    slope = (sig["lut_out"][4] - sig["lut_out"][3]) / (sig["lut_in"][4] - sig["lut_in"][3])
    assert np.abs(can["steer_angle"] + 0.02).max() < slope * (0.075 + 4 * 0.05) * DEG
    # brake pressure: 10 bar for the first 2 s of every 10 s
    t_sim = np.interp(veh["t"], blk["t_log"], blk["t_sim"])
    on = (t_sim % 10.0 > 0.05) & (t_sim % 10.0 < 1.95)
    within(can["brake_pressure"][on].mean(), 10e5, rel=0.001)


def test_bevel_lut_round_trip_including_extrapolation():
    suite = SensorSuite({}, None, np.random.default_rng(0))
    delta = np.linspace(-0.8, 0.8, 101)
    np.testing.assert_allclose(suite.wheel_angle_from_bevel(suite.bevel_from_wheel_angle(delta)), delta, atol=1e-12)


def test_oxts_at_its_mounting_point_with_table_2_3_noise(long_drive):
    blk, out = long_drive
    ref = out["reference"]
    lat, lon, h, v, yaw = _antenna_truth(blk, ref["t"].to_numpy(), key="oxts")
    e = _ned_error(ref["lat"].to_numpy(), ref["lon"].to_numpy(), ref["height"].to_numpy(), lat, lon, h)
    c = sensor_config()["oxts"]
    within(e[:, 0].std(), c["pos_sigma_h_m"])
    within(e[:, 1].std(), c["pos_sigma_h_m"])
    ev = ref[["vel_n", "vel_e", "vel_d"]].to_numpy() - v
    within(ev.std(axis=0).mean(), c["vel_noise_mps"])
    within(S.wrap_pi(ref["heading"].to_numpy() - yaw).std() / DEG, 0.1)
    assert (ref["nav_status"] == 4).all()
    assert (ref[["acc_vel_n", "acc_vel_e", "acc_vel_d"]].to_numpy() == c["vel_noise_mps"]).all()
    assert np.allclose(ref["acc_heading"], 0.1 * DEG)
    hundredths = ref["gps_time_s"].to_numpy() * 100.0
    np.testing.assert_allclose(hundredths, np.round(hundredths), atol=1e-3)   # on the 100 Hz GPS grid


def _autocorrelation(x: np.ndarray, lag: int) -> np.ndarray:
    x = x - x.mean(axis=0)
    return np.sum(x[lag:] * x[:-lag], axis=0) / np.sum(x * x, axis=0)


def test_oxts_errors_are_low_frequency_and_one_trajectory(long_drive):
    """The RT3003's errors are the output of its own filter, not white at 100 Hz: its velocity
    error is the rate of its position error (the velocity integrates to the position change), a
    second-order Gauss-Markov process with omega = vel_noise / pos_sigma (about 2 rad/s); roll, pitch and heading
    errors are second-order Gauss-Markov with their rate sigma (0.1 deg/s in the fixture, omega =
    3.3 and 1 rad/s). A white error would give autocorrelation 0 at every lag checked."""
    blk, out = long_drive
    ref = out["reference"]
    t = ref["t"].to_numpy()
    lat, lon, h, v, yaw = _antenna_truth(blk, t, key="oxts")
    e_p = _ned_error(ref["lat"].to_numpy(), ref["lon"].to_numpy(), ref["height"].to_numpy(), lat, lon, h)
    e_v = ref[["vel_n", "vel_e", "vel_d"]].to_numpy() - v
    # velocity error = d/dt position error: the trapezoid integral over 1 s windows matches
    tg = ref["gps_time_s"].to_numpy()
    integ = np.vstack([np.zeros(3), np.cumsum(0.5 * (e_v[1:] + e_v[:-1]) * np.diff(tg)[:, None], axis=0)])
    lag = 100
    mismatch = (integ[lag:] - integ[:-lag]) - (e_p[lag:] - e_p[:-lag])
    assert np.sqrt(np.mean(mismatch[:, :2] ** 2)) < 2e-3, np.sqrt(np.mean(mismatch ** 2, axis=0))
    assert np.sqrt(np.mean((e_p[lag:, :2] - e_p[:-lag, :2]) ** 2)) > 0.01   # the position does move
    # velocity autocorrelation of the critically damped process: (1 - omega tau) e^(-omega tau)
    c = sensor_config()["oxts"]
    omega = c["vel_noise_mps"] / c["pos_sigma_h_m"]
    for lag_s in (0.2, 0.4, 0.8):
        want = (1.0 - omega * lag_s) * math.exp(-omega * lag_s)
        got = _autocorrelation(e_v[:, :2], int(round(lag_s * 100)))
        assert np.all(np.abs(got - want) < 0.03), (lag_s, got, want)
    att = np.column_stack([ref["roll"].to_numpy(), ref["pitch"].to_numpy(),   # the circle is level
                           S.wrap_pi(ref["heading"].to_numpy() - yaw)])
    for k, sig in enumerate((0.03, 0.03, 0.1)):
        within(att[:, k].std() / DEG, sig)
        # second order with omega = 0.1 deg/s / sigma: (1 + omega tau) e^(-omega tau) at tau = 1/omega
        lag = int(round(sig / 0.1 * 100))
        assert abs(_autocorrelation(att[:, k:k + 1], lag)[0] - 2.0 * math.exp(-1.0)) < 0.05
    # the heading error drifts smoothly: over 10 ms it changes by far less than its 1 sigma
    assert np.std(np.diff(att[:, 2])) < 0.02 * 0.1 * DEG
    # the raw IMU outputs of the RT3003 stay white
    assert abs(_autocorrelation(ref[["f_x"]].to_numpy(), 1)[0]) < 0.02


def test_second_order_gauss_markov_exact_and_stationary():
    dt, omega = 0.01, 2.5
    phi = S.second_order_gauss_markov_transition(dt, omega)
    A = np.array([[0.0, 1.0], [-omega**2, -2.0 * omega]])
    np.testing.assert_allclose(phi, scipy.linalg.expm(A * dt), rtol=1e-12, atol=1e-14)
    n = 400_000
    w = np.random.default_rng(5).normal(size=(n, 2, 2))
    x0 = np.array([[0.02, -0.03], [0.0, 0.0]])
    x = S.second_order_gauss_markov(w, x0, dt, [0.02, 0.0], [0.05, 0.0])
    assert not x[:, 1].any()                                     # sigma 0: no error
    within(x[:, 0, 0].std(), 0.02)
    within(x[:, 0, 1].std(), 0.05)
    # v is the rate of p: its trapezoid integral over 1 s matches the change of p (v independent
    # of p would leave ~0.05 m)
    integ = np.r_[0.0, np.cumsum(0.5 * (x[1:, 0, 1] + x[:-1, 0, 1]) * dt)]
    mismatch = (integ[100:] - integ[:-100]) - (x[100:, 0, 0] - x[:-100, 0, 0])
    assert np.sqrt(np.mean(mismatch**2)) < 0.05 * 0.02, np.sqrt(np.mean(mismatch**2))
    # position autocorrelation (1 + omega tau) e^(-omega tau) at tau = 1/omega
    within(_autocorrelation(x[:, 0, :1], int(round(1 / omega / dt)))[0], 2.0 * math.exp(-1.0), rel=0.05)
    # against the plain recursion x_k = Phi x_(k-1) + L w_k (Q_d from Van Loan's matrix exponential)
    m = 2000
    G = np.zeros((4, 4))
    G[:2, :2], G[:2, 2:], G[2:, 2:] = -A, np.diag([0.0, 4 * omega**3 * 0.02**2]), A.T
    E = scipy.linalg.expm(G * dt)
    Qd = E[2:, 2:].T @ E[:2, 2:]
    L = np.linalg.cholesky(0.5 * (Qd + Qd.T))
    y, ref = x0[0].copy(), np.empty((m, 2))
    for k in range(m):
        y = phi @ y + L @ w[k, 0]
        ref[k] = y
    np.testing.assert_allclose(x[:m, 0], ref, rtol=1e-8, atol=1e-10)
    # state carried across calls: two halves equal one call
    a = S.second_order_gauss_markov(w[:700], x0, dt, [0.02, 0.0], [0.05, 0.0])
    b = S.second_order_gauss_markov(w[700:m], a[-1], dt, [0.02, 0.0], [0.05, 0.0])
    np.testing.assert_allclose(np.vstack([a, b]), x[:m], rtol=1e-9, atol=1e-12)


def test_oxts_error_rates_are_documented_and_consistent():
    c = sensor_config({})
    assert c["oxts"]["att_rate_sigma_dps"] == 0.01 == c["imu"]["gyro_bias_dps"]
    assert "assumption" in S.sensor_key_docs()["oxts.att_rate_sigma_dps"]
    with pytest.raises(ConfigError, match="att_rate_sigma_dps"):
        sensor_config({"oxts": {"att_rate_sigma_dps": 0.0}})
    with pytest.raises(ConfigError, match="vel_noise_mps"):
        sensor_config({"oxts": {"pos_sigma_h_m": 0.0}})
    sensor_config({"oxts": {"pos_sigma_h_m": 0.0, "pos_sigma_v_m": 0.0, "vel_noise_mps": 0.0}})


def test_correvit_velocity_at_rear_bumper(long_drive):
    blk, out = long_drive
    cor = out["correvit"]
    d = mounting()["correvit"]
    # w x d with w = (0, 0, r): (-r d_y, r d_x, 0); sensor frame forward-left
    within(cor["v_long"].mean(), V - YAW_RATE * d[1], rel=1e-3)
    within(cor["v_lat"].mean(), -YAW_RATE * d[0], rel=1e-2)
    assert cor["v_lat"].mean() > 0       # turning right, the rear swings out to the left
    within((cor["v_long"] - (V - YAW_RATE * d[1])).std(), 0.02)


def test_commands_zero_order_hold_and_flag(long_drive):
    blk, out = long_drive
    cmd = out["commands"]
    t_sim = np.interp(cmd["t"], blk["t_log"], blk["t_sim"])
    assert (cmd["maneuver_active"].to_numpy() == ((t_sim % 20.0) > 10.0))[np.abs(t_sim % 10.0) > 0.01].all()
    np.testing.assert_allclose(cmd["steer_angle_ref"], -0.02, atol=0.001 * DEG)


# ---------------------------------------------------------------- state and determinism
def test_output_independent_of_block_partition():
    blk = kinematic_circle_block(30.0, rate_hz=200.0)
    a = run(blk, chunk=len(blk))
    cuts = np.sort(np.random.default_rng(9).choice(np.arange(1, len(blk)), 17, replace=False))
    suite = SensorSuite({}, None, np.random.default_rng(1))
    parts: dict[str, list] = {}
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(blk)]):
        for k, df in suite.sample(blk.iloc[lo:hi]).items():
            parts.setdefault(k, []).append(df)
    b = {k: pd.concat(v, ignore_index=True) for k, v in parts.items()}
    assert set(a) == set(b)
    for k in a:
        pd.testing.assert_frame_equal(a[k], b[k], check_dtype=False, rtol=1e-12, atol=1e-12, obj=k)


def test_seed_reproducible_and_distinct():
    blk = kinematic_circle_block(10.0, rate_hz=100.0)
    a, b, c = run(blk, seed=5), run(blk, seed=5), run(blk, seed=6)
    pd.testing.assert_frame_equal(a["imu"], b["imu"])
    pd.testing.assert_frame_equal(a["gnss_pvt"], b["gnss_pvt"])
    assert not np.allclose(a["imu"]["f_x"], c["imu"]["f_x"])


def test_canonical_tables_have_the_schema_columns(long_drive):
    from evade.schema import TABLES
    blk, out = long_drive
    can = SensorSuite({}, None, np.random.default_rng(0)).canonical(out)
    for name in ("imu", "vehicle", "gnss", "pps", "commands", "reference", "correvit"):
        assert list(TABLES[name]) == [c for c in can[name].columns if c in TABLES[name]], name
        assert set(TABLES[name]) <= set(can[name].columns), name
    assert can["gnss"]["valid"].all()


def test_gnss_outage_flags_epochs_without_fix():
    blk = kinematic_circle_block(30.0, rate_hz=100.0)
    out = run(blk, {"gnss": {"outage_start_s": 10.0, "outage_duration_s": 5.0}})
    p = out["gnss_pvt"]
    t_sim = np.interp(p["t_valid"], blk["t_log"], blk["t_sim"])
    inside = (t_sim >= 10.0 - 1e-9) & (t_sim < 15.0 - 1e-9)
    assert inside.sum() == 25
    assert (p["fixType"][inside] == 0).all() and (p["flags"][inside] & 1 == 0).all()
    assert (p["fixType"][~inside] == 3).all() and (p["hAcc"][~inside] < 3.0).all()
    assert len(out["pps"]) == 31               # the time pulse goes on
    can = SensorSuite({}, None, np.random.default_rng(0)).canonical(out)["gnss"]
    assert (~can["valid"][inside]).all() and can["valid"][~inside].all()


def test_wheel_speeds_read_zero_at_standstill():
    blk = kinematic_circle_block(5.0, rate_hz=100.0, speed_mps=0.0)
    veh = run(blk)["vehicle"]
    assert (veh[[f"wheel_speed_{w}_kph" for w in ("fl", "fr", "rl", "rr")]].to_numpy() == 0.0).all()
