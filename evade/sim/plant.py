"""The vehicle plant of the simulator: a two-track vehicle richer than the estimators' models.

What the estimators (ch. 4, two-track with the friction ellipse and steady-state load transfer
(2.26)-(2.31)) and the MPC (ch. 5, single track) do not model, and this plant does:

* wheel rotational dynamics, I_w omega' = T_drive - T_brake - T_roll - r F_x, so wheel speeds and
  slips arise physically from drive and brake torques;
* combined-slip tyre forces of the Magic Formula 2002 form (Pacejka, Tyre and Vehicle Dynamics,
  ch. 4.3.2): pure-slip curves with load-dependent stiffness and friction, weighted by the
  cosine functions G_xa(alpha, kappa) and G_yk(kappa, alpha) (instead of the friction ellipse);
  transient slip through first-order relaxation lengths (contact-patch lag);
* sprung-mass roll and pitch as spring/damper degrees of freedom, with the dynamic load transfer
  they cause plus the geometric (roll/pitch centre) part;
* rolling resistance (a wheel torque), aerodynamic drag, road grade, friction varying per wheel,
  normal gravity on the WGS84 ellipsoid, and positions integrated in latitude/longitude;
* kinematic steering with optional Ackermann geometry, and an optional steering compliance
  (road-wheel angle = rack angle - trail F_y,front / torsional stiffness);
* optionally, per-axle lateral tyre curves (shape factor C_y, friction scale, peak slip angle,
  hence B, C, D, E per axle) and a road bank (cross slope) with its gravity component in the
  forces, the load transfer and the IMU's specific force (docs/sim-plant.md).

Parameters come from the scenario's ``[plant]`` section, whose defaults take the thesis' Table B.1
values (via :func:`evade.profile.defaults`) and typical mid-size-sedan values for what the thesis
does not give; this module shares no code with evade.tyre / evade.vehicle.

Frames: the vehicle frame at CG is forward-left-up (ch. 4.2) and lies in the road plane; the body
b-frame is forward-right-down; Euler angles n -> b are (roll, pitch, yaw) with yaw clockwise from
north. Roll/pitch of the body are its suspension angles plus the road bank/grade (the suspension
angles are increments of the Euler angles of the road plane).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from evade.jit import kernel
from evade.sim.actuators import first_order_lag_rate, smooth_sign, steering_second_order

# ---------------------------------------------------------------------------------------------
# The plant output: one row per plant step, the interface to the sensor models (SensorSuite)
# ---------------------------------------------------------------------------------------------
WHEELS = ("fl", "fr", "rl", "rr")

PLANT_COLUMNS: tuple[str, ...] = (
    "t_sim",            # simulation time since the start [s]
    "t_gps",            # GPS time of week [s] (advances with t_sim)
    "week",             # GPS week [-] (int64 in the DataFrame)
    "t_log",            # logger clock [s] = offset + (1 + drift) t_sim (evade.sim.clock)
    "lat", "lon",       # geodetic latitude/longitude of CG, WGS84 [rad]
    "height",           # ellipsoidal height of CG [m]
    "vel_n", "vel_e", "vel_d",     # CG velocity over ground, NED [m/s]
    "roll", "pitch", "yaw",        # Euler angles n -> b (FRD), yaw clockwise from north [rad]
    "w_b_x", "w_b_y", "w_b_z",     # inertial angular rate of the body w_ib^b (FRD): what a perfect
                                   # gyro measures, INCLUDING earth rate and transport rate [rad/s]
    "wdot_b_x", "wdot_b_y", "wdot_b_z",  # d/dt of the body rate w_nb^b (FRD) [rad/s^2]
    "f_b_x", "f_b_y", "f_b_z",     # specific force at CG (FRD): what a perfect accelerometer at CG
                                   # measures: R_n^b (dv^n/dt + (2 w_ie + w_en) x v^n - g^n),
                                   # including roll/pitch and Coriolis [m/s^2]
    "v_x", "v_y",       # CG velocity in the vehicle frame (FLU, road plane) [m/s]
    "yaw_rate",         # yaw rate about the road normal, FLU (positive left) [rad/s]
    "a_x", "a_y",       # kinematic acceleration at CG in the vehicle frame (no gravity) [m/s^2]
    "steer_angle",      # front wheel steering angle (mean of the two wheels), positive left [rad]
    "steer_angle_ref",  # demanded steering angle (driver or controller) [rad]
    "accel_ref",        # demanded longitudinal acceleration (driver or controller) [m/s^2]
    "brake_pressure",   # master cylinder pressure [Pa]
    *[f"omega_{w}" for w in WHEELS],        # wheel angular speed [rad/s]
    *[f"wheel_speed_{w}" for w in WHEELS],  # wheel circumferential speed omega r_dyn [m/s]
    *[f"alpha_{w}" for w in WHEELS],        # kinematic tyre slip angle (2.11) [rad]
    *[f"lambda_{w}" for w in WHEELS],       # longitudinal slip ratio as defined in (2.8) [-]
    *[f"fz_{w}" for w in WHEELS],           # vertical tyre load [N]
    "mu",               # road friction coefficient under CG [-]
    "maneuver_active",  # manoeuvre flag as logged (bool in the DataFrame)
    "maneuver_trigger",  # the driver's manoeuvre trigger (scenario window) (bool in the DataFrame)
    "steer_angle_rack",  # front wheel angle set by the rack (mean of the two wheels) before the
                         # steering compliance: what the steering-angle sensor sees [rad]
)
COL = {c: i for i, c in enumerate(PLANT_COLUMNS)}
N_COLS = len(PLANT_COLUMNS)
# integer column constants C_<NAME> for the compiled code (numba cannot read the dict)
for _i, _c in enumerate(PLANT_COLUMNS):
    globals()["C_" + _c.upper()] = _i

# ---------------------------------------------------------------------------------------------
# State vector
# ---------------------------------------------------------------------------------------------
X_LAT, X_LON, X_H, X_YAW = 0, 1, 2, 3
X_VX, X_VY, X_R = 4, 5, 6                    # vehicle frame FLU, yaw rate positive left
X_ROLL, X_ROLL_RATE, X_PITCH, X_PITCH_RATE = 7, 8, 9, 10   # suspension roll/pitch (FRD sense)
X_OMEGA = 11                                 # 11..14 wheel speeds
X_KAPPA = 15                                 # 15..18 transient longitudinal slip kappa'
X_ALPHA = 19                                 # 19..22 transient lateral slip tan(alpha)'
X_DELTA, X_DELTA_RATE = 23, 24
X_PB = 25                                    # master cylinder pressure [Pa]
X_TDRIVE = 26                                # total drive torque at the wheels [Nm]
X_DIST = 27                                  # distance driven [m]
X_PN, X_PE = 28, 29                          # local north/east of CG from the start [m]
NX = 30

# inputs of the continuous plant (held over one integration step)
U_DELTA_IN, U_P_IN, U_T_DEM = 0, 1, 2
U_ABS = 3                                    # 3..6 ABS pressure factor per wheel
NU = 7

# auxiliary outputs of the derivative
A_FZ, A_FXW, A_FYW = 0, 4, 8
A_AX, A_AY = 12, 13
A_VXW, A_VYW = 14, 18
A_DELTA_FL, A_DELTA_FR = 22, 23
A_G, A_GRADE, A_GRADE_DOT = 24, 25, 26
A_VN, A_VE, A_VD = 27, 28, 29
A_AN, A_AE, A_AD = 30, 31, 32                # dv^n/dt
A_BANK, A_BANK_DOT = 33, 34                  # road bank [rad] and its rate [rad/s]
A_STEER_RACK = 35                            # mean front wheel angle before the compliance [rad]
N_AUX = 36

# WGS84 and earth rotation (own constants: the simulator shares no code with the estimators)
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
OMEGA_IE = 7.292115e-5
GAMMA_E = 9.7803253359          # normal gravity at the equator [m/s^2]
SOMIGLIANA_K = 0.00193185265241
GRAV_M = 0.00344978650684       # omega^2 a^2 b / GM


class PlantParams(NamedTuple):
    """All plant parameters as one flat record (SI units) for the compiled code."""

    mass_kg: float
    yaw_inertia_kgm2: float
    roll_inertia_kgm2: float
    pitch_inertia_kgm2: float
    sprung_mass_fraction: float
    l_f_m: float
    l_r_m: float
    track_front_m: float
    track_rear_m: float
    h_cg_m: float
    roll_centre_front_m: float
    roll_centre_rear_m: float
    pitch_centre_m: float
    roll_stiffness_nmprad: float
    roll_stiffness_front_share: float
    roll_damping_nmsprad: float
    pitch_stiffness_nmprad: float
    pitch_damping_nmsprad: float
    wheel_radius_m: float
    wheel_inertia_kgm2: float
    ackermann: float
    # tyre (Magic Formula 2002 form)
    fz_nominal_front_n: float
    fz_nominal_rear_n: float
    c_alpha_front_npr: float
    c_alpha_rear_npr: float
    c_lambda_front_n: float
    c_lambda_rear_n: float
    shape_cx: float
    shape_cy: float
    curv_ex_front: float
    curv_ex_rear: float
    curv_ey_front: float
    curv_ey_rear: float
    mu_load_sensitivity: float       # pDx2 = pDy2
    kx_load_exponent: float          # pKx3
    ky_load_peak: float              # pKy2
    rbx1: float
    rbx2: float
    rcx1: float
    rex1: float
    rby1: float
    rby2: float
    rby3: float
    rcy1: float
    rey1: float
    relax_long_m: float
    relax_lat_m: float
    relax_v_min_mps: float
    relax_v_low_mps: float
    # resistances
    rolling_resistance: float
    cd_area_m2: float
    air_density_kgpm3: float
    omega_eps_radps: float
    # drive and brakes
    drive_split_front: float
    engine_time_constant_s: float
    brake_gain_front_nmppa: float
    brake_gain_rear_nmppa: float
    booster_time_constant_s: float
    # steering
    steer_omega_radps: float
    steer_zeta: float
    steer_rate_max_radps: float
    # structural options (docs/sim-plant.md); the defaults leave the plant as it was
    shape_cy_front: float            # Magic Formula C_y per axle (scenario: <= 0 -> shape_cy)
    shape_cy_rear: float
    mu_y_scale_front: float          # lateral friction scale per axle (D_y), 1 = the road's mu
    mu_y_scale_rear: float
    roll_damping_front_share: float  # front share of the roll damping; < 0: the stiffness share
    steer_compliance_radpn: float    # road-wheel angle per N of front lateral force (trail / K); 0 = rigid


# ---------------------------------------------------------------------------------------------
# Earth
# ---------------------------------------------------------------------------------------------
@kernel
def earth_radii(lat: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature (R_M, R_N) of the WGS84 ellipsoid [m]."""
    s2 = math.sin(lat) ** 2
    w = math.sqrt(1.0 - WGS84_E2 * s2)
    return WGS84_A * (1.0 - WGS84_E2) / (w * w * w), WGS84_A / w


