"""Sensor faults the estimators must bound (issue #18, docs/reliability.md "Sensor faults"): each
test writes its fault into a simulated drive's decoded tables itself, replays the navigation filter
and the state estimator, and checks the error the fault adds after its end against a stated bound."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pytest

from evade.clockstep import repair_clock_steps, repair_times
from evade.nav import truth_at_imu
from evade.runlog import RunLog
from evade.tuning import horizontal_error_n_m

EARTH_R_M = 6_378_137.0
DURATION_S = 90.0         # benchmarks/reliability.py's drive: its manoeuvre brakes hard from 17 m/s
FAULT_AT_S = 27.0          # after the start of the drive: on the straight before the manoeuvre


@dataclass(frozen=True)
class Sim:
    tables: dict
    truth: pd.DataFrame
    profile: object
    t_start: float
    truth_imu: pd.DataFrame      # the truth moved to the IMU, where the navigation filter's position is


@dataclass(frozen=True)
class Replayed:
    nav: pd.DataFrame
    vse: pd.DataFrame
    log: RunLog


@pytest.fixture(scope="module")
def sim(tmp_path_factory, repo_root):
    """The manual double lane change scenario simulated for 90 s (seed 0), decoded as a replay does."""
    from evade import sim as evsim
    from evade.formats.drive import open_drive
    from evade.formats.simdrive import write_drive

    src = repo_root / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"
    scen = evsim.load_scenario(src.read_text(encoding="utf-8"), source=str(src),
                               overrides={"sim.duration_s": DURATION_S})
    path = write_drive(evsim.simulate(scen, seed=0), scen, tmp_path_factory.mktemp("faults") / "drive.mcap")
    drive = open_drive(path)
    return Sim(drive.tables, drive.truth, drive.profile, float(drive.tables["imu"]["t"].iloc[0]),
               truth_at_imu(drive.truth, drive.profile))


def replay(sim: Sim, tables: dict, profile=None) -> Replayed:
    from evade import pipeline

    log = RunLog()
    res = pipeline.replay(tables, sim.truth, profile or sim.profile, log, stages=("nav", "vse"))
    return Replayed(res.nav, res.vse, log)


@pytest.fixture(scope="module")
def clean(sim):
    return replay(sim, {k: v.copy() for k, v in sim.tables.items()})


def position_error_m(nav: pd.DataFrame, sim: Sim) -> tuple[np.ndarray, np.ndarray]:
    """(t, horizontal position error at the IMU [m]) of a nav table against the simulator's truth."""
    d_n, d_e = horizontal_error_n_m(nav, sim.truth_imu)
    return nav["t"].to_numpy(float), np.hypot(d_n, d_e)


def extra_errors_after(got: Replayed, clean: Replayed, sim: Sim, t_end: float) -> tuple[float, float]:
    """(worst position error [m], worst |v_y| error [m/s]) the fault adds to the undamaged replay's
    at the same time, after t_end (docs/reliability.md's columns)."""
    truth = sim.truth
    t, e = position_error_m(got.nav, sim)
    tb, eb = position_error_m(clean.nav, sim)
    after = t >= t_end
    pos = float(np.nanmax(e[after] - np.interp(t[after], tb, eb)))
    tv, tvb = got.vse["t"].to_numpy(float), clean.vse["t"].to_numpy(float)
    ev = np.abs(got.vse["v_y"].to_numpy(float) - np.interp(tv, truth["t"], truth["v_y"]))
    evb = np.abs(clean.vse["v_y"].to_numpy(float) - np.interp(tvb, truth["t"], truth["v_y"]))
    ex = ev - np.interp(tv, tvb, evb)
    m = (tv >= t_end) & np.isfinite(ex)
    return pos, float(np.max(ex[m]))


