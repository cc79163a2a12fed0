"""Vehicle-motion aiding (evade.nav.aid): the measurement model and its Jacobian against finite
differences of the model under the filter's error definition, the update, and the pre-checks."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from evade.geo import dcm_from_quat
from evade.nav.aid import (A_NHC, A_WHEEL, VehicleAidSetup, VehicleMeasurement, prepare_measurement,
                           rear_axle_lever_arm_b, rear_axle_velocity_b, vehicle_update,
                           vehicle_velocity_jacobian, vehicle_velocity_prediction)
from evade.nav.eskf import E_SW, correct_state
from evade.profile import defaults
from tests.nav.test_eskf import inject, make_state

R_RA = np.array([-0.2, 0.05, 0.3])
GATES = (1e9, 1e9, 1e9)


def make_state_sw(scale=0.013, **kw):
    return np.append(make_state(**kw), scale)


def inject_sw(x, dx):
    """Estimate with error dx (16 entries): the 15-state injection plus s^ = s + ds."""
    out = np.append(inject(x[:16], dx[:15]), x[16] + dx[15])
    return out


def prediction(x, w_meas, scaled):
    w_s = w_meas - x[13:16]
    return vehicle_velocity_prediction(x, w_s, R_RA, np.zeros(3), 0.0, scaled)


@pytest.mark.parametrize("scaled", [True, False])
def test_vehicle_velocity_jacobian_matches_finite_differences(scaled):
    x = make_state_sw(vel=(12.0, -9.0, 0.4), euler=(0.04, -0.07, 2.5))
    w_meas = np.array([0.05, -0.08, 0.4]) + x[13:16]
    H = vehicle_velocity_jacobian(x, w_meas - x[13:16], R_RA, scaled)
    steps = np.r_[[1.0] * 3, [0.1] * 3, [1e-3] * 3, [0.01] * 3, [1e-3] * 3, [1e-3]] * 1e-2
    Hn = np.zeros_like(H)
    for j in range(16):
        d = np.zeros(16)
        d[j] = steps[j]
        Hn[:, j] = (prediction(inject_sw(x, d), w_meas, scaled) - prediction(inject_sw(x, -d), w_meas, scaled)) / (2 * d[j])
    np.testing.assert_allclose(H, Hn, atol=2e-6, rtol=1e-4)
    assert (H[0, E_SW] != 0.0) == scaled
    assert np.abs(H[:, 0:3]).max() == 0.0            # the body velocity does not see the position


def test_jacobian_without_scale_state_is_the_first_15_columns():
    x = make_state_sw(vel=(12.0, -9.0, 0.4))
    w_s = np.array([0.05, -0.08, 0.4])
    H16 = vehicle_velocity_jacobian(x, w_s, R_RA, True)
    H15 = vehicle_velocity_jacobian(x[:16].copy(), w_s, R_RA, True)
    assert H15.shape == (3, 15)
    np.testing.assert_allclose(H15, H16[:, :15] / np.array([[1 + x[16]], [1.0], [1.0]]), rtol=1e-12)


def test_rear_axle_velocity_of_a_car_driving_straight_along_its_heading():
    x = make_state_sw(vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, math.radians(30.0)))
    x[3:6] = 10.0 * math.cos(math.radians(30.0)), 10.0 * math.sin(math.radians(30.0)), 0.0
    v = rear_axle_velocity_b(x, np.zeros(3), R_RA)
    np.testing.assert_allclose(v, [10.0, 0.0, 0.0], atol=1e-12)
    # yawing right at 0.5 rad/s: the axle 0.2 m behind the IMU moves 0.1 m/s to the left (-y)
    v = rear_axle_velocity_b(x, np.array([0.0, 0.0, 0.5]), R_RA)
    np.testing.assert_allclose(v[1], -0.5 * 0.2, atol=1e-12)


def _meas(y, var, wheel, nhc, zupt):
    return VehicleMeasurement(np.asarray(y, float), np.asarray(var, float), wheel, nhc, zupt, 0.0, 9.81, *GATES)


def test_wheel_update_estimates_the_scale_factor_and_corrects_velocity():
    """A car at 15 m/s whose wheels read 1.5 % fast: with the velocity known (small P) the update
    puts the difference into the scale factor; with the scale known, into the velocity."""
    x = make_state_sw(scale=0.0, vel=(15.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), b_w=(0, 0, 0))
    u = np.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.0])
    P = np.diag(np.r_[[1.0] * 3, [1e-6] * 3, [1e-8] * 3, [1e-4] * 3, [1e-8] * 3, [0.02 ** 2]])
    m = _meas([15.0 * 1.015, 0.0, 0.0], [0.01 ** 2, 0.05 ** 2, 0.05 ** 2], True, True, False)
    res = vehicle_update(x, P, u, R_RA, m)
    assert res.accepted[A_WHEEL] == 1 and res.accepted[A_NHC] == 1 and res.n_used == 3
    xc = correct_state(x, res.dx)
    assert xc[16] == pytest.approx(0.015, rel=0.05)
    assert abs(xc[3] - 15.0) < 1e-3
    P2 = P.copy()
    P2[3, 3] = 1.0
    P2[15, 15] = 1e-10
    xc = correct_state(x, vehicle_update(x, P2, u, R_RA, m).dx)
    assert xc[3] == pytest.approx(15.0 * 1.015, abs=2e-3)
    assert abs(xc[16]) < 1e-4


def test_zupt_pulls_the_velocity_to_zero_and_the_gate_rejects_an_outlier():
    x = make_state_sw(scale=0.0, vel=(0.3, -0.2, 0.05), euler=(0.0, 0.0, 1.0), b_w=(0, 0, 0))
    u = np.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.0])
    P = np.diag(np.r_[[1.0] * 3, [0.5 ** 2] * 3, [1e-4] * 3, [1e-4] * 3, [1e-8] * 3, [0.02 ** 2]])
    res = vehicle_update(x, P, u, R_RA, _meas([0, 0, 0], [1e-4] * 3, False, False, True))
    assert res.accepted[A_NHC] == 1 and res.n_used == 3
    assert np.abs(correct_state(x, res.dx)[3:6]).max() < 0.01
    gated = VehicleMeasurement(np.zeros(3), np.full(3, 1e-4), False, False, True, 0.0, 9.81, 1.0, 1.0, 1.0)
    x_far = x.copy()
    x_far[3:6] = 20.0, 0.0, 0.0
    res = vehicle_update(x_far, P, u, R_RA, gated)
    assert res.accepted[A_NHC] == 0 and res.n_used == 0 and not res.dx.any()


def _setup(**over):
    prof = defaults()
    nav = dict(prof["nav"], wheel_aiding=True, nhc_aiding=True, zupt_aiding=True, **over)
    return VehicleAidSetup.from_profile({"nav": nav, "vehicle": prof["vehicle"], "mounting": prof["mounting"]},
                                        {1: 10.0, 2: 15.0, 3: 20.0})


def test_pre_checks_reject_braking_acceleration_and_disagreeing_wheels():
    s = _setup()
    x = make_state_sw(scale=0.0, vel=(10.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), b_a=(0, 0, 0), b_w=(0, 0, 0))
    u = np.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.0])
    row = {"wheel_speed_fl": 10.0, "wheel_speed_fr": 10.0, "wheel_speed_rl": 10.0, "wheel_speed_rr": 10.0,
           "brake_pressure": 0.0}
    p = prepare_measurement(s, row, x, u, 0.0, 9.81, False)
    assert p.meas.use_wheel and p.meas.use_nhc and not p.meas.zupt and p.reasons == ()
    assert prepare_measurement(s, dict(row, brake_pressure=2e6), x, u, 0.0, 9.81, False).reasons == ("wheel_rejected_brake",)
    braking = np.array([-5.0, 0.0, -9.81, 0.0, 0.0, 0.0])
    assert prepare_measurement(s, row, x, braking, 0.0, 9.81, False).reasons == ("wheel_rejected_accel",)
    locked = dict(row, wheel_speed_rl=9.0)      # 1 m/s > 0.15 + 0.04 x 9.5
    assert prepare_measurement(s, locked, x, u, 0.0, 9.81, False).reasons == ("wheel_rejected_disagreement",)
    # rolling radii 3 % apart (two wheels at +-1.5 %) are no slip either
    assert prepare_measurement(s, dict(row, wheel_speed_rl=10.15, wheel_speed_rr=9.85), x, u, 0.0, 9.81,
                               False).meas.use_wheel
    # a right turn at 0.3 rad/s: the left (outer) wheel is faster by w_z t_r, which is no slip
    turning = np.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.3])
    d = 0.3 * s.track_rear_m
    p = prepare_measurement(s, dict(row, wheel_speed_rl=10.0 + d / 2, wheel_speed_rr=10.0 - d / 2), x, turning,
                            0.0, 9.81, False)
    assert p.meas.use_wheel and p.meas.y[0] == pytest.approx(10.0)
    # inside the manoeuvre both are off by default (nav.nhc_in_maneuver, nav.wheel_in_maneuver)
    p = prepare_measurement(s, row, x, u, 0.0, 9.81, True)
    assert p.meas is None and p.reasons == ("wheel_off_in_maneuver",)
    p = prepare_measurement(_setup(wheel_in_maneuver=True), row, x, u, 0.0, 9.81, True)
    assert p.meas.use_wheel and not p.meas.use_nhc
    # standing: a zero-velocity update
    still = {k: (0.0 if k.startswith("wheel") else v) for k, v in row.items()}
    assert prepare_measurement(s, still, x, u, 0.0, 9.81, False).meas.zupt


def test_rear_axle_lever_arm_from_the_profile():
    prof = defaults()
    r = rear_axle_lever_arm_b(prof)
    r_cg = np.asarray(prof["mounting"]["r_imu_cg_b_m"])
    assert r[0] == pytest.approx(r_cg[0] - prof["vehicle"]["l_r_m"])
    assert r[2] == pytest.approx(r_cg[2] + prof["vehicle"]["h_cg_m"] - prof["vehicle"]["wheel_radius_m"])


def test_sideslip_model_row_measures_the_single_track_rear_axle_drift():
    """nav.nhc_sideslip = "model": in a right turn (a_y > 0, FRD) the rear axle drifts left,
    v_ra,y = -k a_y v, and only the model's relative error is noise; "variance" measures 0."""
    x = make_state_sw(scale=0.0, vel=(15.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), b_a=(0, 0, 0), b_w=(0, 0, 0))
    a_y = 6.0
    u = np.array([0.0, a_y, -9.81, 0.0, 0.0, a_y / 15.0])
    row = {"wheel_speed_fl": 15.0, "wheel_speed_fr": 15.0, "wheel_speed_rl": 15.0, "wheel_speed_rr": 15.0,
           "brake_pressure": 0.0}
    var_ = prepare_measurement(_setup(), row, x, u, 0.0, 9.81, False).meas
    mod_s = _setup(nhc_sideslip="model", nhc_slip_model_error=0.25)
    mod = prepare_measurement(mod_s, row, x, u, 0.0, 9.81, False).meas
    k, v = mod_s.nhc_slip_rad_per_mps2, 15.0
    assert var_.y[1] == 0.0
    assert mod.y[1] == pytest.approx(-k * a_y * v, rel=1e-6)
    assert math.sqrt(var_.var[1]) == pytest.approx(math.hypot(mod_s.sigma_nhc_lat_mps, k * a_y * v), rel=1e-6)
    assert math.sqrt(mod.var[1]) == pytest.approx(math.hypot(mod_s.sigma_nhc_lat_mps, 0.25 * k * a_y * v), rel=1e-6)


