"""Vehicle-motion aiding of the error-state filter (evade, beyond the thesis; issue 16).

The car tells the filter more than GNSS does: its rear (non-driven) wheels roll along the body
x axis, and its rear axle does not move sideways or vertically except by sideslip. All three are
one measurement of the body-frame velocity of the rear-axle centre,

    v_ra^b = R_b^n,T v^n + w* x r_ra^b                                              (A.1)

(r_ra^b the lever arm IMU -> rear-axle centre, w* the bias-compensated rate; the earth rate's
share of w*, below 1e-4 m/s at a lever arm of 1.5 m, is neglected), whose rows are

    wheel speed    y_x = (v_rl + v_rr) / 2 = (1 + s_w) v_ra,x                        (A.2)
    non-holonomic  y_y = 0 = v_ra,y,  y_z = 0 = v_ra,z                               (A.3)
    zero velocity  y = 0 = v_ra^b (all three rows, standstill)                      (A.4)

with s_w the rear-axle scale factor (the effective rolling radius unknown to 1-2 %), a random-walk
state E_SW of the error state (evade.nav.eskf). The mean of the two rear wheels is the axle centre's
speed in a turn as well (v_rl,rr = v_x +- w_z t_r / 2 in the FRD b-frame, w_z > 0 turning right). Error definition as in
evade.nav.eskf (estimate = truth + error); the Jacobian of (A.1)-(A.2) at the estimate is

    H = [0  (1+s) R^T  (1+s) R^T [v^n x]  0  (1+s) [r_ra x]  v_ra,x]    (wheel row)
    H = [0        R^T        R^T [v^n x]  0        [r_ra x]  0     ]    (NHC/ZUPT rows)

(columns E_POS, E_VEL, E_ATT, E_BA, E_BW, E_SW; tests/nav/test_aid.py checks it by finite
differences). The prediction is extrapolated from the filter step t_k to the CAN sample's time by
the body acceleration (as the GNSS residuals are, evade.nav.eskf).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

import numpy as np
import pandas as pd

from evade.geo import dcm_from_quat, normal_gravity, skew
from evade.nav.eskf import (E_ATT, E_BW, E_SW, E_VEL, N_ERR, UpdateWork, correct_state, innovation_nis_into,
                             kalman_update_into, n_err_of, propagate_block, repropagate, update_work)
from evade.nav.ins import I_HEIGHT, I_LAT, I_Q, I_SW, I_VEL, U_F, U_W, compensate_imu
from evade.jit import kernel
from evade.linalg import copy_matrix_into
from evade.runlog import RunLog

# the measurement blocks of a vehicle update, in the order of VehicleUpdate.nis_blocks / .accepted
A_WHEEL, A_NHC = 0, 1


@kernel
def rear_axle_velocity_b(x: np.ndarray, w_star_b: np.ndarray, r_ra_b: np.ndarray) -> np.ndarray:
    """Body-frame velocity of the rear-axle centre v_ra^b = R^T v^n + w* x r_ra (A.1)."""
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    return r.T @ x[I_VEL:I_VEL + 3] + np.cross(w_star_b, r_ra_b)


@kernel
def wheel_scale_of(x: np.ndarray) -> float:
    """The state's wheel-speed scale factor s_w (0 without the state)."""
    return x[I_SW] if x.shape[0] > I_SW else 0.0


@kernel
def vehicle_velocity_prediction(x: np.ndarray, w_star_b: np.ndarray, r_ra_b: np.ndarray, acc_b: np.ndarray,
                                tau_s: float, scaled: bool) -> np.ndarray:
    """h(x) of (A.2)-(A.4): v_ra^b extrapolated by acc_b tau, its x row times (1 + s_w) when
    ``scaled`` (the wheel-speed row; not at a zero-velocity update)."""
    v = rear_axle_velocity_b(x, w_star_b, r_ra_b) + acc_b * tau_s
    if scaled:
        v[0] *= 1.0 + wheel_scale_of(x)
    return v


@kernel
def vehicle_velocity_jacobian(x: np.ndarray, w_star_b: np.ndarray, r_ra_b: np.ndarray, scaled: bool) -> np.ndarray:
    """Rows of H for (A.2)-(A.4) (module docstring); 3 x n_err."""
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    rt = np.ascontiguousarray(r.T)
    H = np.zeros((3, n_err_of(x)))
    H[:, E_VEL:E_VEL + 3] = rt
    H[:, E_ATT:E_ATT + 3] = rt @ skew(x[I_VEL:I_VEL + 3].copy())
    H[:, E_BW:E_BW + 3] = skew(r_ra_b)
    if scaled and H.shape[1] > N_ERR:
        v_x = rear_axle_velocity_b(x, w_star_b, r_ra_b)[0]
        for j in range(H.shape[1]):
            H[0, j] *= 1.0 + x[I_SW]
        H[0, E_SW] = v_x
    return H


@kernel
def body_acceleration(x: np.ndarray, u: np.ndarray, gravity_mps2: float) -> np.ndarray:
    """Kinematic acceleration in the b-frame, a^b = f* + R^T g^n (the IMU point; rotation terms dropped)."""
    f_s, _ = compensate_imu(u[U_F:U_F + 3].copy(), u[U_W:U_W + 3].copy(), x)
    r = dcm_from_quat(x[I_Q:I_Q + 4].copy())
    return f_s + gravity_mps2 * r[2, :]