@kernel
def normal_gravity(lat: float, h: float) -> float:
    """Somigliana normal gravity with the second-order height correction [m/s^2]."""
    s2 = math.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - WGS84_E2 * s2)
    return g0 * (1.0 - 2.0 / WGS84_A * (1.0 + WGS84_F + GRAV_M - 2.0 * WGS84_F * s2) * h
                 + 3.0 / (WGS84_A * WGS84_A) * h * h)


# ---------------------------------------------------------------------------------------------
# Tyre: Magic Formula pure slip with load dependence, MF 2002 combined-slip weighting
# ---------------------------------------------------------------------------------------------
@kernel
def magic_formula(slip: float, b: float, c: float, d: float, e: float) -> float:
    """y = D sin(C atan(B s - E (B s - atan(B s)))) (Pacejka 2012, eq. 4.49)."""
    bs = b * slip
    return d * math.sin(c * math.atan(bs - e * (bs - math.atan(bs))))


@kernel
def longitudinal_force_pure(kappa: float, fz: float, fz0: float, mu: float, c_lambda: float,
                            cx: float, ex: float, p_dx2: float, p_kx3: float) -> float:
    """F_x0(kappa): friction mu (1 + p_Dx2 dfz) falls with load; slip stiffness
    K_x = c_lambda (Fz/Fz0) exp(p_Kx3 dfz) (MF 2002 K_xk form)."""
    if fz <= 0.0:
        return 0.0
    dfz = (fz - fz0) / fz0
    d = mu * (1.0 + p_dx2 * dfz) * fz
    k = c_lambda * fz / fz0 * math.exp(p_kx3 * dfz)
    return magic_formula(kappa, k / (cx * d), cx, d, ex)


