"""Steering/braking prediction model of ch. 5.3 (5.20)-(5.43) with analytic Jacobians.

State (5.39) ``x = [v_x, v_y, psi_dot, delta, a_x,br, dpsi, dy, d_dy]``, input (5.40)
``u = [delta_ref, a_x,br,ref]``, disturbance (5.41) ``z = kappa``, outputs (5.38)
``y = [dy, v_CG]``. The lateral axle forces are reduced by the friction ellipse (5.35)-(5.36);
the longitudinal forces follow from a_x,br with the ideal brake force distribution (5.31)-(5.32).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from evade.control import mpc, slip_limits as slip
from evade.control.lateral import (ControlStep, LateralModel, first_order_lag_rows, lateral_model_from_profile,
                                   relative_kinematics, slip_angles_with_gradients)
from evade.control.qp import make_solver
from evade.control.slip_limits import magic_formula_normalised
from evade.jit import kernel
from evade.tyre import pacejka_normalized, pacejka_normalized_slope

VX, VY, R, DELTA, AXBR, DPSI, DY, D = range(8)
N_STATE = 8
N_INPUT = 2
STATE_NAMES = ("v_x", "v_y", "yaw_rate", "delta", "a_x_br", "dpsi", "dy", "d_dy")


@dataclass(frozen=True)
class CombinedModel:
    base: LateralModel         # mass, inertia, geometry, tyres, axle loads
    brake_time_constant_s: float
    xi_fx: float               # (5.36) xi_Fx > 1
    # the coasting loss (not in (5.20)): rolling resistance f_r g and aerodynamic drag
    rolling_resistance: float = 0.0     # f_r [-]
    drag_area_m2: float = 0.0           # c_w A [m^2]
    air_density_kgpm3: float = 1.2
    gravity_mps2: float = 9.81          # the g of the axle loads (5.33), profile [vehicle]

    @property
    def brake_distribution(self) -> float:
        # (5.32) ideal brake force distribution i_br = F_z,f / (F_z,f + F_z,r) = l_r / (l_f + l_r)
        return self.base.l_r_m / (self.base.l_f_m + self.base.l_r_m)


def combined_model_from_profile(profile) -> CombinedModel:
    base = lateral_model_from_profile(profile, mu_factor=1.0, stiffness_factor=1.0)
    cfg = profile["mpc"]["combined"]
    return CombinedModel(base, profile["vehicle"]["brake_time_constant_s"], cfg["xi_fx"],
                         cfg["coast_rolling_resistance"], cfg["coast_drag_area_m2"], cfg["coast_air_density_kgpm3"],
                         profile["vehicle"]["gravity_mps2"])


def coasting_deceleration(v_x_mps: float, model: CombinedModel) -> tuple[float, float]:
    """Deceleration of the unbraked car by rolling resistance and aerodynamic drag,
    f_r g + rho c_w A v_x |v_x| / (2 m), and its derivative w.r.t. v_x (evade's addition to
    (5.20): the thesis' model coasts without loss, so with a_x,br,ref <= 0 (5.47g) it plans a
    speed the car cannot hold)."""
    return coasting_loss(v_x_mps, *coasting_coefficients(model))


def coasting_coefficients(model: CombinedModel) -> tuple[float, float]:
    """(f_r g, rho c_w A / (2 m)) of the coasting loss."""
    return (model.rolling_resistance * model.gravity_mps2,
            0.5 * model.air_density_kgpm3 * model.drag_area_m2 / model.base.mass_kg)


@kernel
def coasting_loss(v_x_mps, rolling_g, drag_per_mass):
    # f_r g + (rho c_w A / 2m) v_x |v_x| and its derivative w.r.t. v_x
    return rolling_g + drag_per_mass * v_x_mps * abs(v_x_mps), 2.0 * drag_per_mass * abs(v_x_mps)


@kernel
def longitudinal_axle_forces(a_x_br, delta, mass_kg, i_br):
    """(5.31) F_x,f and F_x,r from a_x,br, with their partials (d/d delta, d/d a_x,br)."""
    kf = (1.0 - i_br) / i_br
    kr = i_br / (1.0 - i_br)
    den_f = math.cos(delta) + kf
    den_r = 1.0 + kr * math.cos(delta)
    fxf = mass_kg * a_x_br / den_f
    fxr = mass_kg * a_x_br / den_r
    dfxf_dd = mass_kg * a_x_br * math.sin(delta) / (den_f * den_f)
    dfxr_dd = mass_kg * a_x_br * kr * math.sin(delta) / (den_r * den_r)
    return fxf, fxr, dfxf_dd, mass_kg / den_f, dfxr_dd, mass_kg / den_r


@kernel
def ellipse_reduction(f_x, mu_fz, xi_fx):
    """(5.35)-(5.36) sqrt(1 - (F_x / F_x,max)^2) and its derivative w.r.t. F_x."""
    if abs(f_x) < mu_fz:
        ratio = f_x / mu_fz
        red = math.sqrt(1.0 - ratio * ratio)
        return red, -ratio / (mu_fz * red)
    # (5.36) F_x,max = xi_Fx |F_x|: the ratio is the constant 1/xi_Fx
    return math.sqrt(1.0 - 1.0 / (xi_fx * xi_fx)), 0.0


# model_parameters' layout for combined_rhs_kernel
(P_M, P_JZ, P_LF, P_LR, P_T_STEER, P_T_BRAKE, P_I_BR, P_XI_FX, P_PEAK_F, P_PEAK_R, P_BF, P_CF, P_EF,
 P_BR, P_CR, P_ER, P_ROLL_G, P_DRAG) = range(18)


def model_parameters(model: CombinedModel, theta: float = 1.0) -> np.ndarray:
    """The model's numbers in the order combined_rhs_kernel reads them (P_*)."""
    p = model.base
    tf, tr = p.tyre_front, p.tyre_rear
    return np.array([p.mass_kg, p.yaw_inertia_kgm2, p.l_f_m, p.l_r_m, p.steer_time_constant_s,
                     model.brake_time_constant_s, model.brake_distribution, model.xi_fx,
                     p.peak_force_front(theta), p.peak_force_rear(theta), tf.b, tf.c, tf.e, tr.b, tr.c, tr.e,
                     *coasting_coefficients(model)])


