"""Fault events with their time span (evade.faults): each fault written into a real drive's tables
becomes one event of its kind with the span it was written into, in the run log (run.log's
[fault] lines, metrics.json run_log.faults / fault_totals); frozen wheel speeds and steering are
detected (evade.frozen) and treated as missing. The undamaged sample drive has none of the
input faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade import faults, frozen, pipeline
from evade.formats.drive import open_drive
from evade.runlog import RunLog

ROOT = Path(__file__).resolve().parents[2]
DRIVE = ROOT / "sample_logs" / "dlc_manual_1g.mcap"


@pytest.fixture(scope="module")
def drive():
    return open_drive(DRIVE)


def _copy(tables):
    return {k: v.copy() for k, v in tables.items()}


def _span(df, t0, t1, col="t"):
    t = df[col].to_numpy(float)
    return (t >= t0) & (t < t1)


def test_runs():
    assert faults.runs(np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)) == [faults.Run(1, 2), faults.Run(4, 4),
                                                                     faults.Run(7, 7)]
    assert faults.runs(np.zeros(0, bool)) == []


def test_the_undamaged_drive_has_no_input_fault(drive):
    assert faults.scan_inputs(drive.tables) == []
    cfg = frozen.FrozenConfig.from_profile(drive.profile)
    assert frozen.frozen_faults(drive.tables["vehicle"], drive.tables["imu"], cfg) == []


def test_can_nan_and_out_of_range_are_events_with_their_span(drive):
    tables = _copy(drive.tables)
    v = tables["vehicle"]
    t0 = float(v["t"].iloc[0]) + 5.0
    nan_rows = _span(v, t0, t0 + 1.0)
    far_rows = _span(v, t0 + 2.0, t0 + 2.5)
    v.loc[nan_rows, "wheel_speed_fl"] = np.nan
    v.loc[far_rows, "steer_angle"] = 50.0
    found = faults.scan_inputs(tables)
    kinds = {(f.kind, f.channel): f for f in found}
    nan = kinds[(faults.CAN_NAN, "vehicle.wheel_speed_fl")]
    far = kinds[(faults.CAN_OUT_OF_RANGE, "vehicle.steer_angle")]
    tv = v["t"].to_numpy()
    assert (nan.t_start_s, nan.t_end_s, nan.count) == (tv[nan_rows][0], tv[nan_rows][-1], int(nan_rows.sum()))
    assert (far.t_start_s, far.t_end_s, far.count) == (tv[far_rows][0], tv[far_rows][-1], int(far_rows.sum()))
    assert len(found) == 2


def test_the_logger_clock_jumping_back_is_an_event(drive):
    tables = _copy(drive.tables)
    imu = tables["imu"]
    t_jump = float(imu["t"].iloc[len(imu) // 2])
    imu.loc[imu["t"] >= t_jump, "t"] -= 0.5
    (f,) = faults.scan_inputs(tables)
    assert f.kind == faults.LOG_TIME_BACK and f.channel == "imu"
    assert f.t_end_s - f.t_start_s == pytest.approx(0.5, abs=0.02)
    assert "0.5" in f.message


def test_a_lost_time_pulse_is_an_event():
    pps = pd.DataFrame({"t_log": np.r_[np.arange(0.0, 10.0), np.arange(40.0, 50.0)]})
    (f,) = faults.pulse_gaps(pps)
    assert (f.kind, f.t_start_s, f.t_end_s, f.count) == (faults.TIME_PULSE_LOST, 9.0, 40.0, 30)


def _frozen_tables(drive, columns, t0, t1):
    tables = _copy(drive.tables)
    v = tables["vehicle"]
    m = _span(v, t0, t1)
    first = int(np.flatnonzero(m)[0])
    for c in columns:
        v.loc[m, c] = v[c].iloc[first - 1]
    return tables, m


def test_frozen_wheel_speeds_are_detected_and_treated_as_missing(drive):
    wheels = frozen.WHEEL_SIGNALS
    t_start = float(drive.tables["vehicle"]["t"].iloc[0])
    tables, m = _frozen_tables(drive, wheels, t_start + 3.0, t_start + 6.0)
    log = RunLog()
    out = frozen.mask_frozen(tables, drive.profile, log)
    assert {f.channel for f in log.faults} == {f"vehicle.{w}" for w in wheels}
    v, tv = out["vehicle"], tables["vehicle"]["t"].to_numpy()
    held = np.flatnonzero(m)
    for f in log.faults:
        assert f.kind == faults.FROZEN_SIGNAL
        assert f.t_start_s == pytest.approx(tv[held[0] - 1], abs=1e-9)   # from the last good value on
        assert f.t_end_s == pytest.approx(tv[held[-1]], abs=1e-9)
        assert f.seconds == pytest.approx(3.0, abs=0.05)
    for w in wheels:
        x = v[w].to_numpy()
        # kept: the last good value and as many rows as the signal repeats a value by itself
        natural = frozen.natural_repeat_rows(drive.tables["vehicle"][w].to_numpy(float), [], 0.5, 0.0)
        assert 1 <= natural <= 5
        kept = held[:natural - 1]
        assert np.isfinite(x[held[0] - 1]) and np.isfinite(x[kept]).all() and np.isnan(x[held[natural - 1:]]).all()
        assert np.isfinite(x[~m]).all()
    assert tables["vehicle"][wheels[0]].notna().all()        # the caller's table is not changed
    assert len(log.warnings()) == len(wheels)


def test_a_held_value_shorter_than_the_threshold_is_not_frozen(drive):
    t_start = float(drive.tables["vehicle"]["t"].iloc[0])
    tables, _ = _frozen_tables(drive, frozen.WHEEL_SIGNALS, t_start + 3.0, t_start + 4.5)
    log = RunLog()
    assert frozen.mask_frozen(tables, drive.profile, log) is tables and not log.faults
    off = drive.profile.overlay({"faults": {"frozen_min_s": 0.0}}, "test")
    tables, _ = _frozen_tables(drive, frozen.WHEEL_SIGNALS, t_start + 3.0, t_start + 9.0)
    assert frozen.mask_frozen(tables, off, log) is tables and not log.faults


def test_steering_held_is_frozen_only_while_the_car_turns(drive):
    """Held on the straight before the manoeuvre: not a fault; held through the lane change
    (the IMU yaw rate changes): frozen."""
    imu = drive.tables["imu"]
    cmd = drive.tables["commands"]
    t_man = float(cmd["t"][cmd["maneuver_active"].astype(bool)].iloc[0])
    t_start = float(imu["t"].iloc[0])
    straight, _ = _frozen_tables(drive, ("steer_angle",), t_start + 1.0, min(t_start + 4.0, t_man - 0.5))
    log = RunLog()
    frozen.mask_frozen(straight, drive.profile, log)
    assert not log.faults
    turning, _ = _frozen_tables(drive, ("steer_angle",), t_man, t_man + 4.0)
    frozen.mask_frozen(turning, drive.profile, log)
    (f,) = log.faults
    assert f.channel == "vehicle.steer_angle" and "yaw rate changed" in f.message


def test_a_frozen_steering_angle_is_missing_from_when_the_yaw_rate_contradicts_it(drive):
    """Frozen 1.5 s before the lane change and held through it: the rows before the yaw rate moves
    keep their (right) values, each within 0.1 deg of road-wheel angle of the true one, and the
    mask starts before the true angle has moved by that much."""
    cmd = drive.tables["commands"]
    t_man = float(cmd["t"][cmd["maneuver_active"].astype(bool)].iloc[0])
    tables, m = _frozen_tables(drive, ("steer_angle",), t_man - 1.5, t_man + 4.0)
    log = RunLog()
    out = frozen.mask_frozen(tables, drive.profile, log)
    (f,) = log.faults
    true = drive.tables["vehicle"]["steer_angle"].to_numpy(float)
    held_value = tables["vehicle"]["steer_angle"].to_numpy(float)[np.flatnonzero(m)[0]]
    x = out["vehicle"]["steer_angle"].to_numpy(float)
    t = out["vehicle"]["t"].to_numpy(float)
    k = int(np.flatnonzero(np.isnan(x))[0])
    assert np.isnan(x[k:np.flatnonzero(m)[-1] + 1]).all() and f"from t={t[k]:.3f} s" in f.message
    kept = np.flatnonzero(m & np.isfinite(x))
    assert kept.size and np.abs(true[kept] - held_value).max() <= np.radians(0.1)
    moved = np.flatnonzero(m & (np.abs(true - held_value) > np.radians(0.1)))
    assert t[k] <= t[moved[0]]


def test_natural_repeat_counts_a_wheel_speeds_own_runs_while_moving():
    x = np.repeat(10.0 + 0.01 * np.arange(600), [1, 2] * 300)       # runs of 1 and 2 samples
    x[:100] = 0.0                                                     # standing: not counted
    held = frozen.Held(300, 420)
    x[held.first:held.last + 1] = x[held.first]                        # a held span: not counted
    assert frozen.natural_repeat_rows(x, [held], 0.5, 0.0) == 2
    assert frozen.natural_repeat_rows(np.zeros(50), [], 0.5, 0.0) == 1


def test_tolerance_counts_values_within_the_quantum_as_held():
    t = np.arange(0.0, 5.0, 0.01)
    x = 10.0 + 0.01 * (np.arange(t.size) % 2)          # toggles by one quantum
    assert frozen.held_spans(t, x, 0.0, 2.0) == []
    (h,) = frozen.held_spans(t, x, 0.011, 2.0)
    assert (h.first, h.last) == (0, t.size - 1)


def test_faults_in_the_replay_run_log_and_metrics(drive):
    """A replay of the drive with frozen wheel speeds, a GNSS outage and NaN steering: the run
    log has each fault with its span, run.log's text has [fault] lines, to_dict has the list and
    the totals; the estimator skips the frozen span (paused: wheel speed dropout)."""
    t_start = float(drive.tables["imu"]["t"].iloc[0])
    tables, _ = _frozen_tables(drive, frozen.WHEEL_SIGNALS, t_start + 4.0, t_start + 7.0)
    g = tables["gnss"]
    tables["gnss"] = g[~_span(g, t_start + 9.0, t_start + 12.0, "t_avail")].reset_index(drop=True)
    log = RunLog()
    res = pipeline.replay(tables, drive.truth, drive.profile, log, stages=("nav", "vse"))
    kinds = {f.kind for f in log.faults}
    assert {faults.FROZEN_SIGNAL, faults.GNSS_OUTAGE} <= kinds
    (outage,) = [f for f in log.faults if f.kind == faults.GNSS_OUTAGE]
    assert outage.t_start_s < t_start + 9.0 + 0.3 and outage.t_end_s > t_start + 12.0 - 0.3
    d = log.to_dict()
    assert d["fault_totals"][faults.FROZEN_SIGNAL]["events"] == 4
    assert d["fault_totals"][faults.FROZEN_SIGNAL]["seconds"] == pytest.approx(12.0, abs=0.2)
    assert [f["t_start_s"] for f in d["faults"]] == sorted(f["t_start_s"] for f in d["faults"])
    assert "[fault] frozen_signal vehicle.wheel_speed_fl" in log.format()
    vse = res.vse
    inside = (vse["t"] > t_start + 4.2) & (vse["t"] < t_start + 6.8)
    assert (vse.loc[inside, "inactive_reason"] == "wheel speed dropout").all()
    assert any(f.kind == faults.VSE_PAUSED and f.channel == "vse.wheel_speed_dropout" for f in log.faults)


def test_result_scans_give_rejected_gnss_runs_and_mpc_fallbacks():
    t = np.arange(0.0, 3.0, 0.1)
    gated = np.zeros(t.size, bool)
    update = np.zeros(t.size, bool)
    update[::2] = True                      # an epoch every 0.2 s
    gated[[4, 6, 8]] = True                 # three consecutive epochs rejected (one partly: updated too)
    update[[4, 8]] = False
    gated[20] = True
    nav = pd.DataFrame({"t": t, "gated": gated, "gnss_update": update})
    status = np.array(["solved"] * t.size, dtype=object)
    status[10:13] = "failed:infeasible"
    status[13] = "failed:max_iter"
    control = pd.DataFrame({"t": t, "status": status})
    found = faults.scan_results({"nav": nav, "control": control})
    rej = [f for f in found if f.kind == faults.GNSS_REJECTED]
    assert [(f.t_start_s, f.t_end_s, f.count) for f in rej] == [(t[4], t[8], 3), (t[20], t[20], 1)]
    (fb,) = [f for f in found if f.kind == faults.MPC_FALLBACK]
    assert (fb.t_start_s, fb.t_end_s, fb.count) == (t[10], t[13], 4)
    assert "failed:infeasible" in fb.message and "failed:max_iter" in fb.message


def test_a_value_held_beyond_the_physical_range_is_out_of_range_not_frozen(drive):
    tables = _copy(drive.tables)
    v = tables["vehicle"]
    t0 = float(v["t"].iloc[0]) + 3.0
    v.loc[_span(v, t0, t0 + 4.0), "wheel_speed_fl"] = 1e4
    log = RunLog()
    assert frozen.mask_frozen(tables, drive.profile, log) is tables and not log.faults
    assert [f.kind for f in faults.scan_inputs(tables)] == [faults.CAN_OUT_OF_RANGE]
