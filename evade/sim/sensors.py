"""Sensor models of the simulated test vehicle (ch. 2.2, Tables 2.2, 2.3 and B.2).

:class:`SensorSuite` turns blocks of plant rows (``evade.sim.plant.PLANT_COLUMNS``: the true state
at CG on the simulation clock, the GPS clock and the logger clock) into the rows each device sends:

=========== ======= ================================================================== ==========
stream      rate    content                                                            bus/topic
=========== ======= ================================================================== ==========
imu         100 Hz  MEMS IMU at its mounting point: specific force (lever arm), rates,  /can/imu
                    white noise, turn-on bias + bias random walk, DBC quantisation
imu_bias    100 Hz  the true IMU biases at the IMU sample times (for the truth table)   -
vehicle     100 Hz  wheel speeds [km/h, 0.01], EPS bevel angle [deg, 0.15], brake       /can/vehicle
                    pressure [bar, 0.1] (DBC units)
gnss_pvt    5 Hz    u-blox NAV-PVT raw rows (formats.ubx column names, SI) of the       /gnss/ubx
                    antenna, Gauss-Markov position error, jumps, output delay; plus
                    ``t_avail`` (logger time the frame is complete) and ``t_valid``
                    (true logger time of the epoch; not a NAV-PVT field)
tim_tp      1 Hz    TIM-TP raw rows announcing the next pulse, with ``t_avail``         /gnss/ubx
pps         1 Hz    time-pulse edges: ``t_log`` (logger), ``tow_pulse``, ``week``       /gnss/pps
reference   100 Hz  OxTS RT3003 at its measurement point (canonical ``reference`` +     /oxts/ncom
                    ``gps_time_s``): Gauss-Markov position/velocity (one consistent
                    trajectory) and attitude errors, white raw IMU noise
correvit    100 Hz  velocity over ground at the Correvit (rear bumper), sensor frame    /can/testrig
commands    100 Hz  test-rig commands and the manoeuvre flag                            /can/testrig
=========== ======= ================================================================== ==========

Every error parameter is a key of the scenario's ``[sensors]`` section; :data:`SENSOR_DEFAULTS`
(the TOML text below, each key documented with its source and unit) is both the defaults and the
schema, and :func:`sensor_config` validates a scenario's section against it.

Frames and mounting: the b-frame is the IMU frame (forward-right-down), aligned with the vehicle
body. ``mounting.r_imu_cg_b_m`` is the vector IMU -> CG (Table B.2), so a device at
``r_imu_<dev>_b_m`` (from the IMU) sits at ``d = r_imu_<dev> - r_imu_cg`` from CG.

Random numbers: every noise source draws from its own child generator of the ``rng`` handed in,
one draw per sample in sample order, so the output does not depend on how the simulation loop cuts
the plant history into blocks (a test checks this).
"""

from __future__ import annotations

import difflib
import math
import tomllib
from typing import Any, Mapping

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from evade.errors import ConfigError

# --------------------------------------------------------------------------------------------
# Configuration: the [sensors] section of a scenario
# --------------------------------------------------------------------------------------------

SENSOR_DEFAULTS = """\
[imu]
# Sample rate of the MEMS IMU on the imu CAN bus (Table 2.3) [Hz]
rate_hz = 100.0
# Accelerometer white noise per sample, 1 sigma, each axis (Table 2.3) [m/s^2]
accel_noise_mps2 = 0.02
# Angular rate white noise per sample, 1 sigma, each axis (Table 2.3) [deg/s]
gyro_noise_dps = 0.2
# Accelerometer turn-on bias, 1 sigma, each axis (Table 2.3) [m/s^2]
accel_bias_mps2 = 0.01
# Angular rate turn-on bias, 1 sigma, each axis (Table 2.3) [deg/s]
gyro_bias_dps = 0.01
# Accelerometer bias random walk (not in the thesis; well below Table C.1's filter tuning) [m/s^2/sqrt(s)]
accel_bias_walk_mps2_rts = 1.0e-4
# Angular rate bias random walk (not in the thesis; well below Table C.1's filter tuning) [deg/s/sqrt(s)]
gyro_bias_walk_dps_rts = 1.0e-4
# CAN transport latency from sampling to the logger's time stamp (assumption) [s]
latency_s = 0.0

[gnss]
# Navigation solution rate of the u-blox LEA-6T (Table 2.2) [Hz]
rate_hz = 5.0
# Horizontal position error, first-order Gauss-Markov, 1 sigma per axis (Table 2.2: 4.1 m 2 sigma) [m]
pos_sigma_h_m = 2.05
# Vertical position error, first-order Gauss-Markov, 1 sigma (assumption: 1.7 x horizontal, typical VDOP/HDOP) [m]
pos_sigma_v_m = 3.5
# Correlation time of the position error (assumption; slowly wandering EGNOS solution) [s]
pos_tau_s = 120.0
# Rate of sudden position jumps, e.g. at satellite constellation changes (assumption) [1/s]
jump_rate_per_s = 0.01
# Smallest horizontal position jump (assumption) [m]
jump_min_m = 0.1
# Largest horizontal position jump (assumption) [m]
jump_max_m = 0.5
# Velocity white noise, 1 sigma, north and east (Table 2.2) [m/s]
vel_noise_mps = 0.1
# Velocity white noise, 1 sigma, down (assumption: 1.5 x horizontal) [m/s]
vel_noise_d_mps = 0.15
# Course angle white noise, 1 sigma, above course_speed_ref_mps (Table 2.2) [deg]
course_noise_deg = 0.5
# Below this speed the course noise grows as course_noise_deg * course_speed_ref_mps / speed (assumption) [m/s]
course_speed_ref_mps = 5.0
# Shortest output delay from the epoch to the complete NAV-PVT frame at the logger (ch. 2.2.1.2: mean 0.18 s) [s]
delay_min_s = 0.17
# Longest output delay (ch. 2.2.1.2) [s]
delay_max_s = 0.20
# Serial line speed of the receiver (frame transmission time) [baud]
baud = 115200.0
# Satellites used, mean (assumption) [-]
num_sv = 9
# Start of a GNSS outage (e.g. under a bridge), simulation time (assumption; see outage_duration_s) [s]
outage_start_s = 0.0
# Duration of the outage, 0 = none: NAV-PVT reports no fix (fixType 0, gnssFixOK 0) while time pulses go on [s]
outage_duration_s = 0.0
# Time-pulse edge jitter at the logger, 1 sigma (Table 2.2: 30 ns 2 sigma, plus logger input capture) [s]
pps_jitter_s = 1.0e-6
# Time-pulse quantisation error reported in TIM-TP qErr, 1 sigma (u-blox: a few ns) [s]
pps_qerr_s = 5.0e-9

[vehicle]
# Cycle of the vehicle CAN messages Bremse_3, Lenkhilfe_3, Bremse_5 (assumption) [Hz]
rate_hz = 100.0
# Wheel speed white noise, 1 sigma (assumption; tooth-wheel jitter) [m/s]
wheel_speed_noise_mps = 0.01
# Slowest wheel speed the ABS sensor detects; slower wheels read 0 (assumption; active sensors) [km/h]
wheel_speed_min_kph = 0.5
# EPS bevel angle white noise, 1 sigma (assumption; below the 0.15 deg resolution) [deg]
steer_bevel_noise_deg = 0.05
# Brake pressure white noise, 1 sigma (assumption) [bar]
brake_pressure_noise_bar = 0.05
# CAN transport latency from sampling to the logger's time stamp (assumption) [s]
latency_s = 0.0

[oxts]
# Output rate of the OxTS RT3003 (Table 2.3) [Hz]
rate_hz = 100.0
# Horizontal position error, 1 sigma per axis: Table 2.3's 0.04 m 2-sigma horizontal accuracy is the
# radius holding 95.4 % of the fixes (the thesis' definition, ch. 2.2.1.2), i.e. 2.48 sigma of each
# axis; second-order Gauss-Markov, its rate is the velocity error [m]
pos_sigma_h_m = 0.0161
# Vertical position error, 1 sigma (assumption: 1.5 x horizontal); second-order Gauss-Markov like the horizontal [m]
pos_sigma_v_m = 0.03
# Velocity error, 1 sigma, each axis: Table 2.3's 0.05 m/s 1-sigma horizontal accuracy is the radius
# holding 68.3 % (ch. 2.2.1.2), i.e. 1.515 sigma of each axis; the time derivative of the position
# error (one consistent trajectory), time scale pos_sigma / vel_noise (0.5 s horizontal) [m/s]
vel_noise_mps = 0.033
# Heading error, 1 sigma (Table 2.3); second-order Gauss-Markov, its rate is att_rate_sigma_dps [deg]
heading_noise_deg = 0.1
# Roll and pitch error, 1 sigma (assumption: RT3003 data sheet 0.03 deg); second-order Gauss-Markov like the heading [deg]
roll_pitch_noise_deg = 0.03
# Rate of the attitude errors, 1 sigma: the residual gyro bias of the RT3003's own filter (assumption: Table 2.3's rate bias); time scale heading 10 s, roll/pitch 3 s [deg/s]
att_rate_sigma_dps = 0.01
# Acceleration white noise, 1 sigma, each axis (Table 2.3) [m/s^2]
accel_noise_mps2 = 0.02
# Angular rate white noise, 1 sigma, each axis (Table 2.3) [deg/s]
gyro_noise_dps = 0.2
# NCOM navigation status byte written (4 = locked) [-]
nav_status = 4
# Latency from the measurement to the packet's arrival at the logger (assumption) [s]
latency_s = 0.0

[correvit]
# Sample rate of the Correvit's analog interface, sent on the test-rig bus (ch. 2.2.1.4) [Hz]
rate_hz = 100.0
# Longitudinal and lateral velocity white noise, 1 sigma (assumption) [m/s]
noise_mps = 0.02

[testrig]
# Cycle of the test-rig CAN bus carrying Testrig_Cmd and Correvit (assumption) [Hz]
rate_hz = 100.0
# CAN transport latency from sampling to the logger's time stamp (assumption) [s]
latency_s = 0.0
"""

