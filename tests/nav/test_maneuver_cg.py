"""CG outputs (4.1)-(4.5) against a rigid-body oracle: a body whose CG path and attitude are
analytic functions of time; the IMU's specific force and rates are generated from them, and the
CG transfer must give back the CG's horizontal acceleration and yaw rate."""

from __future__ import annotations

import numpy as np
import pytest

from evade.nav.maneuver import (CausalAngularAcceleration, angular_acceleration_zero_phase,
                                body_rate_from_euler, cg_outputs, dcm_b_n_rows, level_rotation_rows)

G = 9.81
R_IMU_CG = np.array([1.44, 0.05, 0.10])      # b-frame (FRD), IMU -> CG, as the sample vehicle


def rigid_body(dt=1e-3, duration=4.0):
    """CG weaving at 20 m/s with yaw, roll and pitch oscillating; returns t, euler, a_cg^n, and the
    IMU's f^b, w^b (gravity g^n = [0, 0, G], NED)."""
    t = np.arange(0.0, duration, dt)
    w = 2 * np.pi * 0.5
    yaw = 0.3 + 0.25 * np.sin(w * t)
    roll = 0.06 * np.sin(w * t + 0.4)                    # body roll up to 3.4 deg
    pitch = 0.01 * np.cos(2 * w * t)
    p_cg = np.column_stack([20.0 * t, 3.0 * np.sin(w * t), np.zeros_like(t)])
    r_bn = dcm_b_n_rows(roll, pitch, yaw)
    p_imu = p_cg - np.einsum("nij,j->ni", r_bn, R_IMU_CG)
    acc = lambda p: np.gradient(np.gradient(p, t, axis=0), t, axis=0)   # noqa: E731
    a_cg_n = acc(p_cg)
    a_imu_n = acc(p_imu)
    f_b = np.einsum("nji,nj->ni", r_bn, a_imu_n - np.array([0.0, 0.0, G]))   # R_n^b (a - g)
    w_b = body_rate_from_euler(t, roll, pitch, yaw)
    return t, roll, pitch, yaw, r_bn, a_cg_n, f_b, w_b


def _inner(x, k=50):
    return x[k:-k]


def test_cg_transfer_gives_the_horizontal_cg_acceleration():
    t, roll, pitch, yaw, r_bn, a_cg_n, f_b, w_b = rigid_body()
    w_dot = angular_acceleration_zero_phase(t, w_b, cutoff_hz=100.0)
    z = np.zeros_like(f_b)
    out = cg_outputs(f_b, w_b, z, z, np.zeros_like(f_b), r_bn, R_IMU_CG, w_dot)
    c, s = np.cos(yaw), np.sin(yaw)
    a_fwd = c * a_cg_n[:, 0] + s * a_cg_n[:, 1]            # R_z(psi)^T a^n, then FLU
    a_left = -(-s * a_cg_n[:, 0] + c * a_cg_n[:, 1])
    assert np.abs(a_left).max() > 5.0                      # a real manoeuvre
    np.testing.assert_allclose(_inner(out["a_x_cg"]), _inner(a_fwd), atol=2e-3)
    np.testing.assert_allclose(_inner(out["a_y_cg"]), _inner(a_left), atol=2e-3)
    # psi' about the vertical, FLU: the yaw-angle rate less the pitch-weighted roll rate
    yaw_rate = -(np.gradient(yaw, t) - np.sin(pitch) * np.gradient(roll, t))
    np.testing.assert_allclose(_inner(out["yaw_rate_cg"]), _inner(yaw_rate), atol=1e-6)
    assert out["a_cg_angular_acceleration"].all()


def test_thesis_form_misses_exactly_the_angular_acceleration_term():
    t, roll, pitch, yaw, r_bn, a_cg_n, f_b, w_b = rigid_body()
    w_dot = angular_acceleration_zero_phase(t, w_b, cutoff_hz=100.0)
    z = np.zeros_like(f_b)
    full = cg_outputs(f_b, w_b, z, z, z, r_bn, R_IMU_CG, w_dot)
    thesis = cg_outputs(f_b, w_b, z, z, z, r_bn, R_IMU_CG)
    missing = np.einsum("nij,nj->ni", level_rotation_rows(r_bn), np.cross(w_dot, R_IMU_CG))
    np.testing.assert_allclose(full["a_x_cg"] - thesis["a_x_cg"], missing[:, 0], atol=1e-12)
    np.testing.assert_allclose(full["a_y_cg"] - thesis["a_y_cg"], -missing[:, 1], atol=1e-12)
    assert np.sqrt(np.mean(missing[:, 1] ** 2)) > 0.5     # 1.44 m lever: the larger correction
    assert not thesis["a_cg_angular_acceleration"].any()