class VehicleMeasurement(NamedTuple):
    """One vehicle-motion measurement as :func:`vehicle_update` uses it (a typed tuple in numba)."""

    y: np.ndarray            # (3,) measured v_ra^b: [wheel speed or 0, 0, 0] [m/s]
    var: np.ndarray          # (3,) variances of the rows [m^2/s^2]
    use_wheel: bool          # row 0 is the wheel speed (A.2), scaled by 1 + s_w
    use_nhc: bool            # rows 1, 2 are the non-holonomic constraint (A.3)
    zupt: bool               # all three rows are a zero-velocity update (A.4)
    tau_s: float             # t_measurement - t_k >= 0
    gravity_mps2: float      # normal gravity at the state
    gate_1dof: float         # chi-square gate of the wheel row
    gate_2dof: float         # chi-square gate of the NHC rows
    gate_3dof: float         # chi-square gate of the zero-velocity update


class VehicleUpdate(NamedTuple):
    """Result of :func:`vehicle_update`."""

    dx: np.ndarray           # error-state estimate, zero when nothing is used
    P: np.ndarray            # a-posteriori covariance
    innov: np.ndarray        # (3,) residuals h(x) - y (NaN for rows not formed)
    nis_blocks: np.ndarray   # (2,) NIS of the wheel row / NHC (or ZUPT) rows, offsets A_*
    accepted: np.ndarray     # (2,) 1 where the block passed its gate
    n_used: int              # measurement rows used


def vehicle_update(x: np.ndarray, P: np.ndarray, u: np.ndarray, r_ra_b: np.ndarray,
                   meas: VehicleMeasurement) -> VehicleUpdate:
    """Residuals, Jacobian, chi-square gates and the Joseph update of one vehicle-motion
    measurement at the filter step (x, P, raw IMU sample u). Blocks: the wheel row (1 dof) and the
    NHC rows (2 dof) are gated separately; a zero-velocity update is one 3-dof block (A_NHC).

    The compiled kernel returns a plain tuple and the named one is built here: numba boxes a
    returned NamedTuple by unpickling its class in Python on every call, and a Ctrl-C landing in
    that unpickling makes numba's wrapper call a NULL class (a segmentation fault instead of
    "evade: interrupted"; tests/robust/test_interrupts.py, found with a core dump)."""
    return VehicleUpdate(*_vehicle_update(x, P, u, r_ra_b, meas))


class VehicleWork(NamedTuple):
    """Scratch arrays and results of :func:`vehicle_update_into` (:func:`vehicle_work`), allocated
    once per block of CAN rows instead of per row."""

    h: np.ndarray        # (3,) h(x) of (A.2)-(A.4)
    H: np.ndarray        # (3, n) its Jacobian
    dy: np.ndarray       # (3,) h(x) - y
    R: np.ndarray        # (3, 3) diag of the rows' variances, for the blocks' gates
    Hm: np.ndarray       # (3, n) the rows used, then
    Rm: np.ndarray       # (3, 3) their variances
    dym: np.ndarray      # (3,) and residuals
    innov: np.ndarray    # (3,) VehicleUpdate.innov
    nis_b: np.ndarray    # (2,) VehicleUpdate.nis_blocks
    acc: np.ndarray      # (2,) VehicleUpdate.accepted
    dx: np.ndarray       # (n,) VehicleUpdate.dx
    P: np.ndarray        # (n, n) VehicleUpdate.P
    upd: UpdateWork      # the gates' and the update's scratch, 3 rows


@kernel
def vehicle_work(n_err: int) -> VehicleWork:
    return VehicleWork(np.empty(3), np.empty((3, n_err)), np.empty(3), np.empty((3, 3)), np.empty((3, n_err)),
                       np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(2), np.empty(2, np.int64), np.empty(n_err),
                       np.empty((n_err, n_err)), update_work(3, n_err))


@kernel
def _vehicle_update(x: np.ndarray, P: np.ndarray, u: np.ndarray, r_ra_b: np.ndarray,
                    meas: VehicleMeasurement):
    """vehicle_update's compiled body: (dx, P, innov, nis_blocks, accepted, n_used)."""
    w = vehicle_work(P.shape[0])
    m = vehicle_update_into(x, P, u, r_ra_b, meas, w)
    return w.dx, w.P, w.innov, w.nis_b, w.acc, m


@kernel(refcounted=True)      # allocates; called by the NRT-free vehicle_update_into
def vehicle_measurement_model_into(x: np.ndarray, u: np.ndarray, r_ra_b: np.ndarray, meas: VehicleMeasurement,
                                   h: np.ndarray, H: np.ndarray) -> None:
    """h(x) (3,) and its Jacobian H (3, n) of (A.2)-(A.4) at the filter step (x, raw IMU sample u):
    the wheel row scaled by 1 + s_w unless at a zero-velocity update."""
    _, w_s = compensate_imu(u[U_F:U_F + 3].copy(), u[U_W:U_W + 3].copy(), x)
    acc_b = body_acceleration(x, u, meas.gravity_mps2)
    scaled = meas.use_wheel and not meas.zupt
    h[:] = vehicle_velocity_prediction(x, w_s, r_ra_b, acc_b, meas.tau_s, scaled)
    H[:, :] = vehicle_velocity_jacobian(x, w_s, r_ra_b, scaled)