# ------------------------------------------------------------------- log_time jumping back
def test_repair_times_restamps_a_step_drops_a_late_row_and_never_goes_back():
    t = np.arange(0.0, 2.0, 0.01)
    stepped = t.copy()
    stepped[100:] -= 0.5                        # the logger clock steps back 0.5 s at t = 1 s
    rep = repair_times("imu", stepped, "restamp")
    assert [s.kind for s in rep.steps] == ["step"]
    assert rep.steps[0].shift_s == pytest.approx(0.5)
    assert rep.keep.all()
    np.testing.assert_allclose(rep.t, t, atol=1e-12)     # a fixed-rate channel: its true times
    dropped = repair_times("imu", stepped, "drop")
    assert dropped.steps[0].rows_moved == 50             # the half second the clock repeats
    assert np.all(np.diff(dropped.t[dropped.keep]) > 0.0)
    late = t.copy()
    late[50] = 0.2                                       # one row stamped 0.29 s late
    rep = repair_times("imu", late, "restamp")
    assert [(s.kind, s.row) for s in rep.steps] == [("late row", 50)]
    assert rep.keep.sum() == t.size - 1 and np.all(np.diff(rep.t[rep.keep]) > 0.0)
    twice = t.copy()
    twice[60:] -= 0.3
    twice[150:] -= 0.2
    rep = repair_times("vehicle", twice, "restamp")
    assert len(rep.steps) == 2
    np.testing.assert_allclose(rep.t, t, atol=1e-12)


def test_tables_without_a_backward_stamp_are_handed_on_as_they_are(sim):
    log = RunLog()
    out = repair_clock_steps(sim.tables, "restamp", log)
    assert all(out[k] is sim.tables[k] for k in sim.tables)
    assert not log.counters and not log.events


def clock_jump_back(tables: dict, t0: float, back_s: float) -> dict:
    """The IMU and vehicle tables with every stamp from t0 on back by back_s (the logger clock stepped
    back), in their recorded row order (benchmarks/reliability.py's fault)."""
    out = dict(tables)
    for name in ("imu", "vehicle"):
        df = tables[name].copy()
        df.loc[df["t"].to_numpy(float) >= t0, "t"] -= back_s
        out[name] = df
    return out


def test_a_logger_clock_stepping_back_half_a_second_adds_centimetres_at_most(sim, clean):
    """log_time jumping back 0.5 s in the IMU and vehicle tables: before the repair this left 4.2 m of
    position and 5.7 m/s of v_y error for the rest of the drive (docs/reliability.md, 5 seeds);
    re-stamped, the replay is within 5 cm / 0.05 m/s of the undamaged one, and the run log names
    the step per table with its time."""
    t0 = sim.t_start + FAULT_AT_S
    got = replay(sim, clock_jump_back(sim.tables, t0, 0.5))
    pos, vy = extra_errors_after(got, clean, sim, t0)
    print(f"clock back 0.5 s, restamp: extra position {pos:.3f} m, extra v_y {vy:.3f} m/s")
    assert pos < 0.05 and vy < 0.05
    assert got.log.counters["time.clock_steps"] == 2                  # imu and vehicle
    assert got.log.counters["time.rows_restamped"] == int((sim.tables["imu"]["t"] >= t0).sum()
                                                          + (sim.tables["vehicle"]["t"] >= t0).sum())
    warned = [e for e in got.log.events if e.key == "clock_step_back"]
    assert len(warned) == 2 and all(abs(e.t - t0) < 0.02 for e in warned)
    assert "nav.imu_non_monotonic" not in got.log.counters            # no negative dt reached the filter
    assert np.all(np.diff(got.nav["t"].to_numpy(float)) > 0.0)


def test_with_drop_the_repeated_half_second_is_dropped_and_no_time_goes_back(sim):
    t0 = sim.t_start + FAULT_AT_S
    profile = sim.profile.with_set(["time.clock_step_back=drop"])
    got = replay(sim, clock_jump_back(sim.tables, t0, 0.5), profile)
    assert got.log.counters["time.clock_steps"] == 2
    # about 0.5 s of each 100-Hz table (the stamps jitter around the sample grid)
    assert 95 <= got.log.counters["time.rows_dropped_out_of_order"] <= 100
    assert np.all(np.diff(got.nav["t"].to_numpy(float)) > 0.0)
    assert np.isfinite(got.vse["v_y"].to_numpy(float)[got.vse["active"].to_numpy(bool)]).all()