def test_standing_on_a_tilted_body_gives_no_acceleration():
    """Roll 5 deg, pitch -3 deg, at rest: the accelerometer sees g sin(phi) sideways, the tyres no force."""
    n = 5
    roll, pitch, yaw = np.full(n, np.radians(5.0)), np.full(n, np.radians(-3.0)), np.linspace(-3, 3, n)
    r_bn = dcm_b_n_rows(roll, pitch, yaw)
    f_b = np.einsum("nji,j->ni", r_bn, np.array([0.0, 0.0, -G]))
    assert np.abs(f_b[:, 1]).min() > 0.8
    z = np.zeros((n, 3))
    out = cg_outputs(f_b, z, z, z, z, r_bn, R_IMU_CG, z)
    np.testing.assert_allclose(out["a_x_cg"], 0.0, atol=1e-12)
    np.testing.assert_allclose(out["a_y_cg"], 0.0, atol=1e-12)


def test_causal_derivative_batches_and_delay():
    dt, f_sig, fc = 0.01, 1.0, 5.0
    t = np.arange(0.0, 6.0, dt)
    w = np.column_stack([np.zeros_like(t), np.zeros_like(t), np.sin(2 * np.pi * f_sig * t)])
    one = CausalAngularAcceleration(fc)
    by_sample = np.vstack([one.step(t[k:k + 1], w[k:k + 1]) for k in range(len(t))])
    d = CausalAngularAcceleration(fc)
    batched = np.vstack([d.step(t[a:a + 37], w[a:a + 37]) for a in range(0, len(t), 37)])
    np.testing.assert_allclose(batched, by_sample, atol=1e-12)
    assert np.all(by_sample[0] == 0.0)
    # steady state: the derivative's amplitude and a lag of about 1/(2 pi f_c) + T_s/2
    late = t > 2.0
    true = 2 * np.pi * f_sig * np.cos(2 * np.pi * f_sig * t)
    lag = np.arctan(f_sig / fc) / (2 * np.pi * f_sig) + dt / 2
    expected = 2 * np.pi * f_sig * np.cos(2 * np.pi * f_sig * (t - lag)) / np.hypot(1, f_sig / fc)
    assert np.abs(by_sample[late, 2] - expected[late]).max() < 0.05 * 2 * np.pi * f_sig
    assert np.abs(by_sample[late, 2] - true[late]).max() > 0.5        # causal: it does lag
    # a gap restarts it
    d = CausalAngularAcceleration(fc, max_gap_s=0.1)
    d.step(t[:10], w[:10])
    assert np.all(d.step(t[10:11] + 1.0, w[10:11]) == 0.0)


def test_zero_phase_derivative_has_no_lag():
    dt = 0.01
    t = np.arange(0.0, 10.0, dt)
    rng = np.random.default_rng(0)
    w = np.column_stack([np.zeros_like(t), np.zeros_like(t), 0.5 * np.sin(2 * np.pi * 0.5 * t)])
    noisy = w + rng.normal(0, 3.5e-3, w.shape)              # 0.2 deg/s per sample, as simulated
    d = angular_acceleration_zero_phase(t, noisy, cutoff_hz=5.0)
    true = 0.5 * np.pi * np.cos(2 * np.pi * 0.5 * t)
    inner = slice(100, -100)
    assert np.sqrt(np.mean((d[inner, 2] - true[inner]) ** 2)) < 0.06
    raw = np.gradient(noisy[:, 2], t)
    assert np.sqrt(np.mean((raw[inner] - true[inner]) ** 2)) > 0.2   # why it is smoothed


@pytest.mark.parametrize("n", [1, 2])
def test_zero_phase_short_inputs(n):
    t = np.arange(n) * 0.01
    assert angular_acceleration_zero_phase(t, np.ones((n, 3)), 5.0).shape == (n, 3)


