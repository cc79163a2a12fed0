"""The IMU-GNSS time offset as an error state (nav.imu_error_states = "all_time_offset"): its
Jacobian columns by finite differences of the GNSS update's residuals, and a drive whose GNSS
stamps are 60 ms early, which the state recovers."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from evade.geo import dcm_from_euler, dcm_from_quat, quat_from_dcm
from evade.nav.eskf import (E_TO, N_MEAS, AidingSetup, GnssEpoch, antenna_velocity, gnss_update, time_offset_columns,
                            time_offset_of)
from evade.nav.ins import I_LA, I_TO, compensate_imu
from evade.profile import defaults
from evade.runlog import RunLog

R_ANT = np.array([0.28, 0.19, -0.88])


def _state(offset_s: float) -> np.ndarray:
    x = np.zeros(I_TO + 1)
    x[0:3] = math.radians(48.0), math.radians(11.0), 480.0
    x[3:6] = 22.0, -9.0, 0.4
    x[6:10] = quat_from_dcm(dcm_from_euler(0.08, -0.12, 2.1))
    x[I_LA:I_LA + 3] = 0.05, -0.03, 0.02
    x[I_TO] = offset_s
    return x


def _innovations(x: np.ndarray, u: np.ndarray, tau_s: float) -> np.ndarray:
    meas = np.array([x[0] + 1e-7, x[1] - 2e-7, x[2] + 0.3, x[3] + 0.1, x[4] - 0.05, x[5], math.nan])
    epoch = GnssEpoch(meas, np.full(3, 0.5), np.full(3, 0.05), 0.01, tau_s, 9.81, False, True)
    setup = AidingSetup(R_ANT, 1e9, 1e9, 0.03, 2.0)
    return gnss_update(x, np.eye(x.shape[0] - 1) * 1e-2, u, epoch, setup).innov


def test_time_offset_columns_match_finite_differences_of_the_gnss_residuals():
    x = _state(0.04)
    u = np.array([1.5, -4.0, -9.7, 0.2, -0.1, 0.5])      # f_b, w_b: accelerating and turning
    assert time_offset_of(x) == 0.04 and time_offset_of(x[:I_TO]) == 0.0
    h = 1e-4
    xp, xm = x.copy(), x.copy()
    xp[I_TO] += h
    xm[I_TO] -= h
    fd = (_innovations(xp, u, 0.03) - _innovations(xm, u, 0.03)) / (2 * h)   # error = estimate - truth
    f_s, w_s = compensate_imu(u[0:3].copy(), u[3:6].copy(), x)
    acc_n = dcm_from_quat(x[6:10].copy()) @ f_s + np.array([0.0, 0.0, 9.81])
    H_p, H_v = np.zeros((3, I_TO)), np.zeros((3, I_TO))
    time_offset_columns(H_p, H_v, antenna_velocity(x, w_s, R_ANT), acc_n)
    np.testing.assert_allclose(fd[0:3], H_p[:, E_TO], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(fd[3:6], H_v[:, E_TO], rtol=1e-5, atol=1e-6)
    assert np.linalg.norm(H_p[:, E_TO]) > 20.0 and np.linalg.norm(H_v[:, E_TO]) > 3.0   # resolved, not zero
    assert np.isnan(fd[N_MEAS - 1])                      # no course row was formed


def _stamped_early(tables, offset_s: float):
    """GNSS solutions stamped ``offset_s`` before the instant they are valid at (IMU clock)."""
    g = tables["gnss"].copy()
    g["t_valid"] = g["t_valid"] - offset_s
    g["t_avail"] = g["t_avail"] - offset_s
    return {**tables, "gnss": g}


def test_filter_recovers_a_60_ms_time_offset(trajectory_cls, drive_factory):
    """A weaving drive (the antenna's velocity and acceleration change direction) with an RTK-grade
    receiver whose stamps are 60 ms early (0.9 m along the track at 15 m/s): with the time-offset
    state the filter finds 60 ms to within 5 ms and its own 3 sigma, and its position is back at
    centimetres; without it the position is off by decimetres."""
    from evade.nav.replay import run_nav

    traj = trajectory_cls(speed=15.0, lat_amp=8.0, lat_period=6.0, lat_t0=5.0, n_periods=8)
    tables, truth = drive_factory(traj, duration=60.0, gnss_rate=5.0, seed=5, imu_noise=(0.002, 2e-4),
                                  gnss_noise=(0.01, 0.01, 0.003))
    tables = _stamped_early(tables, 0.06)
    base = ["nav.sigma_pos_nom_m=[0.01, 0.01, 0.02]", "nav.sigma_vel_nom_mps=0.01", "nav.sigma_acc_noise=0.005",
            "nav.sigma_gyro_noise=0.0005"]
    nav = run_nav(tables, defaults().with_set([*base, "nav.imu_error_states=all_time_offset"]), RunLog())
    last = nav.iloc[-1]
    est, sig = float(last["time_offset"]), float(last["sigma_time_offset"])
    assert abs(est - 0.06) < max(3.0 * sig, 0.005), (est, sig)
    assert sig < 0.005

    def hor_rms(n: pd.DataFrame) -> float:
        late = n["t"] > 40.0
        e_n = (n["lat"] - np.interp(n["t"], truth["t"], truth["lat"])) * 6378137.0
        e_e = (n["lon"] - np.interp(n["t"], truth["t"], truth["lon"])) * 6378137.0 * math.cos(truth["lat"].iloc[0])
        return float(np.sqrt(np.mean((e_n[late] ** 2 + e_e[late] ** 2))))

    plain = run_nav(tables, defaults().with_set(base), RunLog())
    assert hor_rms(nav) < 0.05 < 0.2 < hor_rms(plain), (hor_rms(nav), hor_rms(plain))


@pytest.mark.parametrize("states", ["all", "all_time_offset"])
def test_state_sizes(states):
    from evade.nav.filter import FilterSetup

    s = FilterSetup.from_profile(defaults().with_set([f"nav.imu_error_states={states}"]))
    assert s.n_err == (E_TO if states == "all" else E_TO + 1)
    assert len(s.q_psd) == 12 + s.n_err - 15
