"""A synthetic truth for the estimator tests: the two-track plant of ch. 4 integrated finely.

Independent of evade.sim (which has its own plant): here the truth is the estimator's own model
with its own (possibly distorted) tyre parameters, so a test isolates the filter from model error.
The plant is driven by the steering angle and a commanded longitudinal slip on each wheel; wheel
speeds follow from the slip definition (2.8) and the travel-direction convention (4.11), and the
accelerations at CG are the model's body forces over m (the algebraic loop through the load
transfer (4.12)-(4.13) is solved by fixed-point iteration).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade import tyre, vse


def wheel_speeds_for_slip(x, delta, lam_cmd, profile):
    v = profile["vehicle"]
    out = np.empty(4)
    pos = [(v["l_f_m"], v["track_front_m"] / 2, delta), (v["l_f_m"], -v["track_front_m"] / 2, delta),
           (-v["l_r_m"], v["track_rear_m"] / 2, 0.0), (-v["l_r_m"], -v["track_rear_m"] / 2, 0.0)]
    for i, (lx, ly, st) in enumerate(pos):
        hx, hy = tyre.wheel_hub_velocity(x[0], x[1], x[2], lx, ly)
        vf = tyre.free_rolling_speed(hx, hy, st)
        a = tyre.slip_angle(hx, hy, st)
        lam = lam_cmd[i]
        vwx = vf / (1 - lam) if lam >= 0 else vf * (1 + lam)
        out[i] = vwx / np.cos(a)
    return out


def simulate_truth(profile, duration_s, steer_fn, slip_fn, v0, dt=0.002, out_dt=0.01):
    """-> DataFrame t, v_x, v_y, yaw_rate, a_x, a_y, steer_angle, wheel_speed_* at out_dt.

    a_x, a_y are the true kinematic accelerations at CG: (4.23)-(4.24) as printed."""
    profile = profile.overlay({"vse": {"accel_without_angular_acceleration": False}}, "truth at CG")
    n_sub = int(round(out_dt / dt))
    x = np.array([v0, 0.0, 0.0, 1.0, 1.0])
    a = np.zeros(2)
    rows = []

    def inputs(t, x, a):
        d = steer_fn(t)
        vw = wheel_speeds_for_slip(x, d, slip_fn(t), profile)
        for _ in range(6):       # a_x, a_y appear in the loads: fixed point
            m = vse.estimator_model(x, [d, *vw, a[0], a[1]], profile)
            a = m["h"][:2]
        return np.array([d, *vw, a[0], a[1]]), a

    def f(t, x, a):
        u, a = inputs(t, x, a)
        return vse.estimator_model(x, u, profile)["f"], a

    n_out = int(round(duration_s / out_dt)) + 1
    for k in range(n_out):
        t = k * out_dt
        u, a = inputs(t, x, a)
        rows.append([t, x[0], x[1], x[2], u[5], u[6], u[0], *u[1:5]])
        for j in range(n_sub):
            ts = t + j * dt
            k1, a = f(ts, x, a)
            k2, a = f(ts + dt / 2, x + dt / 2 * k1, a)
            k3, a = f(ts + dt / 2, x + dt / 2 * k2, a)
            k4, a = f(ts + dt, x + dt * k3, a)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    cols = ["t", "v_x", "v_y", "yaw_rate", "a_x", "a_y", "steer_angle",
            "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr"]
    return pd.DataFrame(rows, columns=cols)


def truth_to_inputs(truth: pd.DataFrame, t_offset: float = 100.0):
    """Noise-free canonical inputs: tables['vehicle'] and the nav CG columns (heading fixed north)."""
    t = truth["t"].to_numpy() + t_offset
    veh = pd.DataFrame({"t": t, "steer_angle": truth["steer_angle"],
                        **{f"wheel_speed_{w}": truth[f"wheel_speed_{w}"] for w in tyre.WHEELS},
                        "brake_pressure": 0.0})
    nav = pd.DataFrame({"t": t, "a_x_cg": truth["a_x"], "a_y_cg": truth["a_y"],
                        "yaw_rate_cg": truth["yaw_rate"],
                        "v_cg": np.hypot(truth["v_x"], truth["v_y"]),
                        "vel_n_cg": truth["v_x"], "vel_e_cg": -truth["v_y"], "yaw": 0.0, "mode": "nominal"})
    return {"vehicle": veh}, nav


@pytest.fixture(scope="session")
def sine_truth():
    """Sinusoidal steering reaching ~0.8-0.9 g at 20 m/s with drive slip pulses on the rear axle."""
    from evade.profile import defaults
    prof = defaults()

    def steer(t):
        return 0.0 if t < 1.0 else 0.06 * np.sin(2 * np.pi * 0.4 * (t - 1.0))

    def slip(t):
        s = 0.03 if (3.0 < t < 4.5 or 7.0 < t < 8.0) else (-0.04 if 5.0 < t < 6.0 else 0.0)
        return [s * 0.3, s * 0.3, s, s]

    return simulate_truth(prof, 10.0, steer, slip, v0=20.0)


@pytest.fixture(scope="session")
def slip_wheel_speeds():
    """wheel_speeds_for_slip(x, delta, lam_cmd[4], profile) -> CAN wheel speeds (4)."""
    return wheel_speeds_for_slip