def vehicle_rows(vehicle, profile, log):
    """The rows of evade.nav.aid.vehicle_row_table as dicts, [] where it gives none."""
    from evade.nav.aid import vehicle_row_table

    table = vehicle_row_table(vehicle, profile, log)
    return [] if table is None else table.to_dict("records")


def test_aids_switch_themselves_off_on_a_car_without_its_geometry():
    import pandas as pd

    from evade.nav.aid import unset_geometry_keys
    from evade.runlog import RunLog

    prof = defaults()
    veh = pd.DataFrame({"t": np.arange(0.0, 1.0, 0.01), **{f"wheel_speed_{w}": np.full(100, 10.0)
                                                          for w in ("fl", "fr", "rl", "rr")}})
    log = RunLog()
    assert unset_geometry_keys(prof) == []
    assert len(vehicle_rows(veh, prof, log)) == 10               # 10 Hz of the 100-Hz CAN rows
    unset = prof.with_set(["vehicle.l_r_m=nan"])
    assert unset_geometry_keys(unset) == ["vehicle.l_r_m"]
    assert vehicle_rows(veh, unset, log) == []
    assert any(e.key == "aid_geometry_unset" and "vehicle.l_r_m" in e.message for e in log.warnings())


def test_vehicle_rows_thin_the_records_as_the_streaming_feed_does():
    """vehicle_row_table thins on the time column: its rows as dicts are the same as thinning the
    dicts of vehicle_records one by one (the closed loop's streaming feed), out-of-order and
    non-finite times included."""
    import pandas as pd

    from evade.nav.aid import ALL_WHEEL_COLUMNS, RowThinner, vehicle_records
    from evade.runlog import RunLog

    rng = np.random.default_rng(5)
    t = np.round(np.cumsum(rng.uniform(0.002, 0.02, 3000)), 4)
    t[[10, 500]] = np.nan
    t[[100, 101]] = t[[101, 100]]
    t[[200, 201]] = t[199]                      # equal times
    df = pd.DataFrame({"t": t, **{c: rng.uniform(0, 30, t.size) for c in ALL_WHEEL_COLUMNS},
                       "brake_pressure": rng.uniform(0, 5, t.size), "other": 1})
    prof = defaults()
    prof["nav"]["wheel_aiding"] = True
    thin = RowThinner(1.0 / float(prof["nav"]["vehicle_aid_rate_hz"]))
    want = [r for r in vehicle_records(df) if thin.keep(r["t"])]
    got = vehicle_rows(df, prof, RunLog())
    assert 0 < len(got) < len(df) and got == want
    prof["nav"]["vehicle_aid_rate_hz"] = 1e6     # a period below the rows' spacing: all but equal times
    thin = RowThinner(1e-6)
    want = [r for r in vehicle_records(df) if thin.keep(r["t"])]
    got = vehicle_rows(df, prof, RunLog())
    assert len(got) == len(df) - 4 and got == want