@kernel(refcounted=False)
def vehicle_update_into(x: np.ndarray, P: np.ndarray, u: np.ndarray, r_ra_b: np.ndarray,
                        meas: VehicleMeasurement, w: VehicleWork) -> int:
    """:func:`vehicle_update` into the scratch ``w`` (its dx, P, innov, nis_b, acc); returns the
    number of measurement rows used. P is not overwritten (the result is w.P). Allocates nothing
    but in vehicle_measurement_model_into, so it runs without reference counting."""
    vehicle_measurement_model_into(x, u, r_ra_b, meas, w.h, w.H)
    H, R, dy = w.H, w.R, w.dy
    for i in range(3):
        dy[i] = w.h[i] - meas.y[i]
        w.innov[i] = np.nan
        for j in range(3):
            R[i, j] = 0.0
    w.nis_b[0], w.nis_b[1] = np.nan, np.nan
    w.acc[0], w.acc[1] = 0, 0
    use0 = use1 = use2 = False
    if meas.zupt:
        for i in range(3):
            w.innov[i] = dy[i]
            R[i, i] = meas.var[i]
        w.nis_b[A_NHC] = innovation_nis_into(P, H, R, dy, w.upd)
        if w.nis_b[A_NHC] <= meas.gate_3dof:
            w.acc[A_NHC] = 1
            use0 = use1 = use2 = True
    else:
        if meas.use_wheel:
            w.innov[0] = dy[0]
            R[0, 0] = meas.var[0]
            w.nis_b[A_WHEEL] = innovation_nis_into(P, H[0:1], R[0:1, 0:1], dy[0:1], w.upd)
            if w.nis_b[A_WHEEL] <= meas.gate_1dof:
                w.acc[A_WHEEL] = 1
                use0 = True
        if meas.use_nhc:
            w.innov[1], w.innov[2] = dy[1], dy[2]
            R[1, 1], R[2, 2] = meas.var[1], meas.var[2]
            w.nis_b[A_NHC] = innovation_nis_into(P, H[1:3], R[1:3, 1:3], dy[1:3], w.upd)
            if w.nis_b[A_NHC] <= meas.gate_2dof:
                w.acc[A_NHC] = 1
                use1 = use2 = True
    use = (use0, use1, use2)
    m = 0
    for i in range(3):              # the used rows (np.flatnonzero order), their R = diag(var)
        if use[i]:
            for j in range(H.shape[1]):
                w.Hm[m, j] = H[i, j]
            w.dym[m] = dy[i]
            m += 1
    if m == 0:
        for i in range(P.shape[0]):
            w.dx[i] = 0.0
        copy_matrix_into(P, w.P)
        return 0
    k = 0
    for i in range(3):
        if use[i]:
            for j in range(m):
                w.Rm[k, j] = meas.var[i] if j == k else 0.0
            k += 1
    kalman_update_into(P, w.Hm[:m], w.Rm[:m, :m], w.dym[:m], P, w.dx, w.P, w.upd)
    return m


# ---------------------------------------------------------------- re-applied in the full reprocessing

class VehicleUpdateLog:
    """The vehicle-motion updates applied at buffered filter samples, in order, for the full
    reprocessing of a delayed GNSS epoch (ch. 3.5.2.1) to re-apply after it at their own samples:
    a ring of the newest ``capacity`` (at least the ring buffer's) as arrays the compiled
    :func:`repropagate_with_vehicle_updates` reads."""

    def __init__(self, capacity: int) -> None:
        self.k = np.zeros(capacity, np.int64)       # global filter sample of the update
        self.y = np.zeros((capacity, 3))
        self.var = np.zeros((capacity, 3))
        self.flags = np.zeros((capacity, 3), np.bool_)   # use_wheel, use_nhc, zupt
        self.scalars = np.zeros((capacity, 5))      # tau_s, gravity_mps2, gate_1dof, gate_2dof, gate_3dof
        self.n = 0                                  # updates logged since the last clear

    def clear(self) -> None:
        self.n = 0

    def next_slot(self) -> int:
        """The entry the next update goes into (:func:`log_measurement`, then ``n += 1``)."""
        return self.n % len(self.k)

    def window(self) -> tuple[int, int]:
        """(first, count): the logged updates still in the ring, oldest first."""
        count = min(self.n, len(self.k))
        return self.n - count, count


@kernel
def log_measurement(log_k: np.ndarray, y: np.ndarray, var: np.ndarray, flags: np.ndarray, scalars: np.ndarray,
                    i: int, k: int, meas: VehicleMeasurement) -> None:
    """Entry i of a VehicleUpdateLog's arrays = the update ``meas`` applied at filter sample k."""
    log_k[i] = k
    y[i] = meas.y
    var[i] = meas.var
    flags[i, 0], flags[i, 1], flags[i, 2] = meas.use_wheel, meas.use_nhc, meas.zupt
    scalars[i, 0], scalars[i, 1] = meas.tau_s, meas.gravity_mps2
    scalars[i, 2], scalars[i, 3], scalars[i, 4] = meas.gate_1dof, meas.gate_2dof, meas.gate_3dof


@kernel
def logged_measurement(y: np.ndarray, var: np.ndarray, flags: np.ndarray, scalars: np.ndarray, i: int) -> VehicleMeasurement:
    """Entry i of a VehicleUpdateLog's arrays as the VehicleMeasurement it was logged from."""
    return VehicleMeasurement(y[i].copy(), var[i].copy(), flags[i, 0], flags[i, 1], flags[i, 2], scalars[i, 0],
                              scalars[i, 1], scalars[i, 2], scalars[i, 3], scalars[i, 4])


