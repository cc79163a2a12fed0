"""A minimal synthetic drive for the navigation tests, made here (never in evade/nav).

The trajectory is analytic in a local NED frame (straight line at constant speed with an optional
double-lane-change-like lateral sine), yaw = course (no side slip), small roll/pitch. Exact IMU
samples follow from the strapdown equations run backwards:
``w_ib^b = w_nb^b + R^T (w_ie + w_en)``, ``f^b = R^T (v_dot + (2 w_ie + w_en) x v - g^n)``
with v_dot from a 5-point stencil of the analytic velocity.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from evade.geo import (dcm_from_euler, earth_rate_n, geodetic_add_ned, normal_gravity, radii_of_curvature,
                       transport_rate_n)

LAT0, LON0, H0 = math.radians(50.78), math.radians(6.07), 200.0


class Trajectory:
    def __init__(self, speed=15.0, psi0=math.radians(30.0), lat_amp=0.0, lat_period=4.0,
                 lat_t0=10.0, n_periods=1, roll_amp=0.01, pitch0=0.02, climb=0.0):
        self.V, self.psi0, self.A, self.T = speed, psi0, lat_amp, lat_period
        self.t0, self.np, self.roll_amp, self.pitch0, self.climb = lat_t0, n_periods, roll_amp, pitch0, climb

    def _lat_offset(self, t):
        """Lateral offset y(t) (right positive) and two derivatives: smooth bumps A (1 - cos)^2 / 4."""
        w = 2 * math.pi / self.T
        tau = np.asarray(t, float) - self.t0
        on = (tau > 0) & (tau < self.np * self.T)
        c, s = np.cos(w * tau), np.sin(w * tau)
        y = np.where(on, self.A * (1 - c) ** 2 / 4, 0.0)
        yd = np.where(on, self.A / 2 * (1 - c) * w * s, 0.0)
        ydd = np.where(on, self.A / 2 * w * w * (s * s + (1 - c) * c), 0.0)
        return y, yd, ydd

    def ned(self, t):
        """(p, p_dot, p_ddot) in local NED, each (n, 3)."""
        t = np.asarray(t, float)
        y, yd, ydd = self._lat_offset(t)
        c, s = math.cos(self.psi0), math.sin(self.psi0)
        along = self.V * t
        p = np.column_stack([along * c - y * s, along * s + y * c, -self.climb * t])
        pd_ = np.column_stack([self.V * c - yd * s, self.V * s + yd * c, -self.climb * np.ones_like(t)])
        pdd = np.column_stack([-ydd * s, ydd * c, np.zeros_like(t)])
        return p, pd_, pdd

    def geodetic(self, t):
        p, pd_, _ = self.ned(t)
        r_n0, r_e0 = radii_of_curvature(LAT0)
        lat = LAT0 + p[:, 0] / (r_n0 + H0)
        lon = LON0 + p[:, 1] / ((r_e0 + H0) * math.cos(LAT0))
        h = H0 - p[:, 2]
        lat_d = pd_[:, 0] / (r_n0 + H0)
        lon_d = pd_[:, 1] / ((r_e0 + H0) * math.cos(LAT0))
        h_d = -pd_[:, 2]
        r_n, r_e = radii_of_curvature(lat)
        vel = np.column_stack([(r_n + h) * lat_d, (r_e + h) * np.cos(lat) * lon_d, -h_d])
        return lat, lon, h, vel

    def euler(self, t):
        """(roll, pitch, yaw) and their rates."""
        t = np.asarray(t, float)
        _, pd_, pdd = self.ned(t)
        yaw = np.arctan2(pd_[:, 1], pd_[:, 0])
        yaw_d = (pd_[:, 0] * pdd[:, 1] - pd_[:, 1] * pdd[:, 0]) / (pd_[:, 0] ** 2 + pd_[:, 1] ** 2)
        roll = self.roll_amp * np.sin(0.3 * t)
        roll_d = self.roll_amp * 0.3 * np.cos(0.3 * t)
        pitch = self.pitch0 + 0.005 * np.sin(0.2 * t)
        pitch_d = 0.005 * 0.2 * np.cos(0.2 * t)
        return (roll, pitch, yaw), (roll_d, pitch_d, yaw_d)

    def truth(self, t):
        """Truth at the IMU (dict of arrays) incl. exact IMU samples f_b, w_b."""
        t = np.asarray(t, float)
        lat, lon, h, vel = self.geodetic(t)
        step = 1e-3
        v_m2 = self.geodetic(t - 2 * step)[3]
        v_m1 = self.geodetic(t - step)[3]
        v_p1 = self.geodetic(t + step)[3]
        v_p2 = self.geodetic(t + 2 * step)[3]
        vdot = (v_m2 - 8 * v_m1 + 8 * v_p1 - v_p2) / (12 * step)
        (roll, pitch, yaw), (rd, pd_, yd) = self.euler(t)
        n = len(t)
        f_b = np.empty((n, 3))
        w_b = np.empty((n, 3))
        for i in range(n):
            R = dcm_from_euler(roll[i], pitch[i], yaw[i])
            w_ie = earth_rate_n(lat[i])
            w_en = transport_rate_n(lat[i], h[i], vel[i])
            sr, cr = math.sin(roll[i]), math.cos(roll[i])
            sp, cp = math.sin(pitch[i]), math.cos(pitch[i])
            w_nb = np.array([rd[i] - sp * yd[i], cr * pd_[i] + sr * cp * yd[i], -sr * pd_[i] + cr * cp * yd[i]])
            w_b[i] = w_nb + R.T @ (w_ie + w_en)
            g = np.array([0.0, 0.0, normal_gravity(lat[i], h[i])])
            f_b[i] = R.T @ (vdot[i] + np.cross(2 * w_ie + w_en, vel[i]) - g)
        return {"t": t, "lat": lat, "lon": lon, "height": h, "vel": vel, "roll": roll, "pitch": pitch,
                "yaw": yaw, "f_b": f_b, "w_b": w_b}


def make_drive(traj: Trajectory, duration=60.0, imu_rate=100.0, gnss_rate=10.0, delay=0.18,
               delay_jitter=0.01, seed=0, r_ant=(0.28, 0.19, -0.88), imu_noise=None, gnss_noise=None,
               bias_f=(0.0, 0.0, 0.0), bias_w=(0.0, 0.0, 0.0), maneuver=None, t_start=0.0):
    """Canonical tables (imu, gnss, commands) and the truth at the IMU.

    imu_noise = (acc_density, gyro_density) white noise [unit/sqrt(Hz)];
    gnss_noise = (sigma_pos_m, sigma_vel_mps, sigma_course_rad) white noise; maneuver = (t0, t1).
    """
    rng = np.random.default_rng(seed)
    t = t_start + np.arange(int(round(duration * imu_rate)) + 1) / imu_rate
    tr = traj.truth(t)
    f = tr["f_b"] + np.asarray(bias_f)
    w = tr["w_b"] + np.asarray(bias_w)
    if imu_noise is not None:
        f = f + rng.normal(0, imu_noise[0] * math.sqrt(imu_rate), f.shape)
        w = w + rng.normal(0, imu_noise[1] * math.sqrt(imu_rate), w.shape)
    imu = pd.DataFrame({"t": t, "f_x": f[:, 0], "f_y": f[:, 1], "f_z": f[:, 2],
                        "w_x": w[:, 0], "w_y": w[:, 1], "w_z": w[:, 2]})
    tg = t_start + np.arange(1, int(duration * gnss_rate)) / gnss_rate
    g = traj.truth(tg)
    r_ant = np.asarray(r_ant, float)
    rows = []
    for i in range(len(tg)):
        R = dcm_from_euler(g["roll"][i], g["pitch"][i], g["yaw"][i])
        lat, lon, h = geodetic_add_ned(g["lat"][i], g["lon"][i], g["height"][i], R @ r_ant)
        w_s = g["w_b"][i]
        v = g["vel"][i] + R @ np.cross(w_s, r_ant)
        course = math.atan2(v[1], v[0])
        if gnss_noise is not None:
            dn = rng.normal(0, gnss_noise[0], 3)
            lat, lon, h = geodetic_add_ned(lat, lon, h, dn)
            v = v + rng.normal(0, gnss_noise[1], 3)
            course = course + rng.normal(0, gnss_noise[2])
        rows.append({"t_valid": tg[i], "t_avail": tg[i] + delay + rng.uniform(-delay_jitter, delay_jitter),
                     "lat": lat, "lon": lon, "height": h, "vel_n": v[0], "vel_e": v[1], "vel_d": v[2],
                     "course": course, "h_acc": 0.5, "v_acc": 1.0, "s_acc": 0.05, "course_acc": 0.01,
                     "fix_type": 3, "num_sv": 10, "valid": True})
    gnss = pd.DataFrame(rows)
    tables = {"imu": imu, "gnss": gnss}
    if maneuver is not None:
        tables["commands"] = pd.DataFrame({"t": t, "steer_angle_ref": 0.0, "accel_ref": 0.0,
                                           "maneuver_active": (t >= maneuver[0]) & (t < maneuver[1])})
    truth = pd.DataFrame({"t": t, "lat": tr["lat"], "lon": tr["lon"], "height": tr["height"],
                          "vel_n": tr["vel"][:, 0], "vel_e": tr["vel"][:, 1], "vel_d": tr["vel"][:, 2],
                          "roll": tr["roll"], "pitch": tr["pitch"], "yaw": tr["yaw"]})
    for j, a in enumerate("xyz"):
        truth[f"bias_f_{a}"] = bias_f[j]
        truth[f"bias_w_{a}"] = bias_w[j]
    return tables, truth


@pytest.fixture
def trajectory_cls():
    return Trajectory


@pytest.fixture
def drive_factory():
    return make_drive
