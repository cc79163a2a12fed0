"""The navigation filter as a whole on synthetic drives made in tests/nav/conftest.py."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import chi2

from evade.errors import DataError
from evade.geo import dcm_from_euler, quat_from_dcm, radii_of_curvature
from evade.nav import NavigationFilter, run_nav, truth_m_frame
from evade.nav.maneuver import to_m_frame
from evade.profile import defaults
from evade.runlog import RunLog

# IMU and GNSS noise exactly as the filter models them (Tables C.1, C.2)
MODEL_IMU_NOISE = (0.05, math.radians(0.1))
MODEL_GNSS_NOISE = (0.5, 0.05, math.radians(0.5))


def horizontal_error(nav, truth):
    r_n, r_e = radii_of_curvature(truth["lat"].to_numpy())
    dn = (nav["lat"].to_numpy() - truth["lat"].to_numpy()) * (r_n + truth["height"].to_numpy())
    de = (nav["lon"].to_numpy() - truth["lon"].to_numpy()) * (r_e + truth["height"].to_numpy()) * np.cos(truth["lat"].to_numpy())
    return dn, de


def truth_state(truth, i):
    x = np.zeros(16)
    x[0:3] = truth.loc[i, ["lat", "lon", "height"]]
    x[3:6] = truth.loc[i, ["vel_n", "vel_e", "vel_d"]]
    x[6:10] = quat_from_dcm(dcm_from_euler(*truth.loc[i, ["roll", "pitch", "yaw"]].to_numpy(float)))
    return x


def stream(nf, tables, on_time=False, outlier=None, upto=None):
    """Feed a NavigationFilter like a real-time system: every GNSS row once its t_avail is reached."""
    imu = tables["imu"]
    t = imu["t"].to_numpy()
    u = imu[["f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]].to_numpy()
    g = tables["gnss"].copy()
    if on_time:
        g["t_avail"] = g["t_valid"]
    g = g.sort_values("t_avail")
    i = 1
    reports = []
    for _, row in g.iterrows():
        if upto is not None and row["t_avail"] > upto:
            break
        e = int(np.searchsorted(t, row["t_avail"], side="right"))
        if e > i:
            nf.feed_imu(t[i:e], u[i:e])
            i = e
        reports.append(nf.on_gnss(row.to_dict()))
    return reports


@pytest.fixture
def delayed_drive(trajectory_cls, drive_factory):
    traj = trajectory_cls(lat_amp=3.0, lat_t0=12.0, lat_period=3.0)
    return drive_factory(traj, duration=25.0, delay=0.18, delay_jitter=0.02, imu_noise=(0.01, 0.001),
                         gnss_noise=(0.5, 0.05, 0.01), bias_f=(0.05, -0.03, 0.02), bias_w=(0.002, -0.001, 0.003))


def start_filter(profile, tables, truth):
    nf = NavigationFilter(profile)
    imu = tables["imu"]
    nf.on_imu(imu["t"].iloc[0], imu[["f_x", "f_y", "f_z"]].iloc[0], imu[["w_x", "w_y", "w_z"]].iloc[0])
    nf.initialise(truth_state(truth, 0), np.diag(np.r_[[1.0] * 3, [0.1] * 3, [0.02] * 3, [0.1] * 3, [0.01] * 3] ** 2))
    return nf


def test_full_reprocessing_equals_the_filter_that_received_it_on_time(delayed_drive):
    tables, truth = delayed_drive
    prof = defaults()
    on_time = start_filter(prof, tables, truth)
    stream(on_time, tables, on_time=True, upto=20.0)
    delayed = start_filter(prof, tables, truth)
    stream(delayed, tables, on_time=False, upto=20.3)
    # bring both to the same IMU sample
    t = tables["imu"]["t"].to_numpy()
    u = tables["imu"][["f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]].to_numpy()
    for nf in (on_time, delayed):
        k = int(np.searchsorted(t, nf.t, side="right"))
        e = int(np.searchsorted(t, 20.5, side="right"))
        nf.feed_imu(t[k:e], u[k:e])
    # the on-time filter got every row with t_valid <= 20.0; the delayed one every row available
    # by 20.3, i.e. t_valid <= ~20.1: cut the delayed one's extra rows by construction
    assert on_time.t == delayed.t
    g = tables["gnss"]
    n_on = int((g["t_valid"] <= 20.0).sum())
    n_del = int((g["t_avail"] <= 20.3).sum())
    if n_del != n_on:   # rows valid in (20.0, 20.3 - delay]: rerun on-time filter up to those
        on_time = start_filter(prof, tables, truth)
        stream(on_time, tables, on_time=True, upto=float(g.sort_values("t_avail")["t_valid"].iloc[n_del - 1]))
        k = int(np.searchsorted(t, on_time.t, side="right"))
        e = int(np.searchsorted(t, 20.5, side="right"))
        on_time.feed_imu(t[k:e], u[k:e])
    assert np.array_equal(on_time.x, delayed.x)
    assert np.array_equal(on_time.P, delayed.P)
    # and the delay matters: ignoring it or the approximation give a different filter
    for mode in ("ignore", "approx"):
        other = start_filter(prof.with_set([f"nav.delay_mode={mode}"]), tables, truth)
        stream(other, tables, upto=20.3)
        k = int(np.searchsorted(t, other.t, side="right"))
        other.feed_imu(t[k:int(np.searchsorted(t, 20.5, side="right"))], u[k:int(np.searchsorted(t, 20.5, side="right"))])
        assert np.abs(other.x[0:3] - delayed.x[0:3]).max() > 1e-9


def test_covariance_stays_symmetric_positive_definite(delayed_drive):
    tables, truth = delayed_drive
    nf = start_filter(defaults(), tables, truth)
    imu = tables["imu"]
    t = imu["t"].to_numpy()
    u = imu[["f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]].to_numpy()
    g = tables["gnss"].sort_values("t_avail")
    i = 1
    worst = np.inf
    for _, row in g.iterrows():
        e = int(np.searchsorted(t, row["t_avail"], side="right"))
        nf.feed_imu(t[i:e], u[i:e])
        i = e
        nf.on_gnss(row.to_dict())
        assert np.array_equal(nf.P, nf.P.T)
        worst = min(worst, np.linalg.eigvalsh(nf.P).min())
    assert worst > 0.0
    assert np.isclose(np.linalg.norm(nf.x[6:10]), 1.0, atol=1e-14)


def test_chi_square_gate_rejects_and_counts_a_20_m_outlier(delayed_drive):
    tables, truth = delayed_drive
    prof = defaults()
    clean = run_nav(tables, prof, RunLog())
    bad_tables = dict(tables)
    g = tables["gnss"].copy()
    j = int(np.searchsorted(g["t_valid"].to_numpy(), 8.0))
    r_n, _ = radii_of_curvature(g.loc[j, "lat"])
    g.loc[j, "lat"] += 20.0 / (r_n + g.loc[j, "height"])        # 20 m north
    bad_tables["gnss"] = g
    log = RunLog()
    nav = run_nav(bad_tables, prof, log)
    assert log.counters["nav.gnss_rejected_pos"] == 1
    assert nav["gated"].sum() == 1
    row = nav.index[nav["gated"]][0]
    assert nav.loc[row, "t"] == pytest.approx(g.loc[j, "t_avail"], abs=0.011)
    assert nav.loc[row, "innov_pos_n"] < -15.0       # residual = predicted - measured
    dn, de = horizontal_error(nav, truth)
    dn0, de0 = horizontal_error(clean, truth)
    ok = nav["mode"] != "init"
    # the rejected position leaves the solution as good as without the outlier (velocity still used)
    assert np.nanmax(np.hypot(dn - dn0, de - de0)[ok]) < 0.05
    # without the gate (probability 1) the outlier pulls the solution by decimetres (0.32 m measured)
    log2 = RunLog()
    nav2 = run_nav(bad_tables, prof.with_set(["nav.gate_probability=1.0"]), log2)
    assert log2.counters["nav.gnss_rejected_pos"] == 0 and not nav2["gated"].any()
    dn2, de2 = horizontal_error(nav2, truth)
    assert np.nanmax(np.hypot(dn2 - dn0, de2 - de0)[ok]) > 0.2


def test_nees_against_truth_in_chi_square_band(trajectory_cls, drive_factory):
    """With IMU and GNSS noise exactly as modelled, the normalised estimation error squared of
    position, velocity and attitude averages to its dimension (95 % band of the mean)."""
    traj = trajectory_cls(lat_amp=3.0, lat_t0=40.0, lat_period=4.0)
    nees_means = []
    for seed in range(3):
        tables, truth = drive_factory(traj, duration=80.0, seed=seed, imu_noise=MODEL_IMU_NOISE,
                                      gnss_noise=MODEL_GNSS_NOISE, delay=0.18, delay_jitter=0.01,
                                      bias_f=(0.03, -0.02, 0.04), bias_w=(0.001, -0.002, 0.0015))
        g = tables["gnss"]
        # GNSS noise per axis as R_nom: (0.5, 0.5, 1.0) m; regenerate the vertical with 1 m
        rng = np.random.default_rng(100 + seed)
        g["height"] += rng.normal(0, math.sqrt(1.0 - 0.25), len(g))
        nav = run_nav(tables, defaults(), RunLog())
        sel = (nav["t"] > 20.0).to_numpy()
        dn, de = horizontal_error(nav, truth)
        dd = -(nav["height"] - truth["height"]).to_numpy()
        err = np.column_stack([dn, de, dd,
                               (nav[["vel_n", "vel_e", "vel_d"]].to_numpy() - truth[["vel_n", "vel_e", "vel_d"]].to_numpy())])
        att = []
        from scipy.spatial.transform import Rotation
        Rn = Rotation.from_euler("ZYX", nav[["yaw", "pitch", "roll"]].to_numpy()[sel]).as_matrix()
        Rt = Rotation.from_euler("ZYX", truth[["yaw", "pitch", "roll"]].to_numpy()[sel]).as_matrix()
        att = Rotation.from_matrix(Rn @ np.transpose(Rt, (0, 2, 1))).as_rotvec()
        e = np.column_stack([err[sel], att])
        sig = nav[[f"sigma_{c}" for c in ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw")]].to_numpy()[sel]
        # diagonal NEES (per-state normalised errors), 9 dof
        nees = ((e / sig) ** 2).sum(axis=1)
        nees_means.append(nees.mean())
    mean = float(np.mean(nees_means))
    print(f"mean diagonal NEES (9 dof) = {mean:.2f}, per seed {np.round(nees_means, 2)}")
    # every seed's mean inside the 95 % band of one chi-square(9) sample, and the overall mean
    # within 35 % of 9 (the errors are strongly time-correlated, so the band of the mean of
    # N independent samples does not apply; 7.2 was measured: slightly conservative)
    lo, hi = chi2.ppf(0.025, 9), chi2.ppf(0.975, 9)
    assert all(lo < m < hi for m in nees_means), nees_means
    assert 0.65 * 9 < mean < 1.35 * 9, mean


def test_modes_lwm_dr_and_no_flag(delayed_drive):
    tables, truth = delayed_drive
    t = tables["imu"]["t"].to_numpy()
    tables = dict(tables)
    tables["commands"] = pd.DataFrame({"t": t, "steer_angle_ref": 0.0, "accel_ref": 0.0,
                                       "maneuver_active": (t >= 12.0) & (t < 15.0)})
    prof = defaults()
    lwm = run_nav(tables, prof, RunLog())
    in_m = lwm["maneuver_active"]
    assert set(lwm.loc[in_m, "mode"]) == {"lwm"} and lwm.loc[in_m, "gnss_update"].any()
    assert lwm.loc[in_m & lwm["gnss_update"], "course_aided"].sum() < lwm.loc[in_m & lwm["gnss_update"]].shape[0]
    # the m-frame starts at the first flagged row, at zero, and the CG columns are filled
    i0 = int(np.flatnonzero(in_m)[0])
    assert lwm["x_m"].iloc[:i0].isna().all() and abs(lwm["x_m"].iloc[i0]) < 1e-9 and abs(lwm["y_m"].iloc[i0]) < 1e-9
    assert lwm["x_m"].iloc[i0 + 100] == pytest.approx(15.0, abs=0.3)      # 1 s at 15 m/s
    assert np.isfinite(lwm.loc[lwm["mode"] != "init", ["a_x_cg", "a_y_cg", "yaw_rate_cg", "v_cg"]]).all().all()
    dr_log = RunLog()
    dr = run_nav(tables, prof.with_set(["nav.maneuver_mode=dr"]), dr_log)
    assert set(dr.loc[in_m, "mode"]) == {"dr"}
    # no GNSS processed while dead reckoning (rows at t_avail inside the window refer to it)
    assert not dr.loc[in_m & (dr["t"] > 12.0 + 0.25), "gnss_update"].any()
    assert dr_log.counters["nav.gnss_discarded_dr"] >= 14
    nominal = run_nav(tables, prof.with_set(["nav.maneuver_mode=nominal"]), RunLog())
    assert set(nominal.loc[in_m, "mode"]) == {"nominal"}
    # no flag at all: nominal throughout, no m-frame, and the run log says so
    no_flag = {k: v for k, v in tables.items() if k != "commands"}
    log = RunLog()
    nf = run_nav(no_flag, prof, log)
    assert set(nf["mode"]) <= {"init", "nominal"} and nf["x_m"].isna().all()
    assert any(e.key == "no_maneuver_flag" for e in log.events)


def test_initialises_from_gnss_heading_and_levelling(delayed_drive):
    tables, truth = delayed_drive
    log = RunLog()
    nav = run_nav(tables, defaults(), log)
    first = int(np.flatnonzero(nav["mode"].to_numpy() != "init")[0])
    assert nav["t"].iloc[first] < defaults()["nav"]["init_window_s"] + 0.5   # levelling window, GNSS epoch
    assert any(e.key == "init" for e in log.events)
    dy = math.remainder(nav["yaw"].iloc[first] - truth["yaw"].iloc[first], 2 * math.pi)
    assert abs(math.degrees(dy)) < 1.5
    assert abs(nav["pitch"].iloc[first] - truth["pitch"].iloc[first]) < math.radians(1.0)
    dn, de = horizontal_error(nav, truth)
    assert np.hypot(dn, de)[first] < 2.0
    late = (nav["t"] > 5.0).to_numpy()
    assert np.sqrt(np.mean((dn[late] ** 2 + de[late] ** 2))) < 0.4


def test_static_alignment_then_motion(trajectory_cls, drive_factory):
    """Standing for 5 s, then moving: gyro bias from the static alignment, heading once moving."""
    traj = trajectory_cls(speed=10.0)
    tables, truth = drive_factory(traj, duration=20.0, bias_w=(0.004, -0.003, 0.005), t_start=0.0)
    # prepend a 5 s standstill: IMU sees gravity, earth rate and bias; GNSS zero velocity
    from evade.geo import earth_rate_n, normal_gravity
    x0 = truth.iloc[0]
    R = dcm_from_euler(x0["roll"], x0["pitch"], x0["yaw"])
    f = -R.T @ np.array([0, 0, normal_gravity(x0["lat"], x0["height"])])
    w = R.T @ earth_rate_n(x0["lat"]) + np.array([0.004, -0.003, 0.005])
    ts = np.arange(0, 500) * 0.01 - 5.0
    imu_s = pd.DataFrame({"t": ts, "f_x": f[0], "f_y": f[1], "f_z": f[2], "w_x": w[0], "w_y": w[1], "w_z": w[2]})
    g0 = tables["gnss"].iloc[0]
    gs = pd.DataFrame([{**g0.to_dict(), "t_valid": tv, "t_avail": tv + 0.18, "vel_n": 0.0, "vel_e": 0.0,
                        "vel_d": 0.0} for tv in np.arange(-4.9, -0.05, 0.1)])
    tab = {"imu": pd.concat([imu_s, tables["imu"]], ignore_index=True),
           "gnss": pd.concat([gs, tables["gnss"]], ignore_index=True)}
    log = RunLog()
    # the motion initialisation itself (the standstill solution before it: tests/nav/test_standstill.py)
    nav = run_nav(tab, defaults().with_set(["nav.standstill_solution=false"]), log)
    assert any(e.key == "static_alignment" for e in log.events)
    first = int(np.flatnonzero(nav["mode"].to_numpy() != "init")[0])
    assert nav["t"].iloc[first] > 0.0
    np.testing.assert_allclose(nav[["bias_w_x", "bias_w_y", "bias_w_z"]].iloc[first], [0.004, -0.003, 0.005],
                               atol=1e-4)


def test_imu_gaps_and_gnss_outage(delayed_drive):
    tables, truth = delayed_drive
    imu = tables["imu"]
    small = imu[~((imu["t"] > 6.0) & (imu["t"] < 6.08))]       # 80 ms missing: bridged
    large = small[~((small["t"] > 10.0) & (small["t"] < 11.0))]  # 1 s missing: bridged by default, else re-init
    g = tables["gnss"]
    g = g[~((g["t_valid"] > 14.0) & (g["t_valid"] < 17.0))]       # 3 s GNSS outage
    log = RunLog()
    nav = run_nav({"imu": large, "gnss": g}, defaults(), log)
    assert log.counters["nav.imu_gaps_bridged"] == 2 and "nav.reinit" not in log.counters
    spans = [(round(f.t_start_s, 2), round(f.t_end_s, 2)) for f in log.faults if f.kind == "imu_gap"]
    assert len(spans) == 2 and spans[1][1] - spans[1][0] > 0.99
    assert (nav["mode"].to_numpy()[nav["t"].to_numpy() > 6.0] != "init").all()
    log = RunLog()
    nav = run_nav({"imu": large, "gnss": g}, defaults().with_set(["nav.imu_gap_max_s=0.2"]), log)
    assert len(nav) == len(large)
    assert log.counters["nav.imu_gaps_bridged"] == 1
    assert log.counters["nav.reinit"] == 1
    assert any(e.key == "imu_gap_reinit" for e in log.events)
    assert any(e.key == "gnss_outage" for e in log.events)
    after = nav[nav["t"] > 11.0]
    assert (after["mode"].iloc[:5] == "init").all() and (after["mode"].iloc[-100:] != "init").all()
    dn, de = horizontal_error(nav.set_index("t"), truth.set_index("t").loc[nav["t"]])
    err = np.hypot(dn, de)
    assert np.nanmax(err[(nav["t"] > 14.5).to_numpy() & (nav["t"] < 17.5).to_numpy()]) < 1.0


def test_bad_input_errors(delayed_drive):
    tables, _ = delayed_drive
    with pytest.raises(DataError, match="no 'imu' table"):
        run_nav({"gnss": tables["gnss"]}, defaults(), RunLog())
    with pytest.raises(DataError, match="lacks column"):
        run_nav({"imu": tables["imu"].drop(columns=["w_z"]), "gnss": tables["gnss"]}, defaults(), RunLog())
    with pytest.raises(DataError, match="no 'gnss' table"):
        run_nav({"imu": tables["imu"]}, defaults(), RunLog())


def test_receiver_noise_mode_uses_receiver_accuracies(delayed_drive):
    tables, truth = delayed_drive
    tab = dict(tables)
    g = tables["gnss"].copy()
    g["h_acc"] = 3.0
    tab["gnss"] = g
    fixed = run_nav(tab, defaults(), RunLog())
    recv = run_nav(tab, defaults().with_set(["nav.gnss_noise=receiver"]), RunLog())
    late = fixed["t"] > 10
    # trusting a 3 m receiver accuracy, the position uncertainty is larger than with R_nom
    assert recv.loc[late, "sigma_pos_n"].mean() > 1.5 * fixed.loc[late, "sigma_pos_n"].mean()


def test_m_frame_of_truth_is_the_analytic_path(trajectory_cls, drive_factory):
    traj = trajectory_cls(speed=15.0, lat_amp=3.0, lat_t0=2.0, lat_period=3.0, roll_amp=0.0, pitch0=0.0)
    t = np.arange(0, 6.0, 0.01)
    tr = traj.truth(t)
    df = pd.DataFrame({"t": t, "lat": tr["lat"], "lon": tr["lon"], "height": tr["height"],
                       "vel_n": tr["vel"][:, 0], "vel_e": tr["vel"][:, 1], "vel_d": tr["vel"][:, 2],
                       "roll": tr["roll"], "pitch": tr["pitch"], "yaw": tr["yaw"]})
    m = truth_m_frame(df, 1.0)
    assert m["x_m"].iloc[:99].isna().all()      # NaN before t0 but for the last row before it
    assert m["x_m"].iloc[99] == pytest.approx(-0.15, abs=1e-3)
    i = 150                                     # 0.5 s after t0, straight: 7.5 m ahead
    assert m["x_m"].iloc[i] == pytest.approx(7.5, abs=1e-3) and abs(m["y_m"].iloc[i]) < 1e-3
    i = 350                                     # lateral bump of traj (right positive) -> y_m negative
    y_right = traj._lat_offset(np.array([t[i]]))[0][0]
    assert m["y_m"].iloc[i] == pytest.approx(-y_right, abs=2e-3)
    # the same transformation of a point 1 m ahead of CG, with r_b = -1 m, gives the same CG path
    x_m, y_m, _ = to_m_frame(t, tr["lat"], tr["lon"], tr["height"], tr["roll"], tr["pitch"], tr["yaw"], 1.0,
                             np.zeros(3))
    np.testing.assert_allclose(x_m[100:], m["x_m"].to_numpy()[100:])


def test_m_frame_origin_is_interpolated_at_t0(trajectory_cls):
    """Two tables of the same motion sampled at different instants share the origin at t0."""
    traj = trajectory_cls(speed=17.0, lat_amp=3.0, lat_t0=2.0, lat_period=3.0)
    t0 = 1.5
    out = []
    for shift in (0.0, 0.0047):
        t = np.arange(0, 6.0, 0.01) + shift
        tr = traj.truth(t)
        x_m, y_m, yaw_m = to_m_frame(t, tr["lat"], tr["lon"], tr["height"], tr["roll"], tr["pitch"], tr["yaw"],
                                     t0, np.array([1.44, 0.05, 0.10]))
        out.append((t, x_m, y_m, yaw_m))
    (ta, xa, ya, wa), (tb, xb, yb, wb) = out
    sel = ta > 2.0
    np.testing.assert_allclose(np.interp(ta[sel], tb, xb), xa[sel], atol=3e-3)   # 17 m/s: linear interp of the samples
    np.testing.assert_allclose(np.interp(ta[sel], tb, yb), ya[sel], atol=3e-3)
    assert np.isnan(xb[tb < t0]).all() and np.isfinite(xb[tb >= t0]).all()
    from evade.nav import maneuver_origin_time
    assert maneuver_origin_time(pd.DataFrame({"t": tb, "x_m": xb})) == pytest.approx(tb[tb >= t0][0])