def test_the_replays_row_arrays_are_the_rows_values():
    """The replay reads the thinned CAN rows as arrays (vehicle_table_arrays): each row equals
    row_values of the table's row as a dict, NaN for a column the table lacks (here the front wheels and
    the brake), and vehicle_row gives the dict NavigationFilter.on_vehicle reads back."""
    import math

    import pandas as pd

    from evade.nav.aid import row_values, vehicle_row, vehicle_row_table, vehicle_table_arrays
    from evade.runlog import RunLog

    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.005, 0.015, 500))
    df = pd.DataFrame({"t": t, "wheel_speed_rl": rng.uniform(0, 30, t.size),
                       "wheel_speed_rr": rng.uniform(0, 30, t.size)})
    df.loc[7, "wheel_speed_rl"] = np.nan
    prof = defaults()
    prof["nav"]["wheel_aiding"] = True
    rows = vehicle_row_table(df, prof, RunLog()).to_dict("records")
    row_t, row_v = vehicle_table_arrays(vehicle_row_table(df, prof, RunLog()))
    assert row_v.shape == (len(rows), 5)
    assert np.array_equal(row_t, [r["t"] for r in rows])
    assert np.array_equal(row_v, np.array([row_values(r) for r in rows]), equal_nan=True)
    assert np.isnan(row_v[:, [0, 1, 4]]).all()
    for i in (0, 3, len(rows) - 1):
        back = vehicle_row(row_t, row_v, i)
        assert back["t"] == rows[i]["t"]
        assert all(a == b or (math.isnan(a) and math.isnan(b)) for a, b in zip(row_values(back), row_values(rows[i])))
    prof["nav"].update(wheel_aiding=False, nhc_aiding=False, zupt_aiding=False)
    assert vehicle_row_table(df, prof, RunLog()) is None
    t0, v0 = vehicle_table_arrays(None)
    assert t0.shape == (0,) and v0.shape == (0, 5)