def test_zero_phase_derivative_over_a_repeated_time_stamp():
    """A repeated IMU time stamp (damaged data the filter counts as nav.imu_non_monotonic) takes
    the derivative at its first occurrence: finite, and the rows without a repeat as without it
    (np.gradient divided by the zero interval: inf and NaN in the CG columns)."""
    t = np.arange(0.0, 5.0, 0.01)
    w = np.column_stack([np.zeros_like(t), 0.1 * t, 0.5 * np.sin(2 * np.pi * 0.5 * t)])
    k = 200
    t_rep = np.insert(t, k + 1, t[k])
    w_rep = np.insert(w, k + 1, w[k], axis=0)
    with np.errstate(all="raise"):
        d = angular_acceleration_zero_phase(t_rep, w_rep, cutoff_hz=50.0)   # above Nyquist: no filter
    assert np.isfinite(d).all()
    want = angular_acceleration_zero_phase(t, w, cutoff_hz=50.0)
    np.testing.assert_array_equal(np.delete(d, k + 1, axis=0), want)
    np.testing.assert_array_equal(d[k + 1], d[k])
    np.testing.assert_allclose(d[50:-50, 1], 0.1, rtol=1e-9)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def test_level_rotation_is_pitch_then_roll_whatever_the_heading():
    """R_z(psi)^T R_b^n = R_y(theta) R_x(phi) for headings all round the circle (the rows are
    formed from R_b^n alone, without the heading's angle); at pitch +-90 deg the heading is
    undefined and taken as 0, as atan2(0, 0) gives."""
    rng = np.random.default_rng(3)
    n = 200
    roll, pitch = rng.uniform(-0.6, 0.6, n), rng.uniform(-1.2, 1.2, n)
    yaw = np.linspace(-np.pi, np.pi, n)
    lev = level_rotation_rows(dcm_b_n_rows(roll, pitch, yaw))
    want = np.stack([_ry(p) @ _rx(r) for r, p in zip(roll, pitch)])
    np.testing.assert_allclose(lev, want, atol=1e-14)
    up = dcm_b_n_rows(np.array([0.3]), np.array([np.pi / 2]), np.array([0.0]))
    up[0, 0, 0] = up[0, 1, 0] = 0.0                       # exactly vertical
    np.testing.assert_array_equal(level_rotation_rows(up), up)


def test_m_frame_origin_heading_interpolated_across_the_wrap():
    """A manoeuvre starting between two samples whose yaw crosses +-pi: the origin heading is
    interpolated the short way round (3.179 rad, not the 0.0 of the two samples' plain mean),
    so yaw_m is 0 at the origin and the car drives along x_m."""
    from evade.nav.maneuver import to_m_frame
    t = np.arange(0.0, 2.0, 0.01)
    psi = 3.13 + 0.05 * t                                  # heading through pi at t = 0.23 s
    yaw = (psi + np.pi) % (2 * np.pi) - np.pi
    lat0, lon0 = 0.88, 0.11
    r = 6.4e6
    north = np.concatenate([[0.0], np.cumsum(20.0 * np.cos(psi[:-1]) * 0.01)])   # 20 m/s along the heading
    east = np.concatenate([[0.0], np.cumsum(20.0 * np.sin(psi[:-1]) * 0.01)])
    lat = lat0 + north / r
    lon = lon0 + east / (r * np.cos(lat0))
    t0 = 0.235                                             # between the samples around the wrap
    z = np.zeros_like(t)
    x_m, y_m, yaw_m = to_m_frame(t, lat, lon, z, z, z, yaw, t0, np.zeros(3))
    after = t > t0
    np.testing.assert_allclose(yaw_m[after], -0.05 * (t[after] - t0), atol=1e-6)
    soon = after & (t < t0 + 0.5)                          # 10 m on, 0.125 m of arc at 0.05 rad/s
    np.testing.assert_allclose(x_m[soon], 20.0 * (t[soon] - t0), atol=0.05)
    assert np.all(np.abs(y_m[soon]) < 0.15)
    r_bn = dcm_b_n_rows(z, z, yaw)
    np.testing.assert_array_equal(np.stack(to_m_frame(t, lat, lon, z, z, z, yaw, t0, np.array([1.4, 0.0, 0.1]),
                                                      r_bn=r_bn)),
                                  np.stack(to_m_frame(t, lat, lon, z, z, z, yaw, t0, np.array([1.4, 0.0, 0.1]))))


def test_m_frame_of_a_table_without_a_finite_position_is_nan():
    """A reference whose positions are all missing (a damaged OxTS log) gives NaN m-frame columns,
    not an exception from the origin's interpolation."""
    from evade.nav.maneuver import to_m_frame
    t = np.arange(0.0, 2.0, 0.01)
    nan, z = np.full_like(t, np.nan), np.zeros_like(t)
    with np.errstate(invalid="ignore"):
        out = to_m_frame(t, nan, nan, nan, z, z, z, 1.0, np.array([1.4, 0.0, 0.1]), keep_before=1)
    assert all(np.isnan(a).all() for a in out)
