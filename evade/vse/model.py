"""The estimator's model (4.6)-(4.18) and measurement model (4.23)-(4.28) with analytic partials.

State x = [v_x, v_y, psi', theta_Fx, theta_Fy] (4.19)-(4.21) at CG, vehicle frame forward-left-up;
inputs u = [delta, v^w_fl, v^w_fr, v^w_rl, v^w_rr, a_x, a_y] (4.22). The Jacobians are analytic
(forward-mode chain rule through the tyre model) over z = [x, u].
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.tyre import (free_rolling_speed, friction_ellipse_factor, friction_ellipse_factor_slope,
                        pacejka_normalized, pacejka_normalized_slope, slip_angle, slip_angle_partials,
                        slip_ratio, slip_ratio_partials, tyre_params, wheel_hub_velocity,
                        wheel_loads, wheel_loads_partials, wheel_longitudinal_speed)
from evade.vehicle import two_track_body_forces, two_track_derivatives
from evade.vse.layout import (AX, AY, DEL, NX, NY, NZ, THX, THY, TP_B_X, TP_B_Y, TP_C_X, TP_C_Y, TP_E_X,
                              TP_E_Y, U_AX, U_AY, U_STEER, U_WHEEL_FL, VW0, VX, VY, X_THETA_FX,
                              X_THETA_FY, X_VX, X_VY, X_YAW_RATE, Y_AX, Y_AY, Y_THETA_FX, Y_THETA_FY,
                              Y_V_CG, Y_YAW_RATE, YR, Z_INPUTS, Z_X)



class ModelParams(NamedTuple):
    """Vehicle and tyre parameters of the compiled model (Table B.1, [tyre], [vse]); a namedtuple
    so that numba passes it as a struct of named fields."""

    mass_kg: float
    yaw_inertia_kgm2: float
    l_f_m: float
    l_r_m: float
    track_front_m: float
    track_rear_m: float
    h_cg_m: float
    gravity_mps2: float
    mu: float
    ellipse_floor: float
    wheel_speed_along_travel: bool      # (4.11): the wheel speed is taken along the wheel's travel
    # psi'' coefficients of h_1, h_2: the missing -(psi'' e_z x r_IMU,CG) of (4.1), 0 when absent
    tan_ax_m: float
    tan_ay_m: float


@kernel(inline="always")
def with_angular_term(par, scale):
    """``par`` with the psi'' x r coefficients of h_1, h_2 scaled by ``scale`` (0 or 1 per step)."""
    return ModelParams(par.mass_kg, par.yaw_inertia_kgm2, par.l_f_m, par.l_r_m, par.track_front_m,
                       par.track_rear_m, par.h_cg_m, par.gravity_mps2, par.mu, par.ellipse_floor,
                       par.wheel_speed_along_travel, par.tan_ax_m * scale, par.tan_ay_m * scale)


@kernel
def _lever(par, i):
    """(forward, left) position of wheel i relative to CG and whether it is steered."""
    if i == 0:
        return par.l_f_m, par.track_front_m / 2.0, 1.0
    if i == 1:
        return par.l_f_m, -par.track_front_m / 2.0, 1.0
    if i == 2:
        return -par.l_r_m, par.track_rear_m / 2.0, 0.0
    return -par.l_r_m, -par.track_rear_m / 2.0, 0.0


# rows of the model's workspace (new_workspace): the wheel forces' gradients over z, the scratch
# gradients of one wheel, and the wheel forces
WS_DFX, WS_DFY = 0, 4                      # + wheel i: dF_x,i/dz, dF_y,i/dz
WS_GA, WS_GVF, WS_GVW, WS_GFZ = 8, 9, 10, 11   # d alpha/dz, d v_free/dz, d v_wheel/dz, d F_z/dz
WS_FX, WS_FY = 12, 13                      # F_x,i, F_y,i in columns 0-3


@kernel(refcounted=False)
def tyre_states(x, u, par, tp, ws, alpha, lam, jac):
    """Tyre slips and forces of the four wheels (4.9)-(4.15); with ``jac`` their gradients over z.

    Writes the forces and gradients into the rows WS_* of ws (new_workspace; no allocation and no
    array views in the per-step path), alpha, lam: (4,) outputs.
    """
    v_x, v_y, r = x[X_VX], x[X_VY], x[X_YAW_RATE]
    th_x, th_y = x[X_THETA_FX], x[X_THETA_FY]
    delta, a_x, a_y = u[U_STEER], u[U_AX], u[U_AY]
    mu, floor = par.mu, par.ellipse_floor
    fz = wheel_loads(par.mass_kg, par.gravity_mps2, par.l_f_m, par.l_r_m, par.track_front_m, par.track_rear_m,
                     par.h_cg_m, a_x, a_y)
    if jac:
        dfz_ax, dfz_ay = wheel_loads_partials(par.mass_kg, par.gravity_mps2, par.l_f_m, par.l_r_m, par.track_front_m,
                                              par.track_rear_m, par.h_cg_m, a_x, a_y)
    for i in range(4):
        lx, ly, steered = _lever(par, i)
        steer = steered * delta
        hx, hy = wheel_hub_velocity(v_x, v_y, r, lx, ly)
        a = slip_angle(hx, hy, steer)                                       # (2.14)-(2.15)
        v_free = free_rolling_speed(hx, hy, steer)                          # (2.9)-(2.10)
        vw = u[U_WHEEL_FL + i]
        if par.wheel_speed_along_travel:
            vwx = wheel_longitudinal_speed(vw, a)                           # (4.11)
        else:
            vwx = vw
        lm = slip_ratio(vwx, v_free)                                        # (4.10)
        b_x, c_x, e_x, b_y, c_y, e_y = (tp[TP_B_X, i], tp[TP_C_X, i], tp[TP_E_X, i],
                                        tp[TP_B_Y, i], tp[TP_C_Y, i], tp[TP_E_Y, i])
        f_x = pacejka_normalized(lm, b_x, c_x, e_x)
        f_y = pacejka_normalized(a, b_y, c_y, e_y)
        g = friction_ellipse_factor(f_x, floor)
        fz_i = fz[i]
        alpha[i] = a
        lam[i] = lm
        ws[WS_FX, i] = th_x * mu * fz_i * f_x                               # (4.9)
        ws[WS_FY, i] = th_y * mu * fz_i * f_y * g                           # (4.14), (4.15)
        if jac:
            for j in range(NZ):
                ws[WS_GA, j] = 0.0
                ws[WS_GVF, j] = 0.0
                ws[WS_GVW, j] = 0.0
                ws[WS_GFZ, j] = 0.0
            # slip angle gradient (2.11) through the hub velocity
            da_hx, da_hy = slip_angle_partials(hx, hy)
            ws[WS_GA, VX] = da_hx
            ws[WS_GA, VY] = da_hy
            ws[WS_GA, YR] = -ly * da_hx + lx * da_hy
            ws[WS_GA, DEL] = steered
            # free rolling speed gradient (2.9)-(2.10)
            cs, sn = math.cos(steer), math.sin(steer)
            ws[WS_GVF, VX] = cs
            ws[WS_GVF, VY] = sn
            ws[WS_GVF, YR] = -ly * cs + lx * sn
            ws[WS_GVF, DEL] = steered * (-hx * sn + hy * cs)
            # wheel speed along the wheel axis (4.11)
            if par.wheel_speed_along_travel:
                ws[WS_GVW, VW0 + i] = math.cos(a)
                c_a = -vw * math.sin(a)
                for j in range(NZ):
                    ws[WS_GVW, j] += c_a * ws[WS_GA, j]
            else:
                ws[WS_GVW, VW0 + i] = 1.0
            dl_vw, dl_vf = slip_ratio_partials(vwx, v_free)
            # forces (4.9), (4.14), (4.15)
            ws[WS_GFZ, AX] = dfz_ax[i]
            ws[WS_GFZ, AY] = dfz_ay[i]
            dfx_dl = pacejka_normalized_slope(lm, b_x, c_x, e_x)
            dfy_da = pacejka_normalized_slope(a, b_y, c_y, e_y)
            dg = friction_ellipse_factor_slope(f_x, floor)
            for j in range(NZ):
                gl = dl_vw * ws[WS_GVW, j] + dl_vf * ws[WS_GVF, j]          # slip ratio gradient (4.10)
                gfz_j = ws[WS_GFZ, j]
                ws[WS_DFX + i, j] = th_x * mu * (fz_i * dfx_dl * gl + f_x * gfz_j)
                ws[WS_DFY + i, j] = th_y * mu * (gfz_j * f_y * g + fz_i * dfy_da * ws[WS_GA, j] * g
                                                 + fz_i * f_y * dg * dfx_dl * gl)
            ws[WS_DFX + i, THX] += mu * fz_i * f_x
            ws[WS_DFY + i, THY] += mu * fz_i * f_y * g


@kernel
def new_workspace():
    """Scratch array for model_eval: rows 0-3 dF_x/dz, 4-7 dF_y/dz, 8-11 work, 12 F_x, 13 F_y (WS_*)."""
    return np.zeros((14, NZ))


@kernel(refcounted=False)
def model_eval(x, u, par, tp, jac, fdot, hval, dfz, dhz, alpha, lam, ws):
    """State derivative f (4.18) and measurement model h (4.23)-(4.28) at (x, u).

    fdot (5,), hval (6,); with ``jac`` also df/dz (5, 12) and dh/dz (6, 12) over z = [x, u].
    alpha, lam (4,) receive the tyre slip angles and slip ratios; ws from new_workspace().
    """
    tyre_states(x, u, par, tp, ws, alpha, lam, jac)
    fx0, fx1, fx2, fx3 = ws[WS_FX, 0], ws[WS_FX, 1], ws[WS_FX, 2], ws[WS_FX, 3]
    fy0, fy1, fy2, fy3 = ws[WS_FY, 0], ws[WS_FY, 1], ws[WS_FY, 2], ws[WS_FY, 3]
    v_x, v_y, r = x[X_VX], x[X_VY], x[X_YAW_RATE]
    delta = u[U_STEER]
    m, jz = par.mass_kg, par.yaw_inertia_kgm2
    d = two_track_derivatives(v_x, v_y, r, delta, fx0, fx1, fx2, fx3, fy0, fy1, fy2, fy3,
                              m, jz, par.l_f_m, par.l_r_m, par.track_front_m, par.track_rear_m)   # (4.6)-(4.8)
    f_xb, f_yb = two_track_body_forces(delta, fx0, fx1, fx2, fx3, fy0, fy1, fy2, fy3)
    fdot[X_VX], fdot[X_VY], fdot[X_YAW_RATE] = d[0], d[1], d[2]
    fdot[X_THETA_FX] = 0.0                                                            # (4.16)
    fdot[X_THETA_FY] = 0.0                                                            # (4.17)
    # (4.23)-(4.24); plus, when the CG accelerations were transferred by (4.1) without the
    # angular-acceleration term, the missing -(psi'' e_z x r_IMU,CG) with psi'' = f_3
    hval[Y_AX] = f_xb / m + par.tan_ax_m * d[2]                               # (4.23)
    hval[Y_AY] = f_yb / m + par.tan_ay_m * d[2]                               # (4.24)
    hval[Y_YAW_RATE] = r                                                              # (4.25)
    hval[Y_V_CG] = math.sqrt(v_x * v_x + v_y * v_y)                               # (4.26)
    hval[Y_THETA_FX] = x[X_THETA_FX]                                               # (4.27)
    hval[Y_THETA_FY] = x[X_THETA_FY]                                               # (4.28)
    if not jac:
        return
    for a in range(NX):
        for j in range(NZ):
            dfz[a, j] = 0.0
    for a in range(NY):
        for j in range(NZ):
            dhz[a, j] = 0.0
    cs, sn = math.cos(delta), math.sin(delta)
    for i in range(4):
        lx, ly, steered = _lever(par, i)
        c_i = cs if steered > 0.5 else 1.0
        s_i = sn if steered > 0.5 else 0.0
        # gradient of the wheel force in the body frame; yaw moment = lx F_y,b - ly F_x,b ((4.8) corrected)
        for j in range(NZ):
            gbx = c_i * ws[WS_DFX + i, j] - s_i * ws[WS_DFY + i, j]
            gby = s_i * ws[WS_DFX + i, j] + c_i * ws[WS_DFY + i, j]
            dfz[X_VX, j] += gbx / m
            dfz[X_VY, j] += gby / m
            dfz[X_YAW_RATE, j] += (lx * gby - ly * gbx) / jz
        if steered > 0.5:
            gbx_d = -ws[WS_FX, i] * sn - ws[WS_FY, i] * cs
            gby_d = ws[WS_FX, i] * cs - ws[WS_FY, i] * sn
            dfz[X_VX, DEL] += gbx_d / m
            dfz[X_VY, DEL] += gby_d / m
            dfz[X_YAW_RATE, DEL] += (lx * gby_d - ly * gbx_d) / jz
    for j in range(NZ):
        dhz[Y_AX, j] = dfz[X_VX, j] + par.tan_ax_m * dfz[X_YAW_RATE, j]
        dhz[Y_AY, j] = dfz[X_VY, j] + par.tan_ay_m * dfz[X_YAW_RATE, j]
    # kinematic terms of (4.6)-(4.7)
    dfz[X_VX, VY] += r
    dfz[X_VX, YR] += v_y
    dfz[X_VY, VX] += -r
    dfz[X_VY, YR] += -v_x
    dhz[Y_YAW_RATE, YR] = 1.0
    v = math.sqrt(v_x * v_x + v_y * v_y)
    dhz[Y_V_CG, VX] = v_x / v
    dhz[Y_V_CG, VY] = v_y / v
    dhz[Y_THETA_FX, THX] = 1.0
    dhz[Y_THETA_FY, THY] = 1.0


class Rk4Scratch(NamedTuple):
    """The scratch arrays of rk4_step_into (new_rk4_scratch): the stages and what model_eval
    writes besides f, which the integration does not read."""

    stages: np.ndarray     # (5, NX): k1..k4 (rows 0-3) and the stage state (row RK4_XS)
    h: np.ndarray          # (NY,)
    alpha: np.ndarray      # (4,)
    lam: np.ndarray        # (4,)
    no_jac: np.ndarray     # (1, 1): stands for df/dz, dh/dz, untouched without the Jacobians
    model: np.ndarray      # model_eval's workspace (new_workspace)


RK4_XS = 4                 # row of the stage state in Rk4Scratch.stages


@kernel
def new_rk4_scratch(ws):
    """Rk4Scratch around the model workspace ``ws`` (new_workspace)."""
    return Rk4Scratch(np.empty((5, NX)), np.empty(NY), np.empty(4), np.empty(4), np.empty((1, 1)), ws)


@kernel(refcounted=False)
def rk4_step_into(x, u, par, tp, dt, sc, out):
    """out <- explicit fourth-order Runge-Kutta integration of f over dt from x with u held (4.36);
    ``sc`` from new_rk4_scratch; ``out`` may be x itself."""
    k = sc.stages
    model_eval(x, u, par, tp, False, k[0], sc.h, sc.no_jac, sc.no_jac, sc.alpha, sc.lam, sc.model)
    rk4_step_from_slope_into(x, k[0], u, par, tp, dt, sc, out)


@kernel(refcounted=False)
def rk4_step_from_slope_into(x, f_x, u, par, tp, dt, sc, out):
    """rk4_step_into given its first stage f_x = f(x, u), e.g. the f of a model evaluation at
    (x, u) done already; ``f_x`` must not be a row of sc.stages other than the first."""
    k = sc.stages
    xs = k[RK4_XS]
    for a in range(NX):
        xs[a] = x[a] + 0.5 * dt * f_x[a]
    model_eval(xs, u, par, tp, False, k[1], sc.h, sc.no_jac, sc.no_jac, sc.alpha, sc.lam, sc.model)
    for a in range(NX):
        xs[a] = x[a] + 0.5 * dt * k[1, a]
    model_eval(xs, u, par, tp, False, k[2], sc.h, sc.no_jac, sc.no_jac, sc.alpha, sc.lam, sc.model)
    for a in range(NX):
        xs[a] = x[a] + dt * k[2, a]
    model_eval(xs, u, par, tp, False, k[3], sc.h, sc.no_jac, sc.no_jac, sc.alpha, sc.lam, sc.model)
    for a in range(NX):
        out[a] = x[a] + dt / 6.0 * (f_x[a] + 2.0 * k[1, a] + 2.0 * k[2, a] + k[3, a])


@kernel
def rk4_step(x, u, par, tp, dt, ws=None):
    """Explicit fourth-order Runge-Kutta integration of f over dt with u held (4.36)
    (rk4_step_into into a new array)."""
    if ws is None:
        ws = new_workspace()
    out = np.empty(NX)
    rk4_step_into(x, u, par, tp, dt, new_rk4_scratch(ws), out)
    return out


def pack_parameters(profile, angular_term: bool | None = None) -> tuple[ModelParams, np.ndarray]:
    """(par, tp): vehicle/tyre parameters for the compiled model (Table B.1, [tyre], [vse]) and the
    (6, 4) tyre coefficients (rows TP_*, columns the wheels).

    ``angular_term`` (default: vse.accel_without_angular_acceleration) puts the psi'' x r_IMU,CG
    coefficients into h_1, h_2."""
    v, t = profile["vehicle"], profile["tyre"]
    tan_ax = tan_ay = 0.0
    if angular_term is None:
        angular_term = bool(profile["vse"]["accel_without_angular_acceleration"])
    if angular_term:
        # lever arm IMU -> CG in the vehicle frame (FLU); the acceleration at the IMU differs from
        # CG by -(psi'' e_z x r) = psi'' (r_y, -r_x) beyond the centripetal part (4.1) moves
        r_b = np.asarray(profile["mounting"]["r_imu_cg_b_m"], float)
        r_x, r_y = r_b[0], -r_b[1]
        tan_ax, tan_ay = r_y, -r_x
    par = ModelParams(float(v["mass_kg"]), float(v["yaw_inertia_kgm2"]), float(v["l_f_m"]), float(v["l_r_m"]),
                      float(v["track_front_m"]), float(v["track_rear_m"]), float(v["h_cg_m"]),
                      float(v["gravity_mps2"]), float(t["mu"]), float(t["ellipse_floor"]),
                      bool(profile["vse"]["wheel_speed_along_travel"]), float(tan_ax), float(tan_ay))
    return par, tyre_params(profile).as_array()


def estimator_model(x, u, profile) -> dict[str, np.ndarray]:
    """f (4.18), h (4.23)-(4.28), A = df/dx, B = df/du, H = dh/dx, D = dh/du, slips at (x, u).

    x = [v_x, v_y, psi', theta_Fx, theta_Fy], u = [delta, v^w_fl..rr, a_x, a_y] (4.22).
    """
    par, tp = pack_parameters(profile)
    f = np.empty(NX)
    h = np.empty(NY)
    dfz = np.zeros((NX, NZ))
    dhz = np.zeros((NY, NZ))
    al = np.empty(4)
    la = np.empty(4)
    model_eval(np.asarray(x, float), np.asarray(u, float), par, tp, True, f, h, dfz, dhz, al, la, new_workspace())
    return {"f": f, "h": h, "A": dfz[:, Z_X], "B": dfz[:, Z_INPUTS], "H": dhz[:, Z_X], "D": dhz[:, Z_INPUTS],
            "alpha": al, "lambda": la}
