"""evade.nav.bridge: an IMU gap shaped by the rear wheels' yaw rate (B.1)-(B.3)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evade.nav.bridge import bridge_imu_gaps, centripetal_specific_force_b, rear_axle_yaw_rate_b, wheel_gain
from evade.nav.ins import U_F, U_W
from evade.profile import defaults

DT = 0.01
TRACK_M = defaults()["vehicle"]["track_rear_m"]
SPEED_MPS = 15.0
W_X, W_Z, F_Y = U_W, U_W + 2, U_F + 1


def rigid_rear_wheels(v_x_mps: np.ndarray, w_z_radps: np.ndarray, track_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal speeds of the rear wheel centres of a rigid body, v + w x r with r = (x, -+t/2, 0)
    in the FRD b-frame (left wheel at y = -t/2), computed by the cross product itself."""
    out = []
    for y in (-0.5 * track_m, 0.5 * track_m):
        r = np.array([-1.5, y, 0.0])
        w = np.stack([np.zeros_like(w_z_radps), np.zeros_like(w_z_radps), w_z_radps], axis=1)
        out.append(v_x_mps + np.cross(w, r)[:, 0])
    return out[0], out[1]


def test_the_rear_axle_yaw_rate_is_the_frd_gyros():
    w_z = np.array([-0.4, -0.05, 0.0, 0.2, 0.6])            # FRD: + is a right turn
    v_rl, v_rr = rigid_rear_wheels(np.full(5, SPEED_MPS), w_z, TRACK_M)
    assert np.all(v_rl[w_z > 0] > v_rr[w_z > 0])              # right turn: the left wheel is outside
    np.testing.assert_allclose(rear_axle_yaw_rate_b(v_rl, v_rr, TRACK_M), w_z, atol=1e-12)
    # a right turn accelerates the car to the right (+y): f_y = v w_z > 0
    assert centripetal_specific_force_b(np.array([SPEED_MPS]), np.array([0.3]))[0] == pytest.approx(4.5)


def true_yaw_rate(t: np.ndarray) -> np.ndarray:
    """A weave before the gap (the gain fit's excitation) and a turn-in pulse inside the gap at 30-32 s."""
    weave = 0.1 * np.sin(2 * np.pi * 0.5 * t) * (t < 25.0)
    pulse = 0.25 * np.exp(-0.5 * ((t - 31.2) / 0.3) ** 2)
    return weave + pulse


ROLL_SLOPE = -0.005     # the body's roll phi = c f_y [rad per m/s^2]: w_x = c d f_y / dt


def drive(wheel_gain_true: float = 1.0, gap=(30.0, 32.0)):
    rng = np.random.default_rng(3)
    t = np.round(np.arange(0.0, 40.0, DT), 6)
    w_z = true_yaw_rate(t)
    u = np.zeros((len(t), 6))
    u[:, U_F + 2] = -9.81
    u[:, W_Z] = w_z + 0.002 + rng.normal(0.0, 0.002, len(t))     # a bias and the gyro's noise
    u[:, F_Y] = SPEED_MPS * w_z + rng.normal(0.0, 0.02, len(t))
    u[:, W_X] = ROLL_SLOPE * np.gradient(SPEED_MPS * w_z, t) + rng.normal(0.0, 0.002, len(t))
    v_rl, v_rr = rigid_rear_wheels(np.full(len(t), SPEED_MPS), wheel_gain_true * w_z, TRACK_M)
    vehicle = pd.DataFrame({"t": t + 0.003, "wheel_speed_rl": v_rl * 1.004 + rng.normal(0.0, 0.01, len(t)),
                            "wheel_speed_rr": v_rr + rng.normal(0.0, 0.01, len(t))})   # unequal radii
    keep = (t <= gap[0]) | (t >= gap[1])
    return t, u, vehicle, keep, w_z


