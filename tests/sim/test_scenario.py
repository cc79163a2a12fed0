"""Scenario files, validation, road geometry, determinism and the closed-loop interface."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from evade.errors import ConfigError
from evade.schema import TRUTH
from evade.sim import PLANT_COLUMNS, load_scenario, simulate
from evade.sim.road import dlc_path_y

SCENARIOS = sorted((Path(__file__).resolve().parents[2] / "sample_logs" / "scenarios").glob("*.toml"))
DLC = dict(dy1=3.5, dy2=3.5, z11=1.7, z12=11.4, z13=6.5, z14=2.0, z21=1.7, z22=11.4, z23=29.3, z24=2.0)


def test_the_thesis_drives_are_all_there() -> None:
    names = {p.stem for p in SCENARIOS}
    assert {"dlc_manual_1g", "accel_dlc", "sine_manual_1g", "dlc_auto_15_5", "dlc_auto_15_5_snow",
            "evasion_brake_20"} <= names


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_scenario_loads_and_simulates(path: Path) -> None:
    scen = load_scenario(path.read_text(), str(path))
    assert scen.description
    # >= 10 s of straight driving before the trigger, and the manoeuvre flag window is present
    out_full = simulate(scen, sensors=False)
    t_trig = out_full.info["trigger_t_sim"]
    assert t_trig >= 10.0
    truth = out_full.truth
    assert truth.maneuver_active.any()
    assert list(truth.columns) == list(TRUTH)
    assert len(truth) == int(round(scen.duration_s * scen.truth_rate_hz)) + 1
    assert np.all(np.diff(truth.t.to_numpy()) > 0)
    # the car stays on the road and in control
    assert np.abs(np.arctan2(truth.v_y, np.maximum(truth.v_x, 1.0))).max() < 0.2
    # short run with all sensors
    short = load_scenario(path.read_text(), str(path), {"sim.duration_s": 3.0})
    out = simulate(short)
    assert {"imu", "vehicle", "gnss_pvt", "reference", "correvit", "commands", "pps"} <= set(out.streams)
    assert out.truth.bias_f_x.notna().all()


def test_same_seed_same_output_other_seed_other_noise() -> None:
    text = SCENARIOS[0].read_text()
    scen = load_scenario(text, "a.toml", {"sim.duration_s": 4.0})
    a, b = simulate(scen, seed=7), simulate(scen, seed=7)
    c = simulate(scen, seed=8)
    pd.testing.assert_frame_equal(a.truth, b.truth)
    for k in a.streams:
        pd.testing.assert_frame_equal(a.streams[k], b.streams[k])
    assert not a.streams["imu"].equals(c.streams["imu"])
    # the plant itself does not depend on the sensor noise
    np.testing.assert_array_equal(a.truth.v_x.to_numpy(), c.truth.v_x.to_numpy())


def test_block_length_does_not_change_the_drive() -> None:
    text = SCENARIOS[0].read_text()
    a = simulate(load_scenario(text, "a.toml", {"sim.duration_s": 3.0, "sim.block_s": 10.0}), seed=1, keep_plant=True)
    b = simulate(load_scenario(text, "a.toml", {"sim.duration_s": 3.0, "sim.block_s": 0.37}), seed=1, keep_plant=True)
    pd.testing.assert_frame_equal(a.plant, b.plant)
    pd.testing.assert_frame_equal(a.truth, b.truth)


BAD_SCENARIOS = [
    ("[plant]\nmas_kg = 1500.0\n", r"my\.toml: unknown key 'plant\.mas_kg' \(did you mean 'mass_kg'\?\)"),
    ("[frictoin]\nmu = 0.3\n", r"my\.toml: unknown section \[frictoin\] \(did you mean 'friction'\?\)"),
    ("[sim]\nduration_s = 'long'\n", r"my\.toml: 'sim\.duration_s' = 'long' must be a number"),
    ("[path]\nkind = 'dcl'\n", r"'path\.kind' = 'dcl' must be one of dlc, table, straight \(did you mean 'dlc'\?\)"),
    ("[sim]\ndt_s = 0.01\n", r"sim\.dt_s"),
    ("[friction]\npatches = [{x_min_m = 0.0, x_max_m = 1.0, y_min_m = 0.0, y_max_m = 1.0, mux = 0.2}]\n",
     r"friction\.patches\[0\]\.mux"),
    ("[sim\n", r"my\.toml: not valid TOML"),
    ("[profile.vehicle]\nmass_kgg = 1.0\n", "mass_kgg"),    # [profile] is validated by evade.profile
]


@pytest.mark.parametrize("text, message", BAD_SCENARIOS)
def test_unknown_keys_and_bad_values_name_the_file_and_key(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_scenario(text, "my.toml")


def test_sensors_section_is_passed_verbatim() -> None:
    # validated by the sensor models, not by the scenario
    scen = load_scenario("[sensors.imu]\nrate_hz = 200.0\n", "my.toml")
    assert scen.sensors == {"imu": {"rate_hz": 200.0}}


def test_plant_defaults_come_from_the_profile() -> None:
    from evade.profile import defaults
    scen = load_scenario("", "empty.toml")
    veh, tyre = defaults()["vehicle"], defaults()["tyre"]
    p = scen.plant_params
    assert p.mass_kg == veh["mass_kg"] and p.l_f_m == veh["l_f_m"] and p.h_cg_m == veh["h_cg_m"]
    assert p.c_alpha_front_npr == tyre["cornering_stiffness_front_npr"]
    assert scen.road.mu_default == tyre["mu"]


def test_dlc_path_is_the_corrected_eq_6_1() -> None:
    x = np.linspace(-50.0, 120.0, 3401)
    y = dlc_path_y(x, **DLC)
    assert abs(y[0]) < 1e-3 and abs(y[-1]) < 1e-3                 # back in the original lane
    assert 3.0 < y.max() < 3.5                                     # about one lane width, not 7 m
    # peak lateral acceleration of the path at 15.5 m/s ~ 7 m/s^2 (ERRATA)
    y1 = np.gradient(y, x)
    kappa = np.gradient(y1, x) / (1 + y1**2) ** 1.5
    assert 6.0 < np.abs(kappa).max() * 15.5**2 < 8.5
    scen = load_scenario("[path]\nlead_in_m = 100.0\n", "p.toml")
    path = scen.road.path
    assert path.y[path.x < 99.0].max() < 0.01                      # straight lead-in
    assert scen.road.maneuver_station_m == 100.0


def test_table_path_is_smooth_and_through_the_points() -> None:
    xs = [0.0, 50.0, 100.0, 150.0, 200.0]
    ys = [0.0, 0.0, 5.0, 5.0, 5.0]
    scen = load_scenario(f"[path]\nkind = 'table'\nx_m = {xs}\ny_m = {ys}\n", "t.toml")
    path = scen.road.path
    for x0, y0 in zip(xs, ys):
        assert np.min(np.hypot(path.x - x0, path.y - y0)) < 0.15
    assert np.all(np.abs(np.diff(path.heading)) < 0.01)            # no kinks at 0.2 m spacing
    # closed circuit: periodic, the driver laps it
    circ = "[path]\nkind = 'table'\nclosed = true\nx_m = [0.0, 100.0, 130.0, 100.0, 0.0, -30.0]\ny_m = [0.0, 0.0, 40.0, 80.0, 80.0, 40.0]\n"
    scen = load_scenario(circ + "[speed]\nv_mps = [12.0]\n[sim]\nduration_s = 60.0\n", "c.toml")
    out = simulate(scen, sensors=False)
    assert scen.road.path.closed
    dist = np.sum(np.hypot(out.truth.vel_n, out.truth.vel_e)) / scen.truth_rate_hz
    assert dist > 1.5 * scen.road.path.length                     # more than one lap
    assert np.abs(out.truth.v_y).max() < 1.0


class RecordingController:
    """A minimal closed-loop controller: engages on the driver's trigger, steers a fixed angle and
    brakes, and records what it is handed."""

    sample_time_s = 0.02

    def __init__(self) -> None:
        self.calls: list[tuple[float, dict[str, pd.DataFrame]]] = []

    def step(self, t_log, sensors):
        self.calls.append((t_log, sensors))
        active = bool(sensors["trigger"]["maneuver_trigger"].iloc[-1])
        return (0.03 if active else 0.0), (-3.0 if active else 0.0), active


def test_closed_loop_controller_is_called_at_its_sample_time_and_drives() -> None:
    scen = load_scenario("[path]\nkind = 'straight'\nlead_in_m = 150.0\n[maneuver]\nduration_s = 1.5\n"
                         "[speed]\nv_mps = [15.0]\n[sim]\nduration_s = 16.0\n", "cl.toml")
    ctl = RecordingController()
    out = simulate(scen, controller=ctl, keep_plant=True)
    t = np.array([c[0] for c in ctl.calls])
    assert len(ctl.calls) == pytest.approx(16.0 / 0.02, abs=2)
    assert np.allclose(np.diff(t)[:-1], 0.02 * (1 + scen.clock.drift_ppm * 1e-6), atol=1e-9)
    batch = ctl.calls[-1][1]
    assert {"imu", "vehicle", "gnss", "pps", "trigger"} <= set(batch)      # canonical tables
    assert {"t_valid", "t_avail"} <= set(batch["gnss"].columns) and {"f_x", "w_z"} <= set(batch["imu"].columns)
    p = out.plant
    on = p[p.maneuver_active]
    assert len(on) > 0 and on.accel_ref.eq(-3.0).all()
    assert p.steer_angle.max() > 0.025                              # the controller steered
    assert p.brake_pressure.max() > 10e5                            # ... and braked
    after = p[p.t_sim > on.t_sim.max() + 2.0]
    assert (~after.maneuver_active).all() and abs(after.steer_angle.iloc[-1]) < 0.01   # driver took over


def test_plant_columns_cover_the_truth_table() -> None:
    assert set(TRUTH) - {"t"} - {c for c in TRUTH if c.startswith("bias_")} <= set(PLANT_COLUMNS)


def test_scenario_template_reads_back_as_the_defaults() -> None:
    from evade.sim.scenario import SCHEMA, scenario_template
    text = scenario_template()
    assert load_scenario(text, "template.toml").data == load_scenario("", "template.toml").data
    # every key of SCHEMA once, each below its documentation line
    section, docs = "", {}
    for prev, line in zip(text.splitlines(), text.splitlines()[1:]):
        if line.startswith("["):
            section = line.strip("[]")
        elif " = " in line and not line.startswith("#"):
            docs[(section, line.split(" = ")[0])] = prev
    assert docs == {(s, k): f"# {doc}" for s, keys in SCHEMA.items() for k, (_, doc) in keys.items()}
