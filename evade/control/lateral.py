"""Steering-only prediction model of ch. 5.2 (5.1)-(5.16) with analytic Jacobians.

State (5.12) ``x = [v_x, v_y, psi_dot, delta, dpsi, dy, d_dy]`` (vehicle frame at CG, FLU),
input (5.13) ``u = [delta_ref]``, system disturbance (5.14) ``z = kappa``, adaptation parameter
``theta = theta_Fy`` (5.8). Output (5.16, ERRATA: the row has 7 entries) ``y = dy = x[5]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from evade.control import mpc, slip_limits as slip
from evade.control.qp import make_solver
from evade.control.slip_limits import AxleTyre, magic_formula_normalised, magic_formula_slope
from evade.jit import kernel

# indices into the state vector (5.12)
VX, VY, R, DELTA, DPSI, DY, D = range(7)
N_STATE = 7
N_INPUT = 1
STATE_NAMES = ("v_x", "v_y", "yaw_rate", "delta", "dpsi", "dy", "d_dy")


@dataclass(frozen=True)
class LateralModel:
    """Parameters of the steering-only prediction model (Table B.1 values via the profile)."""

    mass_kg: float
    yaw_inertia_kgm2: float
    l_f_m: float
    l_r_m: float
    steer_time_constant_s: float
    mu: float                 # friction coefficient assumed by the controller
    fz_front_n: float         # nominal axle load (5.9)
    fz_rear_n: float
    tyre_front: AxleTyre
    tyre_rear: AxleTyre

    def peak_force_front(self, theta: float = 1.0) -> float:
        # (5.8) theta_Fy mu F_z,f: the force at the peak of the normalised curve
        return theta * self.mu * self.fz_front_n

    def peak_force_rear(self, theta: float = 1.0) -> float:
        return theta * self.mu * self.fz_rear_n


def nominal_axle_loads(mass_kg: float, l_f_m: float, l_r_m: float, g: float) -> tuple[float, float]:
    # (5.9) / (5.33) F_z,f = m g l_r / (l_f + l_r), F_z,r = m g l_f / (l_f + l_r)
    l = l_f_m + l_r_m
    return mass_kg * g * l_r_m / l, mass_kg * g * l_f_m / l


def lateral_model_from_profile(profile, mu_factor: float | None = None,
                               stiffness_factor: float | None = None) -> LateralModel:
    """The steering-only model with the controller's (possibly distorted, ch. 6.2.2) tyre data."""
    veh, tyre, mpc = profile["vehicle"], profile["tyre"], profile["mpc"]
    lat = mpc["lateral"]
    mu_factor = lat["model_mu_factor"] if mu_factor is None else mu_factor
    stiffness_factor = lat["model_cornering_stiffness_factor"] if stiffness_factor is None else stiffness_factor
    fz_f, fz_r = nominal_axle_loads(veh["mass_kg"], veh["l_f_m"], veh["l_r_m"], veh["gravity_mps2"])
    mu = tyre["mu"] * mu_factor
    c = tyre["shape_factor_lat"]
    # axle cornering stiffness = two tyres; alpha_max is kept constant under distortion (ch. 6.2.2)
    front = AxleTyre.from_stiffness(2.0 * tyre["cornering_stiffness_front_npr"] * stiffness_factor,
                                    mu * fz_f, tyre["alpha_max_rad"], c)
    rear = AxleTyre.from_stiffness(2.0 * tyre["cornering_stiffness_rear_npr"] * stiffness_factor,
                                   mu * fz_r, tyre["alpha_max_rad"], c)
    return LateralModel(veh["mass_kg"], veh["yaw_inertia_kgm2"], veh["l_f_m"], veh["l_r_m"],
                        veh["steer_time_constant_s"], mu, fz_f, fz_r, front, rear)