def test_nodes_carry_the_yaw_rate_a_line_misses():
    t, u, vehicle, keep, w_z = drive()
    b = bridge_imu_gaps(t[keep], u[keep], vehicle, defaults(), DT)
    assert len(b.gaps) == 1 and b.gaps[0].nodes == 19 and b.node.sum() == 19
    assert np.all(np.diff(b.t) > 0) and np.array_equal(b.t[~b.node], t[keep]) and np.array_equal(b.u[~b.node], u[keep])
    tn = b.t[b.node]
    truth = np.interp(tn, t, w_z) + 0.002
    line = np.interp(tn, t[keep], u[keep, W_Z])
    err_nodes = b.u[b.node, W_Z] - truth
    assert np.max(np.abs(err_nodes)) < 0.012 and np.max(np.abs(line - truth)) > 0.2
    # the heading the gap's input integrates to: within 2 % of the pulse's, where the line misses most of it
    tt = np.r_[t[keep][t[keep] <= 30.0][-1], tn, t[keep][t[keep] >= 32.0][0]]
    ww = np.r_[u[keep][t[keep] <= 30.0][-1, W_Z], b.u[b.node, W_Z], u[keep][t[keep] >= 32.0][0, W_Z]]
    turned = np.trapezoid(np.interp(t, t, w_z)[(t >= tt[0]) & (t <= tt[-1])], dx=DT)
    assert abs(np.trapezoid(ww, tt) - 0.002 * (tt[-1] - tt[0]) - turned) < 0.02 * turned
    np.testing.assert_allclose(b.u[b.node, F_Y], SPEED_MPS * np.interp(tn, t, w_z), atol=0.25)


def test_the_gain_of_the_wheels_is_fitted_before_the_gap():
    t, u, vehicle, keep, w_z = drive(wheel_gain_true=0.8)
    b = bridge_imu_gaps(t[keep], u[keep], vehicle, defaults(), DT)
    assert b.gaps[0].gain == pytest.approx(0.8, abs=0.02)
    tn = b.t[b.node]
    assert np.max(np.abs(b.u[b.node, W_Z] - np.interp(tn, t, w_z) - 0.002)) < 0.012
    assert wheel_gain(np.zeros(200), np.zeros(200)) == 1.0          # nothing to fit on: 1


@pytest.mark.parametrize("case", ["nan in the gap", "slow", "no wheels", "off", "short"])
def test_a_gap_the_wheels_do_not_cover_keeps_the_plain_interpolation(case):
    gap = (30.0, 30.1) if case == "short" else (30.0, 32.0)
    t, u, vehicle, keep, _ = drive(gap=gap)
    prof = defaults()
    if case == "nan in the gap":
        vehicle.loc[(vehicle["t"] > 31.0) & (vehicle["t"] < 31.1), "wheel_speed_rr"] = np.nan   # frozen, masked
    elif case == "slow":
        vehicle[["wheel_speed_rl", "wheel_speed_rr"]] *= 0.1
    elif case == "no wheels":
        vehicle = vehicle.drop(columns=["wheel_speed_rr"])
    elif case == "off":
        prof = prof.with_set(["nav.imu_bridge=none"])
    b = bridge_imu_gaps(t[keep], u[keep], vehicle, prof, DT)
    assert not b.gaps and not b.node.any() and np.array_equal(b.t, t[keep])


def test_the_nodes_roll_the_body_as_the_lateral_force_does():
    """(B.4): the roll the turn-in of the gap brings (phi = c f_y) is in the nodes' w_x, with c
    fitted on the weave before the gap; the line alone misses it."""
    t, u, vehicle, keep, w_z = drive()
    b = bridge_imu_gaps(t[keep], u[keep], vehicle, defaults(), DT)
    assert b.gaps[0].roll_slope == pytest.approx(ROLL_SLOPE, rel=0.1)
    tk, uk = t[keep], u[keep]
    tt = np.r_[tk[tk <= 30.0][-1], b.t[b.node], tk[tk >= 32.0][0]]
    roll_rate_true = ROLL_SLOPE * np.gradient(SPEED_MPS * w_z, t)
    rolled_true = np.trapezoid(roll_rate_true[30 * 100:32 * 100 + 1], dx=DT)       # phi(32) - phi(30)
    # roll in the first half of the gap, where the turn-in is (phi(31.2) - phi(30): the pulse's peak)
    half = tt <= 31.2
    ww = np.r_[uk[tk <= 30.0][-1, W_X], b.u[b.node, W_X], uk[tk >= 32.0][0, W_X]]
    got = np.trapezoid(ww[half], tt[half])
    want = np.trapezoid(roll_rate_true[(t >= 30.0) & (t <= 31.2)], dx=DT)
    line = np.trapezoid(np.interp(tt[half], [tt[0], tt[-1]], [ww[0], ww[-1]]), tt[half])
    assert abs(want) > 0.01 and abs(got - want) < 0.25 * abs(want) and abs(line - want) > 0.8 * abs(want)
    assert abs(rolled_true) < 0.1 * abs(want)          # over the whole gap the pulse rolls in and out again
