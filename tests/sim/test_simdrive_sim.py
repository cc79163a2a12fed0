"""A drive from the real simulator (plant + sensors) written by write_drive and imported with
formats.drive.open_drive: every canonical table the simulator made comes back, equal to what a
perfect decoder gives (SensorSuite.canonical) within the quantisation of its format, and the
truth attachment lines up with the sensors in time."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from evade.formats.drive import open_drive
from evade.formats.simdrive import write_drive
from evade.sim import load_scenario, simulate
from evade.sim.sensors import SensorSuite

SCEN = Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"
DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def sim_drive(tmp_path_factory):
    scen = load_scenario(SCEN.read_text(), source=str(SCEN))
    out = simulate(scen, seed=7)
    path = tmp_path_factory.mktemp("simdrive") / "dlc.mcap"
    write_drive(out, scen, path)
    expected = SensorSuite(scen.sensors, scen, np.random.default_rng(0)).canonical(out.streams)
    return scen, out, expected, open_drive(path)


TOL = {  # per table and column: the resolution of the format that carries it
    "imu": {"f_x": 1e-9, "f_y": 1e-9, "f_z": 1e-9, "w_x": 1e-9, "w_y": 1e-9, "w_z": 1e-9},
    "vehicle": {"wheel_speed_fl": 1e-9, "wheel_speed_fr": 1e-9, "wheel_speed_rl": 1e-9, "wheel_speed_rr": 1e-9,
                "steer_angle": 1e-9, "brake_pressure": 1e-4},
    "commands": {"steer_angle_ref": 1e-9, "accel_ref": 1e-9},
    "correvit": {"v_long": 1e-9, "v_lat": 1e-9},
    "reference": {"lat": 1e-12, "lon": 1e-12, "height": 1e-3, "vel_n": 1e-4, "vel_e": 1e-4, "vel_d": 1e-4,
                  "roll": 1e-6, "pitch": 1e-6, "f_x": 1e-4, "f_y": 1e-4, "f_z": 1e-4,
                  "w_x": 1e-5, "w_y": 1e-5, "w_z": 1e-5},
    "gnss": {"t_avail": 1e-9, "t_valid": 5e-6, "itow": 1e-9, "lat": 1e-7 * DEG, "lon": 1e-7 * DEG,
             "height": 1e-3, "vel_n": 1e-3, "vel_e": 1e-3, "vel_d": 1e-3, "course": 1e-5 * DEG,
             "h_acc": 1e-3, "s_acc": 1e-3},
    "pps": {"t_log": 1e-9, "tow_pulse": 1e-9},
}


@pytest.mark.parametrize("table", list(TOL))
def test_every_signal_comes_back_within_its_quantisation(sim_drive, table):
    _, _, expected, drive = sim_drive
    got, exp = drive.tables[table], expected[table]
    assert len(got) == len(exp) > 0, table
    key = "t_log" if table == "pps" else ("t_avail" if table == "gnss" else "t")
    np.testing.assert_allclose(got[key], exp[key], atol=1e-9)
    for col, tol in TOL[table].items():
        d = got[col].to_numpy(float) - exp[col].to_numpy(float)
        if col in ("course",):
            d = (d + math.pi) % (2 * math.pi) - math.pi
        assert np.nanmax(np.abs(d)) <= tol, f"{table}.{col}: max error {np.nanmax(np.abs(d))}"
    if table == "commands":
        assert (got["maneuver_active"].to_numpy() == exp["maneuver_active"].to_numpy()).all()
        assert got["maneuver_active"].any()


def test_drive_info_time_sync_and_metadata(sim_drive):
    scen, _, _, drive = sim_drive
    ts = drive.info["time_sync"]
    assert ts["mode"] == "time pulse" and ts["pulses_rejected"] == 0
    assert abs(ts["drift_ppm"] - scen.clock.drift_ppm) < 0.5
    assert 0.17 <= ts["delay_min_s"] and ts["delay_max_s"] <= 0.20
    meta = drive.metadata["evade.drive"]
    assert meta["simulated"] == "true" and meta["seed"] == "7" and meta["scenario"] == "dlc_manual_1g"


def test_truth_lines_up_in_time(sim_drive):
    """The IMU yaw rate minus the truth's gyro bias matches the truth's yaw rate best at lag 0
    (FRD w_z = -FLU yaw rate on a level road), the wheel angle on CAN the truth's."""
    _, _, _, drive = sim_drive
    tr, imu = drive.truth, drive.tables["imu"]
    assert np.abs(tr["yaw_rate"]).max() > 0.4           # the lane change is in the drive
    bias = np.interp(imu["t"], tr["t"], tr["bias_w_z"])
    err = [np.std(imu["w_z"] - bias + np.interp(imu["t"] + lag * 0.01, tr["t"], tr["yaw_rate"]))
           for lag in (-2, -1, 0, 1, 2)]
    assert int(np.argmin(err)) == 2, err
    assert err[2] < 1.2 * 0.2 * DEG                     # Table 2.3 noise (plus quantisation)
    veh = drive.tables["vehicle"]
    d = veh["steer_angle"] - np.interp(veh["t"], tr["t"], tr["steer_angle"])
    assert np.abs(d).max() < 0.002                      # 0.15 deg bevel resolution through the LUT