# ------------------------------------------------------------------- the state estimator's v_y
def imu_dropout(tables: dict, t0: float, t1: float) -> dict:
    imu = tables["imu"]
    t = imu["t"].to_numpy(float)
    return {**tables, "imu": imu[(t < t0) | (t >= t1)].reset_index(drop=True)}


@pytest.fixture(scope="module")
def dropout_2s(sim):
    t0 = sim.t_start + FAULT_AT_S
    return imu_dropout(sim.tables, t0, t0 + 2.0), t0 + 2.0


def test_after_a_2_s_imu_dropout_the_estimators_sideslip_stays_bounded(sim, clean, dropout_2s):
    """A 2-s IMU dropout (bridged by the navigation filter; until 2026-12-24 it re-initialised): its
    solution differs from the undamaged one by decimetres, but in the hard braking of the manoeuvre 40 s later the thesis adaptation
    (vse.adaptation = "thesis") holds theta_Fy at 0.6 where the undamaged replay has 0.93, and the estimator turns
    the measured speed sideways: v_y 7.5 m/s off (docs/reliability.md). The sideslip bound
    (vse.diverged_sideslip_max_rad, 0.35 rad) declares such a state diverged and re-initialises it
    with theta back at 1: |v_y| <= tan(0.35) v_x on every row."""
    tables, t_end = dropout_2s
    thesis = sim.profile.with_set(["vse.adaptation=thesis"])     # the rule that runs away here
    got = replay(sim, tables, thesis)
    v = got.vse[got.vse["active"].to_numpy(bool)]
    assert np.all(np.abs(v["v_y"].to_numpy()) <= np.tan(0.35) * v["v_x"].to_numpy() + 1e-9)
    _, vy = extra_errors_after(got, replay(sim, dict(sim.tables), thesis), sim, t_end)
    unbounded = thesis.with_set(["vse.diverged_sideslip_max_rad=1.5"])
    _, vy_unbounded = extra_errors_after(replay(sim, tables, unbounded), replay(sim, dict(sim.tables), unbounded),
                                         sim, t_end)
    # 2026-12-24: 4.07 m/s with the bound, 7.51 without after a re-initialisation; 3.86 / 11.36 bridged (whether the adaptation runs away here hangs
    # on centimetres of the navigation inputs, so only the invariant above is asserted)
    print(f"2-s IMU dropout: extra v_y {vy:.2f} m/s with the sideslip bound, {vy_unbounded:.2f} m/s without")


def test_an_estimator_whose_tyres_are_too_weak_is_declared_diverged_at_the_sideslip_bound(sim, clean):
    """The estimator's road friction set to 0.4 of the simulated one (tyre.mu, adaptation off): in the
    manoeuvre it can explain the measured lateral acceleration only by a sideslip the car does not
    have. Without the bound its v_y / v_x goes beyond tan(0.35); with it every row stays within and
    the diverged steps are counted (the estimator re-initialises from v_CG, v_y = 0)."""
    from evade.vse import run_vse

    weak = sim.profile.with_set(["tyre.mu=0.4", "vse.adaptive=false"])
    ratio = {}
    for name, profile in (("bounded", weak), ("unbounded", weak.with_set(["vse.diverged_sideslip_max_rad=1.5"]))):
        log = RunLog()
        v = run_vse(sim.tables, clean.nav, profile, log)
        ratio[name] = (float(np.nanmax(np.abs(v["v_y"] / v["v_x"]).to_numpy())), log.counters.get("vse.diverged_steps", 0))
    print(f"tyre.mu = 0.4: max |v_y|/v_x {ratio['bounded'][0]:.3f} bounded ({ratio['bounded'][1]} diverged steps), "
          f"{ratio['unbounded'][0]:.3f} without the bound")
    assert ratio["bounded"][0] <= np.tan(0.35) + 1e-9 < ratio["unbounded"][0]
    assert ratio["bounded"][1] >= 1


