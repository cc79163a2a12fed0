"""The estimator's model (4.6)-(4.18) and measurement model (4.23)-(4.28) with analytic partials.

State x = [v_x, v_y, psi', theta_Fx, theta_Fy] (4.19)-(4.21) at CG, vehicle frame forward-left-up;
inputs u = [delta, v^w_fl, v^w_fr, v^w_rl, v^w_rr, a_x, a_y] (4.22). The Jacobians are analytic
(forward-mode chain rule through the tyre model) over z = [x, u].
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from evade.tyre import (free_rolling_speed, friction_ellipse_factor, friction_ellipse_factor_slope,
                        pacejka_normalized, pacejka_normalized_slope, slip_angle, slip_angle_partials,
                        slip_ratio, slip_ratio_partials, tyre_params, wheel_hub_velocity,
                        wheel_loads, wheel_loads_partials, wheel_longitudinal_speed)
from evade.vehicle import two_track_body_forces, two_track_derivatives

NX, NU, NW, NY = 5, 7, 9, 6
# indices into z = [x (5), u (7)] for the Jacobians
VX, VY, YR, THX, THY, DEL, VW0, AX, AY = 0, 1, 2, 3, 4, 5, 6, 10, 11
NZ = 12

# indices into the packed parameter vector (see pack_parameters)
(P_M, P_JZ, P_LF, P_LR, P_TWF, P_TWR, P_HCG, P_G, P_MU, P_FLOOR, P_TRAVEL,
 P_TAN_AX, P_TAN_AY) = range(13)


@njit(cache=True)
def _lever(par, i):
    """(forward, left) position of wheel i relative to CG and whether it is steered."""
    if i == 0:
        return par[P_LF], par[P_TWF] / 2.0, 1.0
    if i == 1:
        return par[P_LF], -par[P_TWF] / 2.0, 1.0
    if i == 2:
        return -par[P_LR], par[P_TWR] / 2.0, 0.0
    return -par[P_LR], -par[P_TWR] / 2.0, 0.0


@njit(cache=True)
def tyre_states(x, u, par, tp, fx, fy, alpha, lam, jac, dfx, dfy, work):
    """Tyre slips and forces of the four wheels (4.9)-(4.15); with ``jac`` their gradients over z.

    fx, fy, alpha, lam: (4,) outputs; dfx, dfy: (4, 12) gradients over z = [x, u];
    work: (4, 12) scratch (no allocation in the per-step path).
    """
    v_x, v_y, r, th_x, th_y = x[0], x[1], x[2], x[3], x[4]
    delta, a_x, a_y = u[0], u[5], u[6]
    mu, floor = par[P_MU], par[P_FLOOR]
    fz = wheel_loads(par[P_M], par[P_G], par[P_LF], par[P_LR], par[P_TWF], par[P_TWR], par[P_HCG], a_x, a_y)
    ga, gvf, gvw, gfz = work[0], work[1], work[2], work[3]
    if jac:
        dfz_ax, dfz_ay = wheel_loads_partials(par[P_M], par[P_G], par[P_LF], par[P_LR], par[P_TWF],
                                              par[P_TWR], par[P_HCG], a_x, a_y)
    for i in range(4):
        lx, ly, steered = _lever(par, i)
        steer = steered * delta
        hx, hy = wheel_hub_velocity(v_x, v_y, r, lx, ly)
        a = slip_angle(hx, hy, steer)                                       # (2.14)-(2.15)
        v_free = free_rolling_speed(hx, hy, steer)                          # (2.9)-(2.10)
        vw = u[1 + i]
        if par[P_TRAVEL] > 0.5:
            vwx = wheel_longitudinal_speed(vw, a)                           # (4.11)
        else:
            vwx = vw
        lm = slip_ratio(vwx, v_free)                                        # (4.10)
        b_x, c_x, e_x, b_y, c_y, e_y = tp[0, i], tp[1, i], tp[2, i], tp[3, i], tp[4, i], tp[5, i]
        f_x = pacejka_normalized(lm, b_x, c_x, e_x)
        f_y = pacejka_normalized(a, b_y, c_y, e_y)
        g = friction_ellipse_factor(f_x, floor)
        fz_i = fz[i]
        alpha[i] = a
        lam[i] = lm
        fx[i] = th_x * mu * fz_i * f_x                                      # (4.9)
        fy[i] = th_y * mu * fz_i * f_y * g                                  # (4.14), (4.15)
        if jac:
            # slip angle gradient (2.11) through the hub velocity
            da_hx, da_hy = slip_angle_partials(hx, hy)
            ga[:] = 0.0
            ga[VX] = da_hx
            ga[VY] = da_hy
            ga[YR] = -ly * da_hx + lx * da_hy
            ga[DEL] = steered
            # free rolling speed gradient (2.9)-(2.10)
            cs, sn = math.cos(steer), math.sin(steer)
            gvf[:] = 0.0
            gvf[VX] = cs
            gvf[VY] = sn
            gvf[YR] = -ly * cs + lx * sn
            gvf[DEL] = steered * (-hx * sn + hy * cs)
            # wheel speed along the wheel axis (4.11)
            gvw[:] = 0.0
            if par[P_TRAVEL] > 0.5:
                gvw[VW0 + i] = math.cos(a)
                gvw += -vw * math.sin(a) * ga
            else:
                gvw[VW0 + i] = 1.0
            dl_vw, dl_vf = slip_ratio_partials(vwx, v_free)
            gl = dl_vw * gvw + dl_vf * gvf
            # forces (4.9), (4.14), (4.15)
            gfz[:] = 0.0
            gfz[AX] = dfz_ax[i]
            gfz[AY] = dfz_ay[i]
            dfx_dl = pacejka_normalized_slope(lm, b_x, c_x, e_x)
            dfy_da = pacejka_normalized_slope(a, b_y, c_y, e_y)
            dg = friction_ellipse_factor_slope(f_x, floor)
            for j in range(NZ):
                dfx[i, j] = th_x * mu * (fz_i * dfx_dl * gl[j] + f_x * gfz[j])
                dfy[i, j] = th_y * mu * (gfz[j] * f_y * g + fz_i * dfy_da * ga[j] * g
                                         + fz_i * f_y * dg * dfx_dl * gl[j])
            dfx[i, THX] += mu * fz_i * f_x
            dfy[i, THY] += mu * fz_i * f_y * g


@njit(cache=True)
def new_workspace():
    """Scratch array for model_eval: rows 0-3 dF_x/dz, 4-7 dF_y/dz, 8-11 work, 12 F_x, 13 F_y."""
    return np.zeros((14, NZ))


@njit(cache=True)
def model_eval(x, u, par, tp, jac, fdot, hval, dfz, dhz, alpha, lam, ws):
    """State derivative f (4.18) and measurement model h (4.23)-(4.28) at (x, u).

    fdot (5,), hval (6,); with ``jac`` also df/dz (5, 12) and dh/dz (6, 12) over z = [x, u].
    alpha, lam (4,) receive the tyre slip angles and slip ratios; ws from new_workspace().
    """
    dfx = ws[0:4]
    dfy = ws[4:8]
    fx = ws[12, 0:4]
    fy = ws[13, 0:4]
    tyre_states(x, u, par, tp, fx, fy, alpha, lam, jac, dfx, dfy, ws[8:12])
    v_x, v_y, r = x[0], x[1], x[2]
    delta = u[0]
    m, jz = par[P_M], par[P_JZ]
    d = two_track_derivatives(v_x, v_y, r, delta, fx[0], fx[1], fx[2], fx[3], fy[0], fy[1], fy[2], fy[3],
                              m, jz, par[P_LF], par[P_LR], par[P_TWF], par[P_TWR])   # (4.6)-(4.8)
    f_xb, f_yb = two_track_body_forces(delta, fx[0], fx[1], fx[2], fx[3], fy[0], fy[1], fy[2], fy[3])
    fdot[0], fdot[1], fdot[2] = d[0], d[1], d[2]
    fdot[3] = 0.0                                                            # (4.16)
    fdot[4] = 0.0                                                            # (4.17)
    # (4.23)-(4.24); plus, when the CG accelerations were transferred by (4.1) without the
    # angular-acceleration term, the missing -(psi'' e_z x r_IMU,CG) with psi'' = f_3
    hval[0] = f_xb / m + par[P_TAN_AX] * d[2]                                # (4.23)
    hval[1] = f_yb / m + par[P_TAN_AY] * d[2]                                # (4.24)
    hval[2] = r                                                              # (4.25)
    hval[3] = math.sqrt(v_x * v_x + v_y * v_y)                               # (4.26)
    hval[4] = x[3]                                                           # (4.27)
    hval[5] = x[4]                                                           # (4.28)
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
            gbx = c_i * dfx[i, j] - s_i * dfy[i, j]
            gby = s_i * dfx[i, j] + c_i * dfy[i, j]
            dfz[0, j] += gbx / m
            dfz[1, j] += gby / m
            dfz[2, j] += (lx * gby - ly * gbx) / jz
        if steered > 0.5:
            gbx_d = -fx[i] * sn - fy[i] * cs
            gby_d = fx[i] * cs - fy[i] * sn
            dfz[0, DEL] += gbx_d / m
            dfz[1, DEL] += gby_d / m
            dfz[2, DEL] += (lx * gby_d - ly * gbx_d) / jz
    for j in range(NZ):
        dhz[0, j] = dfz[0, j] + par[P_TAN_AX] * dfz[2, j]
        dhz[1, j] = dfz[1, j] + par[P_TAN_AY] * dfz[2, j]
    # kinematic terms of (4.6)-(4.7)
    dfz[0, VY] += r
    dfz[0, YR] += v_y
    dfz[1, VX] += -r
    dfz[1, YR] += -v_x
    dhz[2, YR] = 1.0
    v = math.sqrt(v_x * v_x + v_y * v_y)
    dhz[3, VX] = v_x / v
    dhz[3, VY] = v_y / v
    dhz[4, THX] = 1.0
    dhz[5, THY] = 1.0


@njit(cache=True)
def rk4_step(x, u, par, tp, dt, ws=None):
    """Explicit fourth-order Runge-Kutta integration of f over dt with u held (4.36)."""
    if ws is None:
        ws = new_workspace()
    k = np.empty((5, NX))            # k1..k4 and the stage state
    h = np.empty(NY)
    al = np.empty(4)
    la = np.empty(4)
    dummy = np.empty((1, 1))
    xs = k[4]
    model_eval(x, u, par, tp, False, k[0], h, dummy, dummy, al, la, ws)
    for a in range(NX):
        xs[a] = x[a] + 0.5 * dt * k[0, a]
    model_eval(xs, u, par, tp, False, k[1], h, dummy, dummy, al, la, ws)
    for a in range(NX):
        xs[a] = x[a] + 0.5 * dt * k[1, a]
    model_eval(xs, u, par, tp, False, k[2], h, dummy, dummy, al, la, ws)
    for a in range(NX):
        xs[a] = x[a] + dt * k[2, a]
    model_eval(xs, u, par, tp, False, k[3], h, dummy, dummy, al, la, ws)
    out = np.empty(NX)
    for a in range(NX):
        out[a] = x[a] + dt / 6.0 * (k[0, a] + 2.0 * k[1, a] + 2.0 * k[2, a] + k[3, a])
    return out


def pack_parameters(profile, angular_term: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(par, tp): vehicle/tyre parameters for the compiled model (Table B.1, [tyre], [vse]).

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
    par = np.array([v["mass_kg"], v["yaw_inertia_kgm2"], v["l_f_m"], v["l_r_m"], v["track_front_m"],
                    v["track_rear_m"], v["h_cg_m"], v["gravity_mps2"], t["mu"], t["ellipse_floor"],
                    1.0 if profile["vse"]["wheel_speed_along_travel"] else 0.0, tan_ax, tan_ay],
                   dtype=np.float64)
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
    return {"f": f, "h": h, "A": dfz[:, :NX], "B": dfz[:, NX:], "H": dhz[:, :NX], "D": dhz[:, NX:],
            "alpha": al, "lambda": la}