@kernel
def repropagate_with_vehicle_updates(k_from: int, k_to: int, q_psd: np.ndarray, bias_rate_per_s: np.ndarray,
                                     dt_nominal: float, gap_var: np.ndarray, buf_t: np.ndarray, buf_x: np.ndarray,
                                     buf_P: np.ndarray, buf_u: np.ndarray, r_ra_b: np.ndarray, log_k: np.ndarray,
                                     log_y: np.ndarray, log_var: np.ndarray, log_flags: np.ndarray,
                                     log_scalars: np.ndarray, first: int, count: int) -> None:
    """Full reprocessing (ch. 3.5.2.1, evade.nav.eskf.repropagate) from the updated ring-buffer
    slot k_from to k_to, re-applying each logged vehicle-motion update after k_from (entries
    first .. first + count - 1 of a VehicleUpdateLog) at its own sample, with its residual from
    the re-run state."""
    nb = buf_t.shape[0]
    cap = log_k.shape[0]
    work = vehicle_work(buf_P.shape[1])
    k_prev = k_from
    for e in range(count):
        i = (first + e) % cap
        k = log_k[i]
        if k <= k_from:
            continue
        repropagate(k_prev, k, q_psd, bias_rate_per_s, dt_nominal, gap_var, buf_t, buf_x, buf_P, buf_u)
        s = k % nb
        meas = logged_measurement(log_y, log_var, log_flags, log_scalars, i)
        if vehicle_update_into(buf_x[s], buf_P[s], buf_u[s], r_ra_b, meas, work):
            buf_x[s] = correct_state(buf_x[s], work.dx)
            copy_matrix_into(work.P, buf_P[s])
        k_prev = k
    if k_prev < k_to:
        repropagate(k_prev, k_to, q_psd, bias_rate_per_s, dt_nominal, gap_var, buf_t, buf_x, buf_P, buf_u)


# ---------------------------------------------------------------- configuration and the pre-checks

WHEEL_COLUMNS = ("wheel_speed_rl", "wheel_speed_rr")
ALL_WHEEL_COLUMNS = ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")


def rear_axle_lever_arm_b(profile: Any) -> np.ndarray:
    """Lever arm IMU -> rear-axle centre in the b-frame (forward, right, down) [m]: the IMU -> CG
    arm (mounting.r_imu_cg_b_m) plus CG -> axle, l_r back and h_cg - wheel radius down (vehicle.*)."""
    v = profile["vehicle"]
    r_cg = np.asarray(profile["mounting"]["r_imu_cg_b_m"], float)
    return r_cg + np.array([-float(v["l_r_m"]), 0.0, float(v["h_cg_m"]) - float(v["wheel_radius_m"])])


class VehicleAidSetup(NamedTuple):
    """What the vehicle-motion aiding needs of the profile ([nav], [vehicle], [mounting]); a typed
    tuple in the compiled :func:`_prepare_measurement` and :func:`vehicle_aid_step`."""

    wheel: bool                  # nav.wheel_aiding
    nhc: bool                    # nav.nhc_aiding
    zupt: bool                   # nav.zupt_aiding
    nhc_in_maneuver: bool        # nav.nhc_in_maneuver
    wheel_in_maneuver: bool      # nav.wheel_in_maneuver
    period_s: float              # 1 / nav.vehicle_aid_rate_hz
    r_ra_b_m: np.ndarray         # lever arm IMU -> rear-axle centre
    track_rear_m: float          # vehicle.track_rear_m
    sigma_wheel_mps: float
    wheel_slip_per_mps2: float
    brake_max_pa: float
    accel_max_mps2: float
    disagreement_max_mps: float
    disagreement_max_rel: float
    sigma_nhc_lat_mps: float
    sigma_nhc_vert_mps: float
    nhc_slip_rad_per_mps2: float
    nhc_slip_model: bool         # nav.nhc_sideslip == "model": the lateral row measures -k a_y v, not 0
    nhc_slip_model_error: float  # nav.nhc_slip_model_error: relative error of that model (its sigma)
    sigma_zupt_mps: float
    zupt_speed_max_mps: float
    gates: tuple[float, float, float]   # chi-square gates for 1, 2, 3 dof (nav.gate_probability)

    @property
    def any(self) -> bool:
        return self.wheel or self.nhc or self.zupt

    @classmethod
    def from_profile(cls, profile: Any, gates: Mapping[int, float]) -> VehicleAidSetup:
        n = profile["nav"]
        return cls(bool(n["wheel_aiding"]), bool(n["nhc_aiding"]), bool(n["zupt_aiding"]), bool(n["nhc_in_maneuver"]),
                   bool(n["wheel_in_maneuver"]),
                   1.0 / float(n["vehicle_aid_rate_hz"]), rear_axle_lever_arm_b(profile),
                   float(profile["vehicle"]["track_rear_m"]), float(n["sigma_wheel_speed_mps"]),
                   float(n["wheel_slip_per_mps2"]),
                   float(n["wheel_brake_max_pa"]), float(n["wheel_accel_max_mps2"]),
                   float(n["wheel_disagreement_max_mps"]), float(n["wheel_disagreement_max_rel"]),
                   float(n["sigma_nhc_lat_mps"]),
                   float(n["sigma_nhc_vert_mps"]), float(n["nhc_slip_rad_per_mps2"]),
                   str(n["nhc_sideslip"]) == "model", float(n["nhc_slip_model_error"]), float(n["sigma_zupt_mps"]),
                   float(n["zupt_speed_max_mps"]), (gates[1], gates[2], gates[3]))