def combined_rhs(x: np.ndarray, u: np.ndarray, kappa: float, model: CombinedModel, theta: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(5.37) f(x, u, z) and the Jacobians A = df/dx, B = df/du, E = df/dz."""
    return combined_rhs_kernel(np.asarray(x, float), np.asarray(u, float), float(kappa),
                               model_parameters(model, theta))


@kernel
def combined_rhs_kernel(x, u, kappa, prm):
    """combined_rhs on the model's numbers (model_parameters)."""
    n = N_STATE
    f = np.zeros(n)
    a = np.zeros((n, n))
    b = np.zeros((n, N_INPUT))
    e = np.zeros(n)
    m, jz, lf, lr = prm[P_M], prm[P_JZ], prm[P_LF], prm[P_LR]
    v_x, v_y, r, delta, axbr = x[VX], x[VY], x[R], x[DELTA], x[AXBR]
    sd, cd = math.sin(delta), math.cos(delta)
    alpha_f, alpha_r, ga_f, ga_r = slip_angles_with_gradients(x, lf, lr, n, DELTA)
    # (5.31)
    fxf, fxr, dfxf_dd, dfxf_da, dfxr_dd, dfxr_da = longitudinal_axle_forces(axbr, delta, m, prm[P_I_BR])
    gfxf = np.zeros(n)
    gfxf[DELTA], gfxf[AXBR] = dfxf_dd, dfxf_da
    gfxr = np.zeros(n)
    gfxr[DELTA], gfxr[AXBR] = dfxr_dd, dfxr_da
    # (5.34) pure cornering forces: theta mu F_z,i times the normalised curve (2.21)
    muf, mur = prm[P_PEAK_F], prm[P_PEAK_R]
    fyf0 = muf * pacejka_normalized(alpha_f, prm[P_BF], prm[P_CF], prm[P_EF])
    fyr0 = mur * pacejka_normalized(alpha_r, prm[P_BR], prm[P_CR], prm[P_ER])
    gfyf0 = muf * pacejka_normalized_slope(alpha_f, prm[P_BF], prm[P_CF], prm[P_EF]) * ga_f
    gfyr0 = mur * pacejka_normalized_slope(alpha_r, prm[P_BR], prm[P_CR], prm[P_ER]) * ga_r
    # (5.35)-(5.36) friction ellipse
    redf, dredf = ellipse_reduction(fxf, muf, prm[P_XI_FX])
    redr, dredr = ellipse_reduction(fxr, mur, prm[P_XI_FX])
    fyf = fyf0 * redf
    fyr = fyr0 * redr
    gfyf = gfyf0 * redf + fyf0 * dredf * gfxf
    gfyr = gfyr0 * redr + fyr0 * dredr * gfxr
    # (5.20) v_x_dot = psi_dot v_y - F_y,f sin(delta)/m + a_x,br, minus the coasting loss
    a_coast, da_coast = coasting_loss(v_x, prm[P_ROLL_G], prm[P_DRAG])
    f[VX] = r * v_y - fyf * sd / m + axbr - a_coast
    a[VX] = -gfyf * sd / m
    a[VX, VX] += -da_coast
    a[VX, VY] += r
    a[VX, R] += v_y
    a[VX, DELTA] += -fyf * cd / m
    a[VX, AXBR] += 1.0
    # (5.21) v_y_dot = -psi_dot v_x + (F_y,f cos(delta) + F_y,r + F_x,f sin(delta))/m
    f[VY] = -r * v_x + (fyf * cd + fyr + fxf * sd) / m
    a[VY] = (gfyf * cd + gfyr + gfxf * sd) / m
    a[VY, VX] += -r
    a[VY, R] += -v_x
    a[VY, DELTA] += (-fyf * sd + fxf * cd) / m
    # (5.22) psi_ddot = (F_y,f cos(delta) l_f + F_x,f sin(delta) l_f - F_y,r l_r)/J_z
    f[R] = (fyf * cd * lf + fxf * sd * lf - fyr * lr) / jz
    a[R] = (gfyf * cd * lf + gfxf * sd * lf - gfyr * lr) / jz
    a[R, DELTA] += (-fyf * sd * lf + fxf * cd * lf) / jz
    # (5.23) steering lag, (5.24) braking lag
    first_order_lag_rows(x, u, DELTA, 0, prm[P_T_STEER], f, a, b)
    first_order_lag_rows(x, u, AXBR, 1, prm[P_T_BRAKE], f, a, b)
    # (5.25)-(5.27)
    relative_kinematics(x, kappa, DPSI, D, f, a, e)
    return f, a, b, e


def combined_outputs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(5.38) y = [dy, v_CG] linearised as (5.43) y = C x + Pi."""
    v = math.hypot(x[VX], x[VY])
    c = np.zeros((2, N_STATE))
    c[0, DY] = 1.0
    c[1, VX] = x[VX] / v
    c[1, VY] = x[VY] / v
    y = np.array([x[DY], v])
    return y, c, y - c @ x


def combined_slip_angles(x: np.ndarray, model: CombinedModel) -> tuple[np.ndarray, np.ndarray]:
    af, ar, gf, gr = slip_angles_with_gradients(x, model.base.l_f_m, model.base.l_r_m, N_STATE, DELTA)
    return np.array([af, ar]), np.vstack([gf, gr])


def combined_axle_forces(x: np.ndarray, model: CombinedModel, theta: float = 1.0
                         ) -> tuple[float, float, float, float]:
    """(5.31), (5.35): F_y,f, F_y,r and the ellipse-reduced peak forces of both axles [N]."""
    p = model.base
    af, ar, _, _ = slip_angles_with_gradients(x, p.l_f_m, p.l_r_m, N_STATE, DELTA)
    fxf, fxr, *_ = longitudinal_axle_forces(x[AXBR], x[DELTA], p.mass_kg, model.brake_distribution)
    muf, mur = p.peak_force_front(theta), p.peak_force_rear(theta)
    redf = ellipse_reduction(fxf, muf, model.xi_fx)[0]
    redr = ellipse_reduction(fxr, mur, model.xi_fx)[0]
    return (muf * redf * float(magic_formula_normalised(af, p.tyre_front)),
            mur * redr * float(magic_formula_normalised(ar, p.tyre_rear)), muf * redf, mur * redr)


def braking_deceleration(a_x_cg: float, fy_front_n: float, delta: float, mass_kg: float,
                         a_coast_mps2: float = 0.0) -> float:
    # (5.45) a_x,br = a_x + F_y,f sin(delta) / m (+ the coasting loss, when the model has it)
    return a_x_cg + fy_front_n * math.sin(delta) / mass_kg + a_coast_mps2


def acceleration_reference(a_x_br_ref: float, fy_front_n: float, delta: float, mass_kg: float,
                           a_coast_mps2: float = 0.0) -> float:
    # (5.51) a_x,ref = a_x,br,ref - F_y,f sin(delta) / m (- the coasting loss, when the model has it)
    return a_x_br_ref - fy_front_n * math.sin(delta) / mass_kg - a_coast_mps2


def brake_delay_steps(dead_time_s: float, sample_time_s: float) -> int:
    """The brake interface's dead time (ch. 2.2.2.2: ~0.1 s once the pressure is built, ~0.2 s
    before) in whole controller steps, for the prediction model's input delay (evade's addition:
    (2.35) models the lag only)."""
    return int(round(dead_time_s / sample_time_s))


# --- the steering/braking controller (5.44)-(5.51) ----------------------------------------------

class SteeringBrakingController:
    """Steering/braking LTV-MPC (ch. 5.3, Table 6.2); no adaptation (ch. 5.3.1)."""

    def __init__(self, profile, backend: str | None = None, model: CombinedModel | None = None) -> None:
        cfg = profile["mpc"]["combined"]
        solver_cfg = profile["mpc"]["solver"]
        self.model = model or combined_model_from_profile(profile)
        self.parameters = model_parameters(self.model)
        self.sample_time_s = cfg["sample_time_s"]
        self.prediction_horizon = cfg["prediction_horizon"]
        self.xi_alpha = cfg["xi_alpha"]
        self.min_speed_mps = profile["mpc"]["min_speed_mps"]
        # ch. 2.2.2.2: the dead time is longer while the brake pressure is still to be built
        self.delay_built = brake_delay_steps(cfg["brake_dead_time_s"], cfg["sample_time_s"])
        init = cfg["brake_dead_time_init_s"]
        self.delay_init = self.delay_built if init <= 0.0 else brake_delay_steps(init, cfg["sample_time_s"])
        self.built_mps2 = cfg["brake_built_mps2"]
        smax, dmax = cfg["steer_max_rad"], cfg["steer_step_max_rad"]
        self.setup = mpc.MpcSetup(
            N_STATE, N_INPUT, 2, cfg["prediction_horizon"], cfg["control_horizon"], cfg["sample_time_s"],
            (cfg["q_dy"], cfg["q_v"]), (cfg["q_dy_terminal"], cfg["q_v_terminal"]),
            (cfg["r_steer"], cfg["r_accel"]), (cfg["rho_front"], cfg["rho_rear"]),
            solver_cfg["slack_quadratic_weight"],
            (-smax, cfg["accel_min_mps2"]), (smax, cfg["accel_max_mps2"]),
            (-dmax, cfg["accel_step_min_mps2"]), (dmax, cfg["accel_step_max_mps2"]),
            input_delay_steps=(0, brake_delay_steps(cfg["brake_dead_time_s"], cfg["sample_time_s"])),
            under_weight=(0.0, cfg["q_v_under"]), under_stride=cfg["q_v_under_stride"],
            under_margin=(0.0, cfg["q_v_under_margin_mps"]), relinearise_stride=cfg["relinearise_stride"])
        self.backend = backend or solver_cfg["backend"]
        self.mpc = mpc.LtvMpc(self.setup, make_solver(self.backend, solver_cfg))

    def brake_delay(self, a_x_br: float) -> int:
        """Dead time of the brake in steps now: ``brake_dead_time_init_s`` while the braking
        deceleration (5.45) is under ``brake_built_mps2`` (the pressure still to be built), else
        ``brake_dead_time_s`` (ch. 2.2.2.2: ~0.2 s, then ~0.1 s)."""
        return self.delay_init if abs(a_x_br) < self.built_mps2 else self.delay_built

    def linearise(self, x: np.ndarray, u_prev: np.ndarray, kappa0: float):
        """(5.44) linearisation at (x_k, u_k-1, kappa_k), outputs (5.43) and slip angle rows."""
        f0, a, b, e = combined_rhs_kernel(x, u_prev, float(kappa0), self.parameters)
        _, c_out, pi_out = combined_outputs(x)
        alpha, ga = combined_slip_angles(x, self.model)
        lin = mpc.Linearisation(a, b, e, mpc.affine_term(f0, a, b, e, x, u_prev, kappa0), c_out, pi_out,
                                ga, alpha - ga @ x)
        return lin, alpha

    def linearise_on_plan(self, x: np.ndarray, u_prev: np.ndarray, kappa: float):
        """The linearisation at a state the previous plan reaches (mpc.combined.relinearise_stride),
        or None where the plan has the car below mpc.min_speed_mps (the slip angles and v_CG's row
        of (5.43) are not defined at standstill): the MPC keeps the model before."""
        if not np.all(np.isfinite(x)) or math.hypot(x[VX], x[VY]) < self.min_speed_mps or x[VX] <= 0.0:
            return None
        return self.linearise(x, u_prev, kappa)[0]

    def limits(self, x: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(5.52)-(5.56) with the ellipse-reduced peak force of each axle (5.35)."""
        _, _, peak_f, peak_r = combined_axle_forces(x, self.model)
        lo_f, hi_f = slip.slip_angle_limits(float(alpha[0]), peak_f, self.model.base.tyre_front, self.xi_alpha)
        lo_r, hi_r = slip.slip_angle_limits(float(alpha[1]), peak_r, self.model.base.tyre_rear, self.xi_alpha)
        return np.array([lo_f, lo_r]), np.array([hi_f, hi_r])

    def step(self, x: np.ndarray, u_prev: np.ndarray, kappa: np.ndarray, v_ref: np.ndarray,
             hold_deceleration: bool = False):
        """One step; ``hold_deceleration`` (stop logic, ch. 6.3.1) freezes a_x,br,ref."""
        t0 = time.perf_counter()
        x = np.asarray(x, float)
        u_prev = np.asarray(u_prev, float)
        lin, alpha = self.linearise(x, u_prev, float(kappa[0]))
        self.mpc.delays = (0, self.brake_delay(float(x[AXBR])))
        a_min, a_max = self.limits(x, alpha)
        t1 = time.perf_counter()
        hp = self.prediction_horizon
        y_ref = np.column_stack([np.zeros(hp), np.asarray(v_ref, float)])
        setup = self.mpc.setup
        if hold_deceleration:
            self.mpc.setup = dataclasses.replace(setup, du_min=(setup.du_min[0], 0.0), du_max=(setup.du_max[0], 0.0))
        try:
            sol = self.mpc.step(lin, x, u_prev, np.asarray(kappa, float), y_ref, a_min, a_max,
                                relinearise=lambda x_j, kappa_j: self.linearise_on_plan(x_j, u_prev, kappa_j))
        finally:
            self.mpc.setup = setup
        t2 = time.perf_counter()
        return ControlStep(sol.u, sol, alpha, a_min, a_max, (t2 - t0) * 1e3,
                           dict(sol.timing_ms, linearise_ms=(t1 - t0) * 1e3))