@kernel
def lateral_force_pure(tan_alpha: float, fz: float, fz0: float, mu: float, c_alpha: float,
                       cy: float, ey: float, p_dy2: float, p_ky2: float) -> float:
    """F_y0(alpha): cornering stiffness saturating with load,
    K_y = p_Ky1 Fz0 sin(2 atan(Fz / (p_Ky2 Fz0))) with p_Ky1 such that K_y(Fz0) = c_alpha."""
    if fz <= 0.0:
        return 0.0
    dfz = (fz - fz0) / fz0
    d = mu * (1.0 + p_dy2 * dfz) * fz
    k = c_alpha * math.sin(2.0 * math.atan(fz / (p_ky2 * fz0))) / math.sin(2.0 * math.atan(1.0 / p_ky2))
    return magic_formula(tan_alpha, k / (cy * d), cy, d, ey)


@kernel
def weight_g_xa(tan_alpha: float, kappa: float, rbx1: float, rbx2: float, rcx1: float, rex1: float) -> float:
    """G_xa: reduction of F_x by side slip (MF 2002, Pacejka 2012 eqs. 4.E54-4.E57, S_Hxa = 0)."""
    b = rbx1 * math.cos(math.atan(rbx2 * kappa))
    ba = b * tan_alpha
    return max(math.cos(rcx1 * math.atan(ba - rex1 * (ba - math.atan(ba)))), 0.0)


@kernel
def weight_g_yk(kappa: float, tan_alpha: float, rby1: float, rby2: float, rby3: float, rcy1: float,
                rey1: float) -> float:
    """G_yk: reduction of F_y by longitudinal slip (MF 2002, Pacejka 2012 eqs. 4.E58-4.E64,
    S_Hyk = S_Vyk = 0)."""
    b = rby1 * math.cos(math.atan(rby2 * (tan_alpha - rby3)))
    bk = b * kappa
    return max(math.cos(rcy1 * math.atan(bk - rey1 * (bk - math.atan(bk)))), 0.0)


@kernel
def slip_relaxation_rate(slip_state: float, slip_velocity: float, v_roll: float, sigma: float,
                         v_min: float, v_low: float) -> float:
    """First-order contact-patch lag sigma s' + |V_x| s = -V_s (Pacejka 2012, eq. 7.11):
    the transient slip s follows -V_s/|V_x| with the relaxation length sigma.

    Low-speed treatment: the rolling speed is floored at v_min, and the relaxation length shrinks
    linearly below v_low (to 20 %), so near standstill the transient slip follows the (floored)
    kinematic slip within a few hundredths of a second and a sliding tyre's force fades as the
    sliding stops, instead of a 'wound-up' patch pushing the stopped car backwards."""
    sigma_eff = sigma * max(min(abs(v_roll) / v_low, 1.0), 0.2)
    return (-slip_velocity - max(abs(v_roll), v_min) * slip_state) / sigma_eff


def peak_curvature(stiffness: float, shape_c: float, d_peak: float, slip_peak: float) -> float:
    """Magic Formula curvature E that puts the force peak at ``slip_peak`` (B = K/(C D)): the peak
    is where C atan(...) = pi/2. Clamped to E <= 1 as the formula requires."""
    b = stiffness / (shape_c * d_peak)
    bs = b * slip_peak
    e = (bs - math.tan(math.pi / (2.0 * shape_c))) / (bs - math.atan(bs))
    return min(e, 1.0)


# ---------------------------------------------------------------------------------------------
# Vehicle body
# ---------------------------------------------------------------------------------------------
@kernel
def ackermann_angles(delta: float, ackermann: float, wheelbase: float, track: float) -> tuple[float, float]:
    """Left/right front wheel angles for the mean angle delta; ackermann = 0 parallel steering,
    1 full Ackermann geometry (the inner wheel steers more)."""
    if ackermann == 0.0 or delta == 0.0:
        return delta, delta
    t = math.tan(delta)
    half = 0.5 * ackermann * track
    return math.atan(wheelbase * t / (wheelbase - half * t)), math.atan(wheelbase * t / (wheelbase + half * t))


@kernel
def lateral_specific_force(a_y: float, g: float, grade: float, bank: float) -> float:
    """Lateral specific force along the road plane, F_y / m = a_y + g cos(grade) sin(bank): what
    the tyres carry and what rolls the body (a_y kinematic; bank > 0 rolls the road to the right)."""
    if bank == 0.0:
        return a_y
    return a_y + g * math.cos(grade) * math.sin(bank)


@kernel
def normal_gravity_factor(grade: float, bank: float) -> float:
    """Share of gravity normal to the road plane, cos(grade) cos(bank)."""
    if bank == 0.0:
        return math.cos(grade)
    return math.cos(grade) * math.cos(bank)


@kernel
def roll_moments_per_axle(p: PlantParams, roll: float, roll_rate: float) -> tuple[float, float]:
    """Suspension roll moment (spring + damper) taken by the front and the rear axle: the springs
    split by the stiffness share, the dampers by the damping share (< 0: the stiffness share)."""
    k_share = p.roll_stiffness_front_share
    if p.roll_damping_front_share < 0.0:
        roll_moment = p.roll_stiffness_nmprad * roll + p.roll_damping_nmsprad * roll_rate
        return k_share * roll_moment, (1.0 - k_share) * roll_moment
    d_share = p.roll_damping_front_share
    spring = p.roll_stiffness_nmprad * roll
    damper = p.roll_damping_nmsprad * roll_rate
    return k_share * spring + d_share * damper, (1.0 - k_share) * spring + (1.0 - d_share) * damper