@kernel
def wheel_disagreement_bound_mps(setup: VehicleAidSetup, v_rl_mps: float, v_rr_mps: float) -> float:
    """Largest |v_rl - v_rr - w_z t_r| of rolling wheels: an absolute part and one relative to the
    speed, for the two wheels' different rolling radii (up to twice the radius error)."""
    return setup.disagreement_max_mps + setup.disagreement_max_rel * 0.5 * (abs(v_rl_mps) + abs(v_rr_mps))


@kernel
def wheel_sigma_mps(setup: VehicleAidSetup, speed_mps: float, a_x_mps2: float, a_y_mps2: float) -> float:
    """sigma of the wheel row (A.2): the floor and the longitudinal tyre slip a change of the
    wheels' longitudinal force brings (driven wheels: the drive force that holds the speed in a
    turn or accelerates; braking), taken linear in the horizontal acceleration: lambda = k |a|.
    The steady slip of cruising is part of the scale factor s_w."""
    slip = setup.wheel_slip_per_mps2 * math.hypot(a_x_mps2, a_y_mps2)
    return math.hypot(setup.sigma_wheel_mps, slip * abs(speed_mps))


@kernel
def rear_axle_sideslip_velocity_mps(setup: VehicleAidSetup, speed_mps: float, a_y_mps2: float) -> float:
    """Lateral velocity of the rear-axle centre the single-track model expects (FRD b-frame):
    v_ra,y = -beta_r v with the rear slip angle linear in the lateral acceleration,
    beta_r = k a_y (k = nav.nhc_slip_rad_per_mps2 ~ m_r / C_r): the axle drifts out of the turn."""
    return -setup.nhc_slip_rad_per_mps2 * a_y_mps2 * speed_mps


@kernel
def nhc_lateral_sigma_mps(setup: VehicleAidSetup, speed_mps: float, a_y_mps2: float) -> float:
    """sigma of the lateral NHC row (A.3): the floor and the rear-axle sideslip v beta_r, with the
    slip angle linear in the lateral acceleration (single-track model: beta_r ~ m_r a_y / C_r);
    with nav.nhc_sideslip = "model" the row measures that sideslip, and only its relative error
    nav.nhc_slip_model_error is noise."""
    slip = abs(rear_axle_sideslip_velocity_mps(setup, speed_mps, a_y_mps2))
    if setup.nhc_slip_model:
        slip *= setup.nhc_slip_model_error
    return math.hypot(setup.sigma_nhc_lat_mps, slip)


class Prepared(NamedTuple):
    """What :func:`prepare_measurement` decided for one CAN row."""

    meas: VehicleMeasurement | None   # None: nothing to update
    reasons: tuple[str, ...]          # run-log counter suffixes of the rows left out (slip checks)


# why the wheel row of a CAN row is left out: the run-log counter suffixes, by the code
# :func:`_prepare_measurement` returns (0: not left out)
WHEEL_REASONS = ("", "wheel_off_in_maneuver", "wheel_missing", "wheel_rejected_brake", "wheel_rejected_accel",
                 "wheel_rejected_disagreement")


def row_values(row: Mapping[str, float]) -> tuple[float, float, float, float, float]:
    """(v_fl, v_fr, v_rl, v_rr [m/s], brake pressure [Pa]) of a ``vehicle`` row, NaN where missing."""
    v_fl, v_fr, v_rl, v_rr = (float(row.get(c, math.nan)) for c in ALL_WHEEL_COLUMNS)
    return v_fl, v_fr, v_rl, v_rr, float(row.get("brake_pressure", math.nan))


def prepare_measurement(setup: VehicleAidSetup, row: Mapping[str, float], x: np.ndarray, u: np.ndarray,
                        tau_s: float, gravity_mps2: float, maneuver: bool) -> Prepared:
    """The measurement of one ``vehicle`` row (canonical units: m/s, Pa) at the filter step (x, u):
    a zero-velocity update when all wheels read at most nav.zupt_speed_max_mps, else the wheel
    row unless the wheels may slip (brake pressure, |a_x|, rear left-right disagreement beyond
    w_z t_r) unless inside the manoeuvre (nav.wheel_in_maneuver), and the NHC rows unless inside the
    manoeuvre (nav.nhc_in_maneuver)."""
    reason, formed, y, var, use_wheel, use_nhc, zupt = _prepare_measurement(setup, *row_values(row), x, u,
                                                                             gravity_mps2, bool(maneuver))
    reasons = (WHEEL_REASONS[reason],) if reason else ()
    if not formed:
        return Prepared(None, reasons)
    return Prepared(VehicleMeasurement(y, var, use_wheel, use_nhc, zupt, tau_s, gravity_mps2, *setup.gates), reasons)