@kernel
def slip_angles_with_gradients(x: np.ndarray, l_f: float, l_r: float, n: int, i_delta: int
                               ) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(2.12), (2.13) alpha_f, alpha_r and their gradients w.r.t. the state (length n)."""
    v_x, v_y, r, delta = x[VX], x[VY], x[R], x[i_delta]
    qf = v_y + l_f * r
    qr = v_y - l_r * r
    alpha_f = delta - math.atan2(qf, v_x) if v_x > 0 else delta - math.atan(qf / v_x)
    alpha_r = -math.atan2(qr, v_x) if v_x > 0 else -math.atan(qr / v_x)
    den_f = v_x * v_x + qf * qf
    den_r = v_x * v_x + qr * qr
    ga_f = np.zeros(n)
    ga_r = np.zeros(n)
    ga_f[VX] = qf / den_f
    ga_f[VY] = -v_x / den_f
    ga_f[R] = -l_f * v_x / den_f
    ga_f[i_delta] = 1.0
    ga_r[VX] = qr / den_r
    ga_r[VY] = -v_x / den_r
    ga_r[R] = l_r * v_x / den_r
    return alpha_f, alpha_r, ga_f, ga_r


@kernel
def relative_kinematics(x: np.ndarray, kappa: float, i_dpsi: int, i_d: int,
                        f: np.ndarray, a: np.ndarray, e: np.ndarray) -> None:
    """(5.5)-(5.7) rows of f, A, E for dpsi, dy, d_dy (in place; dy is i_dpsi + 1)."""
    v_x, v_y, dpsi = x[VX], x[VY], x[i_dpsi]
    v = math.hypot(v_x, v_y)
    i_dy = i_dpsi + 1
    # (5.5) dpsi_dot = psi_dot - kappa v_CG
    f[i_dpsi] = x[R] - kappa * v
    a[i_dpsi, VX] = -kappa * v_x / v
    a[i_dpsi, VY] = -kappa * v_y / v
    a[i_dpsi, R] = 1.0
    e[i_dpsi] = -v
    # (5.6) dy_dot = v_CG sin(dpsi) + v_y + d_dy
    s, c = math.sin(dpsi), math.cos(dpsi)
    f[i_dy] = v * s + v_y + x[i_d]
    a[i_dy, VX] = v_x / v * s
    a[i_dy, VY] = v_y / v * s + 1.0
    a[i_dy, i_dpsi] = v * c
    a[i_dy, i_d] = 1.0
    # (5.7) d_dy_dot = 0: row stays zero


@kernel
def first_order_lag_rows(x: np.ndarray, u: np.ndarray, i_state: int, i_input: int, time_constant_s: float,
                         f: np.ndarray, a: np.ndarray, b: np.ndarray) -> None:
    """Row i_state of f, A, B for an actuator lag x_dot = (u - x) / T (in place): the steering
    (5.4), (5.23) and the braking (5.24) lags, (2.34)-(2.35)."""
    f[i_state] = (u[i_input] - x[i_state]) / time_constant_s
    a[i_state, i_state] = -1.0 / time_constant_s
    b[i_state, i_input] = 1.0 / time_constant_s


def lateral_rhs(x: np.ndarray, u: np.ndarray, kappa: float, model: LateralModel, theta: float = 1.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(5.10) f(x, u, z, theta) and the Jacobians A = df/dx, B = df/du, E = df/dz."""
    n = N_STATE
    f = np.zeros(n)
    a = np.zeros((n, n))
    b = np.zeros((n, N_INPUT))
    e = np.zeros(n)
    m, jz, lf, lr = model.mass_kg, model.yaw_inertia_kgm2, model.l_f_m, model.l_r_m
    v_x, v_y, r, delta = x[VX], x[VY], x[R], x[DELTA]
    alpha_f, alpha_r, ga_f, ga_r = slip_angles_with_gradients(x, lf, lr, n, DELTA)
    # (5.8) F_y,i = theta mu F_z,i f_y,i(alpha_i)
    kf, kr = model.peak_force_front(theta), model.peak_force_rear(theta)
    fyf = kf * float(magic_formula_normalised(alpha_f, model.tyre_front))
    fyr = kr * float(magic_formula_normalised(alpha_r, model.tyre_rear))
    gfyf = kf * float(magic_formula_slope(alpha_f, model.tyre_front)) * ga_f
    gfyr = kr * float(magic_formula_slope(alpha_r, model.tyre_rear)) * ga_r
    sd, cd = math.sin(delta), math.cos(delta)
    # (5.1) v_x_dot = psi_dot v_y - F_y,f sin(delta) / m
    f[VX] = r * v_y - fyf * sd / m
    a[VX] = -gfyf * sd / m
    a[VX, VY] += r
    a[VX, R] += v_y
    a[VX, DELTA] += -fyf * cd / m
    # (5.2) v_y_dot = -psi_dot v_x + (F_y,f cos(delta) + F_y,r) / m
    f[VY] = -r * v_x + (fyf * cd + fyr) / m
    a[VY] = (gfyf * cd + gfyr) / m
    a[VY, VX] += -r
    a[VY, R] += -v_x
    a[VY, DELTA] += -fyf * sd / m
    # (5.3) psi_ddot = (F_y,f cos(delta) l_f - F_y,r l_r) / J_z
    f[R] = (fyf * cd * lf - fyr * lr) / jz
    a[R] = (gfyf * cd * lf - gfyr * lr) / jz
    a[R, DELTA] += -fyf * sd * lf / jz
    # (5.4) delta_dot = (delta_ref - delta) / T_delta
    first_order_lag_rows(x, u, DELTA, 0, model.steer_time_constant_s, f, a, b)
    relative_kinematics(x, kappa, DPSI, D, f, a, e)
    return f, a, b, e


