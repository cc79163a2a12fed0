"""The shipped closed-loop sample drives replayed open loop (nav -> VSE -> MPC, evade replay's
pipeline): the recorded drive is the manoeuvre it claims to be (checked on the OxTS reference),
and the MPC recomputed on the low-cost navigation and the VSE stays close to the commands the
OxTS-fed MPC put on the test-rig bus when the drive was made.

Both drives were made by ``evade simulate ... --controller <name>-truth`` (sample_logs/README.md):
the recorded commands come from the chain fed by the simulated RT3003, the recomputed ones from the
chain fed by the navigation filter and the VSE, and in open loop the car does not answer the
recomputed command (the disturbance estimator absorbs the mismatch). So they are not expected to be
equal; the bounds below are the measured differences with a margin (docs/control.md, "Sample
drives"), tight enough that a broken chain, a wrong controller or a time shift fails them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evade import pipeline
from evade.control.path import curvature, path_from_profile
from evade.formats.drive import open_drive
from evade.reports.metrics import compute


def _replay(repo_root, name):
    path = repo_root / "sample_logs" / f"{name}.mcap"
    assert path.exists(), (f"{path} is a shipped sample drive; regenerate it with the command in "
                           "sample_logs/README.md")
    drive = open_drive(path)
    # the shipped closed-loop drives were recorded before the loop's streaming filter was fed the
    # CAN rows (evade.closed_loop, issue 16): replay them with the GNSS/INS filter they drove with
    # (the vehicle-motion aids, on by default, would feed the MPC a different estimate)
    profile = drive.profile.with_set(["nav.wheel_aiding=false", "nav.nhc_aiding=false", "nav.zupt_aiding=false"])
    res = pipeline.replay(drive.tables, drive.truth, profile, drive.log)
    return drive, res, compute(res)


@pytest.fixture(scope="module")
def dlc(repo_root):
    return _replay(repo_root, "dlc_auto_15_5")


@pytest.fixture(scope="module")
def evasion(repo_root):
    return _replay(repo_root, "evasion_brake_20")


def oxts_at_cg_level(drive, t0, t1):
    """The RT3003's acceleration moved to CG (a_CG = a_P + w_dot x r + w x (w x r)) and rotated
    into the level frame (roll, pitch removed): (t, a_x, a_y) [m/s^2], FRD (a_y positive right)."""
    ref = drive.tables["reference"]
    rw = ref[(ref["t"] >= t0) & (ref["t"] <= t1)]
    m = drive.profile["mounting"]
    r = np.broadcast_to(np.asarray(m["r_imu_cg_b_m"], float) - np.asarray(m["r_imu_oxts_b_m"], float), (len(rw), 3))
    f = rw[["f_x", "f_y", "f_z"]].to_numpy(float)
    w = rw[["w_x", "w_y", "w_z"]].to_numpy(float)
    t = rw["t"].to_numpy(float)
    w_dot = np.gradient(w, t, axis=0)
    k = np.ones(5) / 5.0
    w_dot = np.column_stack([np.convolve(w_dot[:, i], k, mode="same") for i in range(3)])
    a = f + np.cross(w_dot, r) + np.cross(w, np.cross(w, r))
    roll, pitch = rw["roll"].to_numpy(float), rw["pitch"].to_numpy(float)
    y1 = np.cos(roll) * a[:, 1] - np.sin(roll) * a[:, 2]
    z1 = np.sin(roll) * a[:, 1] + np.cos(roll) * a[:, 2]
    x1 = np.cos(pitch) * a[:, 0] + np.sin(pitch) * z1
    return t[3:-3], x1[3:-3], y1[3:-3]          # the ends of the moving average are one-sided


def oxts_speed(res):
    ref = res.references["ref_m"]
    t0, t1, _ = res.window
    sel = (ref["t"] >= t0) & (ref["t"] <= t1) & np.isfinite(ref["vel_n_cg"])
    return ref.loc[sel, "t"].to_numpy(float), np.hypot(ref.loc[sel, "vel_n_cg"], ref.loc[sel, "vel_e_cg"]).to_numpy()


def commands_vs_recorded(control):
    """(RMS, max, correlation) of recomputed - recorded steer_angle_ref [deg], and RMS / max of accel_ref [m/s^2]."""
    rec, new = control["recorded_steer_angle_ref"].to_numpy(float), control["steer_angle_ref"].to_numpy(float)
    assert np.isfinite(rec).all(), "every controller step has a recorded command before it"
    e = np.degrees(new - rec)
    ea = (control["accel_ref"] - control["recorded_accel_ref"]).to_numpy(float)
    return (float(np.sqrt(np.mean(e ** 2))), float(np.abs(e).max()), float(np.corrcoef(new, rec)[0, 1]),
            float(np.sqrt(np.mean(ea ** 2))), float(np.abs(ea).max()))


def test_the_oxts_at_cg_measures_the_true_acceleration(evasion):
    """The reference-side acceleration used below agrees with the simulator's truth (kinematic, CG)."""
    drive, res, _ = evasion
    t0, t1, _ = res.window
    t, ax, ay = oxts_at_cg_level(drive, t0, t1)
    tr = drive.truth
    ah_true = np.interp(t, tr["t"], np.hypot(tr["a_x"], tr["a_y"]))
    err = np.hypot(ax, ay) - ah_true
    assert np.sqrt(np.mean(err ** 2)) < 0.15 and np.abs(err).max() < 0.5