def test_without_the_thesis_adaptation_a_2_s_imu_dropout_adds_a_tenth_of_a_metre_per_second(sim, dropout_2s):
    """The same fault with vse.adaptive = false (theta held at 1): the v_y the fault adds stays within
    the 0.3 m/s of issue #18, so the divergence above is the adaptation's, not the fault's."""
    tables, t_end = dropout_2s
    fixed = sim.profile.with_set(["vse.adaptive=false"])
    _, vy = extra_errors_after(replay(sim, tables, fixed), replay(sim, dict(sim.tables), fixed), sim, t_end)
    print(f"2-s IMU dropout, vse.adaptive = false: extra v_y {vy:.3f} m/s")
    assert vy < 0.3


def test_after_an_imu_gap_the_navigation_filter_bridges_the_estimator_restarts_instead_of_one_long_prediction(
        sim, dropout_2s):
    """With nav.imu_gap_max_s = 2.5 the navigation filter bridges the 2-s dropout (its covariance
    grown by the unknown input, evade.nav.eskf.gap_noise_psd) and its rows resume at once, 2 s after
    the last: the state estimator re-initialises there (vse.step_max_s, counted as
    vse.step_gap_reinit) and its v_y stays within 1 m/s of the undamaged replay's; one prediction
    (4.36) across the 2 s instead (step_max_s = 5) runs the estimator into the sideslip bound."""
    tables, t_end = dropout_2s
    bridged = sim.profile.with_set(["nav.imu_gap_max_s=2.5"])
    clean_b = replay(sim, dict(sim.tables), bridged)
    got = replay(sim, tables, bridged)
    assert got.log.counters.get("nav.reinit", 0) == 0 and got.log.counters["nav.imu_gaps_bridged"] == 1
    assert got.log.counters["vse.step_gap_reinit"] == 1
    pos, vy = extra_errors_after(got, clean_b, sim, t_end)
    one_step = bridged.with_set(["vse.step_max_s=5"])
    long = replay(sim, tables, one_step)
    _, vy_long = extra_errors_after(long, replay(sim, dict(sim.tables), one_step), sim, t_end)
    print(f"bridged 2-s IMU dropout: extra position {pos:.2f} m, v_y {vy:.2f} m/s; one prediction across it: "
          f"v_y {vy_long:.2f} m/s, {long.log.counters.get('vse.diverged_steps', 0)} diverged steps")
    assert vy < 1.0
    assert long.log.counters.get("vse.diverged_steps", 0) >= 1 and "vse.step_gap_reinit" not in long.log.counters


# ------------------------------------------------------------------- a receiver overstating its accuracy
def overconfident_offset(tables: dict, t0: float, t1: float, metres: float, acc_m: float) -> dict:
    """GNSS positions between t0 and t1 (t_avail) moved north by ``metres`` while the receiver reports
    ``acc_m`` of accuracy (benchmarks/reliability.py's "GNSS 3 m off, reports 1 cm")."""
    g = tables["gnss"].copy()
    m = (g["t_avail"] >= t0) & (g["t_avail"] < t1)
    g.loc[m, "lat"] += metres / EARTH_R_M
    g.loc[m, ["h_acc", "v_acc"]] = acc_m
    return {**tables, "gnss": g}


def nav_extra_m(sim: Sim, tables: dict, profile, t0: float, t1: float) -> tuple[float, float]:
    """(worst extra position error during [t0, t1), after t1) of the navigation filter alone."""
    from evade.nav import run_nav

    base = run_nav(sim.tables, profile, RunLog())
    got = run_nav(tables, profile, RunLog())
    t, e = position_error_m(got, sim)
    tb, eb = position_error_m(base, sim)
    ex = e - np.interp(t, tb, eb)
    return float(np.nanmax(ex[(t >= t0) & (t < t1)])), float(np.nanmax(ex[t >= t1]))


