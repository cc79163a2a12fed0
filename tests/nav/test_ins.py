"""INS mechanisation: stationary invariance, accuracy on an analytic trajectory, unit quaternion."""

from __future__ import annotations

import math

import numpy as np

from evade.geo import (dcm_from_euler, dcm_from_quat, earth_rate_n, euler_from_dcm, ned_offset,
                       normal_gravity, quat_from_dcm)
from evade.nav.eskf import gap_noise_psd, propagate_block
from evade.nav.ins import mechanise


def run_ins(x0, t, u):
    """Pure mechanisation (the covariance rides along but is not looked at)."""
    x = x0.copy()
    P = np.eye(15) * 1e-6
    n = len(t) - 1
    nb = 4
    bt, bx, bP, bu = np.zeros(nb), np.zeros((nb, 16)), np.zeros((nb, 15, 15)), np.zeros((nb, 6))
    ox, os_ = np.zeros((n, 16)), np.zeros((n, 15))
    done, gaps = propagate_block(x, P, u[0].copy(), t[0], t[1:], u[1:], np.zeros(12), np.zeros(6), 0.01,
                                 np.zeros(2), 1.0, 0, bt, bx, bP, bu, ox, os_)
    assert done == n and gaps == 0
    return ox


def test_stationary_imu_with_exact_earth_rate_and_gravity_stays_put():
    lat, lon, h = math.radians(50.78), math.radians(6.07), 200.0
    roll, pitch, yaw = 0.02, -0.03, 1.2
    R = dcm_from_euler(roll, pitch, yaw)
    f_b = -R.T @ np.array([0.0, 0.0, normal_gravity(lat, h)])     # (3.16) with v = 0
    w_b = R.T @ earth_rate_n(lat)                                   # (3.12) with w_en = 0
    x0 = np.zeros(16)
    x0[0:3] = lat, lon, h
    x0[6:10] = quat_from_dcm(R)
    minutes = 5
    t = np.arange(minutes * 60 * 100 + 1) * 0.01
    u = np.tile(np.concatenate([f_b, w_b]), (len(t), 1))
    out = run_ins(x0, t, u)
    d = ned_offset(out[-1, 0], out[-1, 1], out[-1, 2], lat, lon, h)
    drift = max(np.linalg.norm(ned_offset(o[0], o[1], o[2], lat, lon, h)) for o in out[::500])
    assert np.linalg.norm(d) < 1e-3 and drift < 1e-3, f"drift {drift:.2e} m"
    assert np.abs(out[:, 3:6]).max() < 1e-5
    np.testing.assert_allclose(euler_from_dcm(dcm_from_quat(out[-1, 6:10])), (roll, pitch, yaw), atol=1e-9)


def test_mechanisation_follows_analytic_trajectory(trajectory_cls):
    traj = trajectory_cls(speed=20.0, lat_amp=3.5, lat_t0=5.0, lat_period=3.0, roll_amp=0.03, climb=0.3)
    t = np.arange(0, 20.0 + 1e-9, 0.01)
    tr = traj.truth(t)
    x0 = np.zeros(16)
    x0[0:3] = tr["lat"][0], tr["lon"][0], tr["height"][0]
    x0[3:6] = tr["vel"][0]
    x0[6:10] = quat_from_dcm(dcm_from_euler(tr["roll"][0], tr["pitch"][0], tr["yaw"][0]))
    u = np.hstack([tr["f_b"], tr["w_b"]])
    out = run_ins(x0, t, u)
    err = [np.linalg.norm(ned_offset(out[i, 0], out[i, 1], out[i, 2], tr["lat"][i + 1], tr["lon"][i + 1],
                                     tr["height"][i + 1])) for i in range(0, len(out), 10)]
    # 20 s of pure inertial navigation through a 0.7 g lane change with exact inputs
    assert max(err) < 0.02, f"max position error {max(err):.3e} m"
    assert np.abs(out[:, 3:6] - tr["vel"][1:]).max() < 5e-3
    yaw = np.array([euler_from_dcm(dcm_from_quat(q))[2] for q in out[:, 6:10]])
    dyaw = np.angle(np.exp(1j * (yaw - tr["yaw"][1:])))
    assert np.abs(dyaw).max() < 5e-5          # 0.003 deg at the peak yaw acceleration
    norms = np.linalg.norm(out[:, 6:10], axis=1)
    assert np.abs(norms - 1.0).max() < 1e-14     # the quaternion stays unit