@kernel
def _prepare_measurement(setup: VehicleAidSetup, v_fl: float, v_fr: float, v_rl: float, v_rr: float,
                         brake_pa: float, x: np.ndarray, u: np.ndarray, gravity_mps2: float, maneuver: bool):
    """prepare_measurement's compiled body: (wheel reason code of WHEEL_REASONS, formed, y, var,
    use_wheel, use_nhc, zupt)."""
    finite_all = math.isfinite(v_fl) and math.isfinite(v_fr) and math.isfinite(v_rl) and math.isfinite(v_rr)
    if setup.zupt and finite_all and max(abs(v_fl), abs(v_fr), abs(v_rl), abs(v_rr)) <= setup.zupt_speed_max_mps:
        return 0, True, np.zeros(3), np.full(3, setup.sigma_zupt_mps ** 2), False, False, True
    acc_b = body_acceleration(x, u, gravity_mps2)
    _, w_s = compensate_imu(u[U_F:U_F + 3], u[U_W:U_W + 3], x)
    reason = 0
    use_wheel = False
    v_wheel = math.nan
    if setup.wheel and x.shape[0] > I_SW and maneuver and not setup.wheel_in_maneuver:
        reason = 1
    elif setup.wheel and x.shape[0] > I_SW:
        if not (math.isfinite(v_rl) and math.isfinite(v_rr)):
            reason = 2
        elif math.isfinite(brake_pa) and brake_pa > setup.brake_max_pa:
            reason = 3
        elif abs(acc_b[0]) > setup.accel_max_mps2:
            reason = 4
        elif abs((v_rl - v_rr) - w_s[2] * setup.track_rear_m) > wheel_disagreement_bound_mps(setup, v_rl, v_rr):
            reason = 5                                    # v_rl - v_rr = w_z t_r without slip
        else:
            use_wheel = True
            v_wheel = 0.5 * (v_rl + v_rr)
    use_nhc = setup.nhc and (setup.nhc_in_maneuver or not maneuver)
    if not use_wheel and not use_nhc:
        return reason, False, np.zeros(3), np.zeros(3), False, False, False
    speed = v_wheel if use_wheel else rear_axle_velocity_b(x, w_s, setup.r_ra_b_m)[0]
    sig_lat = nhc_lateral_sigma_mps(setup, speed, acc_b[1])
    y = np.zeros(3)
    y[0] = v_wheel if use_wheel else 0.0
    y[1] = rear_axle_sideslip_velocity_mps(setup, speed, acc_b[1]) if setup.nhc_slip_model else 0.0
    sig_wheel = wheel_sigma_mps(setup, speed, acc_b[0], acc_b[1])
    var = np.empty(3)
    var[0] = sig_wheel ** 2
    var[1] = sig_lat ** 2
    var[2] = setup.sigma_nhc_vert_mps ** 2
    return reason, True, y, var, use_wheel, use_nhc, False


# the run-log counters of the vehicle rows (vehicle_aid_step's ``counts``, nav.<name>): the wheel
# reasons at their WHEEL_REASONS codes, then the updates and gate rejections of each row kind
AID_COUNTERS = WHEEL_REASONS + ("zupt_updates", "zupt_rejected_gate", "wheel_updates", "wheel_rejected_gate",
                                "nhc_updates", "nhc_rejected_gate")
C_ZUPT = len(WHEEL_REASONS)
C_WHEEL = C_ZUPT + 2
C_NHC = C_ZUPT + 4


@kernel
def vehicle_aid_step(setup: VehicleAidSetup, v_fl: float, v_fr: float, v_rl: float, v_rr: float, brake_pa: float,
                     x: np.ndarray, P: np.ndarray, u: np.ndarray, tau_s: float, maneuver: bool, buf_x: np.ndarray,
                     buf_P: np.ndarray, slot: int, log_k: np.ndarray, log_y: np.ndarray, log_var: np.ndarray,
                     log_flags: np.ndarray, log_scalars: np.ndarray, log_i: int, k: int, keep: bool,
                     counts: np.ndarray):
    """One ``vehicle`` row at the filter's newest sample (:func:`vehicle_aid_step_in`, in a scratch
    of its own; the arrays returned are new)."""
    return vehicle_aid_step_in(setup, v_fl, v_fr, v_rl, v_rr, brake_pa, x, P, u, tau_s, maneuver, buf_x, buf_P, slot,
                               log_k, log_y, log_var, log_flags, log_scalars, log_i, k, keep, counts,
                               vehicle_work(P.shape[0]))


@kernel
def vehicle_aid_step_in(setup: VehicleAidSetup, v_fl: float, v_fr: float, v_rl: float, v_rr: float, brake_pa: float,
                        x: np.ndarray, P: np.ndarray, u: np.ndarray, tau_s: float, maneuver: bool, buf_x: np.ndarray,
                        buf_P: np.ndarray, slot: int, log_k: np.ndarray, log_y: np.ndarray, log_var: np.ndarray,
                        log_flags: np.ndarray, log_scalars: np.ndarray, log_i: int, k: int, keep: bool,
                        counts: np.ndarray, work: VehicleWork):
    """One ``vehicle`` row at the filter's newest sample k (state x, covariance P, raw IMU sample
    u): the measurement of :func:`prepare_measurement` and the update of :func:`vehicle_update` in
    one compiled call. The corrected state and covariance go into x, P (in place) and ring-buffer
    slot ``slot``; with ``keep`` (the full reprocessing) the measurement into entry ``log_i`` of a
    VehicleUpdateLog; the row's run-log counters are added to ``counts`` (AID_COUNTERS). Returns
    (wheel reason code, formed, use_wheel, use_nhc, zupt, innov, nis_blocks, accepted, n_used),
    the arrays those of the scratch ``work`` (:func:`vehicle_work`) once the row is formed."""
    g = normal_gravity(x[I_LAT], x[I_HEIGHT])
    reason, formed, y, var, use_wheel, use_nhc, zupt = _prepare_measurement(setup, v_fl, v_fr, v_rl, v_rr, brake_pa,
                                                                             x, u, g, maneuver)
    if reason:
        counts[reason] += 1
    if not formed:
        return reason, False, False, False, False, np.full(3, np.nan), np.full(2, np.nan), np.zeros(2, np.int64), 0
    meas = VehicleMeasurement(y, var, use_wheel, use_nhc, zupt, tau_s, g, setup.gates[0], setup.gates[1],
                              setup.gates[2])
    m = vehicle_update_into(x, P, u, setup.r_ra_b_m, meas, work)
    acc = work.acc
    if zupt:
        counts[C_ZUPT + (0 if acc[A_NHC] else 1)] += 1
    else:
        if use_wheel:
            counts[C_WHEEL + (0 if acc[A_WHEEL] else 1)] += 1
        if use_nhc:
            counts[C_NHC + (0 if acc[A_NHC] else 1)] += 1
    if m:
        x[:] = correct_state(x, work.dx)
        copy_matrix_into(work.P, P)
        buf_x[slot] = x
        buf_P[slot] = P
        if keep:
            log_measurement(log_k, log_y, log_var, log_flags, log_scalars, log_i, k, meas)
    return reason, True, use_wheel, use_nhc, zupt, work.innov, work.nis_b, acc, m