def test_dlc_auto_15_5_is_the_steering_only_double_lane_change_of_ch_6_2(dlc):
    drive, res, m = dlc
    t0, t1, source = res.window
    assert source == "maneuver flag" and 4.0 < t1 - t0 < 6.0
    t, v = oxts_speed(res)
    assert v[0] == pytest.approx(15.5, abs=0.3)
    assert v.min() > 13.0                   # steering only: the car coasts, no braking
    _, ax, ay = oxts_at_cg_level(drive, t0, t1)
    # the path of (6.1) asks v^2 kappa_max = 7.2 m/s^2 at 15.5 m/s; a steering-only car that
    # follows it loses speed and cuts the peaks slightly (docs/control.md, "Peak lateral acceleration")
    kappa_max = np.abs(curvature(path_from_profile(drive.profile), np.linspace(0.0, 70.0, 7001))).max()
    assert 5.5 < np.abs(ay).max() < 1.05 * v[0] ** 2 * kappa_max
    assert ax.min() > -1.5                  # no brake intervention
    c = m["control"]
    assert c["qp_failures"] == 0 and c["steps"] >= 200 and c["slip_violation_max"] < 1e-9
    # Table 6.3, OxTS-based steering-only: max 0.22 m, RMSE 0.10 m (the recorded car vs the path)
    assert c["dy_ref"]["max"] < 0.22 and c["dy_ref"]["rmse"] < 0.10
    # ch. 3.2 / 6.2.1.1: the low-cost solution's dy within 0.2 m of the reference's
    diff = (res.control["dy"] - res.control["dy_ref"]).abs()
    assert diff.max() < 0.2


def test_dlc_auto_15_5_recomputed_steering_tracks_the_recorded_commands(dlc):
    _, res, _ = dlc
    rms, mx, corr, a_rms, a_max = commands_vs_recorded(res.control)
    # measured: RMS 0.92 deg, max 1.95 deg, correlation 0.966 (recorded command RMS 3.1 deg)
    assert rms < 1.1 and mx < 2.5 and corr > 0.95
    assert a_max == 0.0                     # the steering-only MPC never brakes


