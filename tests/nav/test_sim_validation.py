"""Validation on the simulated manual double lane change at +-1 g (Table 3.1 of the thesis).

Run with ``-s`` to see the side-by-side table (conventional / LWM / DR, reprocess / approx /
ignore, against the simulator truth and the simulated OxTS reference). Metrics over the manoeuvre
flag window, in the m-frame (position), n-frame (velocity at the IMU, yaw):

    max / RMSE of the x_m, y_m and horizontal position error, largest step of the horizontal error
    between consecutive samples, horizontal velocity error, yaw error.

Two parameter sets: the thesis' defaults (Tables C.1, C.2) and SIM_MATCHED, the simulated sample
vehicle's tuning that the scenario files carry in [profile.nav] (and hence every sample drive's
profile.toml; a test below keeps the two equal): the process noise of the simulated IMU's data sheet
(evade/sim/sensors/imu.py, with a margin of 2-6), the initial gyro-bias sigma from its turn-on bias
(2 x 0.01 deg/s), the receiver's accuracies for R_nom and a low-weight velocity of 0.1 m/s (the
simulated velocity noise is white and unbiased, so LWM only needs to take the weight off the
position). The simulated u-blox position error is a first-order Gauss-Markov process (sigma 2 m,
tau 120 s: 0.12 m increments per 5 Hz epoch) plus jumps; with the thesis' R_nom (0.5 m white) the
filter takes much of that for motion, and the velocity it starts the manoeuvre with is off by up
to 0.2 m/s, which then dominates LWM and DR.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from evade.nav import reference_m_frame, run_nav, truth_at_imu, truth_m_frame
from evade.profile import defaults
from evade.runlog import RunLog

sim = pytest.importorskip("evade.sim")

SCENARIO = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"
SIM_MATCHED = ["nav.sigma_acc_noise=0.005", "nav.sigma_gyro_noise=0.0007", "nav.sigma_acc_bias_noise=0.0005",
               "nav.sigma_gyro_bias_noise=1e-5", "nav.gnss_noise=receiver", "nav.sigma_vel_lw_mps=0.1",
               "nav.init_sigma_gyro_bias=0.00035"]
CONFIGS = {"LWM reprocess": [], "LWM approx": ["nav.delay_mode=approx"], "LWM ignore": ["nav.delay_mode=ignore"],
           "conventional": ["nav.maneuver_mode=nominal"], "DR": ["nav.maneuver_mode=dr"]}
TABLE_3_1 = {"hor_max": 0.24, "hor_rms": 0.15, "step": 0.07, "v_rms": 0.06, "yaw_rms": 0.29}


def window_metrics(nav: pd.DataFrame, ref: pd.DataFrame) -> dict[str, float]:
    m = (nav["maneuver_active"] & (nav["mode"] != "init")).to_numpy()
    t = nav["t"].to_numpy()[m]
    ok = np.isfinite(ref["x_m"].to_numpy())
    r = {c: np.interp(t, ref["t"].to_numpy()[ok], ref[c].to_numpy()[ok]) for c in ("x_m", "y_m", "vel_n", "vel_e")}
    ref_yaw = np.interp(t, ref["t"].to_numpy(), np.unwrap(ref["yaw"].to_numpy()))
    ex = nav["x_m"].to_numpy()[m] - r["x_m"]
    ey = nav["y_m"].to_numpy()[m] - r["y_m"]
    eh = np.hypot(ex, ey)
    ev = np.hypot(nav["vel_n"].to_numpy()[m] - r["vel_n"], nav["vel_e"].to_numpy()[m] - r["vel_e"])
    eyaw = np.angle(np.exp(1j * (nav["yaw"].to_numpy()[m] - ref_yaw)))
    rms = lambda a: float(np.sqrt(np.mean(a ** 2)))  # noqa: E731
    return {"x_max": float(np.abs(ex).max()), "x_rms": rms(ex), "y_max": float(np.abs(ey).max()), "y_rms": rms(ey),
            "hor_max": float(eh.max()), "hor_rms": rms(eh), "step": float(np.hypot(np.diff(ex), np.diff(ey)).max()),
            "v_max": float(ev.max()), "v_rms": rms(ev), "yaw_max": float(np.degrees(np.abs(eyaw).max())),
            "yaw_rms": float(np.degrees(rms(eyaw)))}


def nees_vel_att(nav: pd.DataFrame, truth: pd.DataFrame, profile) -> float:
    """Mean (diagonal) NEES of velocity and attitude at the IMU over the manoeuvre, 6 dof.
    (Absolute position is left out: the simulated GNSS error is a 2 m Gauss-Markov bias that the
    filter, like the thesis', models as white, so its absolute position NEES is meaningless.)"""
    ti = truth_at_imu(truth, profile).set_index("t").reindex(nav["t"], method="nearest").reset_index()
    sel = (nav["maneuver_active"] & (nav["mode"] != "init")).to_numpy()
    ev = (nav[["vel_n", "vel_e", "vel_d"]].to_numpy() - ti[["vel_n", "vel_e", "vel_d"]].to_numpy())[sel]
    rn = Rotation.from_euler("ZYX", nav[["yaw", "pitch", "roll"]].to_numpy()[sel]).as_matrix()
    rt = Rotation.from_euler("ZYX", ti[["yaw", "pitch", "roll"]].to_numpy()[sel]).as_matrix()
    ea = Rotation.from_matrix(rn @ np.transpose(rt, (0, 2, 1))).as_rotvec()
    sig = nav[[f"sigma_{c}" for c in ("vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw")]].to_numpy()[sel]
    return float(((np.column_stack([ev, ea]) / sig) ** 2).sum(axis=1).mean())


# the thesis' filter: GNSS and IMU only (the vehicle-motion aids, on by default since issue 16, are
# evaluated in docs/nav.md and tests/nav/test_aid*.py)
GNSS_INS_ONLY = ["nav.wheel_aiding=false", "nav.nhc_aiding=false", "nav.zupt_aiding=false"]


@pytest.fixture(scope="module")
def dlc_drive():
    scen = sim.load_scenario(SCENARIO.read_text(), source=str(SCENARIO))
    out = sim.simulate(scen, seed=1)
    from evade.sim.sensors import canonical_tables
    return canonical_tables(out.streams), out.truth


@pytest.fixture(scope="module")
def results(dlc_drive):
    tables, truth = dlc_drive
    base = defaults()
    rows, navs = [], {}
    for tuning, extra in (("thesis", []), ("sim-matched", SIM_MATCHED)):
        for name, sets in CONFIGS.items():
            prof = base.with_set(GNSS_INS_ONLY + extra + sets)
            nav = run_nav(tables, prof, RunLog())
            navs[(tuning, name)] = nav
            m = (nav["maneuver_active"] & (nav["mode"] != "init")).to_numpy()
            t0 = float(nav["t"].to_numpy()[m][0])
            refs = {"truth": truth_m_frame(truth, t0, prof), "oxts": reference_m_frame(tables["reference"], t0, prof)}
            for vs, ref in refs.items():
                rows.append({"tuning": tuning, "config": name, "vs": vs, **window_metrics(nav, ref),
                             "nees6": nees_vel_att(nav, truth, prof)})
    df = pd.DataFrame(rows)
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print("\nTable 3.1 on the simulated dlc_manual_1g (seed 1); position [m], velocity [m/s], yaw [deg]")
        print(df.round(3).to_string(index=False))
    return df, navs


def row(df, tuning, config, vs):
    return df[(df.tuning == tuning) & (df.config == config) & (df.vs == vs)].iloc[0]


def test_scenarios_carry_the_sim_matched_tuning():
    """Every scenario's [profile] (hence every simulated drive's profile.toml) is SIM_MATCHED on top
    of the defaults, and the defaults keep the thesis' tables."""
    base = defaults()
    want = base.with_set(SIM_MATCHED)["nav"]
    assert want != base["nav"]
    assert base["nav"]["gnss_noise"] == "fixed" and base["nav"]["sigma_acc_noise"] == 0.05   # Table C.1/C.2
    for path in sorted(SCENARIO.parent.glob("*.toml")):
        scen = sim.load_scenario(path.read_text(), source=str(path))
        assert scen.profile["nav"] == want, path.name


def test_sim_matched_lwm_reprocess_meets_table_3_1_against_truth(results):
    df, _ = results
    r = row(df, "sim-matched", "LWM reprocess", "truth")
    for k, limit in TABLE_3_1.items():
        assert r[k] <= limit, (k, r[k])


def test_sim_matched_against_oxts_reference(results, dlc_drive):
    df, navs = results
    r = row(df, "sim-matched", "LWM reprocess", "oxts")
    for k in ("hor_max", "hor_rms", "step", "yaw_rms"):
        assert r[k] <= TABLE_3_1[k], (k, r[k])
    # Velocity: the simulated OxTS carries 0.05 m/s white velocity noise per axis (Table 2.3 read as
    # white noise at 100 Hz), so its own horizontal velocity error over the window is ~0.057 m/s and
    # Table 3.1's 0.06 m/s cannot be met against it by any filter. What can be asserted: the error
    # against the OxTS is no more than the root sum square of Table 3.1's bound and the reference's
    # own error (measured here against the truth).
    tables, truth = dlc_drive
    nav = navs[("sim-matched", "LWM reprocess")]
    m = (nav["maneuver_active"] & (nav["mode"] != "init")).to_numpy()
    t0 = float(nav["t"].to_numpy()[m][0])
    prof = defaults().with_set(SIM_MATCHED)
    ref, tru = reference_m_frame(tables["reference"], t0, prof), truth_m_frame(truth, t0, prof)
    t = nav["t"].to_numpy()[m]
    dv = [np.interp(t, ref["t"], ref[c]) - np.interp(t, tru["t"], tru[c]) for c in ("vel_n", "vel_e")]
    ref_floor = float(np.sqrt(np.mean(dv[0] ** 2 + dv[1] ** 2)))
    assert 0.03 < ref_floor < 0.09, ref_floor
    assert r["v_rms"] <= float(np.hypot(TABLE_3_1["v_rms"], ref_floor)), (r["v_rms"], ref_floor)


def test_delay_compensation_matters(results):
    df, _ = results
    for tuning in ("thesis", "sim-matched"):
        rep = row(df, tuning, "LWM reprocess", "truth")
        ign = row(df, tuning, "LWM ignore", "truth")
        app = row(df, tuning, "LWM approx", "truth")
        assert rep["step"] < ign["step"] and app["step"] < ign["step"]
    rep, ign = row(df, "sim-matched", "LWM reprocess", "truth"), row(df, "sim-matched", "LWM ignore", "truth")
    assert rep["hor_max"] < 0.5 * ign["hor_max"] and rep["step"] < 0.25 * ign["step"]


def test_modes_behave_as_in_ch_3_7_2(results):
    df, navs = results
    nav_dr = navs[("sim-matched", "DR")]
    in_m = nav_dr["maneuver_active"] & (nav_dr["t"] > nav_dr.loc[nav_dr["maneuver_active"], "t"].min() + 0.25)
    assert not nav_dr.loc[in_m, "gnss_update"].any()
    nav_lwm = navs[("sim-matched", "LWM reprocess")]
    assert nav_lwm.loc[nav_lwm["maneuver_active"], "gnss_update"].sum() >= 25     # 5 Hz over 6 s
    # LWM: smooth (step) like DR, accurate (no monotonic drift) unlike DR
    lwm, dr = row(df, "sim-matched", "LWM reprocess", "truth"), row(df, "sim-matched", "DR", "truth")
    assert lwm["hor_max"] < dr["hor_max"]


def test_nees_of_velocity_and_attitude_in_chi_square_band(results):
    """Mean NEES (6 dof) over the manoeuvre inside the 95 % chi-square band of one sample."""
    from scipy.stats import chi2
    df, _ = results
    lo, hi = chi2.ppf(0.025, 6), chi2.ppf(0.975, 6)
    for tuning in ("thesis", "sim-matched"):
        n = row(df, tuning, "LWM reprocess", "truth")["nees6"]
        assert lo < n < hi, (tuning, n, lo, hi)


@pytest.mark.xfail(strict=True, reason="thesis tuning (Tables C.1/C.2) on the simulated u-blox (Gauss-Markov "
                   "position error, 0.1 m/s velocity noise): m-frame errors ~1 m, see module docstring")
def test_thesis_tuning_meets_table_3_1(results):
    df, _ = results
    r = row(df, "thesis", "LWM reprocess", "truth")
    for k, limit in TABLE_3_1.items():
        assert r[k] <= limit, (k, r[k])
