"""Manoeuvre frame and outputs at CG (ch. 3.7.1, ch. 4.2).

The m-frame (forward-left-up) has its origin at CG at manoeuvre start and its x-axis along the
vehicle's longitudinal axis then (3.63)-(3.75). The same transformation is applied to the
navigation solution (IMU point), the OxTS reference (its measurement point) and the simulator's
truth (CG), so that the metrics compare like with like.

All functions here are vectorised numpy over rows.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from evade.geo import radii_of_curvature, wrap_angle
from evade.lowpass import butter2_lowpass, filtfilt_iir2


def dcm_b_n_rows(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R_b^n for every row, shape (n, 3, 3) (the ZYX sequence of evade.geo.dcm_from_euler)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty((len(roll), 3, 3))
    r[:, 0, 0] = cy * cp
    r[:, 0, 1] = cy * sp * sr - sy * cr
    r[:, 0, 2] = cy * sp * cr + sy * sr
    r[:, 1, 0] = sy * cp
    r[:, 1, 1] = sy * sp * sr + cy * cr
    r[:, 1, 2] = sy * sp * cr - cy * sr
    r[:, 2, 0] = -sp
    r[:, 2, 1] = cp * sr
    r[:, 2, 2] = cp * cr
    return r


def ned_from_origin(lat, lon, height, lat0: float, lon0: float, height0: float) -> np.ndarray:
    """r^n from the origin to each position in the local n-frame at the origin (3.69)-(3.72), (n, 3)."""
    r_n, r_e = radii_of_curvature(lat0)
    return np.column_stack([(np.asarray(lat) - lat0) * (r_n + height0),                  # (3.70)
                            (np.asarray(lon) - lon0) * (r_e + height0) * np.cos(lat0),   # (3.71)
                            -(np.asarray(height) - height0)])                            # (3.72), height up


def maneuver_origin_time(nav) -> float:
    """t0 of the (first) m-frame of a nav table: the time of its first row with a finite x_m (NaN
    when the drive has no manoeuvre). Pass this to reference_m_frame/truth_m_frame so that all
    m-frames share the origin time exactly (at 17 m/s, 10 ms are 0.17 m)."""
    x = np.asarray(nav["x_m"], float)
    ok = np.flatnonzero(np.isfinite(x))
    return float(np.asarray(nav["t"], float)[ok[0]]) if len(ok) else float("nan")


def reaches_origin(t, t0: float) -> bool:
    """Whether samples at times ``t`` (NaN ignored) lie on both sides of the manoeuvre start ``t0``,
    where every m-frame interpolates its origin pose (3.63)-(3.75)."""
    t = np.asarray(t, float)
    t = t[np.isfinite(t)]
    return bool(len(t)) and bool(t[0] <= t0 <= t[-1])


def _at_time(t: np.ndarray, a: np.ndarray, t0: float, angle: bool = False) -> float:
    """a(t0), linear between the two samples around t0 (an angle's step between them taken as
    the shorter way round, as np.unwrap would); NaN without samples (a table with no finite
    position: its m-frame columns are NaN, not an error)."""
    if len(t) == 0:
        return math.nan
    k = int(np.searchsorted(t, t0, side="right"))     # t[k - 1] <= t0 < t[k], as np.interp picks them
    if k == 0 or k == len(t) or t[k - 1] == t0:
        return float(a[max(k - 1, 0)])
    a0, a1 = float(a[k - 1]), float(a[k])
    if angle:
        a1 = a0 + float(wrap_angle(a1 - a0))
    return float(np.interp(t0, t[k - 1:k + 1], [a0, a1]))


def to_m_frame(t, lat, lon, height, roll, pitch, yaw, t0: float, r_b, keep_before: int = 0,
               r_bn: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_m, y_m, yaw_m) of the point at ``r_b`` (b-frame vector from the measured point to CG) for
    every row, in the m-frame whose origin is CG at time t0 (3.63)-(3.75); NaN before t0 except
    for the last ``keep_before`` rows before it (references keep one, so that they can be
    interpolated onto the navigation solution's t0).

    The pose at t0 is interpolated linearly between the samples around it (exact when t0 is a
    sample time, as for the navigation solution itself), so tables sampled at other instants get
    the same origin. yaw_m = psi_0 - psi (3.74) is wrapped to (-pi, pi] rather than [0, 2pi) as
    (3.75) does, so that it is continuous around 0, where it lives during a manoeuvre.
    ``r_bn``: :func:`dcm_b_n_rows` of roll, pitch, yaw when the caller has it already.
    """
    t = np.asarray(t, float)
    lat, lon, height = (np.asarray(a, float) for a in (lat, lon, height))
    roll, pitch, yaw = (np.asarray(a, float) for a in (roll, pitch, yaw))
    r_b = np.asarray(r_b, float)
    if not (t[0] <= t0 <= t[-1]):   # callers check reaches_origin first (NaN times are not samples)
        raise ValueError(f"manoeuvre start t0={t0:.3f}s is outside the samples [{t[0]:.3f}, {t[-1]:.3f}] s")
    ok = np.isfinite(lat) & np.isfinite(yaw)
    tt = t[ok]
    lat0, lon0, h0 = (_at_time(tt, a[ok], t0) for a in (lat, lon, height))
    roll0, pitch0 = _at_time(tt, roll[ok], t0, True), _at_time(tt, pitch[ok], t0, True)
    psi0 = _at_time(tt, yaw[ok], t0, True)
    if r_bn is None:
        r_bn = dcm_b_n_rows(roll, pitch, yaw)
    lever_n = np.einsum("nij,j->ni", r_bn, r_b)                       # R_b^n r_IMU,CG^b
    lever0 = dcm_b_n_rows(np.array([roll0]), np.array([pitch0]), np.array([psi0]))[0] @ r_b
    r_imu = ned_from_origin(lat, lon, height, lat0, lon0, h0)
    r_cg = r_imu + lever_n - lever0                                   # (3.65)-(3.68)
    c, s = np.cos(psi0), np.sin(psi0)
    # R_n^m: rotation by -psi_0 about z^n, then 180 deg about the new x-axis (3.73)
    x_m = c * r_cg[:, 0] + s * r_cg[:, 1]
    y_m = s * r_cg[:, 0] - c * r_cg[:, 1]
    yaw_m = wrap_angle(psi0 - yaw)                                    # (3.74)
    before = t < t0
    if keep_before > 0:
        idx = np.flatnonzero(before)
        before[idx[-keep_before:]] = False
    for a in (x_m, y_m, yaw_m):
        a[before] = np.nan
    return x_m, y_m, yaw_m