@pytest.mark.parametrize("case", ["wheel_and_nhc", "braking", "in_maneuver", "zupt", "gated"])
def test_fused_vehicle_step_equals_prepare_update_and_correct(case):
    """vehicle_aid_step (the filter's one compiled call per CAN row) is prepare_measurement, then
    vehicle_update, then correct_state, written into the state, covariance, ring-buffer slot and
    VehicleUpdateLog entry: the same numbers bit for bit, and the measurement it logs is the one
    prepare_measurement forms."""
    from evade.nav.aid import (AID_COUNTERS, WHEEL_REASONS, VehicleUpdateLog, logged_measurement, row_values,
                               vehicle_aid_step)
    from evade.geo import normal_gravity
    s = _setup()
    x = make_state_sw(scale=0.004, vel=(0.0, 0.0, 0.0) if case == "zupt" else (9.0, 0.05, 0.01),
                      euler=(0.01, -0.02, 0.0), b_a=(0.01, -0.02, 0.0), b_w=(0.0, 0.001, 0.0))
    rng = np.random.default_rng(5)
    a = rng.normal(size=(16, 16)) * 0.05
    P = a @ a.T + np.eye(16) * 1e-3
    u = np.array([0.3, -0.4, -9.7, 0.01, -0.02, 0.05])
    row = {"wheel_speed_fl": 9.1, "wheel_speed_fr": 9.0, "wheel_speed_rl": 9.05, "wheel_speed_rr": 8.95,
           "brake_pressure": 0.0}
    maneuver = case == "in_maneuver"
    if case == "braking":
        row["brake_pressure"] = 3e6
    if case == "zupt":
        row = {k: (0.0 if k.startswith("wheel") else v) for k, v in row.items()}
    if case == "gated":
        s = s._replace(gates=(1e-9, 1e-9, 1e-9))
    g = normal_gravity(x[0], x[2])
    prep = prepare_measurement(s, row, x, u, 0.004, g, maneuver)
    log = VehicleUpdateLog(8)
    buf_x, buf_P = np.zeros((4, 17)), np.zeros((4, 16, 16))
    xs, Ps = x.copy(), P.copy()
    reason, formed, use_wheel, use_nhc, zupt, innov, nis_b, acc, m = vehicle_aid_step(
        s, *row_values(row), xs, Ps, u, 0.004, maneuver, buf_x, buf_P, 2, log.k, log.y, log.var, log.flags,
        log.scalars, log.next_slot(), 11, True, counts := np.zeros(len(AID_COUNTERS), np.int64))
    assert bool(reason) == bool(prep.reasons) and formed == (prep.meas is not None)
    assert [AID_COUNTERS[i] for i in np.flatnonzero(counts) if i < len(WHEEL_REASONS)] == list(prep.reasons)
    if prep.meas is None:
        assert m == 0 and np.array_equal(xs, x) and np.array_equal(Ps, P)
        return
    res = vehicle_update(x, P, u, s.r_ra_b_m, prep.meas)
    assert (use_wheel, use_nhc, zupt) == (prep.meas.use_wheel, prep.meas.use_nhc, prep.meas.zupt)
    assert m == res.n_used and np.array_equal(acc, res.accepted)
    assert np.array_equal(innov, res.innov, equal_nan=True) and np.array_equal(nis_b, res.nis_blocks, equal_nan=True)
    if case == "gated":
        assert m == 0 and np.array_equal(xs, x) and not buf_x.any()
        return
    assert m > 0
    assert np.array_equal(xs, correct_state(x, res.dx)) and np.array_equal(Ps, res.P)
    assert np.array_equal(buf_x[2], xs) and np.array_equal(buf_P[2], Ps)
    logged = logged_measurement(log.y, log.var, log.flags, log.scalars, 0)
    assert log.k[0] == 11
    for got, want in zip(logged, prep.meas):
        assert np.array_equal(np.asarray(got), np.asarray(want))