@kernel
def vertical_loads(p: PlantParams, g: float, grade: float, roll: float, roll_rate: float, pitch: float,
                   pitch_rate: float, a_x: float, a_y: float, fz: np.ndarray, bank: float) -> None:
    """Tyre loads from the static axle loads on the grade and bank, the suspension moments of the
    roll and pitch degrees of freedom (spring + damper) and the geometric transfer through the
    roll and pitch centres (which acts without suspension travel). In steady state the sum equals
    the quasi-static transfer m a h_CG / l (cf. 2.29, 2.30) with the sprung mass's lateral shift
    m_s g h_roll sin(roll) added (docs/sim-plant.md). ``a_y`` is kinematic; on a banked road the
    lateral specific force a_y + g cos(grade) sin(bank) transfers the load."""
    m = p.mass_kg
    l = p.l_f_m + p.l_r_m
    f_spec_x = a_x + g * math.sin(grade)           # longitudinal specific force along the road
    f_spec_y = lateral_specific_force(a_y, g, grade, bank)
    c_normal = normal_gravity_factor(grade, bank)
    fz_front = m * g * c_normal * p.l_r_m / l
    fz_rear = m * g * c_normal * p.l_f_m / l
    d_long = (p.pitch_stiffness_nmprad * pitch + p.pitch_damping_nmsprad * pitch_rate
              + m * f_spec_x * p.pitch_centre_m) / l
    fz_front -= d_long
    fz_rear += d_long
    m_roll_f, m_roll_r = roll_moments_per_axle(p, roll, roll_rate)
    d_lat_f = (m_roll_f + m * p.l_r_m / l * f_spec_y * p.roll_centre_front_m) / p.track_front_m
    d_lat_r = (m_roll_r + m * p.l_f_m / l * f_spec_y * p.roll_centre_rear_m) / p.track_rear_m
    # positive roll (right side down) and a left turn (a_y > 0) load the right wheels
    fz[0] = max(0.5 * fz_front - d_lat_f, 0.0)
    fz[1] = max(0.5 * fz_front + d_lat_f, 0.0)
    fz[2] = max(0.5 * fz_rear - d_lat_r, 0.0)
    fz[3] = max(0.5 * fz_rear + d_lat_r, 0.0)


@kernel
def tyre_forces_wheel_frame(i: int, x: np.ndarray, p: PlantParams, mu4: np.ndarray,
                            fz: np.ndarray) -> tuple[float, float]:
    """Tyre forces of wheel ``i`` in its wheel frame (F_x, F_y) from its transient slips (states)
    and load: pure-slip Magic Formula curves (lateral: C_y and the friction scale of its axle),
    weighted for combined slip (MF 2002)."""
    front = i < 2
    kap = x[X_KAPPA + i]
    tal = x[X_ALPHA + i]
    fz0 = p.fz_nominal_front_n if front else p.fz_nominal_rear_n
    fx0 = longitudinal_force_pure(kap, fz[i], fz0, mu4[i], p.c_lambda_front_n if front else p.c_lambda_rear_n,
                                  p.shape_cx, p.curv_ex_front if front else p.curv_ex_rear,
                                  p.mu_load_sensitivity, p.kx_load_exponent)
    mu_y = mu4[i] * (p.mu_y_scale_front if front else p.mu_y_scale_rear)
    fy0 = lateral_force_pure(tal, fz[i], fz0, mu_y, p.c_alpha_front_npr if front else p.c_alpha_rear_npr,
                             p.shape_cy_front if front else p.shape_cy_rear,
                             p.curv_ey_front if front else p.curv_ey_rear,
                             p.mu_load_sensitivity, p.ky_load_peak)
    fxw = weight_g_xa(tal, kap, p.rbx1, p.rbx2, p.rcx1, p.rex1) * fx0
    fyw = weight_g_yk(kap, tal, p.rby1, p.rby2, p.rby3, p.rcy1, p.rey1) * fy0
    return fxw, fyw


@kernel
def steer_compliance_angle(x: np.ndarray, p: PlantParams, mu4: np.ndarray, fz: np.ndarray) -> float:
    """Road-wheel angle lost in the steering's torsional compliance: the aligning moment of the
    front lateral forces about the kingpins, trail (F_y,fl + F_y,fr), twists the column of
    stiffness K: delta_c = (trail / K) F_y,front (positive F_y steers the wheels back). The forces
    come from the transient slip states, so there is no algebraic loop."""
    if p.steer_compliance_radpn == 0.0:
        return 0.0
    _, fy_fl = tyre_forces_wheel_frame(0, x, p, mu4, fz)
    _, fy_fr = tyre_forces_wheel_frame(1, x, p, mu4, fz)
    return p.steer_compliance_radpn * (fy_fl + fy_fr)


@kernel
def wheel_force_and_slip_rates(i: int, x: np.ndarray, p: PlantParams, mu4: np.ndarray, fz: np.ndarray,
                               d_fl: float, d_fr: float, dx: np.ndarray,
                               aux: np.ndarray) -> tuple[float, float, float, float]:
    """Tyre forces of wheel ``i`` (fl, fr, rl, rr) in the vehicle frame and the wheel's position
    from CG, (fx, fy, px, py); fills its transient slip rates in ``dx`` and its wheel-frame
    velocities and forces in ``aux``."""
    vx, vy, r = x[X_VX], x[X_VY], x[X_R]
    rw = p.wheel_radius_m
    front = i < 2
    left = i % 2 == 0
    px = p.l_f_m if front else -p.l_r_m
    half = 0.5 * (p.track_front_m if front else p.track_rear_m)
    py = half if left else -half
    di = (d_fl if left else d_fr) if front else 0.0
    cd, sd = math.cos(di), math.sin(di)
    # velocity of the wheel centre (vehicle frame), then in the wheel frame
    vwx = vx - r * py
    vwy = vy + r * px
    vxw = vwx * cd + vwy * sd
    vyw = -vwx * sd + vwy * cd
    aux[A_VXW + i] = vxw
    aux[A_VYW + i] = vyw
    omega = x[X_OMEGA + i]
    # transient slips (relaxation lengths)
    dx[X_KAPPA + i] = slip_relaxation_rate(x[X_KAPPA + i], vxw - omega * rw, vxw, p.relax_long_m,
                                           p.relax_v_min_mps, p.relax_v_low_mps)
    dx[X_ALPHA + i] = slip_relaxation_rate(x[X_ALPHA + i], vyw, vxw, p.relax_lat_m, p.relax_v_min_mps,
                                           p.relax_v_low_mps)
    fxw, fyw = tyre_forces_wheel_frame(i, x, p, mu4, fz)
    aux[A_FXW + i] = fxw
    aux[A_FYW + i] = fyw
    return fxw * cd - fyw * sd, fxw * sd + fyw * cd, px, py