def body_rate_from_euler(t: np.ndarray, roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """omega_nb^b from numerically differentiated Euler angles, (n, 3) [rad/s] (earth rate neglected)."""
    t = np.asarray(t, float)
    if len(t) < 2:
        return np.zeros((len(t), 3))
    dr = np.gradient(roll, t)
    dp = np.gradient(pitch, t)
    dy = np.gradient(np.unwrap(yaw), t)
    sr, cr = np.sin(roll), np.cos(roll)
    sp, cp = np.sin(pitch), np.cos(pitch)
    return np.column_stack([dr - sp * dy, cr * dp + sr * cp * dy, -sr * dp + cr * cp * dy])


def move_velocity(vel_n: np.ndarray, r_bn: np.ndarray, w_b: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Velocity of the point at r_b from the velocity of the reference point: v + R_b^n (w x r) (4.4)."""
    return vel_n + np.einsum("nij,nj->ni", r_bn, np.cross(w_b, r_b))


def angular_acceleration_zero_phase(t: np.ndarray, w_b: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """omega_dot_ib^b [rad/s^2], (n, 3), for an offline replay: the bias-compensated rates low-pass
    filtered forwards and backwards (second-order Butterworth at ``cutoff_hz``, zero phase), then
    differentiated by central differences. No delay, so the term w_dot x r of the CG transfer is in
    phase with the specific force it corrects; not realisable in real time (see
    :class:`CausalAngularAcceleration`)."""
    t = np.asarray(t, float)
    w = np.asarray(w_b, float)
    n = len(t)
    if n < 3:
        return np.zeros((n, 3))
    dt = float(np.median(np.diff(t)))
    wn = 2.0 * cutoff_hz * dt                                   # cutoff / Nyquist
    if 0.0 < wn < 1.0 and n > 12:
        # scipy.signal's butter(2, wn) and filtfilt(b, a, w, axis=0, padlen=3 * 3), in numpy
        w = filtfilt_iir2(butter2_lowpass(wn), w, padlen=min(9, n - 1))
    return _gradient_over_distinct_times(w, t)


def _gradient_over_distinct_times(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """np.gradient(w, t, axis=0) for time-ordered t, over the first row of each distinct time: a
    repeated time stamp (a damaged IMU sample, counted as nav.imu_non_monotonic) takes the
    derivative at its first occurrence instead of dividing by a zero interval."""
    first = np.concatenate([[True], np.diff(t) > 0.0])
    if first.all():
        return np.gradient(w, t, axis=0)
    if first.sum() < 2:
        return np.zeros_like(w)
    return np.gradient(w[first], t[first], axis=0)[np.cumsum(first) - 1]


class CausalAngularAcceleration:
    """omega_dot_ib^b for a streaming filter: backward difference of the bias-compensated rates,
    smoothed by a first-order low-pass at ``cutoff_hz`` (delay about 1/(2 pi f_c) + T_s/2).

    ``step(t, w_b) -> w_dot (n, 3)`` takes any number of new rows (also one) and keeps its state
    between calls, so batched and sample-by-sample feeding give the same result. The first row
    after construction (or after a gap > ``max_gap_s``) yields zeros.
    """

    def __init__(self, cutoff_hz: float, max_gap_s: float = 0.1):
        self.cutoff_hz = float(cutoff_hz)
        self.max_gap_s = float(max_gap_s)
        self._t: float | None = None
        self._w = np.zeros(3)
        self._y = np.zeros(3)

    def step(self, t: np.ndarray, w_b: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        w = np.atleast_2d(np.asarray(w_b, float))
        out = np.zeros((len(t), 3))
        for k in range(len(t)):
            if self._t is not None and 0.0 < t[k] - self._t <= self.max_gap_s and np.all(np.isfinite(w[k])):
                dt = t[k] - self._t
                d = (w[k] - self._w) / dt
                a = 1.0 - np.exp(-2.0 * np.pi * self.cutoff_hz * dt)
                self._y = self._y + a * (d - self._y)
            else:
                self._y = np.zeros(3)
            if np.all(np.isfinite(w[k])):
                self._t, self._w = float(t[k]), w[k].copy()
            out[k] = self._y
        return out


def level_rotation_rows(r_bn: np.ndarray) -> np.ndarray:
    """R_y(theta) R_x(phi) = R_z(psi)^T R_b^n per row, (n, 3, 3): b-frame vectors into the level
    frame that turns with the heading (x forward and horizontal, z down)."""
    r00, r10 = r_bn[:, 0, 0], r_bn[:, 1, 0]
    cos_pitch = np.hypot(r00, r10)
    vertical = cos_pitch == 0.0                # the heading undefined: psi = 0 (atan2(0, 0))
    d = np.where(vertical, 1.0, cos_pitch)
    c = np.where(vertical, 1.0, r00 / d)       # cos psi
    s = np.where(vertical, 0.0, r10 / d)       # sin psi
    out = np.empty_like(r_bn)
    for j in range(3):                         # R_z(psi)^T R_b^n, column by column
        a, b = r_bn[:, 0, j], r_bn[:, 1, j]
        out[:, 0, j] = c * a + s * b
        out[:, 1, j] = c * b - s * a
        out[:, 2, j] = r_bn[:, 2, j]
    return out


def cg_outputs(f_b: np.ndarray, w_b: np.ndarray, bias_f: np.ndarray, bias_w: np.ndarray,
               vel_n: np.ndarray, r_bn: np.ndarray, r_imu_cg_b,
               w_dot_b: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Navigation outputs at CG in the vehicle frame (4.1)-(4.5) for every row.

    f* and w* are the bias-compensated IMU samples (3.61), (3.62). Two corrections to the printed
    (4.1)-(4.3), which the estimator model needs (ch. 4.3: its a_x, a_y are the tyre forces over
    m on a level road, (4.23)-(4.24), and psi' is the rate about the road normal):

    * the rigid-body transfer is complete, f_CG = f* + w* x (w* x r) + w_dot x r, when the angular
      acceleration ``w_dot_b`` is given ((4.1) neglects it; with the IMU 1.44 m behind CG it is the
      larger term in a sine manoeuvre, ~0.8 m/s^2 RMS at +-1 g). ``a_cg_angular_acceleration``
      says per row whether it is included (the estimator adds its model's psi'' where not);
    * a_x, a_y and psi' are the horizontal components in the heading-level frame, R_y(theta)
      R_x(phi) f_CG with the filter's own roll and pitch (``r_bn``): body roll tilts the
      accelerometer, so that f_y^b carries g sin(phi) (~0.2 m/s^2 RMS on the sine), which no
      tyre force produces. On a level road this is a_x = f_x cos(theta) + (f_y sin(phi) +
      f_z cos(phi)) sin(theta), a_y = -(f_y cos(phi) - f_z sin(phi)).
    """
    r = np.asarray(r_imu_cg_b, float)
    f_s = f_b - bias_f
    w_s = w_b - bias_w
    f_cg = f_s + np.cross(w_s, np.cross(w_s, r))                     # (4.1)
    if w_dot_b is not None:
        f_cg = f_cg + np.cross(w_dot_b, r)                            # angular-acceleration term
    lev = level_rotation_rows(r_bn)
    f_lev = np.einsum("nij,nj->ni", lev, f_cg)                        # gravity has no horizontal part
    w_lev = np.einsum("nij,nj->ni", lev, w_s)
    v_cg_n = move_velocity(vel_n, r_bn, w_s, r)                       # (4.4)
    return {
        "a_x_cg": f_lev[:, 0],                                        # (4.2), level frame
        "a_y_cg": -f_lev[:, 1],                                       # (4.2), level frame
        "yaw_rate_cg": -w_lev[:, 2],                                  # (4.3), about the vertical
        "vel_n_cg": v_cg_n[:, 0],
        "vel_e_cg": v_cg_n[:, 1],
        "v_cg": np.hypot(v_cg_n[:, 0], v_cg_n[:, 1]),                 # (4.5)
        "a_cg_angular_acceleration": np.full(len(f_cg), w_dot_b is not None),
    }


def cg_outputs_offline(t: np.ndarray, f_b: np.ndarray, w_b: np.ndarray, bias_f: np.ndarray,
                       bias_w: np.ndarray, vel_n: np.ndarray, r_bn: np.ndarray,
                       profile: Any, r_point_cg_b=None) -> dict[str, np.ndarray]:
    """:func:`cg_outputs` of a whole replayed drive (evade.nav.run_nav) with the angular
    acceleration from :func:`angular_acceleration_zero_phase` of the bias-compensated rates
    (vse.cg_angular_acceleration = "zero_phase", cutoff vse.cg_angular_acceleration_cutoff_hz),
    or without it ("none", the thesis' (4.1)). ``r_point_cg_b``: the lever arm from the point
    the samples were measured at to CG (default mounting.r_imu_cg_b_m: the IMU's samples)."""
    c = profile["vse"]
    w_dot = None
    if c["cg_angular_acceleration"] == "zero_phase":
        w_dot = angular_acceleration_zero_phase(t, w_b - bias_w, c["cg_angular_acceleration_cutoff_hz"])
    r = profile["mounting"]["r_imu_cg_b_m"] if r_point_cg_b is None else r_point_cg_b
    return cg_outputs(f_b, w_b, bias_f, bias_w, vel_n, r_bn, r, w_dot)


def maneuver_flag(commands: pd.DataFrame | None, t: np.ndarray) -> np.ndarray:
    """The commands' manoeuvre flag held onto ``t`` (False without one)."""
    if commands is None or len(commands) == 0 or "maneuver_active" not in commands:
        return np.zeros(len(t), bool)
    c = commands.sort_values("t")
    cv = c["maneuver_active"].to_numpy()
    cv = np.where(pd.isna(cv), False, cv).astype(bool)
    idx = np.searchsorted(c["t"].to_numpy(float), t, side="right") - 1
    return np.where(idx >= 0, cv[np.clip(idx, 0, None)], False).astype(bool)


def maneuver_starts(flag: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Row indices where a manoeuvre starts: the flag rises (or is set at the first valid row)."""
    on = np.asarray(flag, bool) & np.asarray(valid, bool)
    return np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))


def m_frame_segments(t, lat, lon, height, roll, pitch, yaw, starts, r_b,
                     r_bn: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_m, y_m, yaw_m) of a whole table whose m-frame is re-origined at each row of ``starts``
    (:func:`maneuver_starts`), NaN before the first (3.63)-(3.75); ``r_b``: measured point -> CG;
    ``r_bn``: :func:`dcm_b_n_rows` of the rows when the caller has it already."""
    n = len(t)
    x_m, y_m, yaw_m = (np.full(n, np.nan) for _ in range(3))
    bounds = list(starts) + [n]
    for s, e in zip(bounds[:-1], bounds[1:]):
        sl = slice(s, e)
        x_m[sl], y_m[sl], yaw_m[sl] = to_m_frame(t[sl], lat[sl], lon[sl], height[sl], roll[sl], pitch[sl],
                                                 yaw[sl], t[s], r_b, r_bn=None if r_bn is None else r_bn[sl])
    return x_m, y_m, yaw_m


def _frame_table(t, lat, lon, height, roll, pitch, yaw, vel_n, w_b, t0, r_point_cg_b,
                 r_point_imu_b) -> pd.DataFrame:
    r_bn = dcm_b_n_rows(roll, pitch, yaw)
    x_m, y_m, yaw_m = to_m_frame(t, lat, lon, height, roll, pitch, yaw, t0, r_point_cg_b, keep_before=1, r_bn=r_bn)
    v_imu = move_velocity(vel_n, r_bn, w_b, np.asarray(r_point_imu_b, float))
    v_cg = move_velocity(vel_n, r_bn, w_b, np.asarray(r_point_cg_b, float))
    return pd.DataFrame({"t": t, "x_m": x_m, "y_m": y_m, "yaw_m": yaw_m,
                         "vel_n": v_imu[:, 0], "vel_e": v_imu[:, 1], "yaw": wrap_angle(yaw),
                         "vel_n_cg": v_cg[:, 0], "vel_e_cg": v_cg[:, 1]})


def reference_m_frame(reference_df: pd.DataFrame, t0: float, profile: Any) -> pd.DataFrame:
    """The OxTS reference (measured at mounting.r_imu_oxts_b_m, axes as the IMU's) through the
    same m-frame transformation as the navigation solution.

    Columns t, x_m, y_m, yaw_m (CG, m-frame; NaN before t0 but for the last row before it),
    vel_n, vel_e (moved to the IMU point with the OxTS
    rates, comparable with nav.vel_n), yaw (n-frame), vel_n_cg, vel_e_cg (at CG).
    """
    return point_m_frame(reference_df, t0, profile, profile["mounting"]["r_imu_oxts_b_m"])


def point_m_frame(reference_df: pd.DataFrame, t0: float, profile: Any, r_imu_point_b) -> pd.DataFrame:
    """:func:`reference_m_frame` of any INS table with the reference columns (lat, lon, height,
    vel_n/e/d, roll, pitch, heading, w_x..w_z; axes as the IMU's) measured at ``r_imu_point_b``."""
    m = profile["mounting"]
    r_imu_oxts = np.asarray(r_imu_point_b, float)
    r_imu_cg = np.asarray(m["r_imu_cg_b_m"], float)
    df = reference_df.sort_values("t")
    w_b = df[["w_x", "w_y", "w_z"]].to_numpy(float)
    vel = df[["vel_n", "vel_e", "vel_d"]].to_numpy(float)
    return _frame_table(df["t"].to_numpy(float), df["lat"].to_numpy(float), df["lon"].to_numpy(float),
                        df["height"].to_numpy(float), df["roll"].to_numpy(float),
                        df["pitch"].to_numpy(float), df["heading"].to_numpy(float), vel, w_b, t0,
                        r_imu_cg - r_imu_oxts, -r_imu_oxts)


def truth_m_frame(truth_df: pd.DataFrame, t0: float, profile: Any = None) -> pd.DataFrame:
    """The simulator's truth (at CG) through the same m-frame transformation.

    Same columns as :func:`reference_m_frame`; vel_n, vel_e are moved from CG to the IMU point
    (mounting.r_imu_cg_b_m of ``profile``, the defaults when None) with body rates from the
    differentiated truth attitude.
    """
    if profile is None:
        from evade.profile import defaults
        profile = defaults()
    r_imu_cg = np.asarray(profile["mounting"]["r_imu_cg_b_m"], float)
    df = truth_df.sort_values("t")
    t = df["t"].to_numpy(float)
    roll, pitch, yaw = (df[c].to_numpy(float) for c in ("roll", "pitch", "yaw"))
    w_b = body_rate_from_euler(t, roll, pitch, yaw)
    vel = df[["vel_n", "vel_e", "vel_d"]].to_numpy(float)
    return _frame_table(t, df["lat"].to_numpy(float), df["lon"].to_numpy(float),
                        df["height"].to_numpy(float), roll, pitch, yaw, vel, w_b, t0,
                        np.zeros(3), -r_imu_cg)


def truth_at_imu(truth_df: pd.DataFrame, profile: Any) -> pd.DataFrame:
    """The truth moved from CG to the IMU: t, lat, lon, height, vel_n/e/d, roll, pitch, yaw, biases
    (for NEES of the navigation filter)."""
    r_cg_imu = -np.asarray(profile["mounting"]["r_imu_cg_b_m"], float)
    df = truth_df.sort_values("t")
    t = df["t"].to_numpy(float)
    roll, pitch, yaw = (df[c].to_numpy(float) for c in ("roll", "pitch", "yaw"))
    r_bn = dcm_b_n_rows(roll, pitch, yaw)
    d_n = r_bn @ r_cg_imu
    lat, lon, h = df["lat"].to_numpy(float), df["lon"].to_numpy(float), df["height"].to_numpy(float)
    r_n, r_e = radii_of_curvature(lat)
    out = pd.DataFrame({"t": t,
                        "lat": lat + d_n[:, 0] / (r_n + h),
                        "lon": lon + d_n[:, 1] / ((r_e + h) * np.cos(lat)),
                        "height": h - d_n[:, 2]})
    w_b = body_rate_from_euler(t, roll, pitch, yaw)
    v = move_velocity(df[["vel_n", "vel_e", "vel_d"]].to_numpy(float), r_bn, w_b, r_cg_imu)
    out["vel_n"], out["vel_e"], out["vel_d"] = v[:, 0], v[:, 1], v[:, 2]
    out["roll"], out["pitch"], out["yaw"] = roll, pitch, yaw
    for c in ("bias_f_x", "bias_f_y", "bias_f_z", "bias_w_x", "bias_w_y", "bias_w_z"):
        if c in df:
            out[c] = df[c].to_numpy(float)
    return out
