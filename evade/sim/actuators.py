"""Actuator models of the test vehicle (ch. 2.2.2), richer than the first-order lags (2.34), (2.35)
that the estimators and the MPC assume.

Steering (EPS, ch. 2.2.2.1): the demand is sampled by the 50 Hz EPS interface, held for an initial
activation delay when the autonomous intervention is engaged, passed through a transport delay, and
drives a lightly damped second-order element with a rate limit: its response has the identified
T_delta ~ 0.15 s (63 % rise) and the overshoot of Fig. 2.10 that (2.34) neglects.

Brake booster (ch. 2.2.2.2): the PI deceleration controller of Fig. 2.11 (100 Hz) turns a_x,ref into
a master-cylinder pressure demand p_bc,ref; the booster follows it after a dead time of ~0.2 s while
the pressure is still to be built and ~0.1 s once it is built, through a first-order lag. ABS limits
each wheel's brake torque when the wheel locks (the thesis' tests ran with ABS/ESC enabled).

Drive: a first-order engine torque lag; the torque is split between the axles and by open
differentials between the wheels.

The continuous parts are functions of the plant state (compiled, used inside the plant derivative);
the discrete ECU parts (PI controller, ABS, delay lines) run between integration steps.
"""

from __future__ import annotations

import math

import numpy as np

from evade.jit import kernel


@kernel
def steering_second_order(delta: float, delta_rate: float, delta_in: float, omega_n: float,
                          zeta: float, rate_max: float) -> tuple[float, float]:
    """d/dt of (delta, delta_rate) of the EPS: delta'' = w^2 (delta_in - delta) - 2 zeta w delta',
    with |delta'| <= rate_max (the motor's speed limit, with anti-windup)."""
    acc = omega_n * omega_n * (delta_in - delta) - 2.0 * zeta * omega_n * delta_rate
    if (delta_rate >= rate_max and acc > 0.0) or (delta_rate <= -rate_max and acc < 0.0):
        acc = 0.0
    return min(max(delta_rate, -rate_max), rate_max), acc


@kernel
def first_order_lag_rate(y: float, y_in: float, time_constant: float) -> float:
    """dy/dt of T dy/dt + y = y_in (booster pressure, engine torque)."""
    return (y_in - y) / time_constant


@kernel
def smooth_sign(omega: float, omega_eps: float) -> float:
    """tanh(omega/omega_eps): Coulomb friction (brake, rolling resistance) made Lipschitz so that a
    fixed-step integrator can hold a wheel at rest."""
    return math.tanh(omega / omega_eps)


@kernel
def booster_dead_time_s(pressure_pa: float, built_pa: float, dead_init_s: float, dead_built_s: float) -> float:
    """Dead time of the brake pressure interface: long while the pressure must first be built (no
    pre-charge), short once it is (ch. 2.2.2.2: ~0.2 s, then ~0.1 s)."""
    return dead_init_s if pressure_pa < built_pa else dead_built_s


@kernel
def pi_deceleration_controller(a_ref: float, a_meas: float, integ: float, dt: float, gain_ff: float,
                               kp: float, ki: float, p_max: float, integrate: bool) -> tuple[float, float]:
    """Low-level PI deceleration controller (Fig. 2.11): a_x,ref -> p_bc,ref [Pa].

    Feed-forward of the static pressure for the demanded deceleration plus PI on the deceleration
    error; the integrator is clamped, held while ``integrate`` is false (the booster is still in
    its dead time: integrating then only winds up) and reset when no deceleration is demanded.
    Returns (p_ref, integrator)."""
    if a_ref >= 0.0:
        return 0.0, 0.0
    err = a_meas - a_ref                       # > 0: decelerating less than demanded
    if integrate:
        integ = min(max(integ + ki * err * dt, -p_max), p_max)
    p = gain_ff * (-a_ref) + kp * err + integ
    return min(max(p, 0.0), p_max), integ


@kernel
def abs_factor_update(factor: float, slip: float, slip_threshold: float, dump: float, rise: float,
                      v_x: float, v_min: float) -> float:
    """One 100 Hz step of a threshold ABS: the share of master pressure reaching a wheel is cut
    when its braking slip exceeds the threshold and re-applied slowly when the wheel recovers."""
    if v_x < v_min:
        return 1.0
    if slip < -slip_threshold:
        return max(factor - dump, 0.0)
    if slip > -0.5 * slip_threshold:
        return min(factor + rise, 1.0)
    return factor


@kernel
def traction_factor_update(factor: float, slip: float, slip_threshold: float, cut: float, rise: float) -> float:
    """One 100 Hz step of traction control (ESC, which cannot be switched off on the test car):
    the drive torque share is cut while a driven wheel's slip exceeds the threshold."""
    if slip > slip_threshold:
        return max(factor - cut, 0.0)
    if slip < 0.5 * slip_threshold:
        return min(factor + rise, 1.0)
    return factor


@kernel
def delay_push(buf: np.ndarray, head: int, value: float) -> int:
    """Write ``value`` into the ring buffer at the next slot; returns the new head."""
    head = (head + 1) % buf.shape[0]
    buf[head] = value
    return head


@kernel
def delay_read(buf: np.ndarray, head: int, delay_steps: int) -> float:
    """The value pushed ``delay_steps`` pushes ago (0 = the newest)."""
    n = buf.shape[0]
    if delay_steps >= n:
        delay_steps = n - 1
    return buf[(head - delay_steps) % n]


@kernel
def drive_torque_limit(v_x: float, torque_max: float, power_max: float, wheel_radius: float) -> float:
    """Largest total wheel torque: the traction limit of the gearbox/engine (constant torque at low
    speed, constant power above): min(T_max, P_max r / v)."""
    return min(torque_max, power_max * wheel_radius / max(v_x, 1.0))