@kernel
def wheel_spin_rate(i: int, x: np.ndarray, p: PlantParams, u: np.ndarray, fz_i: float, fxw: float) -> float:
    """omega' of wheel ``i``: I_w omega' = T_drive - T_brake - T_roll - r F_x, with the drive
    torque split by open differentials, the ABS-modulated brake and rolling resistance."""
    front = i < 2
    omega = x[X_OMEGA + i]
    rw = p.wheel_radius_m
    split = p.drive_split_front if front else 1.0 - p.drive_split_front
    t_dr = 0.5 * split * x[X_TDRIVE]
    k_b = p.brake_gain_front_nmppa if front else p.brake_gain_rear_nmppa
    t_br = k_b * x[X_PB] * u[U_ABS + i] * smooth_sign(omega, p.omega_eps_radps)
    t_rr = p.rolling_resistance * fz_i * rw * smooth_sign(omega, p.omega_eps_radps)
    return (t_dr - t_br - t_rr - rw * fxw) / p.wheel_inertia_kgm2


@kernel
def body_rates(x: np.ndarray, p: PlantParams, fx_sum: float, fy_sum: float, mz_sum: float, g: float,
               grade: float, dx: np.ndarray, aux: np.ndarray, bank: float) -> tuple[float, float, float, float]:
    """Newton-Euler in the road plane (vehicle frame FLU) with aerodynamic drag, the grade and the
    bank (gravity along the road plane, g^v = g (-sin grade, -cos grade sin bank)):
    fills vx', vy', r' and the accelerations a_x, a_y; returns (vx', vy', a_x, a_y)."""
    m = p.mass_kg
    vx, vy, r = x[X_VX], x[X_VY], x[X_R]
    f_aero = 0.5 * p.air_density_kgpm3 * p.cd_area_m2 * vx * abs(vx)
    dvx = r * vy + (fx_sum - f_aero) / m - g * math.sin(grade)
    dvy = -r * vx + fy_sum / m
    if bank != 0.0:
        dvy -= g * math.cos(grade) * math.sin(bank)
    dr = mz_sum / p.yaw_inertia_kgm2
    a_x = dvx - r * vy
    a_y = dvy + r * vx
    dx[X_VX] = dvx
    dx[X_VY] = dvy
    dx[X_R] = dr
    aux[A_AX] = a_x
    aux[A_AY] = a_y
    return dvx, dvy, a_x, a_y


@kernel
def suspension_rates(x: np.ndarray, p: PlantParams, a_x: float, a_y: float, g: float, grade: float,
                     dx: np.ndarray, bank: float) -> None:
    """Sprung-mass roll and pitch as spring/damper degrees of freedom about the roll and pitch
    centres (FRD sense: roll right side down, pitch nose up). Roll: I_x phi'' = m_s h_roll
    (f_y cos phi + g_n sin phi) - K phi - D phi', with f_y the lateral specific force and g_n the
    gravity normal to the road (on a level road a_y and g)."""
    m = p.mass_kg
    ms = p.sprung_mass_fraction * m
    h_roll = p.h_cg_m - 0.5 * (p.roll_centre_front_m + p.roll_centre_rear_m)
    h_pitch = p.h_cg_m - p.pitch_centre_m
    roll, pitch = x[X_ROLL], x[X_PITCH]
    f_y = lateral_specific_force(a_y, g, grade, bank)
    g_n = g if bank == 0.0 else g * normal_gravity_factor(grade, bank)
    dx[X_ROLL] = x[X_ROLL_RATE]
    dx[X_ROLL_RATE] = (ms * h_roll * (f_y * math.cos(roll) + g_n * math.sin(roll))
                       - p.roll_stiffness_nmprad * roll - p.roll_damping_nmsprad * x[X_ROLL_RATE]) / p.roll_inertia_kgm2
    f_spec_x = a_x + g * math.sin(grade)
    dx[X_PITCH] = x[X_PITCH_RATE]
    dx[X_PITCH_RATE] = (ms * h_pitch * (f_spec_x * math.cos(pitch) + g * math.sin(pitch))
                        - p.pitch_stiffness_nmprad * pitch - p.pitch_damping_nmsprad * x[X_PITCH_RATE]) / p.pitch_inertia_kgm2


@kernel
def road_terms_and_position_rates(x: np.ndarray, g: float, grade: float, grade_dot: float, bank: float,
                                  bank_dot: float, vn: float, ve: float, vd: float, yaw_dot: float,
                                  speed: float, dx: np.ndarray, aux: np.ndarray) -> None:
    """The part :func:`navigation_rates` and :func:`navigation_rates_banked` share: the road's
    gravity, grade and bank into ``aux``; latitude/longitude/height rates on the WGS84 ellipsoid
    from the NED ground velocity, heading rate, distance driven and the local N/E position rates."""
    aux[A_G] = g
    aux[A_GRADE] = grade
    aux[A_GRADE_DOT] = grade_dot
    aux[A_BANK] = bank
    aux[A_BANK_DOT] = bank_dot
    lat, h = x[X_LAT], x[X_H]
    r_m, r_n = earth_radii(lat)
    dx[X_LAT] = vn / (r_m + h)
    dx[X_LON] = ve / ((r_n + h) * math.cos(lat))
    dx[X_H] = -vd
    dx[X_YAW] = yaw_dot
    dx[X_DIST] = speed
    dx[X_PN] = vn
    dx[X_PE] = ve