def test_vehicle_frame_coerces_drops_and_orders_as_the_aids_read_it():
    """Nullable integers, numbers written as text (an unreadable one as NaN), booleans as 0/1,
    rows without a finite time dropped, equal times kept in their order."""
    from evade.nav.aid import vehicle_frame
    raw = pd.DataFrame({"t": [0.3, np.nan, 0.1, 0.1, np.inf, 0.2],
                        "wheel_speed_rl": pd.array([1, None, 3, 4, 5, None], dtype="Int64"),
                        "wheel_speed_rr": ["1.5", "x", "2", "3", "4", "y"],
                        "brake_pressure": [True, False, True, False, True, False],
                        "steer_angle": np.zeros(6)})
    v = vehicle_frame(raw)
    assert list(v.columns) == ["t", "wheel_speed_rl", "wheel_speed_rr", "brake_pressure"]
    assert all(v[c].dtype == np.float64 for c in v.columns)
    np.testing.assert_array_equal(v["t"], [0.1, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(v["wheel_speed_rl"], [3.0, 4.0, np.nan, 1.0])
    np.testing.assert_array_equal(v["wheel_speed_rr"], [2.0, 3.0, np.nan, 1.5])
    np.testing.assert_array_equal(v["brake_pressure"], [1.0, 0.0, 0.0, 1.0])
    raw.loc[0, "t"] = 0.0                               # the frame is a copy
    assert v["t"].iloc[-1] == 0.3