@kernel
def propagate_with_vehicle_rows(setup: VehicleAidSetup, x: np.ndarray, P: np.ndarray, u_prev: np.ndarray,
                                t_prev: float, k_prev: int, t: np.ndarray, u: np.ndarray, q_psd: np.ndarray,
                                bias_rate_per_s: np.ndarray, dt_nominal: float, gap_var: np.ndarray,
                                gap_max_s: float, buf_t: np.ndarray, buf_x: np.ndarray, buf_P: np.ndarray,
                                buf_u: np.ndarray, out_x: np.ndarray, out_sig: np.ndarray, row_end: np.ndarray,
                                row_t: np.ndarray, row_v: np.ndarray, maneuver: np.ndarray, last_t: float,
                                log_k: np.ndarray, log_y: np.ndarray, log_var: np.ndarray, log_flags: np.ndarray,
                                log_scalars: np.ndarray, log_n: int, keep: bool, counts: np.ndarray):
    """The IMU samples t, u (propagate_block, from sample k_prev at t_prev with input u_prev) with
    the ``vehicle`` rows j applied after the first row_end[j] samples, each as
    NavigationFilter.on_vehicle applies it (vehicle_aid_step at the newest sample, rows closer than
    nav.vehicle_aid_rate_hz to the last formed one skipped): one compiled call for the samples and
    rows between two GNSS epochs. row_v (rows, 5): v_fl, v_fr, v_rl, v_rr [m/s], brake [Pa];
    maneuver: the flag at each row. The run-log counters go into ``counts`` (AID_COUNTERS).

    Returns (samples done, rows done, small gaps bridged, last_t, log_n): it stops, with the rows
    after that sample not done, before a sample propagate_block stops at (an interval <= 0 or
    beyond gap_max_s), which the caller handles."""
    n = t.shape[0]
    m = row_end.shape[0]
    nb = buf_t.shape[0]
    nl = log_k.shape[0]
    up = u_prev.copy()
    tp = t_prev
    i = 0
    gaps = 0
    work = vehicle_work(P.shape[0])
    for j in range(m + 1):
        e = row_end[j] if j < m else n
        if e > i:
            done, g = propagate_block(x, P, up, tp, t[i:e], u[i:e], q_psd, bias_rate_per_s, dt_nominal, gap_var,
                                      gap_max_s, k_prev + i + 1, buf_t, buf_x, buf_P, buf_u, out_x[i:e], out_sig[i:e])
            gaps += g
            if done:
                tp = t[i + done - 1]
                up[:] = u[i + done - 1]
            i += done
            if i < e:
                return i, j, gaps, last_t, log_n
        if j == m:
            break
        t_row = row_t[j]
        if t_row < last_t + setup.period_s - 1e-9:
            continue
        k = k_prev + i
        _, formed, _, _, _, _, _, _, n_used = vehicle_aid_step_in(
            setup, row_v[j, 0], row_v[j, 1], row_v[j, 2], row_v[j, 3], row_v[j, 4], x, P, up, max(0.0, t_row - tp),
            maneuver[j], buf_x, buf_P, k % nb, log_k, log_y, log_var, log_flags, log_scalars, log_n % nl, k, keep,
            counts, work)
        if not formed:
            continue
        last_t = t_row
        if n_used and keep:
            log_n += 1
    return i, m, gaps, last_t, log_n


@dataclass
class RowThinner:
    """nav.vehicle_aid_rate_hz: keep the first CAN row at least one period after the kept one (the
    replay's :func:`vehicle_rows` and the closed loop's streaming feed thin alike)."""

    period_s: float
    last_t: float = -math.inf

    def keep(self, t: float) -> bool:
        if t >= self.last_t + self.period_s - 1e-9:
            self.last_t = t
            return True
        return False


AID_ROW_COLUMNS = ("t",) + ALL_WHEEL_COLUMNS + ("brake_pressure",)


def vehicle_frame(vehicle: pd.DataFrame) -> pd.DataFrame:
    """The ``vehicle`` columns the aids read (t, wheel_speed_*, brake_pressure as floats), rows
    with a finite t, in time order."""
    cols = {c: _float_column(vehicle[c]) for c in AID_ROW_COLUMNS if c in vehicle}
    t = cols["t"]
    keep = np.isfinite(t)
    if not keep.all():
        cols = {c: a[keep] for c, a in cols.items()}
        t = cols["t"]
    if len(t) > 1 and not (t[1:] >= t[:-1]).all():
        order = np.argsort(t, kind="stable")
        cols = {c: a[order] for c, a in cols.items()}
    return pd.DataFrame(cols, copy=False)