@kernel
def navigation_rates(x: np.ndarray, g: float, grade: float, grade_slope: float, dvx: float, dvy: float,
                     dx: np.ndarray, aux: np.ndarray) -> None:
    """Kinematics: heading rate from the yaw rate about the road normal, ground velocity and its
    rate in NED, latitude/longitude/height rates on the WGS84 ellipsoid, distance driven."""
    yaw = x[X_YAW]
    vx, vy, r = x[X_VX], x[X_VY], x[X_R]
    cg, sg = math.cos(grade), math.sin(grade)
    cy, sy = math.cos(yaw), math.sin(yaw)
    speed = math.sqrt(vx * vx + vy * vy)
    grade_dot = grade_slope * speed
    yaw_dot = -r / cg
    vn = cy * cg * vx + sy * vy
    ve = sy * cg * vx - cy * vy
    vd = -sg * vx
    aux[A_VN], aux[A_VE], aux[A_VD] = vn, ve, vd
    aux[A_AN] = -sy * yaw_dot * cg * vx - cy * sg * grade_dot * vx + cy * cg * dvx + cy * yaw_dot * vy + sy * dvy
    aux[A_AE] = cy * yaw_dot * cg * vx - sy * sg * grade_dot * vx + sy * cg * dvx + sy * yaw_dot * vy - cy * dvy
    aux[A_AD] = -cg * grade_dot * vx - sg * dvx
    road_terms_and_position_rates(x, g, grade, grade_dot, 0.0, 0.0, vn, ve, vd, yaw_dot, speed, dx, aux)


@kernel
def road_yaw_rate(r: float, grade: float, grade_dot: float, bank: float) -> float:
    """psi' of the road plane's ZYX Euler angles (bank, grade, yaw) from the yaw rate about the
    road normal: omega_z = -grade' sin(bank) + psi' cos(bank) cos(grade) = -r (FRD)."""
    return (-r + grade_dot * math.sin(bank)) / (math.cos(bank) * math.cos(grade))


@kernel
def navigation_rates_banked(x: np.ndarray, g: float, grade: float, grade_slope: float, bank: float,
                            bank_slope: float, dvx: float, dvy: float, dx: np.ndarray, aux: np.ndarray) -> None:
    """:func:`navigation_rates` on a road with bank and grade: v^n = R v^r and
    dv^n/dt = R (dv^r/dt + w^r x v^r), R the road plane's DCM (FRD -> NED, Euler angles bank,
    grade, yaw), v^r = (v_x, -v_y, 0) and w^r its angular rate from the Euler rates (ZYX)."""
    yaw = x[X_YAW]
    vx, vy, r = x[X_VX], x[X_VY], x[X_R]
    speed = math.sqrt(vx * vx + vy * vy)
    grade_dot = grade_slope * speed
    bank_dot = bank_slope * speed
    yaw_dot = road_yaw_rate(r, grade, grade_dot, bank)
    R = dcm_b_to_n(bank, grade, yaw)
    w_x = bank_dot - yaw_dot * math.sin(grade)
    w_y = grade_dot * math.cos(bank) + yaw_dot * math.sin(bank) * math.cos(grade)
    # FRD road frame: v = (vx, -vy, 0), w_z = -r; acceleration dv/dt + w x v
    a_rx = dvx - r * vy
    a_ry = -(dvy + r * vx)
    a_rz = -w_x * vy - w_y * vx
    vn = R[0, 0] * vx - R[0, 1] * vy
    ve = R[1, 0] * vx - R[1, 1] * vy
    vd = R[2, 0] * vx - R[2, 1] * vy
    aux[A_VN], aux[A_VE], aux[A_VD] = vn, ve, vd
    aux[A_AN] = R[0, 0] * a_rx + R[0, 1] * a_ry + R[0, 2] * a_rz
    aux[A_AE] = R[1, 0] * a_rx + R[1, 1] * a_ry + R[1, 2] * a_rz
    aux[A_AD] = R[2, 0] * a_rx + R[2, 1] * a_ry + R[2, 2] * a_rz
    road_terms_and_position_rates(x, g, grade, grade_dot, bank, bank_dot, vn, ve, vd, yaw_dot, speed, dx, aux)


@kernel
def actuator_rates(x: np.ndarray, p: PlantParams, u: np.ndarray, dx: np.ndarray) -> None:
    """EPS second-order element with rate limit (2.34), booster and engine first-order lags (2.35)."""
    dx[X_DELTA], dx[X_DELTA_RATE] = steering_second_order(x[X_DELTA], x[X_DELTA_RATE], u[U_DELTA_IN],
                                                          p.steer_omega_radps, p.steer_zeta, p.steer_rate_max_radps)
    dx[X_PB] = first_order_lag_rate(x[X_PB], u[U_P_IN], p.booster_time_constant_s)
    dx[X_TDRIVE] = first_order_lag_rate(x[X_TDRIVE], u[U_T_DEM], p.engine_time_constant_s)