def lateral_outputs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(5.16) y = C x + Pi with C = [0 0 0 0 0 1 0] (ERRATA: seven entries, dy is the sixth)."""
    c = np.zeros((1, N_STATE))
    c[0, DY] = 1.0
    return c @ x, c, np.zeros(1)


def lateral_slip_angles(x: np.ndarray, model: LateralModel) -> tuple[np.ndarray, np.ndarray]:
    """alpha = [alpha_f, alpha_r] (2.12)-(2.13) and d alpha / dx (2 x 7) for (5.19h)-(5.19k)."""
    af, ar, gf, gr = slip_angles_with_gradients(x, model.l_f_m, model.l_r_m, N_STATE, DELTA)
    return np.array([af, ar]), np.vstack([gf, gr])


def lateral_axle_forces(x: np.ndarray, model: LateralModel, theta: float = 1.0) -> tuple[float, float]:
    """(5.8) F_y,f and F_y,r at the state x [N]."""
    af, ar, _, _ = slip_angles_with_gradients(x, model.l_f_m, model.l_r_m, N_STATE, DELTA)
    return (model.peak_force_front(theta) * float(magic_formula_normalised(af, model.tyre_front)),
            model.peak_force_rear(theta) * float(magic_formula_normalised(ar, model.tyre_rear)))


# --- the steering-only controller (5.17)-(5.19) -------------------------------------------------

@dataclass
class ControlStep:
    """What one controller step produced (inputs, plan, limits), for the control table."""

    u: np.ndarray
    solution: object          # evade.control.mpc.MpcSolution
    alpha: np.ndarray         # current slip angles [front, rear] at the state (2.12)-(2.13)
    alpha_min: np.ndarray     # (5.53)-(5.56) [front, rear]
    alpha_max: np.ndarray
    step_ms: float            # linearise + discretise + condense + solve
    timing_ms: dict


class SteeringController:
    """Steering-only LTV-MPC (ch. 5.2, Table 6.1); adaptive through theta_Fy when ``adaptive``."""

    def __init__(self, profile, backend: str | None = None, adaptive: bool | None = None,
                 model: LateralModel | None = None) -> None:
        cfg = profile["mpc"]["lateral"]
        solver_cfg = profile["mpc"]["solver"]
        self.model = model or lateral_model_from_profile(profile)
        self.adaptive = profile["mpc"]["adaptive"] if adaptive is None else adaptive
        self.sample_time_s = cfg["sample_time_s"]
        self.prediction_horizon = cfg["prediction_horizon"]
        xi = cfg["xi_alpha"]
        if xi <= 0.0:
            # app. E.1: strictly below the bound for delta at its limit (E.2)-(E.3)
            xi = cfg["xi_alpha_margin"] * slip.xi_alpha_bound(self.model.tyre_front, cfg["steer_max_rad"])
        self.xi_alpha = xi
        smax, dmax = cfg["steer_max_rad"], cfg["steer_step_max_rad"]
        self.setup = mpc.MpcSetup(N_STATE, N_INPUT, 1, cfg["prediction_horizon"], cfg["control_horizon"],
                                  cfg["sample_time_s"], (cfg["q_dy"],), (cfg["q_dy_terminal"],),
                                  (cfg["r_steer"],), (cfg["rho_front"], cfg["rho_rear"]),
                                  solver_cfg["slack_quadratic_weight"], (-smax,), (smax,), (-dmax,), (dmax,),
                                  input_delay_steps=(int(round(cfg["steer_dead_time_s"] / cfg["sample_time_s"])),))
        self.backend = backend or solver_cfg["backend"]
        self.mpc = mpc.LtvMpc(self.setup, make_solver(self.backend, solver_cfg))

    def linearise(self, x: np.ndarray, u_prev: np.ndarray, kappa0: float, theta: float):
        """(5.17) linearisation at (x_k, delta_ref,k-1, kappa_k) and the slip angle rows."""
        f0, a, b, e = lateral_rhs(x, u_prev, kappa0, self.model, theta)
        _, c_out, pi_out = lateral_outputs(x)
        alpha, ga = lateral_slip_angles(x, self.model)
        lin = mpc.Linearisation(a, b, e, mpc.affine_term(f0, a, b, e, x, u_prev, kappa0), c_out, pi_out,
                                ga, alpha - ga @ x)
        return lin, alpha

    def limits(self, alpha: np.ndarray, theta: float) -> tuple[np.ndarray, np.ndarray]:
        """(5.52)-(5.56) for both axles at the current operating point (nominal formulation)."""
        lo_f, hi_f = slip.slip_angle_limits(float(alpha[0]), self.model.peak_force_front(1.0),
                                            self.model.tyre_front, self.xi_alpha)
        lo_r, hi_r = slip.slip_angle_limits(float(alpha[1]), self.model.peak_force_rear(1.0),
                                            self.model.tyre_rear, self.xi_alpha)
        return np.array([lo_f, lo_r]), np.array([hi_f, hi_r])

    def step(self, x: np.ndarray, u_prev: float, kappa: np.ndarray, theta_fy: float = 1.0) -> ControlStep:
        t0 = time.perf_counter()
        theta = theta_fy if self.adaptive else 1.0
        u_prev_v = np.array([u_prev], dtype=float)
        lin, alpha = self.linearise(np.asarray(x, float), u_prev_v, float(kappa[0]), theta)
        a_min, a_max = self.limits(alpha, theta)
        t1 = time.perf_counter()
        sol = self.mpc.step(lin, x, u_prev_v, np.asarray(kappa, float), np.zeros((self.prediction_horizon, 1)),
                            a_min, a_max)
        t2 = time.perf_counter()
        timing = dict(sol.timing_ms, linearise_ms=(t1 - t0) * 1e3)
        return ControlStep(sol.u, sol, alpha, a_min, a_max, (t2 - t0) * 1e3, timing)
