"""evade/nav/external.py and evade/sources.py: an INS table turned into the estimator's inputs
(closed-form checks of the lever arms and (4.1)-(4.5)), and the choice of the reference."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade.errors import DataError
from evade.geo import radii_of_curvature
from evade.nav.external import navigation_from_ins, vehicle_velocities
from evade.profile import defaults
from evade.runlog import RunLog
from evade.sources import JUDGES, choose_reference

G = 9.80665
LAT0, LON0, H0 = 0.8, 0.2, 100.0


def _ins(n=201, dt=0.01, speed=10.0, w_z=0.0, f=(0.0, 0.0, -G)) -> pd.DataFrame:
    """A level car heading north at ``speed`` (the point's velocity), rates and specific force constant."""
    t = 1.0 + dt * np.arange(n)
    r_n, _ = radii_of_curvature(LAT0)
    return pd.DataFrame({"t": t, "lat": LAT0 + speed * (t - t[0]) / (r_n + H0), "lon": np.full(n, LON0),
                         "height": np.full(n, H0), "vel_n": np.full(n, speed), "vel_e": np.zeros(n), "vel_d": np.zeros(n),
                         "roll": np.zeros(n), "pitch": np.zeros(n), "heading": np.zeros(n),
                         "w_x": np.zeros(n), "w_y": np.zeros(n), "w_z": np.full(n, w_z),
                         "f_x": np.full(n, f[0]), "f_y": np.full(n, f[1]), "f_z": np.full(n, f[2])})


def _commands(t_on: float) -> pd.DataFrame:
    return pd.DataFrame({"t": [0.0, t_on], "maneuver_active": [False, True]})


def test_straight_line_lever_arms_and_m_frame():
    """Heading north, the point 0.5 m ahead, 0.3 m right and 0.2 m above the IMU: the IMU lies
    0.5 m south, 0.3 m west and 0.2 m below it; CG moves along x_m at the speed, y_m = yaw_m = 0."""
    prof = defaults()
    r_point = [0.5, 0.3, -0.2]
    ins = _ins()
    nav = navigation_from_ins(ins, r_point, _commands(1.5), prof, RunLog())
    r_n, r_e = radii_of_curvature(LAT0)
    np.testing.assert_allclose((nav["lat"] - ins["lat"]) * (r_n + H0), -0.5, atol=1e-6)
    np.testing.assert_allclose((nav["lon"] - ins["lon"]) * (r_e + H0) * np.cos(LAT0), -0.3, atol=1e-6)
    np.testing.assert_allclose(nav["height"] - ins["height"], -0.2, atol=1e-9)
    np.testing.assert_allclose(nav[["vel_n", "v_cg"]].to_numpy(), 10.0, atol=1e-12)
    np.testing.assert_allclose(nav[["a_x_cg", "a_y_cg", "yaw_rate_cg"]].to_numpy(), 0.0, atol=1e-12)
    after = nav["t"] >= 1.5 - 1e-9
    assert np.isnan(nav.loc[~after, "x_m"]).all()
    np.testing.assert_allclose(nav.loc[after, "x_m"], 10.0 * (nav.loc[after, "t"] - 1.5), atol=2e-3)
    np.testing.assert_allclose(nav.loc[after, ["y_m", "yaw_m"]].to_numpy(), 0.0, atol=1e-6)
    assert (nav["mode"] == "nominal").all() and nav["maneuver_active"].to_numpy()[after].all()


def test_rotating_car_moves_velocity_and_acceleration_to_cg():
    """Yaw rate omega (FRD, turning right) and CG at (dx, dy) from the point: v_CG = v + omega x r
    (4.4), a_CG = f + omega x (omega x r) (4.1) -> a_x = -omega^2 dx, a_y = omega^2 dy (FLU, (4.2)),
    psi' = -omega (4.3), in the vehicle frame of vehicle_velocities."""
    prof = defaults()
    omega = 0.4
    r_cg = np.asarray(prof["mounting"]["r_imu_cg_b_m"])
    r_point = np.array([0.1, -0.2, 0.0])
    dx, dy, _ = r_cg - r_point
    nav = navigation_from_ins(_ins(w_z=omega), r_point, None, prof, RunLog())
    np.testing.assert_allclose(nav["vel_n_cg"], 10.0 - omega * dy, atol=1e-9)
    np.testing.assert_allclose(nav["vel_e_cg"], omega * dx, atol=1e-9)
    np.testing.assert_allclose(nav["a_x_cg"], -omega ** 2 * dx, atol=1e-9)
    np.testing.assert_allclose(nav["a_y_cg"], omega ** 2 * dy, atol=1e-9)
    np.testing.assert_allclose(nav["yaw_rate_cg"], -omega, atol=1e-12)
    v = vehicle_velocities(nav)
    np.testing.assert_allclose(v["v_x"], 10.0 - omega * dy, atol=1e-9)
    np.testing.assert_allclose(v["v_y"], -omega * dx, atol=1e-9)      # FLU: CG ahead moves right


def test_rows_without_solution_are_dropped_and_counted():
    ins = _ins()
    ins.loc[10:19, "heading"] = np.nan
    ins["nav_status"] = 4
    ins.loc[30:34, "nav_status"] = 2
    log = RunLog()
    nav = navigation_from_ins(ins, [0, 0, 0], None, defaults(), log)
    assert len(nav) == len(ins) - 15
    assert log.to_dict()["counters"]["navigation.rows_dropped"] == 15
    with pytest.raises(DataError, match="lacks column"):
        navigation_from_ins(ins.drop(columns=["f_x"]), [0, 0, 0], None, defaults(), RunLog(), "ins.csv")


def test_oxts_navigation_matches_the_truth(sample_drive):
    """The sample drive's OxTS moved to CG gives the truth's speed, yaw rate and lateral
    acceleration to the sensor's noise."""
    prof, truth = sample_drive.profile, sample_drive.truth
    nav = navigation_from_ins(sample_drive.tables["reference"], prof["mounting"]["r_imu_oxts_b_m"],
                              sample_drive.tables["commands"], prof, RunLog())
    tt = truth["t"].to_numpy()
    inside = (tt > nav["t"].iloc[0] + 1) & (tt < nav["t"].iloc[-1] - 1)

    def rms(col, ref):
        e = np.interp(tt, nav["t"], nav[col])[inside] - ref[inside]
        return float(np.sqrt(np.mean(e ** 2)))

    assert rms("v_cg", np.hypot(truth["v_x"], truth["v_y"]).to_numpy()) < 0.06
    assert rms("yaw_rate_cg", truth["yaw_rate"].to_numpy()) < 0.006
    assert rms("a_y_cg", truth["a_y"].to_numpy()) < 0.06


def _tables(*names):
    one = pd.DataFrame({"t": [0.0, 1.0]})
    return {n: one for n in names}


def test_reference_choice():
    prof = defaults()
    auto = choose_reference(_tables("reference", "gnss_reference", "correvit"), None, prof)
    assert (auto.nav, auto.vse, auto.is_default) == ("oxts", "correvit", True)
    no_ncom = choose_reference(_tables("gnss_reference"), pd.DataFrame(), prof)
    assert (no_ncom.nav, no_ncom.vse, no_ncom.is_default) == ("gnss", "truth", False)
    assert choose_reference(_tables(), pd.DataFrame(), prof).nav == "truth"
    gnss = choose_reference(_tables("reference", "gnss_reference"), None, prof.with_set(["replay.reference=gnss"]))
    assert (gnss.nav, gnss.vse) == ("gnss", None)
    assert gnss.as_dict()["nav"]["judges"] == list(JUDGES["gnss"]["nav"]) and "yaw" not in JUDGES["gnss"]["nav"]
    cor = choose_reference(_tables("reference", "correvit"), None, prof.with_set(["replay.reference=correvit"]))
    assert (cor.nav, cor.vse) == (None, "correvit") and cor.as_dict()["vse"]["judges"] == ["vx", "vy"]
    with pytest.raises(DataError, match="replay.reference = 'gnss': the drive has no gnss_reference table"):
        choose_reference(_tables("reference"), None, prof.with_set(["replay.reference=gnss"]))