@kernel
def plant_derivative(x: np.ndarray, p: PlantParams, u: np.ndarray, mu4: np.ndarray, grade: float,
                     grade_slope: float, bank: float, bank_slope: float, a_prev: np.ndarray, dx: np.ndarray,
                     aux: np.ndarray) -> None:
    """dx/dt of the plant state for held inputs ``u``; fills ``aux`` (forces, loads, accelerations).

    ``grade_slope``, ``bank_slope`` are d(grade)/d(distance), d(bank)/d(distance) [rad/m];
    ``a_prev`` the vehicle-frame accelerations of the previous step, used only for the geometric
    (roll/pitch-centre) part of the load transfer to avoid an algebraic loop (one step, 2 ms, of
    lag)."""
    g = normal_gravity(x[X_LAT], x[X_H])
    fz = aux[A_FZ:A_FZ + 4]
    vertical_loads(p, g, grade, x[X_ROLL], x[X_ROLL_RATE], x[X_PITCH], x[X_PITCH_RATE],
                   a_prev[0], a_prev[1], fz, bank)
    d_fl, d_fr = ackermann_angles(x[X_DELTA], p.ackermann, p.l_f_m + p.l_r_m, p.track_front_m)
    aux[A_STEER_RACK] = 0.5 * (d_fl + d_fr)
    if p.steer_compliance_radpn != 0.0:
        d_c = steer_compliance_angle(x, p, mu4, fz)
        d_fl -= d_c
        d_fr -= d_c
    aux[A_DELTA_FL] = d_fl
    aux[A_DELTA_FR] = d_fr
    fx_sum = 0.0
    fy_sum = 0.0
    mz_sum = 0.0
    for i in range(4):
        fxi, fyi, px, py = wheel_force_and_slip_rates(i, x, p, mu4, fz, d_fl, d_fr, dx, aux)
        fx_sum += fxi
        fy_sum += fyi
        mz_sum += px * fyi - py * fxi
        dx[X_OMEGA + i] = wheel_spin_rate(i, x, p, u, fz[i], aux[A_FXW + i])
    dvx, dvy, a_x, a_y = body_rates(x, p, fx_sum, fy_sum, mz_sum, g, grade, dx, aux, bank)
    suspension_rates(x, p, a_x, a_y, g, grade, dx, bank)
    if bank == 0.0 and bank_slope == 0.0:
        navigation_rates(x, g, grade, grade_slope, dvx, dvy, dx, aux)
    else:
        navigation_rates_banked(x, g, grade, grade_slope, bank, bank_slope, dvx, dvy, dx, aux)
    actuator_rates(x, p, u, dx)



# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------
@kernel
def slip_ratio_2_8(v_wheel: float, v_free: float) -> float:
    """Longitudinal slip ratio (2.8): 1 - v_free/v_w when driving (v_w >= v_free), v_w/v_free - 1
    when braking; 0 when both speeds are below 0.1 m/s (undefined at rest)."""
    if abs(v_wheel) < 0.1 and abs(v_free) < 0.1:
        return 0.0
    if abs(v_wheel) < 1e-9 or abs(v_free) < 1e-9:
        return -1.0 if abs(v_wheel) < abs(v_free) else 1.0    # locked / spinning on the spot
    if v_wheel - v_free >= 0.0:
        return 1.0 - v_free / v_wheel
    return v_wheel / v_free - 1.0


@kernel
def slip_angle_2_11(vxw: float, vyw: float) -> float:
    """Tyre side-slip angle (2.11), alpha = -atan(v_y^w / v_x^w); 0 below 0.1 m/s."""
    if abs(vxw) < 0.1:
        return 0.0
    return -math.atan(vyw / abs(vxw))