def test_quaternion_stays_unit_under_large_rates():
    x = np.zeros(16)
    x[0] = 0.8
    x[6] = 1.0
    rng = np.random.default_rng(3)
    for _ in range(5000):
        f = rng.normal(0, 5, 3)
        w0, w1 = rng.normal(0, 3, 3), rng.normal(0, 3, 3)
        x = mechanise(x, f, w0, f, w1, 0.01)
        x[3:6] = 0.0
    assert abs(np.linalg.norm(x[6:10]) - 1.0) < 1e-14


def test_a_bridged_imu_gap_grows_the_attitude_variance_by_the_unknown_input_held_over_it():
    """gap_noise_psd: a gyro input unknown to sigma_w over a gap of T adds sigma_w^2 T^2 to the
    heading variance; each horizontal velocity variance grows by sigma_f^2 T^2 and by the tilt
    that the gyro PSD sigma_w^2 T integrates, seen through gravity: g^2 sigma_w^2 T^4 / 3 (the car
    at rest, level, no sensor noise). An interval of nominal length adds nothing, so a drive
    without gaps keeps its numbers."""
    lat, lon, h = math.radians(50.78), math.radians(6.07), 200.0
    R = dcm_from_euler(0.0, 0.0, 0.3)
    f_b = -R.T @ np.array([0.0, 0.0, normal_gravity(lat, h)])
    w_b = R.T @ earth_rate_n(lat)
    x0 = np.zeros(16)
    x0[0:3] = lat, lon, h
    x0[6:10] = quat_from_dcm(R)
    sigma_f, sigma_w, gap = 0.5, 0.02, 1.5
    t = np.array([0.0, 0.01, 0.01 + gap, 0.02 + gap])
    u = np.tile(np.concatenate([f_b, w_b]), (len(t), 1))

    def variances(gap_var):
        P = np.zeros((15, 15))
        nb = 8
        bt, bx, bP, bu = np.zeros(nb), np.zeros((nb, 16)), np.zeros((nb, 15, 15)), np.zeros((nb, 6))
        ox, os_ = np.zeros((3, 16)), np.zeros((3, 15))
        done, gaps = propagate_block(x0.copy(), P, u[0].copy(), t[0], t[1:], u[1:], np.zeros(12), np.zeros(6),
                                     0.01, gap_var, 2.0, 0, bt, bx, bP, bu, ox, os_)
        assert done == 3 and gaps == 1
        return os_ ** 2

    white = variances(np.zeros(2))
    grown = variances(np.array([sigma_f ** 2, sigma_w ** 2]))
    np.testing.assert_allclose(grown[0], white[0], atol=1e-18)                # the nominal interval before
    np.testing.assert_allclose(grown[1, 8] - white[1, 8], sigma_w ** 2 * gap ** 2, rtol=0.02)   # yaw
    g = normal_gravity(lat, h)
    np.testing.assert_allclose(grown[1, 3:5] - white[1, 3:5],
                               sigma_f ** 2 * gap ** 2 + g ** 2 * sigma_w ** 2 * gap ** 4 / 3.0, rtol=0.02)
    q = np.arange(12.0)
    np.testing.assert_array_equal(gap_noise_psd(q, 0.012, 0.01, np.array([sigma_f ** 2, sigma_w ** 2])), q)  # jitter
