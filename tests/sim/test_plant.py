"""Physics of the simulator's plant and actuators against closed forms and invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evade.sim import load_scenario
from evade.sim.plant import (X_OMEGA, X_VX, dcm_b_to_n, earth_radii, lateral_force_pure,
                             longitudinal_force_pure, mechanical_energy, normal_gravity, weight_g_xa,
                             weight_g_yk, OMEGA_IE)
from evade.sim.simulate import Simulation

STRAIGHT = """
[path]
kind = "straight"
lead_in_m = 100.0
length_after_m = 2000.0
[speed]
v_mps = [{v}]
"""


def _sim(v: float = 20.0, **overrides) -> Simulation:
    return Simulation(load_scenario(STRAIGHT.format(v=v), "straight.toml", overrides))


def test_steady_cornering_matches_linear_single_track() -> None:
    # yaw rate / steering = v / (l (1 + K v^2)), K = m/l^2 (l_r/C_f - l_f/C_r) with the tyres'
    # linear cornering stiffness per axle; a stiffer rear axle makes the car clearly understeer
    for c_rear in (50000.0, 75000.0):
        for v, delta in ((10.0, 0.02), (22.0, 0.004)):
            sim = _sim(v, **{"plant.c_alpha_rear_npr": c_rear, "plant.rolling_resistance": 0.0,
                             "plant.cd_area_m2": 0.0})
            blk = sim.advance(2500, (delta, 0.0, True))        # 5 s on the EPS, coasting
            last = blk.iloc[-1]
            p = sim.p
            l = p.l_f_m + p.l_r_m
            K = p.mass_kg / l**2 * (p.l_r_m / (2 * p.c_alpha_front_npr) - p.l_f_m / (2 * c_rear))
            v_now = last.v_x
            expected = v_now / (l * (1.0 + K * v_now**2)) * last.steer_angle
            assert abs(last.a_y) < 1.2                          # linear range
            assert last.yaw_rate == pytest.approx(expected, rel=0.01)


def test_full_stop_from_20_mps_takes_the_distance_physics_allows() -> None:
    v0 = 20.0
    sim = _sim(v0)
    sim.advance(500)                                            # settle on the straight
    x0 = sim.x[X_VX]
    assert x0 == pytest.approx(v0, abs=0.05)
    blk = sim.advance(4000, (0.0, -12.0, True))                 # full braking demand from now on
    speed = np.hypot(blk.v_x, blk.v_y).to_numpy()
    stop = int(np.argmax(speed < 0.05))
    assert stop > 0
    dt = sim.lp.dt
    dist = float(np.sum(speed[:stop]) * dt)
    g = normal_gravity(sim.scen.origin["lat"], 150.0)
    mu_peak = 1.0 * (1.0 - sim.p.mu_load_sensitivity * 0.6)     # lightest-loaded tyre's friction
    dead = sim.lp.booster_dead_init_s
    # lower bound: the brake is dead for 0.2 s, then no tyre can exceed its peak friction
    assert dist > v0 * dead + v0**2 / (2 * mu_peak * g)
    # upper bound: dead time + booster/PI rise (< 0.15 s) + ABS cycling at >= 85 % of mu g
    assert dist < v0 * (dead + 0.15) + v0**2 / (2 * 0.85 * g)
    # and the wheels do not stay locked above the ABS speed threshold
    fast = speed[:stop] > 5.0
    assert np.all(blk.lambda_fl.to_numpy()[:stop][fast][200:] > -0.5)


def test_abs_shortens_the_stop() -> None:
    def distance(abs_on: bool) -> float:
        sim = _sim(20.0, **{"actuators.abs_enabled": abs_on})
        sim.advance(250)
        blk = sim.advance(4000, (0.0, -12.0, True))
        s = np.hypot(blk.v_x, blk.v_y).to_numpy()
        return float(np.sum(s[: int(np.argmax(s < 0.05))]) * sim.lp.dt)
    assert distance(True) < distance(False) - 1.0


def test_coasting_creates_no_energy() -> None:
    # no steering, no pedals: kinetic + rotational energy never increases, also from a disturbed
    # start (side slip, yaw rate, wheels spinning faster than the road, roll in motion)
    for disturbed in (False, True):
        sim = _sim(25.0)
        if disturbed:
            sim.x[5] = 1.0        # v_y
            sim.x[6] = 0.3        # yaw rate
            sim.x[8] = 0.2        # roll rate
            sim.x[X_OMEGA:X_OMEGA + 4] *= 1.05
        g = normal_gravity(sim.scen.origin["lat"], 150.0)
        energies = []
        for _ in range(1500):
            sim.advance(2, (0.0, 0.0, True))
            energies.append(mechanical_energy(sim.x, sim.p, g))
        e = np.array(energies)
        assert np.all(np.diff(e) <= 1e-6 * e[0])
        assert e[-1] < e[0]


def test_steering_step_has_t_0_15_and_overshoot() -> None:
    sim = _sim(15.0)
    sim.advance(500, (0.0, 0.0, True))                          # engaged: activation delay is over
    step = 0.05
    blk = sim.advance(1000, (step, 0.0, True))
    t = blk.t_sim.to_numpy() - blk.t_sim.iloc[0]
    d = blk.steer_angle.to_numpy()
    t63 = t[np.argmax(d >= (1 - math.exp(-1)) * step)]
    assert 0.12 <= t63 <= 0.18                                  # T_delta = 0.15 s (2.34)
    overshoot = d.max() / step - 1.0
    assert 0.03 < overshoot < 0.25                              # the higher-order dynamics of Fig. 2.10
    assert d[-1] == pytest.approx(step, rel=0.01)


def test_steering_activation_delay() -> None:
    sim = _sim(15.0)
    sim.advance(100)
    blk = sim.advance(300, (0.05, 0.0, True))                   # first engagement
    t = blk.t_sim.to_numpy() - blk.t_sim.iloc[0]
    moving = t[np.argmax(np.abs(blk.steer_angle.to_numpy()) > 1e-4)]
    assert moving >= sim.lp.eps_activation_delay_s + sim.lp.eps_delay_steps * sim.lp.dt - 1e-9


def test_brake_dead_time_is_0_2_s_first_then_0_1_s() -> None:
    sim = _sim(20.0)
    sim.advance(250)
    blk = sim.advance(1000, (0.0, -2.0, True))
    t = blk.t_sim.to_numpy() - blk.t_sim.iloc[0]
    p = blk.brake_pressure.to_numpy()
    first = t[np.argmax(p > 0.01e5)]
    assert 0.19 <= first <= 0.23
    # the PI controller establishes the demanded deceleration
    assert blk.a_x.iloc[-1] == pytest.approx(-2.0, abs=0.1)
    p_before = p[-1]
    blk = sim.advance(500, (0.0, -4.0, True))
    t = blk.t_sim.to_numpy() - blk.t_sim.iloc[0]
    p = blk.brake_pressure.to_numpy()
    second = t[np.argmax(p > p_before + 0.05e5)]
    assert 0.09 <= second <= 0.13
    # deceleration response once the pressure is built: the 0.1 s delay + T_ax ~ 0.15 s of (2.35),
    # well damped (the PI design of Fig. 2.11 maximises damping)
    a = blk.a_x.to_numpy()
    t63 = t[np.argmax(a <= a[0] + (-4.0 - a[0]) * (1 - math.exp(-1)))]
    assert 0.15 <= t63 <= 0.3
    assert a.min() > -4.0 * 1.15


def test_ackermann_geometry() -> None:
    from evade.sim.plant import ackermann_angles
    l, tw, delta = 2.71, 1.55, 0.2
    left, right = ackermann_angles(delta, 1.0, l, tw)
    radius = l / math.tan(delta)                               # turn radius of the axle centre
    assert math.tan(left) == pytest.approx(l / (radius - tw / 2))
    assert math.tan(right) == pytest.approx(l / (radius + tw / 2))
    assert ackermann_angles(delta, 0.0, l, tw) == (delta, delta)


def test_specific_force_and_rates_are_consistent_with_the_motion() -> None:
    # a hard lane change: d(vel_n)/dt must equal R_b^n f_b + g - (2 w_ie + w_en) x v, and the
    # attitude must rotate with w_nb = w_ib - R_n^b w_in (finite differences of the outputs)
    from evade.sim import simulate
    scen = load_scenario(open("sample_logs/scenarios/dlc_manual_1g.toml").read(), "dlc_manual_1g.toml",
                         {"sim.duration_s": 17.0, "road.grade_s_m": [0.0, 300.0], "road.grade_percent": [0.0, 6.0]})
    out = simulate(scen, sensors=False, keep_plant=True)
    p = out.plant.iloc[6000:]
    dt = scen.dt_s
    R = np.array([dcm_b_to_n(r, q, y) for r, q, y in zip(p.roll, p.pitch, p.yaw)])
    f_b = p[["f_b_x", "f_b_y", "f_b_z"]].to_numpy()
    v = p[["vel_n", "vel_e", "vel_d"]].to_numpy()
    lat, h = p.lat.to_numpy(), p.height.to_numpy()
    g = np.array([normal_gravity(a, b) for a, b in zip(lat, h)])
    rm, rn = np.array([earth_radii(a) for a in lat]).T
    w_ie = OMEGA_IE * np.stack([np.cos(lat), 0 * lat, -np.sin(lat)], axis=1)
    w_en = np.stack([v[:, 1] / (rn + h), -v[:, 0] / (rm + h), -v[:, 1] * np.tan(lat) / (rn + h)], axis=1)
    a_model = (np.einsum("nij,nj->ni", R, f_b) + np.stack([0 * g, 0 * g, g], axis=1)
               - np.cross(2 * w_ie + w_en, v))
    a_fd = np.gradient(v, dt, axis=0)
    err = np.abs(a_fd - a_model)[2:-2]
    assert err.max() < 0.02 * max(np.abs(a_fd).max(), 1.0)
    assert np.hypot(a_fd[:, 0], a_fd[:, 1]).max() > 5.0        # the test does see the manoeuvre
    # attitude: R(t+dt) ~ R(t) expm([w_nb x] dt)
    w_ib = p[["w_b_x", "w_b_y", "w_b_z"]].to_numpy()
    w_nb = w_ib - np.einsum("nji,nj->ni", R, w_ie + w_en)
    dR = np.einsum("nji,njk->nik", R[:-2], R[2:])              # R_b(t)^T R_b(t+2dt)
    w_fd = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]],
                    axis=1) / (2 * 2 * dt)
    assert np.abs(w_fd - w_nb[1:-1]).max() < 0.01 * np.abs(w_nb).max() + 1e-5
    # and the angular acceleration is the derivative of the body rate
    wdot = p[["wdot_b_x", "wdot_b_y", "wdot_b_z"]].to_numpy()
    wdot_fd = np.gradient(w_nb, dt, axis=0)
    assert np.abs(wdot_fd - wdot)[2:-2].max() < 0.03 * np.abs(wdot_fd).max() + 1e-3


def test_grade_loads_the_accelerometer_and_pitches_the_body() -> None:
    sim = _sim(15.0, **{"road.grade_s_m": [0.0], "road.grade_percent": [5.0], "speed.v_mps": [15.0]})
    sim.advance(500)
    blk = sim.advance(2500)                                    # the driver holds the speed uphill
    last = blk.iloc[-1]
    grade = math.atan(0.05)
    assert abs(last.a_x) < 0.05
    assert last.f_b_x == pytest.approx(normal_gravity(last.lat, last.height) * math.sin(grade), abs=0.05)
    assert last.pitch == pytest.approx(grade, abs=0.01)
    assert last.vel_d == pytest.approx(-15.0 * math.sin(grade), abs=0.1)
    assert last.fz_rl > last.fz_fl * (sim.p.l_f_m / sim.p.l_r_m)   # load moves to the rear axle


def test_tyre_combined_slip_and_load_dependence() -> None:
    fz0 = 5000.0
    # linear range: the slope at zero slip is the nominal stiffness at nominal load
    assert lateral_force_pure(1e-5, fz0, fz0, 1.0, 50000.0, 1.3, -5.0, -0.08, 2.0) / 1e-5 == pytest.approx(50000.0, rel=1e-3)
    assert longitudinal_force_pure(1e-5, fz0, fz0, 1.0, 35000.0, 1.65, -4.0, -0.08, -0.25) / 1e-5 == pytest.approx(35000.0, rel=1e-3)
    # cornering stiffness is degressive in load; friction coefficient falls with load
    k2 = lateral_force_pure(1e-5, 2 * fz0, fz0, 1.0, 50000.0, 1.3, -5.0, -0.08, 2.0) / 1e-5
    assert 50000.0 < k2 < 2 * 50000.0
    peak1 = max(lateral_force_pure(a, fz0, fz0, 1.0, 50000.0, 1.3, -5.0, -0.08, 2.0) for a in np.linspace(0, 0.5, 200))
    peak2 = max(lateral_force_pure(a, 2 * fz0, fz0, 1.0, 50000.0, 1.3, -5.0, -0.08, 2.0) for a in np.linspace(0, 0.5, 200))
    assert peak1 == pytest.approx(fz0, rel=0.01)
    assert peak2 / (2 * fz0) < peak1 / fz0
    # weighting functions: 1 for pure slip, falling with the other slip, symmetric
    assert weight_g_xa(0.0, 0.1, 13.0, 9.7, 1.0, -0.4) == 1.0
    assert weight_g_yk(0.0, 0.0, 10.6, 7.8, 0.0, 1.0, 0.3) == 1.0
    assert weight_g_yk(0.2, 0.05, 10.6, 7.8, 0.0, 1.0, 0.3) < weight_g_yk(0.05, 0.05, 10.6, 7.8, 0.0, 1.0, 0.3) < 1.0
    assert weight_g_xa(0.1, 0.05, 13.0, 9.7, 1.0, -0.4) == pytest.approx(weight_g_xa(-0.1, -0.05, 13.0, 9.7, 1.0, -0.4))


def test_friction_map_under_the_wheels() -> None:
    scen_text = STRAIGHT.format(v=15.0) + """