@kernel
def dcm_b_to_n(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_b^n = R_z(yaw) R_y(pitch) R_x(roll) (app. C, C.1 transposed).

    The same formula as evade.geo.dcm_from_euler, written again on purpose: the simulator keeps its own
    math (geodesy, rotations) so that a wrong formula in evade.geo cannot hide itself in a
    simulated drive that the estimators, which use evade.geo, are then tested against."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    R = np.empty((3, 3))
    R[0, 0] = cy * cp
    R[0, 1] = cy * sp * sr - sy * cr
    R[0, 2] = cy * sp * cr + sy * sr
    R[1, 0] = sy * cp
    R[1, 1] = sy * sp * sr + cy * cr
    R[1, 2] = sy * sp * cr - cy * sr
    R[2, 0] = -sp
    R[2, 1] = cp * sr
    R[2, 2] = cp * cr
    return R


@kernel
def plant_output_row(x: np.ndarray, dx: np.ndarray, aux: np.ndarray, p: PlantParams, mu_cg: float,
                     t_sim: float, steer_ref: float, accel_ref: float, active: float, trigger: float,
                     row: np.ndarray) -> None:
    """One PLANT_COLUMNS row from the state, its derivative and the auxiliary outputs
    (the clock columns t_gps, week, t_log are filled afterwards by evade.sim.clock)."""
    lat, h, yaw = x[X_LAT], x[X_H], x[X_YAW]
    vx, vy, r = x[X_VX], x[X_VY], x[X_R]
    grade, grade_dot = aux[A_GRADE], aux[A_GRADE_DOT]
    bank, bank_dot = aux[A_BANK], aux[A_BANK_DOT]
    roll = x[X_ROLL]
    pitch = grade + x[X_PITCH]
    roll_d = x[X_ROLL_RATE]
    pitch_d = grade_dot + x[X_PITCH_RATE]
    cg = math.cos(grade)
    yaw_d = -r / cg
    # second derivatives of the Euler angles (grade and bank piecewise linear in distance)
    roll_dd = dx[X_ROLL_RATE]
    speed = max(math.sqrt(vx * vx + vy * vy), 1e-9)
    speed_d = (vx * dx[X_VX] + vy * dx[X_VY]) / speed
    pitch_dd = dx[X_PITCH_RATE] + (grade_dot / speed) * speed_d
    yaw_dd = -dx[X_R] / cg - r * math.sin(grade) * grade_dot / (cg * cg)
    if bank != 0.0 or bank_dot != 0.0:
        roll += bank
        roll_d += bank_dot
        roll_dd += (bank_dot / speed) * speed_d
        yaw_d = dx[X_YAW]
        # psi' = N / D with N = -r + grade' sin(bank), D = cos(bank) cos(grade)
        n_d = -dx[X_R] + (grade_dot / speed) * speed_d * math.sin(bank) + grade_dot * math.cos(bank) * bank_dot
        d_d = -math.sin(bank) * bank_dot * cg - math.cos(bank) * math.sin(grade) * grade_dot
        yaw_dd = (n_d - yaw_d * d_d) / (math.cos(bank) * cg)
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    # body rate w_nb^b from the Euler rates (ZYX) and its time derivative
    wx = roll_d - yaw_d * sp
    wy = pitch_d * cr + yaw_d * sr * cp
    wz = -pitch_d * sr + yaw_d * cr * cp
    wdx = roll_dd - yaw_dd * sp - yaw_d * cp * pitch_d
    wdy = (pitch_dd * cr - pitch_d * sr * roll_d + yaw_dd * sr * cp + yaw_d * cr * cp * roll_d
           - yaw_d * sr * sp * pitch_d)
    wdz = (-pitch_dd * sr - pitch_d * cr * roll_d + yaw_dd * cr * cp - yaw_d * sr * cp * roll_d
           - yaw_d * cr * sp * pitch_d)
    R = dcm_b_to_n(roll, pitch, yaw)
    vn, ve, vd = aux[A_VN], aux[A_VE], aux[A_VD]
    r_m, r_n = earth_radii(lat)
    # earth rate and transport rate in n (NED)
    wie_n = OMEGA_IE * math.cos(lat)
    wie_d = -OMEGA_IE * math.sin(lat)
    wen_n = ve / (r_n + h)
    wen_e = -vn / (r_m + h)
    wen_d = -ve * math.tan(lat) / (r_n + h)
    win_n, win_e, win_d = wie_n + wen_n, wen_e, wie_d + wen_d
    # inertial rate of the body: w_ib^b = w_nb^b + R_n^b w_in^n
    row[C_W_B_X] = wx + R[0, 0] * win_n + R[1, 0] * win_e + R[2, 0] * win_d
    row[C_W_B_Y] = wy + R[0, 1] * win_n + R[1, 1] * win_e + R[2, 1] * win_d
    row[C_W_B_Z] = wz + R[0, 2] * win_n + R[1, 2] * win_e + R[2, 2] * win_d
    row[C_WDOT_B_X] = wdx
    row[C_WDOT_B_Y] = wdy
    row[C_WDOT_B_Z] = wdz
    # specific force: f^n = dv^n/dt + (2 w_ie + w_en) x v^n - g^n, rotated into b
    cn, ce, cd = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d
    fn = aux[A_AN] + (ce * vd - cd * ve)
    fe = aux[A_AE] + (cd * vn - cn * vd)
    fd = aux[A_AD] + (cn * ve - ce * vn) - aux[A_G]
    row[C_F_B_X] = R[0, 0] * fn + R[1, 0] * fe + R[2, 0] * fd
    row[C_F_B_Y] = R[0, 1] * fn + R[1, 1] * fe + R[2, 1] * fd
    row[C_F_B_Z] = R[0, 2] * fn + R[1, 2] * fe + R[2, 2] * fd
    row[C_T_SIM] = t_sim
    row[C_LAT] = lat
    row[C_LON] = x[X_LON]
    row[C_HEIGHT] = h
    row[C_VEL_N] = vn
    row[C_VEL_E] = ve
    row[C_VEL_D] = vd
    row[C_ROLL] = roll
    row[C_PITCH] = pitch
    row[C_YAW] = math.atan2(math.sin(yaw), math.cos(yaw))
    row[C_V_X] = vx
    row[C_V_Y] = vy
    row[C_YAW_RATE] = r
    row[C_A_X] = aux[A_AX]
    row[C_A_Y] = aux[A_AY]
    row[C_STEER_ANGLE] = 0.5 * (aux[A_DELTA_FL] + aux[A_DELTA_FR])
    row[C_STEER_ANGLE_REF] = steer_ref
    row[C_ACCEL_REF] = accel_ref
    row[C_BRAKE_PRESSURE] = x[X_PB]
    rw = p.wheel_radius_m
    for i in range(4):
        om = x[X_OMEGA + i]
        row[C_OMEGA_FL + i] = om
        row[C_WHEEL_SPEED_FL + i] = om * rw
        row[C_ALPHA_FL + i] = slip_angle_2_11(aux[A_VXW + i], aux[A_VYW + i])
        row[C_LAMBDA_FL + i] = slip_ratio_2_8(om * rw, aux[A_VXW + i])
        row[C_FZ_FL + i] = aux[A_FZ + i]
    row[C_MU] = mu_cg
    row[C_MANEUVER_ACTIVE] = active
    row[C_MANEUVER_TRIGGER] = trigger
    row[C_STEER_ANGLE_RACK] = aux[A_STEER_RACK]


@kernel
def mechanical_energy(x: np.ndarray, p: PlantParams, g: float) -> float:
    """Kinetic energy of the body (translation, yaw, roll, pitch), rotational energy of the wheels
    and the potential energy of the suspension springs [J] (level road, height excluded)."""
    m = p.mass_kg
    ms = p.sprung_mass_fraction * m
    h_roll = p.h_cg_m - 0.5 * (p.roll_centre_front_m + p.roll_centre_rear_m)
    h_pitch = p.h_cg_m - p.pitch_centre_m
    e = 0.5 * m * (x[X_VX] ** 2 + x[X_VY] ** 2) + 0.5 * p.yaw_inertia_kgm2 * x[X_R] ** 2
    e += 0.5 * p.roll_inertia_kgm2 * x[X_ROLL_RATE] ** 2 + 0.5 * p.pitch_inertia_kgm2 * x[X_PITCH_RATE] ** 2
    e += 0.5 * p.roll_stiffness_nmprad * x[X_ROLL] ** 2 + ms * g * h_roll * (math.cos(x[X_ROLL]) - 1.0)
    e += 0.5 * p.pitch_stiffness_nmprad * x[X_PITCH] ** 2 + ms * g * h_pitch * (math.cos(x[X_PITCH]) - 1.0)
    for i in range(4):
        e += 0.5 * p.wheel_inertia_kgm2 * x[X_OMEGA + i] ** 2
    return e


def initial_state(lat: float, lon: float, height: float, yaw: float, speed: float, p: PlantParams) -> np.ndarray:
    """Steady straight driving at ``speed``: wheels rolling freely, no slip, springs at rest."""
    x = np.zeros(NX)
    x[X_LAT], x[X_LON], x[X_H], x[X_YAW] = lat, lon, height, yaw
    x[X_VX] = speed
    x[X_OMEGA:X_OMEGA + 4] = speed / p.wheel_radius_m
    return x