def test_a_receiver_reporting_1_cm_while_3_m_off_is_kept_out_for_readmit_tracking_epochs(sim):
    """10 s of positions 3 m off reported at 1 cm, while tracking. With the default re-admission
    (nav.readmit_tracking_epochs = 2) the second rejected epoch widens P, the 1-cm epochs are taken in
    with full weight and the yaw and the biases they pull stay wrong with a covariance they shrank:
    metres for the rest of the drive (docs/reliability.md). With 60 epochs (12 s at 5 Hz) and the
    forced acceptance as late, the whole stretch is rejected: decimetres during and after it."""
    t0 = sim.t_start + FAULT_AT_S
    tables = overconfident_offset(sim.tables, t0, t0 + 10.0, 3.0, 0.01)
    during, after = nav_extra_m(sim, tables, sim.profile, t0, t0 + 10.0)
    held = sim.profile.with_set(["nav.readmit_tracking_epochs=60", "nav.gate_max_consecutive=60"])
    during_held, after_held = nav_extra_m(sim, tables, held, t0, t0 + 10.0)
    print(f"3 m off at 1 cm for 10 s: default {during:.2f} / {after:.2f} m, 60 epochs {during_held:.2f} / "
          f"{after_held:.2f} m (during / after)")
    # 2026-12-24: default 2.82 / 2.28 m (the limit stated in docs/reliability.md), 60 epochs 0.24 / 0.26 m
    assert during_held < 0.5 and after_held < 0.5


def test_a_lasting_shift_is_still_readmitted_after_readmit_tracking_epochs():
    """The 3.6-m shift of tests/nav/test_gate.py (a receiver's datum moving for good, 5-cm noise):
    with nav.readmit_tracking_epochs = 60 it is followed after 60 rejected epochs instead of two."""
    from tests.nav.conftest import Trajectory, make_drive
    from tests.nav.test_gate import _profile, _reject_run, _shifted
    from evade.nav import run_nav

    tables, _ = make_drive(Trajectory(speed=15.0), duration=40.0, gnss_rate=5.0, seed=2,
                           imu_noise=(0.002, 0.0002), gnss_noise=(0.05, 0.02, 0.005))
    shifted = _shifted(tables, 25.0, (3.0, -2.0, 0.0))
    log = RunLog()
    nav = run_nav(shifted, _profile("inflate").with_set(["nav.readmit_tracking_epochs=60",
                                                          "nav.gate_max_consecutive=60"]), log)
    assert 58 <= _reject_run(nav) <= 61
    assert log.counters.get("nav.gate_inflations", 0) >= 1
    late = nav["t"].to_numpy() > 38.0
    innov = np.abs(nav["innov_pos_n"].to_numpy(float)[late])
    assert np.nanmax(innov) < 0.5           # following the shifted receiver again


def test_a_filter_reinitialised_as_the_manoeuvre_begins_marks_its_m_frame_unconverged(sim, clean):
    """A 2-s IMU dropout ending at the lane change (11-13 s; the flag rises at ~12.9 s) re-initialises
    the navigation filter inside the manoeuvre: its m-frame starts at the first initialised row with a
    heading ~7 deg off (1 sigma ~2.9 deg), and the MPC's lateral deviation inherits it (7 m,
    docs/reliability.md). The replay says so: an m_frame_unconverged fault event at that row, naming
    the sigma; the undamaged replay (0.085 deg) has none. (The re-initialisation of nav.imu_gap_max_s
    = 0.2 s, the default until 2026-12-24; the bridged gaps are the tests below.)"""
    t0 = sim.t_start + 11.0
    got = replay(sim, imu_dropout(sim.tables, t0, t0 + 2.0), sim.profile.with_set(["nav.imu_gap_max_s=0.2"]))
    kinds = [f.kind for f in got.log.faults]
    assert "m_frame_unconverged" not in [f.kind for f in clean.log.faults]
    assert kinds.count("m_frame_unconverged") == 1 and "imu_gap" in kinds
    ev = next(f for f in got.log.faults if f.kind == "m_frame_unconverged")
    t_m = float(got.nav.loc[np.isfinite(got.nav["x_m"].to_numpy()), "t"].iloc[0])
    assert ev.t_start_s == pytest.approx(t_m) and t_m > t0 + 2.0
    sigma_deg = np.rad2deg(got.nav.loc[got.nav["t"] == t_m, "sigma_yaw"].iloc[0])
    assert sigma_deg > 0.5 and f"{sigma_deg:.2f} deg" in ev.message and "already set" in ev.message