[friction]
mu = 1.0
patches = [{x_min_m = 60.0, x_max_m = 80.0, y_min_m = -5.0, y_max_m = 0.5, mu = 0.2}]
"""
    sim = Simulation(load_scenario(scen_text, "split.toml"))
    blk = sim.advance(3000)
    on_patch = blk[(blk.t_sim > 60.0 / 15.0 + 0.3) & (blk.t_sim < 80.0 / 15.0 - 0.3)]
    assert (on_patch.mu == 0.2).all()                          # CG and right wheels on the patch
    assert blk.mu.iloc[0] == 1.0


def test_steady_load_transfer_matches_the_quasi_static_form() -> None:
    # in steady cornering the roll DOF and the roll centres together transfer about m a_y h_CG
    # (the quasi-static (2.29)); the roll angle is the spring balance of the sprung mass
    sim = _sim(15.0, **{"plant.rolling_resistance": 0.0, "plant.cd_area_m2": 0.0})
    blk = sim.advance(3000, (0.05, 0.0, True))
    last = blk.iloc[-1]
    p = sim.p
    g = normal_gravity(last.lat, last.height)
    assert last.a_y > 3.0
    moment = ((last.fz_fr - last.fz_fl) * p.track_front_m + (last.fz_rr - last.fz_rl) * p.track_rear_m) / 2
    assert moment / (p.mass_kg * last.a_y * p.h_cg_m) == pytest.approx(1.0, abs=0.12)
    ms = p.sprung_mass_fraction * p.mass_kg
    h_roll = p.h_cg_m - 0.5 * (p.roll_centre_front_m + p.roll_centre_rear_m)
    assert last.roll == pytest.approx(ms * h_roll * last.a_y / (p.roll_stiffness_nmprad - ms * g * h_roll), rel=0.02)
    assert last.roll > 0                                   # left turn: the body leans right (FRD roll > 0)


def test_mu_split_braking_yaws_towards_the_grippy_side() -> None:
    text = STRAIGHT.format(v=20.0) + """