def test_evasion_brake_20_brakes_from_20_mps_at_the_handling_limit(evasion):
    drive, res, m = evasion
    t0, t1, source = res.window
    assert source == "maneuver flag" and 5.0 < t1 - t0 < 8.0
    t, v = oxts_speed(res)
    assert v[0] == pytest.approx(20.0, abs=0.3)
    assert v[-1] < 2.5                      # braked down to the MPC's cut-off of 2 m/s (ch. 6.3.1)
    _, ax, ay = oxts_at_cg_level(drive, t0, t1)
    a_h = np.hypot(ax, ay)
    assert ax.min() < -7.0                  # the final -8 m/s^2 phase of the velocity reference
    # the handling limit is reached while braking and steering at once (the -5 m/s^2 phase of
    # ch. 6.3.1, first lane change): measured 8.39 m/s^2 there, which is also the window's peak
    # (thesis 8.8-8.9 m/s^2, Table 6.3)
    both = (ax < -3.0) & (np.abs(ay) > 3.0)
    assert both.sum() >= 25 and a_h[both].max() >= 8.0
    assert a_h[both].max() == pytest.approx(a_h.max(), abs=0.2)
    assert a_h.max() < 1.1 * 9.81           # inside mu = 1 with the load-transfer margin
    c = m["control"]
    assert c["qp_failures"] == 0 and c["steps"] >= 130 and c["slip_violation_max"] < 1e-9
    # the recomputed combined MPC tracks v_ref of ch. 6.3.1 on the recorded car (Table 6.3: v RMSE 1.0 m/s)
    assert c["v_cg"]["n"] == c["steps"] and c["v_cg"]["rmse"] < 1.0
    # Table 6.3, OxTS-based steering/braking: max 0.25 m, RMSE 0.12 m (measured 0.218 / 0.099 m)
    assert c["dy_ref"]["max"] < 0.25 and c["dy_ref"]["rmse"] < 0.12
    diff = (res.control["dy"] - res.control["dy_ref"]).abs()
    assert diff.max() < 0.2
    # the stop logic of ch. 6.3.1 held the deceleration at the end
    assert res.control["stop_logic"].to_numpy(bool)[-5:].all()


def test_evasion_brake_20_recomputed_commands_track_the_recorded_ones(evasion):
    _, res, _ = evasion
    # above 8 m/s: measured steering RMS 1.97 deg, max 4.2 deg, correlation 0.89 (the thesis' one
    # linearisation: 1.80 / 3.0 deg, 0.91). Below, the replay's low-cost navigation puts the car
    # 0.2 m off the path where the OxTS-fed car that recorded the drive was on it, and the MPC,
    # whose steering moves dy less per degree as the car slows, asks up to 10 deg at 4 m/s for it
    # (4.8 deg with the one linearisation, which predicts the speed of now over the horizon)
    fast = res.control["v_cg"].to_numpy(float) > 8.0
    assert fast.sum() > 100
    rms, mx, corr, _, _ = commands_vs_recorded(res.control[fast])
    assert rms < 2.3 and mx < 5.0 and corr > 0.85
    # a_x,ref over the whole window: RMS 0.25 m/s^2, max 0.54 m/s^2
    _, _, _, a_rms, a_max = commands_vs_recorded(res.control)
    assert a_rms < 0.4 and a_max < 1.0
    # the controller that recomputed them is the drive's own: steering/braking, every 0.04 s
    dt = np.diff(res.control["t"].to_numpy(float))
    assert np.median(dt) == pytest.approx(0.04, abs=1e-6)
    assert math.isfinite(res.control["accel_ref"].min()) and res.control["accel_ref"].min() < -6.0


def test_evasion_brake_20_stops_at_the_estimators_switch_off_without_a_skipped_step_warning(evasion):
    """The VSE is off below 2 m/s one step before the MPC's own 2 m/s limit: the chain stops there
    (info), no 'planner steps skipped' warning for the normal end of the manoeuvre."""
    drive, _, _ = evasion
    keys = [e.key for e in drive.log.events]
    assert "control_stopped" in keys
    assert "control_skipped" not in keys