def heading_at_the_m_frame_origin(got: Replayed, sim: Sim) -> tuple[float, float]:
    """(heading error, its 1 sigma) [deg] at the first row with m-frame coordinates."""
    t_m = float(got.nav.loc[np.isfinite(got.nav["x_m"].to_numpy()), "t"].iloc[0])
    row = got.nav.loc[got.nav["t"] == t_m].iloc[0]
    truth_yaw = float(np.interp(t_m, sim.truth_imu["t"].to_numpy(float), np.unwrap(sim.truth_imu["yaw"].to_numpy(float))))
    err_deg = float(np.rad2deg(np.angle(np.exp(1j * (row["yaw"] - truth_yaw)))))
    return err_deg, float(np.rad2deg(row["sigma_yaw"]))


def test_a_plainly_bridged_imu_gap_before_the_manoeuvre_keeps_the_heading_and_says_how_uncertain_it_is(sim):
    """The same 2-s dropout bridged by the interpolation alone (nav.imu_bridge = none): the m-frame
    starts at the first row after the gap with the heading carried through it, its sigma grown by
    the unknown gyro input (nav.imu_gap_sigma_gyro_radps, 0.02 rad/s over 2 s: ~2.3 deg) instead of
    the ~2.9 deg of a re-alignment inside the manoeuvre, and the heading error itself within 2 sigma
    (the re-alignment: 7-8 deg, 2.5 sigma); the replay marks the gap (imu_gap) and the m-frame
    (m_frame_unconverged, above 0.5 deg)."""
    t0 = sim.t_start + 11.0
    got = replay(sim, imu_dropout(sim.tables, t0, t0 + 2.0), sim.profile.with_set(["nav.imu_bridge=none"]))
    kinds = [f.kind for f in got.log.faults]
    assert "imu_gap" in kinds and kinds.count("m_frame_unconverged") == 1 and "nav.reinit" not in got.log.counters
    err_deg, sigma_deg = heading_at_the_m_frame_origin(got, sim)
    print(f"plainly bridged 2-s dropout before the lane change: heading at the m-frame origin {err_deg:+.2f} deg "
          f"off, 1 sigma {sigma_deg:.2f} deg")
    assert 0.5 < sigma_deg < 2.9 and abs(err_deg) < 2.0 * sigma_deg


def test_an_imu_gap_the_rear_wheels_bridge_keeps_the_heading_of_the_turn_in(sim):
    """The default bridge (nav.imu_bridge = wheels, evade.nav.bridge): the lane change's turn-in
    inside the 2-s gap is in the nodes' yaw rate, so the heading at the m-frame origin is within
    0.3 deg of the truth (the interpolation alone: 1.4 deg), with a sigma of a few tenths of a
    degree (one event, no m_frame_unconverged)."""
    t0 = sim.t_start + 11.0
    damaged = imu_dropout(sim.tables, t0, t0 + 2.0)
    got = replay(sim, damaged)
    gaps = [f for f in got.log.faults if f.kind == "imu_gap"]
    assert len(gaps) == 1 and "rear wheels' yaw rate" in gaps[0].message
    assert got.log.counters["nav.imu_gaps_bridged"] == 1 and got.log.counters["nav.imu_gaps_bridged_by_wheels"] == 1
    assert "m_frame_unconverged" not in [f.kind for f in got.log.faults]
    err_deg, sigma_deg = heading_at_the_m_frame_origin(got, sim)
    print(f"2-s dropout before the lane change bridged by the wheels: heading at the m-frame origin "
          f"{err_deg:+.2f} deg off, 1 sigma {sigma_deg:.2f} deg")
    assert abs(err_deg) < 0.3 and 0.1 < sigma_deg < 0.5
    # the nodes are the filter's own: nav.parquet has a row per IMU sample and no other
    np.testing.assert_array_equal(got.nav["t"].to_numpy(), damaged["imu"]["t"].to_numpy())