[friction]
mu = 1.0
patches = [{x_min_m = 0.0, x_max_m = 5000.0, y_min_m = -10.0, y_max_m = -0.1, mu = 0.15}]
"""
    sim = Simulation(load_scenario(text, "split.toml", {"actuators.abs_enabled": True}))
    sim.advance(250)
    blk = sim.advance(500, (0.0, -6.0, True))               # right wheels on ice, steering held
    assert blk.mu.iloc[-1] == 1.0
    assert blk.yaw_rate.iloc[-1] > 0.02                    # turns left, towards the high-mu side


def test_relaxation_length_delays_the_lateral_response() -> None:
    # the contact patch needs ~sigma/v to build the side force: a longer relaxation length
    # delays a_y after a steering step (the estimators' tyre model is static)
    def t_half(sigma: float) -> float:
        sim = _sim(20.0, **{"plant.relax_lat_m": sigma})
        sim.advance(500, (0.0, 0.0, True))
        blk = sim.advance(1000, (0.02, 0.0, True))
        a = blk.a_y.to_numpy()
        return float(blk.t_sim.to_numpy()[np.argmax(a >= 0.5 * a[-1])] - blk.t_sim.iloc[0])
    short, long = t_half(0.05), t_half(0.8)
    assert long - short > 0.5 * (0.8 - 0.05) / 20.0