SENSOR_SCHEMA: dict[str, dict[str, Any]] = tomllib.loads(SENSOR_DEFAULTS)


def sensor_key_docs() -> dict[str, str]:
    """``device.key`` -> the comment line documenting it in :data:`SENSOR_DEFAULTS`."""
    docs: dict[str, str] = {}
    section, pending = "", ""
    for line in SENSOR_DEFAULTS.splitlines():
        s = line.strip()
        if s.startswith("[") and s.endswith("]"):
            section = s[1:-1]
        elif s.startswith("#"):
            pending = s[1:].strip()
        elif "=" in s:
            docs[f"{section}.{s.split('=')[0].strip()}"] = pending
    return docs


def _suggest(key: str, candidates) -> str:
    close = difflib.get_close_matches(key, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def sensor_config(section: Mapping[str, Any] | None = None, source: str = "scenario") -> dict[str, dict[str, Any]]:
    """The scenario's ``[sensors]`` section validated and merged over :data:`SENSOR_DEFAULTS`.

    Raises :class:`ConfigError` naming ``sensors.<device>.<key>`` for unknown keys (with a
    did-you-mean), wrong types and negative values."""
    cfg = {dev: dict(keys) for dev, keys in SENSOR_SCHEMA.items()}
    for dev, keys in (section or {}).items():
        if dev not in SENSOR_SCHEMA:
            raise ConfigError(f"{source}: unknown sensor 'sensors.{dev}'{_suggest(dev, SENSOR_SCHEMA)};"
                              f" known: {', '.join(SENSOR_SCHEMA)}")
        if not isinstance(keys, Mapping):
            raise ConfigError(f"{source}: 'sensors.{dev}' must be a table of keys")
        for key, value in keys.items():
            schema = SENSOR_SCHEMA[dev]
            if key not in schema:
                raise ConfigError(f"{source}: unknown key 'sensors.{dev}.{key}'{_suggest(key, schema)};"
                                  f" known keys in [sensors.{dev}]: {', '.join(schema)}")
            ref = schema[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{source}: 'sensors.{dev}.{key}' = {value!r} must be a number like the default {ref!r}")
            if isinstance(ref, int) and not isinstance(value, int):
                raise ConfigError(f"{source}: 'sensors.{dev}.{key}' = {value!r} must be an integer")
            if value < 0:
                raise ConfigError(f"{source}: 'sensors.{dev}.{key}' = {value!r} must not be negative")
            cfg[dev][key] = type(ref)(value)
    for dev in ("imu", "gnss", "vehicle", "oxts", "correvit", "testrig"):
        if cfg[dev]["rate_hz"] <= 0:
            raise ConfigError(f"{source}: 'sensors.{dev}.rate_hz' must be positive")
    g = cfg["gnss"]
    if g["delay_min_s"] > g["delay_max_s"]:
        raise ConfigError(f"{source}: sensors.gnss.delay_min_s ({g['delay_min_s']}) exceeds delay_max_s ({g['delay_max_s']})")
    if g["jump_min_m"] > g["jump_max_m"]:
        raise ConfigError(f"{source}: sensors.gnss.jump_min_m ({g['jump_min_m']}) exceeds jump_max_m ({g['jump_max_m']})")
    if g["pos_tau_s"] <= 0:
        raise ConfigError(f"{source}: sensors.gnss.pos_tau_s must be positive")
    o = cfg["oxts"]
    for key, rate in (("pos_sigma_h_m", "vel_noise_mps"), ("pos_sigma_v_m", "vel_noise_mps"),
                      ("heading_noise_deg", "att_rate_sigma_dps"), ("roll_pitch_noise_deg", "att_rate_sigma_dps")):
        if (o[key] == 0.0) != (o[rate] == 0.0):
            raise ConfigError(f"{source}: sensors.oxts.{key} = {o[key]} and sensors.oxts.{rate} = {o[rate]}:"
                              f" both zero or both positive (the second is the rate of the first's error)")
    if g["baud"] <= 0:
        raise ConfigError(f"{source}: sensors.gnss.baud must be positive")
    return cfg


# --------------------------------------------------------------------------------------------
# Resolution of the CAN signals: the scale factors of formats/dbc/evade_*.dbc (a test checks that
# they agree). The streams carry values already quantised to them.
# --------------------------------------------------------------------------------------------

LSB = {
    "accel_mps2": 0.001,        # evade_imu.dbc IMU_Accel.AccelX/Y/Z
    "rate_dps": 0.01,           # evade_imu.dbc IMU_Rate.RateX/Y/Z
    "wheel_speed_kph": 0.01,    # evade_vehicle.dbc Bremse_3.Radgeschw__*_4_1 (VW PQ)
    "bevel_deg": 0.15,          # evade_vehicle.dbc Lenkhilfe_3.LH3_BLW (VW PQ)
    "brake_bar": 0.1,           # evade_vehicle.dbc Bremse_5.BR5_Bremsdruck (VW PQ)
    "steer_ref_deg": 0.002,     # evade_testrig.dbc Testrig_Cmd.SteerAngleRef
    "accel_ref_mps2": 0.001,    # evade_testrig.dbc Testrig_Cmd.AccelRef
    "v_long_mps": 0.002,        # evade_testrig.dbc Correvit.VLong
    "v_lat_mps": 0.001,         # evade_testrig.dbc Correvit.VLat
}
RAW_MAX = {"wheel_speed_kph": 2**15 - 1, "bevel_deg": 2**12 - 1, "brake_bar": 2**12 - 1}

DEG = math.pi / 180.0
KPH = 1.0 / 3.6
BAR = 1.0e5
GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ns")
# GPS - UTC leap seconds [s] from the GPS time [s since the GPS epoch] they took effect (IERS)
GPS_UTC_LEAPS = ((0.0, 0), (46828800.0, 1), (78364801.0, 2), (109900802.0, 3), (173059203.0, 4),
                 (252028804.0, 5), (315187205.0, 6), (346723206.0, 7), (393984007.0, 8),
                 (425520008.0, 9), (457056009.0, 10), (504489610.0, 11), (551750411.0, 12),
                 (599184012.0, 13), (820108813.0, 14), (914803214.0, 15), (1025136015.0, 16),
                 (1119744016.0, 17), (1167264017.0, 18))
NAV_PVT_FRAME_BYTES = 100    # 6 header + 92 payload + 2 checksum
TIM_TP_FRAME_BYTES = 24      # 6 + 16 + 2
WEEK_S = 604800.0

# WGS84 (as the receiver reports it)
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    """Round to the signal resolution ``lsb`` (what a DBC signal with that scale can carry)."""
    return np.round(np.asarray(x, dtype=np.float64) / lsb) * lsb


# --------------------------------------------------------------------------------------------
# Kinematics of a point on the rigid vehicle body
# --------------------------------------------------------------------------------------------

def dcm_b_to_n(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_b_n (N, 3, 3) from Euler angles, z-y-x sequence (app. C, NED / FRD)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cp * cy
    R[..., 0, 1] = sr * sp * cy - cr * sy
    R[..., 0, 2] = cr * sp * cy + sr * sy
    R[..., 1, 0] = cp * sy
    R[..., 1, 1] = sr * sp * sy + cr * cy
    R[..., 1, 2] = cr * sp * sy - sr * cy
    R[..., 2, 0] = -sp
    R[..., 2, 1] = sr * cp
    R[..., 2, 2] = cr * cp
    return R


def specific_force_at_point_b(f_cg_b: np.ndarray, w_b: np.ndarray, wdot_b: np.ndarray,
                              d_b: np.ndarray) -> np.ndarray:
    """Specific force at a point ``d_b`` from CG on the rigid body (b-frame):
    f_P = f_CG + wdot x d + w x (w x d) (the lever-arm terms of the rigid-body acceleration).
    The plant's w_b is w_ib (with earth rate, ~7e-5 rad/s); its effect on the lever-arm terms is
    below 1e-8 m/s^2 and is not separated out."""
    d = np.broadcast_to(d_b, f_cg_b.shape)
    return f_cg_b + np.cross(wdot_b, d) + np.cross(w_b, np.cross(w_b, d))


def velocity_at_point_n(vel_cg_n: np.ndarray, R_b_n: np.ndarray, w_b: np.ndarray, d_b: np.ndarray) -> np.ndarray:
    """Velocity of a point ``d_b`` from CG: v_P^n = v_CG^n + R_b^n (w^b x d^b) (cf. 4.1-4.3)."""
    return vel_cg_n + np.einsum("nij,nj->ni", R_b_n, np.cross(w_b, np.broadcast_to(d_b, w_b.shape)))


def wgs84_radii(lat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Meridian radius R_M and normal radius R_N of the WGS84 ellipsoid (app. C)."""
    s2 = np.sin(lat) ** 2
    w = np.sqrt(1.0 - WGS84_E2 * s2)
    return WGS84_A * (1.0 - WGS84_E2) / w**3, WGS84_A / w


def offset_llh(lat: np.ndarray, lon: np.ndarray, height: np.ndarray,
               d_n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """lat, lon, height of a point displaced by the small NED vector ``d_n`` (m)."""
    R_M, R_N = wgs84_radii(lat)
    lat2 = lat + d_n[:, 0] / (R_M + height)
    lon2 = lon + d_n[:, 1] / ((R_N + height) * np.cos(lat))
    return lat2, lon2, height - d_n[:, 2]


def gauss_markov(white: np.ndarray, x0: np.ndarray, dt: float, tau: float, sigma) -> np.ndarray:
    """First-order Gauss-Markov process sampled at ``dt``: x_k = phi x_(k-1) + sigma sqrt(1-phi^2) w_k,
    phi = exp(-dt/tau), stationary standard deviation ``sigma`` (scalar or one per column).
    ``white`` (N, m) are N(0,1) draws, ``x0`` (m,) the state before the first sample. Returns (N, m)."""
    phi = math.exp(-dt / tau)
    q = np.asarray(sigma, dtype=np.float64) * math.sqrt(1.0 - phi * phi)
    if white.shape[0] == 0:
        return np.zeros((0,) + white.shape[1:])
    y, _ = lfilter([1.0], [1.0, -phi], white * q, axis=0,
                   zi=(phi * np.asarray(x0, dtype=np.float64))[None, :])
    return y


def second_order_gauss_markov_transition(dt: float, omega: np.ndarray) -> np.ndarray:
    """Transition (m, 2, 2) over ``dt`` of the critically damped second-order Gauss-Markov process
    p'' = -omega^2 p - 2 omega p' + w, state (p, p'): expm(A dt) = e^(-omega dt) [[1 + omega dt, dt],
    [-omega^2 dt, 1 - omega dt]] (A = [[0, 1], [-omega^2, -2 omega]], double eigenvalue -omega)."""
    om = np.asarray(omega, dtype=np.float64)
    e = np.exp(-om * dt)
    return np.stack([np.stack([e * (1.0 + om * dt), e * dt], -1),
                     np.stack([-e * om * om * dt, e * (1.0 - om * dt)], -1)], -2)


def second_order_gauss_markov(white: np.ndarray, x0: np.ndarray, dt: float, sigma_p, sigma_v) -> np.ndarray:
    """Position error and its rate as one critically damped second-order Gauss-Markov process per
    column, sampled exactly at ``dt``: x_k = Phi x_(k-1) + L w_k, x = (p, v), v = dp/dt.

    Its stationary covariance is diag(sigma_p^2, sigma_v^2) with sigma_v = omega sigma_p, so the two
    1-sigma values fix omega = sigma_v / sigma_p; Q_d = P_inf - Phi P_inf Phi^T (exact), L its
    Cholesky factor. ``white`` (N, m, 2) are N(0,1) draws, ``x0`` (m, 2) the state before the
    first sample. Returns (N, m, 2). Columns with sigma_p = sigma_v = 0 stay zero."""
    sp = np.broadcast_to(np.asarray(sigma_p, dtype=np.float64), white.shape[1:2])
    sv = np.broadcast_to(np.asarray(sigma_v, dtype=np.float64), white.shape[1:2])
    n, m = white.shape[0], white.shape[1]
    out = np.zeros((n, m, 2))
    if n == 0:
        return out
    live = (sp > 0.0) & (sv > 0.0)
    for j in np.flatnonzero(live):
        om = sv[j] / sp[j]
        phi = second_order_gauss_markov_transition(dt, om)
        p_inf = np.diag([sp[j] ** 2, sv[j] ** 2])
        q_d = p_inf - phi @ p_inf @ phi.T
        u = white[:, j, :] @ np.linalg.cholesky(0.5 * (q_d + q_d.T)).T
        # zero-state response: (I - Phi z^-1)^-1 u, denominator det = (1 - e z^-1)^2
        e = math.exp(-om * dt)
        den = [1.0, -2.0 * e, e * e]
        p = lfilter([1.0, -phi[1, 1]], den, u[:, 0]) + lfilter([0.0, phi[0, 1]], den, u[:, 1])
        v = lfilter([0.0, phi[1, 0]], den, u[:, 0]) + lfilter([1.0, -phi[0, 0]], den, u[:, 1])
        # free response Phi^(k+1) x0 = expm(A (k+1) dt) x0
        k = np.arange(1, n + 1)
        ek = np.exp(-om * k * dt)
        tk = k * dt
        x0j = np.asarray(x0, dtype=np.float64)[j]
        out[:, j, 0] = p + ek * ((1.0 + om * tk) * x0j[0] + tk * x0j[1])
        out[:, j, 1] = v + ek * (-om * om * tk * x0j[0] + (1.0 - om * tk) * x0j[1])
    return out


def course_noise_sigma_rad(speed: np.ndarray, sigma_rad: float, speed_ref: float) -> np.ndarray:
    """Course angle noise, growing as 1/speed below ``speed_ref`` (the course of a slow vehicle is
    ill-defined), capped at pi."""
    grow = speed_ref / np.maximum(speed, 1e-3)
    return np.minimum(sigma_rad * np.maximum(1.0, grow), math.pi)


def interp_linear_ends(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Piecewise-linear table lookup, continued linearly beyond the first and last segment."""
    x = np.asarray(x, dtype=np.float64)
    out = np.interp(x, xp, fp)
    lo, hi = x < xp[0], x > xp[-1]
    out[lo] = fp[0] + (x[lo] - xp[0]) * (fp[1] - fp[0]) / (xp[1] - xp[0])
    out[hi] = fp[-1] + (x[hi] - xp[-1]) * (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    return out


def wrap_pi(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


def gps_utc_leap_s(gps_s: np.ndarray) -> np.ndarray:
    """GPS - UTC [s] at GPS time ``gps_s`` (s since the GPS epoch)."""
    starts = np.array([s for s, _ in GPS_UTC_LEAPS])
    leaps = np.array([n for _, n in GPS_UTC_LEAPS])
    return leaps[np.searchsorted(starts, np.asarray(gps_s, dtype=np.float64), side="right") - 1]


def gps_to_utc_fields(week: np.ndarray, tow: np.ndarray) -> dict[str, np.ndarray]:
    """NAV-PVT's UTC date and time fields for GPS week/time of week (with the leap seconds then)."""
    gps_s = week.astype(np.float64) * WEEK_S + tow
    ns = np.round((gps_s - gps_utc_leap_s(gps_s)) * 1e9).astype(np.int64)
    # u-blox rounds the UTC time to the nearest second and gives the rest in 'nano' (may be < 0)
    whole_ns = np.floor_divide(ns + 500_000_000, 1_000_000_000) * 1_000_000_000
    nano = (ns - whole_ns) * 1e-9
    t = GPS_EPOCH + whole_ns.astype("timedelta64[ns]")
    day = t.astype("datetime64[D]")
    month = t.astype("datetime64[M]")
    year = t.astype("datetime64[Y]")
    sod = ((t - day) // np.timedelta64(1, "s")).astype(np.int64)
    return {"year": year.astype(np.int64) + 1970, "month": (month - year).astype(np.int64) + 1,
            "day": (day - month.astype("datetime64[D]")).astype(np.int64) + 1,
            "hour": sod // 3600, "min": (sod // 60) % 60, "sec": sod % 60, "nano": nano}


# --------------------------------------------------------------------------------------------
# The suite
# --------------------------------------------------------------------------------------------

# plant columns the sensors read (evade.sim.plant.PLANT_COLUMNS)
_NEEDED = ("t_sim", "t_gps", "t_log", "lat", "lon", "height", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw",
           "w_b_x", "w_b_y", "w_b_z", "wdot_b_x", "wdot_b_y", "wdot_b_z", "f_b_x", "f_b_y", "f_b_z",
           "steer_angle", "steer_angle_ref", "accel_ref", "brake_pressure", "maneuver_active",
           "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")

_CHANNELS = ("imu_white", "imu_bias", "imu_walk", "gnss_pos", "gnss_vel", "gnss_course", "gnss_delay",
             "gnss_jump", "gnss_misc", "pps", "vehicle", "oxts_pos", "oxts_white", "correvit", "phase", "pps_qerr",
             "oxts_att")


def _mounting(scenario: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """(mounting, signals) sections of the scenario's vehicle profile (defaults without one)."""
    prof = getattr(scenario, "profile", None)
    if prof is None:
        from evade.profile import defaults
        prof = defaults()
    return prof["mounting"], prof["signals"]


class _Grid:
    """A periodic sample grid on one time axis: t_k = phase + k / rate, consumed block by block."""

    def __init__(self, rate_hz: float, phase_s: float) -> None:
        self.rate = rate_hz
        self.phase = phase_s
        self.k_next: int | None = None

    def take(self, x0: float, x1: float) -> np.ndarray:
        """Grid times in [x0, x1] on the first block, then in (previous x1, x1]."""
        if self.k_next is None:
            self.k_next = int(math.ceil((x0 - self.phase) * self.rate - 1e-9))
        k_end = int(math.floor((x1 - self.phase) * self.rate + 1e-9))
        if k_end < self.k_next:
            return np.zeros(0)
        k = np.arange(self.k_next, k_end + 1)
        self.k_next = k_end + 1
        return self.phase + k / self.rate


class SensorSuite:
    """All sensors of the test vehicle; ``sample(block)`` -> the rows produced within the block."""

    def __init__(self, cfg: Mapping[str, Any] | None, scenario: Any = None, rng: np.random.Generator | None = None) -> None:
        self.cfg = sensor_config(cfg, source=getattr(scenario, "source", "scenario"))
        self.mounting, self.signals = _mounting(scenario)
        rng = rng if rng is not None else np.random.default_rng(0)
        self.rng = dict(zip(_CHANNELS, rng.spawn(len(_CHANNELS))))
        m = self.mounting
        r_cg = np.asarray(m["r_imu_cg_b_m"], dtype=np.float64)
        # lever arms from CG (b-frame): d = r_imu_dev - r_imu_cg
        self.d_imu = -r_cg
        self.d_antenna = np.asarray(m["r_imu_antenna_b_m"], dtype=np.float64) - r_cg
        self.d_oxts = np.asarray(m["r_imu_oxts_b_m"], dtype=np.float64) - r_cg
        self.d_correvit = np.asarray(m["r_imu_correvit_b_m"], dtype=np.float64) - r_cg
        self.correvit_yaw = float(m.get("correvit_yaw_misalignment_rad", 0.0))
        steer = self.signals.get("steer_angle", {})
        self.lut_in = np.asarray(steer.get("lut_in", []), dtype=np.float64)     # bevel [rad]
        self.lut_out = np.asarray(steer.get("lut_out", []), dtype=np.float64)   # wheel [rad]
        ph = self.rng["phase"].uniform(size=5)
        c = self.cfg
        # each device samples on its own clock phase (sim time), the receiver on GPS time
        self.grid = {
            "imu": _Grid(c["imu"]["rate_hz"], ph[0] / c["imu"]["rate_hz"]),
            "vehicle": _Grid(c["vehicle"]["rate_hz"], ph[1] / c["vehicle"]["rate_hz"]),
            "oxts": _Grid(c["oxts"]["rate_hz"], 0.0),     # the RT3003 outputs on GPS time
            "testrig": _Grid(c["testrig"]["rate_hz"], ph[2] / c["testrig"]["rate_hz"]),
            "gnss": _Grid(c["gnss"]["rate_hz"], 0.0),
            "pps": _Grid(1.0, 0.0),
        }
        # persistent states
        i = c["imu"]
        self.bias_f = self.rng["imu_bias"].normal(0.0, i["accel_bias_mps2"], 3)
        self.bias_w = self.rng["imu_bias"].normal(0.0, i["gyro_bias_dps"] * DEG, 3)
        g = c["gnss"]
        self.gnss_err = self.rng["gnss_pos"].normal(0.0, 1.0, 3) * np.array(
            [g["pos_sigma_h_m"], g["pos_sigma_h_m"], g["pos_sigma_v_m"]])
        o = c["oxts"]
        # position and velocity errors (n, e, d) x (p, v) and attitude errors (roll, pitch,
        # heading), drawn from their stationary distributions at the start
        self.oxts_pos_sigma = np.array([o["pos_sigma_h_m"], o["pos_sigma_h_m"], o["pos_sigma_v_m"]])
        self.oxts_err = self.rng["oxts_pos"].normal(0.0, 1.0, (3, 2)) * np.column_stack(
            [self.oxts_pos_sigma, np.full(3, o["vel_noise_mps"])])
        self.oxts_att_sigma = np.array([o["roll_pitch_noise_deg"], o["roll_pitch_noise_deg"], o["heading_noise_deg"]]) * DEG
        self.oxts_att_err = self.rng["oxts_att"].normal(0.0, 1.0, (3, 2)) * np.column_stack(
            [self.oxts_att_sigma, np.full(3, o["att_rate_sigma_dps"] * DEG)])
        self.num_sv = int(g["num_sv"])
        self._prev: tuple[np.ndarray, int] | None = None
        self._gps0: tuple[int, float] | None = None   # (week0, 0) reference of the GPS axis
        self._pending: dict[str, dict[str, np.ndarray]] = {}   # stream -> columns not yet at the logger
        self._last_avail = -math.inf

    # -- helpers ---------------------------------------------------------------------------
    @staticmethod
    def _interp(x: np.ndarray, blk: dict[str, np.ndarray], xs: np.ndarray, cols) -> dict[str, np.ndarray]:
        out = {}
        for c in cols:
            out[c] = np.interp(xs, x, blk[c])
        return out

    def _block_arrays(self, block: pd.DataFrame) -> dict[str, np.ndarray]:
        """The plant columns the sensors need, as float arrays, with the last row of the previous
        block prepended (so that samples between two blocks interpolate)."""
        m = block[list(_NEEDED)].to_numpy(dtype=np.float64)
        week = block["week"].to_numpy(np.int64)
        if self._prev is not None:
            m = np.vstack([self._prev[0][None, :], m])
            week = np.r_[self._prev[1], week]
        self._prev = (m[-1].copy(), int(week[-1]))
        a = dict(zip(_NEEDED, m.T))
        a["yaw"] = np.unwrap(a["yaw"])
        if self._gps0 is None:
            self._gps0 = (int(week[0]), 0.0)
        a["gps"] = (week - self._gps0[0]) * WEEK_S + a["t_gps"]   # continuous GPS seconds
        return a

    def _state_at(self, a: dict[str, np.ndarray], x: np.ndarray, xs: np.ndarray) -> dict[str, np.ndarray]:
        cols = ["t_sim", "t_log", "gps", "lat", "lon", "height", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw",
                *[f"{p}_{ax}" for p in ("w_b", "wdot_b", "f_b") for ax in "xyz"]]
        s = self._interp(x, a, xs, cols)
        s["R"] = dcm_b_to_n(s["roll"], s["pitch"], s["yaw"])
        s["w"] = np.stack([s["w_b_x"], s["w_b_y"], s["w_b_z"]], axis=1)
        s["wdot"] = np.stack([s["wdot_b_x"], s["wdot_b_y"], s["wdot_b_z"]], axis=1)
        s["f"] = np.stack([s["f_b_x"], s["f_b_y"], s["f_b_z"]], axis=1)
        s["v_n"] = np.stack([s["vel_n"], s["vel_e"], s["vel_d"]], axis=1)
        return s

    # -- the sensors -----------------------------------------------------------------------
    def sample(self, plant_block: pd.DataFrame) -> dict[str, pd.DataFrame]:
        """Sensor rows produced within ``plant_block`` (plant rows in time order, following the
        previous block). GNSS rows are returned in the block in which they become available at
        the logger (``t_avail``), like a logger would record them."""
        if len(plant_block) == 0:
            return {}
        a = self._block_arrays(plant_block)
        t0, t1 = a["t_sim"][0], a["t_sim"][-1]
        out: dict[str, pd.DataFrame] = {}
        ts = self.grid["imu"].take(t0, t1)
        out["imu"], out["imu_bias"] = self._imu(self._state_at(a, a["t_sim"], ts))
        ts = self.grid["vehicle"].take(t0, t1)
        out["vehicle"] = self._vehicle(a, ts)
        g0, g1 = a["gps"][0], a["gps"][-1]
        gs = self.grid["oxts"].take(g0, g1)
        out["reference"] = self._oxts(self._state_at(a, a["gps"], gs))
        ts = self.grid["testrig"].take(t0, t1)
        out["commands"], out["correvit"] = self._testrig(a, ts)
        gs = self.grid["gnss"].take(g0, g1)
        self._gnss(self._state_at(a, a["gps"], gs))
        ps = self.grid["pps"].take(g0, g1)
        out["pps"] = self._pps(a, ps)
        out["gnss_pvt"], out["tim_tp"] = self._release(a["t_log"][-1])
        return out

    def _imu(self, s: dict[str, np.ndarray]) -> tuple[pd.DataFrame, pd.DataFrame]:
        c = self.cfg["imu"]
        n = len(s["t_sim"])
        dt = 1.0 / c["rate_hz"]
        f = specific_force_at_point_b(s["f"], s["w"], s["wdot"], self.d_imu)
        # bias random walk (3.8), (3.9 as corrected in ERRATA): b_k = b_(k-1) + sigma_rw sqrt(dt) n_k
        walk = self.rng["imu_walk"].normal(0.0, 1.0, (n, 6)) * math.sqrt(dt)
        bf = self.bias_f + np.cumsum(walk[:, :3] * c["accel_bias_walk_mps2_rts"], axis=0)
        bw = self.bias_w + np.cumsum(walk[:, 3:] * c["gyro_bias_walk_dps_rts"] * DEG, axis=0)
        if n:
            self.bias_f, self.bias_w = bf[-1].copy(), bw[-1].copy()
        white = self.rng["imu_white"].normal(0.0, 1.0, (n, 6))
        # sensor error model (3.6), (3.7): f~ = f + b_a + n_a, w~ = w + b_w + n_w
        f_meas = quantise(f + bf + white[:, :3] * c["accel_noise_mps2"], LSB["accel_mps2"])
        w_meas = quantise((s["w"] + bw) / DEG + white[:, 3:] * c["gyro_noise_dps"], LSB["rate_dps"]) * DEG
        t = s["t_log"] + c["latency_s"]
        imu = pd.DataFrame({"t": t, "f_x": f_meas[:, 0], "f_y": f_meas[:, 1], "f_z": f_meas[:, 2],
                            "w_x": w_meas[:, 0], "w_y": w_meas[:, 1], "w_z": w_meas[:, 2]})
        bias = pd.DataFrame({"t": t, "t_sim": s["t_sim"],
                             **{f"bias_f_{ax}": bf[:, i] for i, ax in enumerate("xyz")},
                             **{f"bias_w_{ax}": bw[:, i] for i, ax in enumerate("xyz")}})
        return imu, bias

    def bevel_from_wheel_angle(self, delta: np.ndarray) -> np.ndarray:
        """EPS bevel angle [rad] for a front wheel angle [rad]: the inverse of the profile's
        lookup table bevel -> wheel (ch. 2.2.2.1, Fig. 2.9); linear beyond its ends."""
        if self.lut_in.size < 2:
            return np.asarray(delta, dtype=np.float64)
        return interp_linear_ends(delta, self.lut_out, self.lut_in)

    def wheel_angle_from_bevel(self, bevel: np.ndarray) -> np.ndarray:
        """Front wheel angle [rad] from the EPS bevel angle [rad] through the lookup table."""
        if self.lut_in.size < 2:
            return np.asarray(bevel, dtype=np.float64)
        return interp_linear_ends(bevel, self.lut_in, self.lut_out)

    def _vehicle(self, a: dict[str, np.ndarray], ts: np.ndarray) -> pd.DataFrame:
        c = self.cfg["vehicle"]
        n = len(ts)
        x = a["t_sim"]
        white = self.rng["vehicle"].normal(0.0, 1.0, (n, 6))
        out: dict[str, np.ndarray] = {"t": np.interp(ts, x, a["t_log"]) + c["latency_s"]}
        for i, w in enumerate(("fl", "fr", "rl", "rr")):
            v_true = np.interp(ts, x, a[f"wheel_speed_{w}"])
            v = np.abs(v_true + white[:, i] * c["wheel_speed_noise_mps"])   # an unsigned magnitude
            v[np.abs(v_true) < c["wheel_speed_min_kph"] * KPH] = 0.0           # no pulses: standstill
            out[f"wheel_speed_{w}_kph"] = np.clip(quantise(v / KPH, LSB["wheel_speed_kph"]), 0.0,
                                                  RAW_MAX["wheel_speed_kph"] * LSB["wheel_speed_kph"])
        delta = np.interp(ts, x, a["steer_angle"])
        bevel_deg = self.bevel_from_wheel_angle(delta) / DEG + white[:, 4] * c["steer_bevel_noise_deg"]
        lim = RAW_MAX["bevel_deg"] * LSB["bevel_deg"]
        out["steer_bevel_deg"] = np.clip(quantise(bevel_deg, LSB["bevel_deg"]), -lim, lim)
        p_bar = np.interp(ts, x, a["brake_pressure"]) / BAR + white[:, 5] * c["brake_pressure_noise_bar"]
        out["brake_pressure_bar"] = np.clip(quantise(p_bar, LSB["brake_bar"]), 0.0, RAW_MAX["brake_bar"] * LSB["brake_bar"])
        return pd.DataFrame(out)

    def _testrig(self, a: dict[str, np.ndarray], ts: np.ndarray) -> tuple[pd.DataFrame, pd.DataFrame]:
        c, cv = self.cfg["testrig"], self.cfg["correvit"]
        x = a["t_sim"]
        t = np.interp(ts, x, a["t_log"]) + c["latency_s"]
        # commands and the flag: the value last set at or before the sample (zero-order hold)
        idx = np.clip(np.searchsorted(x, ts, side="right") - 1, 0, len(x) - 1)
        cmd = pd.DataFrame({"t": t,
                            "steer_angle_ref": quantise(a["steer_angle_ref"][idx] / DEG, LSB["steer_ref_deg"]) * DEG,
                            "accel_ref": quantise(a["accel_ref"][idx], LSB["accel_ref_mps2"]),
                            "maneuver_active": a["maneuver_active"][idx] > 0.5})
        s = self._state_at(a, x, ts)
        # velocity over ground at the sensor, b-frame: R_n^b v_CG^n + w x d
        v_b = np.einsum("nji,nj->ni", s["R"], s["v_n"]) + np.cross(s["w"], np.broadcast_to(self.d_correvit, s["w"].shape))
        v_long, v_lat = v_b[:, 0], -v_b[:, 1]            # sensor frame forward-left
        cy, sy = math.cos(self.correvit_yaw), math.sin(self.correvit_yaw)
        v_long_s = cy * v_long + sy * v_lat            # sensor rotated by the misalignment (positive left)
        v_lat_s = -sy * v_long + cy * v_lat
        white = self.rng["correvit"].normal(0.0, 1.0, (len(ts), 2)) * cv["noise_mps"]
        cor = pd.DataFrame({"t": t, "v_long": quantise(v_long_s + white[:, 0], LSB["v_long_mps"]),
                            "v_lat": quantise(v_lat_s + white[:, 1], LSB["v_lat_mps"])})
        return cmd, cor

    def _oxts(self, s: dict[str, np.ndarray]) -> pd.DataFrame:
        c = self.cfg["oxts"]
        n = len(s["t_sim"])
        dt = 1.0 / c["rate_hz"]
        # The RT3003's outputs come from its own GNSS/INS Kalman filter, so their errors are
        # low-frequency, not white at 100 Hz, and consistent with each other: the velocity error
        # is the rate of the position error (otherwise the reference's velocity would not
        # integrate to its own position change) and the attitude errors drift at the rate of the
        # filter's residual gyro bias (otherwise the heading would not follow the integrated
        # rates). Each pair is a second-order Gauss-Markov process per axis with the 1 sigma of
        # Table 2.3 for both, which fixes its time scale (sigma / rate sigma). No white part is
        # added: the integrated IMU noise between two 100 Hz outputs (0.02 m/s^2 x 0.01 s =
        # 2e-4 m/s, 0.2 deg/s x 0.01 s = 2e-3 deg) is negligible against the 1 sigma values.
        pv = second_order_gauss_markov(self.rng["oxts_pos"].normal(0.0, 1.0, (n, 3, 2)), self.oxts_err, dt,
                                       self.oxts_pos_sigma, c["vel_noise_mps"])
        att_rate = second_order_gauss_markov(self.rng["oxts_att"].normal(0.0, 1.0, (n, 3, 2)), self.oxts_att_err,
                                             dt, self.oxts_att_sigma, c["att_rate_sigma_dps"] * DEG)
        att = att_rate[:, :, 0]
        if n:
            self.oxts_err, self.oxts_att_err = pv[-1].copy(), att_rate[-1].copy()
        d_n = np.einsum("nij,j->ni", s["R"], self.d_oxts)
        lat, lon, h = offset_llh(s["lat"], s["lon"], s["height"], d_n + pv[:, :, 0])
        v = velocity_at_point_n(s["v_n"], s["R"], s["w"], self.d_oxts) + pv[:, :, 1]
        # specific force and angular rate are the RT3003's raw IMU outputs: white noise (Table 2.3)
        f = specific_force_at_point_b(s["f"], s["w"], s["wdot"], self.d_oxts)
        wn = self.rng["oxts_white"].normal(0.0, 1.0, (n, 6))
        f = f + wn[:, 0:3] * c["accel_noise_mps2"]
        w = s["w"] + wn[:, 3:6] * c["gyro_noise_dps"] * DEG
        gps0 = self._gps0[0] * WEEK_S if self._gps0 else 0.0
        return pd.DataFrame({
            "t": s["t_log"] + c["latency_s"], "lat": lat, "lon": lon, "height": h,
            "vel_n": v[:, 0], "vel_e": v[:, 1], "vel_d": v[:, 2],
            "roll": s["roll"] + att[:, 0], "pitch": s["pitch"] + att[:, 1],
            "heading": wrap_pi(s["yaw"] + att[:, 2]),
            "f_x": f[:, 0], "f_y": f[:, 1], "f_z": f[:, 2], "w_x": w[:, 0], "w_y": w[:, 1], "w_z": w[:, 2],
            "nav_status": np.full(n, int(c["nav_status"]), dtype=np.int64),
            "gps_time_s": gps0 + s["gps"],
            # the RT3003's own accuracy estimates (NCOM status channels 0, 3, 4, 5)
            "num_sats": np.full(n, 12, dtype=np.int64),
            "acc_n": np.full(n, c["pos_sigma_h_m"]), "acc_e": np.full(n, c["pos_sigma_h_m"]),
            "acc_d": np.full(n, c["pos_sigma_v_m"]),
            **{f"acc_vel_{a}": np.full(n, c["vel_noise_mps"]) for a in "ned"},
            "acc_heading": np.full(n, c["heading_noise_deg"] * DEG),
            "acc_pitch": np.full(n, c["roll_pitch_noise_deg"] * DEG),
            "acc_roll": np.full(n, c["roll_pitch_noise_deg"] * DEG),
        })

    def _gnss(self, s: dict[str, np.ndarray]) -> None:
        """Measure the epochs in ``s`` (GPS grid) and queue them until they reach the logger."""
        c = self.cfg["gnss"]
        n = len(s["t_sim"])
        if n == 0:
            return
        dt = 1.0 / c["rate_hz"]
        sig = np.array([c["pos_sigma_h_m"], c["pos_sigma_h_m"], c["pos_sigma_v_m"]])
        # position error: first-order Gauss-Markov per axis (north, east, down) ...
        err = gauss_markov(self.rng["gnss_pos"].normal(0.0, 1.0, (n, 3)), self.gnss_err, dt, c["pos_tau_s"], sig)
        # ... plus occasional jumps (a Poisson process), which then decay with the error
        u = self.rng["gnss_jump"].uniform(size=(n, 3))
        jump = u[:, 0] < (1.0 - math.exp(-c["jump_rate_per_s"] * dt))
        mag = c["jump_min_m"] + (c["jump_max_m"] - c["jump_min_m"]) * u[:, 1]
        ang = 2.0 * math.pi * u[:, 2]
        step = np.zeros((n, 3))
        step[jump, 0] = mag[jump] * np.cos(ang[jump])
        step[jump, 1] = mag[jump] * np.sin(ang[jump])
        if jump.any():
            phi = math.exp(-dt / c["pos_tau_s"])
            # a step at epoch j decays like the Gauss-Markov state: phi^(k-j)
            k = np.arange(n)
            for j in np.flatnonzero(jump):
                err[j:] += step[j] * (phi ** (k[j:] - j))[:, None]
        self.gnss_err = err[-1].copy()
        d_n = np.einsum("nij,j->ni", s["R"], self.d_antenna)
        lat, lon, h = offset_llh(s["lat"], s["lon"], s["height"], d_n + err)
        v_true = velocity_at_point_n(s["v_n"], s["R"], s["w"], self.d_antenna)
        vn = self.rng["gnss_vel"].normal(0.0, 1.0, (n, 3))
        v = v_true + vn * np.array([c["vel_noise_mps"], c["vel_noise_mps"], c["vel_noise_d_mps"]])
        speed_true = np.hypot(v_true[:, 0], v_true[:, 1])
        sig_course = course_noise_sigma_rad(speed_true, c["course_noise_deg"] * DEG, c["course_speed_ref_mps"])
        course = np.arctan2(v_true[:, 1], v_true[:, 0]) + self.rng["gnss_course"].normal(0.0, 1.0, n) * sig_course
        delay = self.rng["gnss_delay"].uniform(c["delay_min_s"], c["delay_max_s"], n)
        misc = self.rng["gnss_misc"].normal(0.0, 1.0, (n, 4))
        frame_s = NAV_PVT_FRAME_BYTES * 10.0 / c["baud"]
        t_valid = s["t_log"]
        t_avail = t_valid + delay
        for i in range(n):  # the serial line sends one frame after the other
            t_avail[i] = max(t_avail[i], self._last_avail + frame_s)
            self._last_avail = t_avail[i]
        # satellites in use: a slow random walk around the mean, within 5..16
        sv = np.empty(n, dtype=np.int64)
        for i in range(n):
            if misc[i, 3] > 2.0:
                self.num_sv += 1
            elif misc[i, 3] < -2.0:
                self.num_sv -= 1
            self.num_sv = int(np.clip(self.num_sv, max(5, c["num_sv"] - 3), c["num_sv"] + 3))
            sv[i] = self.num_sv
        week0 = self._gps0[0] if self._gps0 else 0
        gps_abs = s["gps"]
        week = week0 + np.floor(gps_abs / WEEK_S + 1e-12).astype(np.int64)
        tow = gps_abs - (week - week0) * WEEK_S
        tow = np.round(tow * 1000.0) / 1000.0  # iTOW is integer milliseconds
        utc = gps_to_utc_fields(week, tow)
        # an outage: the receiver keeps sending epochs, flagged as no fix with hopeless accuracies
        out_ = (s["t_sim"] >= c["outage_start_s"]) & (s["t_sim"] < c["outage_start_s"] + c["outage_duration_s"])
        h_acc = np.where(out_, 1.0e3, c["pos_sigma_h_m"] * (1.0 + 0.05 * misc[:, 0]))
        pvt = {
            "iTOW": tow, **utc,
            "valid": np.full(n, 0x07, dtype=np.int64),     # validDate | validTime | fullyResolved
            "tAcc": np.full(n, 20e-9),
            "fixType": np.where(out_, 0, 3).astype(np.int64),      # 3D fix (0: no fix)
            "flags": np.where(out_, 0x00, 0x03).astype(np.int64),  # gnssFixOK | diffSoln (EGNOS)
            "flags2": np.zeros(n, dtype=np.int64),
            "numSV": np.where(out_, np.minimum(sv, 2), sv),
            "lon": lon, "lat": lat, "height": h,
            "hMSL": h - 47.0,                               # a constant geoid separation
            "hAcc": h_acc,
            "vAcc": np.where(out_, 1.5e3, c["pos_sigma_v_m"] * (1.0 + 0.05 * misc[:, 1])),
            "velN": v[:, 0], "velE": v[:, 1], "velD": v[:, 2],
            "gSpeed": np.hypot(v[:, 0], v[:, 1]),
            "headMot": np.mod(course, 2.0 * math.pi),
            "sAcc": np.where(out_, 20.0, c["vel_noise_mps"] * (1.0 + 0.05 * misc[:, 2])),
            "headAcc": np.where(out_, math.pi, sig_course),
            "pDOP": np.full(n, 1.6),
            "headVeh": np.zeros(n), "magDec": np.zeros(n), "magAcc": np.zeros(n),
            "week": week, "t_valid": t_valid, "t_avail": t_avail,
        }
        self._queue("gnss_pvt", pvt)
        # TIM-TP follows the NAV-PVT of each full second and announces the next pulse
        whole = np.abs(tow - np.round(tow)) < 1e-6
        if whole.any():
            nxt = np.round(tow[whole]) + 1.0
            wk = week[whole].copy()
            wrap = nxt >= WEEK_S
            nxt[wrap] -= WEEK_S
            wk[wrap] += 1
            m = int(whole.sum())
            qerr = self.rng["pps_qerr"].normal(0.0, c["pps_qerr_s"], m)
            self._queue("tim_tp", {
                "towMS": nxt, "towSubMS": np.zeros(m), "qErr": qerr, "week": wk,
                "flags": np.full(m, 0x02, dtype=np.int64),   # timeBase 0 = GNSS, utc = 1 (UTC known)
                "refInfo": np.zeros(m, dtype=np.int64),     # timeRefGnss 0 = GPS
                "t_avail": t_avail[whole] + TIM_TP_FRAME_BYTES * 10.0 / c["baud"],
            })

    def _queue(self, name: str, cols: dict[str, np.ndarray]) -> None:
        n = len(cols["t_avail"])
        cols = {k: (np.full(n, v) if np.ndim(v) == 0 else np.asarray(v)) for k, v in cols.items()}
        old = self._pending.get(name)
        self._pending[name] = cols if old is None else {k: np.concatenate([old[k], cols[k]]) for k in cols}

    def _release(self, t_log_now: float) -> tuple[pd.DataFrame, pd.DataFrame]:
        """The queued GNSS rows that have reached the logger by ``t_log_now``."""
        out = []
        for name in ("gnss_pvt", "tim_tp"):
            cols = self._pending.get(name)
            if cols is None:
                out.append(pd.DataFrame())
                continue
            ready = cols["t_avail"] <= t_log_now
            out.append(pd.DataFrame({k: v[ready] for k, v in cols.items()}) if ready.any() else pd.DataFrame())
            self._pending[name] = {k: v[~ready] for k, v in cols.items()}
        return out[0], out[1]

    def pending(self) -> dict[str, pd.DataFrame]:
        """GNSS rows measured but not yet at the logger (lost when the drive ends)."""
        return {name: pd.DataFrame(self._pending.get(name, {})) for name in ("gnss_pvt", "tim_tp")}

    def _pps(self, a: dict[str, np.ndarray], gs: np.ndarray) -> pd.DataFrame:
        c = self.cfg["gnss"]
        n = len(gs)
        t_log = np.interp(gs, a["gps"], a["t_log"]) + self.rng["pps"].normal(0.0, 1.0, n) * c["pps_jitter_s"]
        week0 = self._gps0[0] if self._gps0 else 0
        week = week0 + np.floor(gs / WEEK_S + 1e-12).astype(np.int64)
        tow = np.round(gs - (week - week0) * WEEK_S)
        return pd.DataFrame({"t_log": t_log, "tow_pulse": tow, "week": week})

    # -- what a perfect decoder makes of the streams ---------------------------------------
    def canonical(self, streams: Mapping[str, pd.DataFrame]) -> dict[str, pd.DataFrame]:
        """The canonical tables (evade.schema.TABLES, SI) of ``streams`` as a perfect decoder with
        a perfect time sync would produce them: GNSS rows with their true ``t_valid``."""
        return canonical_tables(streams, self.lut_in, self.lut_out)


def canonical_tables(streams: Mapping[str, Any], lut_in: np.ndarray | None = None,
                     lut_out: np.ndarray | None = None) -> dict[str, pd.DataFrame]:
    """See :meth:`SensorSuite.canonical`; ``lut_in``/``lut_out`` the bevel -> wheel angle table [rad].
    Streams that are absent or empty give empty tables with the canonical columns."""
    from evade.schema import TABLES

    def get(name: str, cols) -> pd.DataFrame | None:
        df = streams.get(name)
        if df is None or len(df) == 0 or not set(cols) <= set(df.columns):
            return None
        return df.reset_index(drop=True)

    out: dict[str, pd.DataFrame] = {}
    imu = get("imu", ["t", "f_x"])
    if imu is not None:
        out["imu"] = imu[["t", "f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]]
    v = get("vehicle", ["t", "steer_bevel_deg"])
    if v is not None:
        bevel = v["steer_bevel_deg"].to_numpy(np.float64) * DEG
        delta = np.interp(bevel, lut_in, lut_out) if lut_in is not None and len(lut_in) >= 2 else bevel
        out["vehicle"] = pd.DataFrame({
            "t": v["t"].to_numpy(),
            **{f"wheel_speed_{w}": v[f"wheel_speed_{w}_kph"].to_numpy() * KPH for w in ("fl", "fr", "rl", "rr")},
            "steer_angle": delta, "brake_pressure": v["brake_pressure_bar"].to_numpy() * BAR})
    p = get("gnss_pvt", ["iTOW", "t_valid"])
    if p is not None:
        out["gnss"] = pd.DataFrame({
            "t_valid": p["t_valid"].to_numpy(), "t_avail": p["t_avail"].to_numpy(),
            "itow": p["iTOW"].to_numpy(), "week": p["week"].to_numpy(),
            "lat": p["lat"].to_numpy(), "lon": p["lon"].to_numpy(), "height": p["height"].to_numpy(),
            "vel_n": p["velN"].to_numpy(), "vel_e": p["velE"].to_numpy(), "vel_d": p["velD"].to_numpy(),
            "course": wrap_pi(p["headMot"].to_numpy()), "h_acc": p["hAcc"].to_numpy(), "v_acc": p["vAcc"].to_numpy(),
            "s_acc": p["sAcc"].to_numpy(), "course_acc": p["headAcc"].to_numpy(),
            "fix_type": p["fixType"].to_numpy(), "num_sv": p["numSV"].to_numpy(),
            "valid": (p["flags"].to_numpy().astype(np.int64) & 1) == 1})
    pps = get("pps", ["t_log"])
    if pps is not None:
        out["pps"] = pps[["t_log", "tow_pulse", "week"]]
    cmd = get("commands", ["t"])
    if cmd is not None:
        out["commands"] = cmd[["t", "steer_angle_ref", "accel_ref", "maneuver_active"]]
    ref = get("reference", ["t"])
    if ref is not None:
        out["reference"] = ref[[*TABLES["reference"], "gps_time_s"]]
    cor = get("correvit", ["t"])
    if cor is not None:
        out["correvit"] = cor[["t", "v_long", "v_lat"]]
    for name in ("imu", "vehicle", "gnss", "pps", "commands", "reference", "correvit"):
        if name not in out:
            out[name] = pd.DataFrame({c: pd.Series(dtype=float) for c in TABLES[name]})
    return out


def kinematic_circle_block(duration_s: float, rate_hz: float = 500.0, speed_mps: float = 15.0,
                           radius_m: float = 200.0, lat0: float = 0.8895, lon0: float = 0.1065,
                           height0: float = 200.0, week: int = 2400, tow0: float = 300000.0,
                           log_offset_s: float = 12.345, log_drift: float = 20e-6,
                           t0: float = 0.0) -> pd.DataFrame:
    """Plant rows of a rigid body driving a circle at constant speed on a level road, in closed
    form (flat earth around lat0/lon0): an exact reference for the sensor models that needs no
    plant. Yaw rate ``speed/radius`` (clockwise from above, FRD ``w_z > 0``), centripetal specific
    force at CG ``f_b = (0, v^2/R, -g)``; wheels, slips and commands are constant and simple."""
    n = int(round(duration_s * rate_hz)) + 1
    t = t0 + np.arange(n) / rate_hz
    r = speed_mps / radius_m
    yaw = r * t
    north = radius_m * np.sin(yaw)
    east = radius_m * (1.0 - np.cos(yaw))
    R_M, R_N = wgs84_radii(np.array([lat0]))
    g = 9.81
    z = np.zeros(n)
    one = np.ones(n)
    cols = {
        "t_sim": t, "t_gps": tow0 + t, "week": np.full(n, week, dtype=np.int64),
        "t_log": log_offset_s + (1.0 + log_drift) * t,
        "lat": lat0 + north / (R_M[0] + height0), "lon": lon0 + east / ((R_N[0] + height0) * math.cos(lat0)),
        "height": np.full(n, height0),
        "vel_n": speed_mps * np.cos(yaw), "vel_e": speed_mps * np.sin(yaw), "vel_d": z,
        "roll": z, "pitch": z, "yaw": wrap_pi(yaw),
        "w_b_x": z, "w_b_y": z, "w_b_z": r * one, "wdot_b_x": z, "wdot_b_y": z, "wdot_b_z": z,
        "f_b_x": z, "f_b_y": speed_mps * r * one, "f_b_z": -g * one,
        "v_x": speed_mps * one, "v_y": z, "yaw_rate": -r * one, "a_x": z, "a_y": -speed_mps * r * one,
        "steer_angle": -0.02 * one, "steer_angle_ref": -0.02 * one, "accel_ref": z,
        "brake_pressure": 10.0e5 * (t % 10.0 < 2.0), "mu": one,
        "maneuver_active": (t % 20.0) > 10.0,
    }
    for w in ("fl", "fr", "rl", "rr"):
        cols[f"omega_{w}"] = speed_mps / 0.3 * one
        cols[f"wheel_speed_{w}"] = speed_mps * one
        cols[f"alpha_{w}"] = z
        cols[f"lambda_{w}"] = z
        cols[f"fz_{w}"] = 4000.0 * one
    return pd.DataFrame(cols)
