"""Tyre model of ch. 2.1.2 / 4.3.2: Pacejka magic formula parameterised from stiffness and peak slip.

Thesis parameterisation (2.16)-(2.25): the shape factor C is fixed ([24]: 1.65 longitudinal, 1.3
lateral), the peak D = mu Fz follows the vertical load, the stiffness factor B is set once from
the nominal stiffness and the nominal peak D_nom (nominal load (2.31), nominal friction), and the
curvature factor E places the maximum of the curve at the configured peak slip.

Slip definitions (2.8)-(2.15), (4.10)-(4.11); friction ellipse (2.26)-(2.27), (4.15); vertical
loads (2.28)-(2.31), (4.12)-(4.13). Frames: vehicle frame at CG, forward-left-up; steering angle
and yaw rate positive to the left; wheel order fl, fr, rl, rr.

All functions are pure and compiled with numba; they take floats or numpy arrays (numpy ufuncs
only, no branches on values). Each ``*_partials`` function returns the analytic partial
derivatives used by the estimator's Jacobians (tests check them against finite differences).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evade.jit import kernel

WHEELS = ("fl", "fr", "rl", "rr")


# --------------------------------------------------------------------------------------------
# Magic formula (2.16)-(2.25)
# --------------------------------------------------------------------------------------------

@kernel
def pacejka_stiffness_factor(stiffness, shape_c, peak_d_nom):
    """B = c / (C D_nom) (2.18), (2.23): the slope of D_nom f(s) at s = 0 equals the stiffness."""
    return stiffness / (shape_c * peak_d_nom)


@kernel
def pacejka_curvature_factor(stiffness_b, shape_c, slip_peak):
    """E such that the curve peaks at ``slip_peak`` (2.20), (2.25)."""
    u = stiffness_b * slip_peak
    return (u - np.tan(np.pi / (2.0 * shape_c))) / (u - np.arctan(u))


@kernel
def pacejka_normalized(slip, b, c, e):
    """Normalised magic formula f(s) = sin(C atan(B s - E (B s - atan(B s)))) (2.16), (2.21)."""
    u = b * slip
    return np.sin(c * np.arctan(u - e * (u - np.arctan(u))))


@kernel
def pacejka_normalized_slope(slip, b, c, e):
    """df/ds of the normalised magic formula (2.16), (2.21), analytic."""
    u = b * slip
    phi = u - e * (u - np.arctan(u))
    dphi_ds = b * (1.0 - e + e / (1.0 + u * u))
    return np.cos(c * np.arctan(phi)) * c / (1.0 + phi * phi) * dphi_ds


# --------------------------------------------------------------------------------------------
# Friction ellipse (2.26)-(2.27), (4.15)
# --------------------------------------------------------------------------------------------

@kernel
def friction_ellipse_factor(f_x, floor):
    """sqrt(1 - f_x^2) (2.27), (4.15), bounded below by sqrt(floor).

    At the longitudinal peak (|f_x| = 1) the exact factor has an infinite slope; ``floor``
    (profile tyre.ellipse_floor) keeps the model and its Jacobian finite there.
    """
    return np.sqrt(np.maximum(1.0 - f_x * f_x, floor))


@kernel
def friction_ellipse_factor_slope(f_x, floor):
    """d sqrt(1 - f_x^2) / d f_x of (4.15), zero where the floor is active."""
    g2 = 1.0 - f_x * f_x
    active = (g2 > floor) * 1.0
    return active * (-f_x) / np.sqrt(np.maximum(g2, floor))


# --------------------------------------------------------------------------------------------
# Vertical loads (2.28)-(2.31), (4.12)-(4.13)
# --------------------------------------------------------------------------------------------

@kernel
def axle_loads_static(mass, g, l_f, l_r):
    """(F_z,f, F_z,r) of the single-track model (2.28)."""
    l = l_f + l_r
    return mass * g * l_r / l, mass * g * l_f / l


@kernel
def wheel_loads_static(mass, g, l_f, l_r):
    """Nominal wheel loads (fl, fr, rl, rr) without load transfer (2.31)."""
    l = l_f + l_r
    fz_f = mass * g * l_r / (2.0 * l)
    fz_r = mass * g * l_f / (2.0 * l)
    return fz_f, fz_f, fz_r, fz_r


@kernel
def wheel_loads(mass, g, l_f, l_r, tw_f, tw_r, h_cg, a_x, a_y):
    """Steady-state wheel loads (fl, fr, rl, rr) from a_x, a_y at CG (2.29)-(2.30), (4.12)-(4.13).

    a_y positive to the left moves load to the right wheels (the 'minus' sign belongs to left).
    """
    l = l_f + l_r
    front = mass * (l_r / l * g - h_cg / l * a_x)
    rear = mass * (l_f / l * g + h_cg / l * a_x)
    qf = h_cg / (tw_f * g) * a_y
    qr = h_cg / (tw_r * g) * a_y
    return front * (0.5 - qf), front * (0.5 + qf), rear * (0.5 - qr), rear * (0.5 + qr)


@kernel
def wheel_loads_partials(mass, g, l_f, l_r, tw_f, tw_r, h_cg, a_x, a_y):
    """d F_z,i / d a_x and d F_z,i / d a_y of (4.12)-(4.13): two 4-tuples (fl, fr, rl, rr)."""
    l = l_f + l_r
    front = mass * (l_r / l * g - h_cg / l * a_x)
    rear = mass * (l_f / l * g + h_cg / l * a_x)
    dfront = -mass * h_cg / l
    drear = mass * h_cg / l
    qf = h_cg / (tw_f * g) * a_y
    qr = h_cg / (tw_r * g) * a_y
    kf = h_cg / (tw_f * g)
    kr = h_cg / (tw_r * g)
    dax = (dfront * (0.5 - qf), dfront * (0.5 + qf), drear * (0.5 - qr), drear * (0.5 + qr))
    day = (-front * kf, front * kf, -rear * kr, rear * kr)
    return dax, day


# --------------------------------------------------------------------------------------------
# Slip angles (2.11)-(2.15) and slip ratios (2.8)-(2.10), (4.10)-(4.11)
# --------------------------------------------------------------------------------------------

@kernel
def slip_angle_front_single_track(v_x, v_y, yaw_rate, delta, l_f):
    """alpha_f = delta - atan((v_y + l_f psi') / v_x) (2.12)."""
    return delta - np.arctan((v_y + l_f * yaw_rate) / v_x)


@kernel
def slip_angle_rear_single_track(v_x, v_y, yaw_rate, l_r):
    """alpha_r = -atan((v_y - l_r psi') / v_x) (2.13)."""
    return -np.arctan((v_y - l_r * yaw_rate) / v_x)


@kernel
def wheel_hub_velocity(v_x, v_y, yaw_rate, lever_x, lever_y):
    """Velocity (v_x, v_y) of the wheel centre at (lever_x forward, lever_y left) of CG (rigid body)."""
    return v_x - lever_y * yaw_rate, v_y + lever_x * yaw_rate


@kernel
def slip_angle(v_hub_x, v_hub_y, steer):
    """alpha = steer - atan(v_hub_y / v_hub_x) (2.11) in the wheel frame; (2.14)-(2.15) per wheel."""
    return steer - np.arctan(v_hub_y / v_hub_x)


@kernel
def slip_angle_partials(v_hub_x, v_hub_y):
    """(d alpha / d v_hub_x, d alpha / d v_hub_y) of (2.11); d alpha / d steer = 1."""
    n2 = v_hub_x * v_hub_x + v_hub_y * v_hub_y
    return v_hub_y / n2, -v_hub_x / n2


@kernel
def free_rolling_speed(v_hub_x, v_hub_y, steer):
    """Hub velocity along the wheel axis v^w_x,free (2.9)-(2.10): rotate the hub velocity by steer."""
    return v_hub_x * np.cos(steer) + v_hub_y * np.sin(steer)


@kernel
def wheel_longitudinal_speed(v_wheel, alpha):
    """v^w_x = v^w cos(alpha) (4.11): CAN wheel speeds refer to the direction of travel."""
    return v_wheel * np.cos(alpha)


@kernel
def slip_ratio(v_wheel_x, v_free):
    """lambda (2.8), (4.10): 1 - v_free/v_w (acceleration), v_w/v_free - 1 (braking).

    Both cases are (v_w - v_free) / max(v_w, v_free), which is how it is computed here.
    """
    return (v_wheel_x - v_free) / np.maximum(v_wheel_x, v_free)


@kernel
def slip_ratio_partials(v_wheel_x, v_free):
    """(d lambda / d v_w, d lambda / d v_free) of (2.8), (4.10)."""
    accel = (v_wheel_x >= v_free) * 1.0          # 1 for acceleration slip, 0 for braking slip
    d_vw = accel * v_free / (v_wheel_x * v_wheel_x) + (1.0 - accel) / v_free
    d_vf = -accel / v_wheel_x - (1.0 - accel) * v_wheel_x / (v_free * v_free)
    return d_vw, d_vf


# --------------------------------------------------------------------------------------------
# Parameters from the profile
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TyreParams:
    """Magic-formula coefficients per wheel (fl, fr, rl, rr) and the friction coefficient."""

    mu: float
    c_x: float
    c_y: float
    b_x: np.ndarray   # (4,)
    e_x: np.ndarray   # (4,)
    b_y: np.ndarray   # (4,)
    e_y: np.ndarray   # (4,)
    ellipse_floor: float

    def as_array(self) -> np.ndarray:
        """Packed (6, 4) array for compiled code: rows b_x, c_x, e_x, b_y, c_y, e_y."""
        return np.vstack([self.b_x, np.full(4, self.c_x), self.e_x,
                          self.b_y, np.full(4, self.c_y), self.e_y]).astype(np.float64)


def tyre_params(profile) -> TyreParams:
    """B, C, E per wheel from [tyre] and [vehicle] (Table B.1), nominal load (2.31), (2.18)-(2.25)."""
    t, v = profile["tyre"], profile["vehicle"]
    fz_nom = np.array(wheel_loads_static(v["mass_kg"], v["gravity_mps2"], v["l_f_m"], v["l_r_m"]))
    d_nom = t["mu"] * fz_nom
    c_lam = np.array([t["long_stiffness_front_n"]] * 2 + [t["long_stiffness_rear_n"]] * 2)
    c_alp = np.array([t["cornering_stiffness_front_npr"]] * 2 + [t["cornering_stiffness_rear_npr"]] * 2)
    c_x, c_y = float(t["shape_factor_long"]), float(t["shape_factor_lat"])
    b_x = pacejka_stiffness_factor(c_lam, c_x, d_nom)
    b_y = pacejka_stiffness_factor(c_alp, c_y, d_nom)
    e_x = pacejka_curvature_factor(b_x, c_x, float(t["lambda_max"]))
    e_y = pacejka_curvature_factor(b_y, c_y, float(t["alpha_max_rad"]))
    return TyreParams(float(t["mu"]), c_x, c_y, b_x, e_x, b_y, e_y, float(t["ellipse_floor"]))


def distorted_profile(profile, mu_factor: float, stiffness_factor: float, source: str | None = None):
    """``profile`` with the friction coefficient and both cornering stiffnesses of [tyre] scaled:
    the distorted tyre parameter sets of ch. 4.7.3 (mu x2, c_alpha x1.5) and ch. 6.2.2 (mu x2.5,
    c_alpha x1.5). Unchanged (the same object) when both factors are 1."""
    if mu_factor == 1.0 and stiffness_factor == 1.0:
        return profile
    t = profile["tyre"]
    return profile.overlay({"tyre": {
        "mu": t["mu"] * mu_factor,
        "cornering_stiffness_front_npr": t["cornering_stiffness_front_npr"] * stiffness_factor,
        "cornering_stiffness_rear_npr": t["cornering_stiffness_rear_npr"] * stiffness_factor}},
        source or f"distorted tyre model (mu x{mu_factor:g}, c_alpha x{stiffness_factor:g})")


def axle_tyre_params(profile) -> dict[str, float]:
    """Single-track (axle) lateral magic formula: B, C, E and nominal axle load per axle (2.28).

    The axle stiffness is twice the wheel stiffness and the axle load twice the wheel load, so
    B and E equal the wheel values (Table B.1: c_alpha,f = 2 c_alpha,fl).
    """
    t, v = profile["tyre"], profile["vehicle"]
    fz_f, fz_r = axle_loads_static(v["mass_kg"], v["gravity_mps2"], v["l_f_m"], v["l_r_m"])
    c_y = float(t["shape_factor_lat"])
    b_f = pacejka_stiffness_factor(2.0 * t["cornering_stiffness_front_npr"], c_y, t["mu"] * fz_f)
    b_r = pacejka_stiffness_factor(2.0 * t["cornering_stiffness_rear_npr"], c_y, t["mu"] * fz_r)
    return {
        "mu": float(t["mu"]), "c_y": c_y, "fz_f": float(fz_f), "fz_r": float(fz_r),
        "b_f": float(b_f), "b_r": float(b_r),
        "e_f": float(pacejka_curvature_factor(b_f, c_y, t["alpha_max_rad"])),
        "e_r": float(pacejka_curvature_factor(b_r, c_y, t["alpha_max_rad"])),
    }