def _float_column(s: pd.Series) -> np.ndarray:
    """A column as float64, what pd.to_numeric(errors="coerce") cannot read as NaN; a copy."""
    if s.dtype.kind != "f":
        s = pd.to_numeric(s, errors="coerce")
    return s.to_numpy(np.float64, copy=True, na_value=np.nan)


def vehicle_records(vehicle: pd.DataFrame) -> list[dict[str, float]]:
    """The ``vehicle`` rows as the aids read them (:func:`vehicle_frame`), one dict per row."""
    return vehicle_frame(vehicle).to_dict("records")


def vehicle_row_table(vehicle: pd.DataFrame | None, profile: Any, log: RunLog,
                      stage: str = "nav") -> pd.DataFrame | None:
    """The ``vehicle`` rows the vehicle-motion aiding uses (t, wheel_speed_*, brake_pressure as
    floats, :func:`vehicle_frame`), thinned to nav.vehicle_aid_rate_hz; None when no aid is
    switched on or the table lacks the wheels (the reason in the run log)."""
    nav = profile["nav"]
    if not (nav["wheel_aiding"] or nav["nhc_aiding"] or nav["zupt_aiding"]):
        return None
    need = ("t",) + (WHEEL_COLUMNS if nav["wheel_aiding"] else ())
    if vehicle is None or len(vehicle) == 0 or any(c not in vehicle for c in need):
        if nav["wheel_aiding"] or nav["zupt_aiding"]:
            log.info(stage, "nav.wheel_aiding / nav.zupt_aiding: the drive has no vehicle table with "
                        f"{', '.join(need)} (wheel speeds [m/s] of the vehicle CAN, [signals]): "
                        "no wheel-speed or zero-velocity updates", key="no_wheel_speeds")
        if vehicle is None or "t" not in vehicle or not nav["nhc_aiding"]:
            return None
    unset = unset_geometry_keys(profile)
    if unset:
        log.warning(stage, "nav.wheel_aiding / nhc_aiding / zupt_aiding: the rear-axle lever arm needs "
                    f"{', '.join(unset)}, unset in the profile: no vehicle-motion updates "
                    "(set them, or the aids off)", key="aid_geometry_unset")
        return None
    v = vehicle_frame(vehicle)
    return v.iloc[thinned_rows(v["t"].to_numpy(), 1.0 / float(nav["vehicle_aid_rate_hz"]))]


def vehicle_table_arrays(table: pd.DataFrame | None) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,), values (n, 5)) of :func:`vehicle_row_table`'s rows, the columns of
    :func:`row_values` (NaN for a column the table lacks), column by column: for
    propagate_with_vehicle_rows."""
    if table is None or len(table) == 0:
        return np.zeros(0), np.zeros((0, 5))
    n = len(table)
    v = np.full((n, 5), np.nan)
    for j, c in enumerate(ALL_WHEEL_COLUMNS + ("brake_pressure",)):
        if c in table:
            v[:, j] = table[c].to_numpy(np.float64)
    return table["t"].to_numpy(np.float64).copy(), v


def vehicle_row(t: np.ndarray, values: np.ndarray, i: int) -> dict[str, float]:
    """Row i of :func:`vehicle_table_arrays` as the dict NavigationFilter.on_vehicle reads."""
    row = {"t": float(t[i])}
    row.update(zip(ALL_WHEEL_COLUMNS + ("brake_pressure",), map(float, values[i])))
    return row


@kernel
def thinned_rows(t: np.ndarray, period_s: float) -> np.ndarray:
    """The indices of the rows of time-ordered ``t`` that RowThinner(period_s) keeps, RowThinner's
    rule in a compiled loop (a one-hour drive's 360 k CAN rows: 0.15 s one by one in Python, 0.07 s
    by a binary search per kept row)."""
    out = np.empty(t.shape[0], np.int64)
    m = 0
    last_t = -np.inf
    for i in range(t.shape[0]):
        if t[i] >= last_t + period_s - 1e-9:
            out[m] = i
            m += 1
            last_t = t[i]
    return out[:m].copy()


GEOMETRY_KEYS = ("mounting.r_imu_cg_b_m", "vehicle.l_r_m", "vehicle.h_cg_m", "vehicle.wheel_radius_m",
                 "vehicle.track_rear_m")


def unset_geometry_keys(profile: Any) -> list[str]:
    """The car-geometry keys the aids read (rear-axle lever arm, rear track) that are unset (NaN,
    as `evade profile init --from` leaves them): the aids switch themselves off on such a car."""
    out = []
    for key in GEOMETRY_KEYS:
        section, name = key.split(".")
        if not np.all(np.isfinite(np.asarray(profile[section][name], float))):
            out.append(key)
    return out


def event_order(t_gnss: np.ndarray, t_vehicle: np.ndarray) -> np.ndarray:
    """Indices into GNSS rows (0..n_g-1) then vehicle rows (n_g..) in time order, GNSS first at a tie;
    the GNSS rows alone keep their order."""
    if len(t_vehicle) == 0:
        return np.arange(len(t_gnss))
    key = np.concatenate([t_gnss, t_vehicle])
    kind = np.concatenate([np.zeros(len(t_gnss)), np.ones(len(t_vehicle))])
    return np.lexsort((np.arange(len(key)), kind, key))
