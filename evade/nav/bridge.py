"""Bridging an IMU gap with the car's own motion (evade, beyond the thesis; issue 18).

The filter propagates over an IMU gap of up to ``nav.imu_gap_max_s`` with the input interpolated
linearly between the samples around it (evade.nav.eskf.nav_interval_into). A line cannot know what
the car did in between: a lane change's turn-in inside a 2-s gap leaves the heading 1.4 deg off
(docs/reliability.md). The CAN rows keep coming during such a gap, and the rear axle is a yaw-rate
sensor: a rigid, unsteered axle's wheels move at v_x +- w_z t_r / 2 (FRD b-frame, left +), so

    w_z,w = (v_rl - v_rr) / t_r                                                  (B.1)

and the centripetal share of the lateral specific force follows from it (steady state, v_y' = 0):

    f_y,w = v_ra w_z,w,   v_ra = (v_rl + v_rr) / 2                               (B.2)

Where the rows cover a gap, nodes are put into it every ``nav.imu_bridge_node_s``; their input is
the linear interpolation u_lin of nav_interval_into plus the wheels' deviation from their own
linear interpolation between the gap's ends,

    w_z = w_z,lin + (w_z,w - w_z,w,lin) / k,   f_y = f_y,lin + (f_y,w - f_y,w,lin) / k    (B.3)

so the nodes meet the samples around the gap and the wheels' offsets (rolling radii, the gyro's
bias) cancel; k is the wheels' yaw-rate gain against the gyro, fitted on the IMU samples before the
gap (least squares, where the yaw rate varied enough; else 1). The line u_lin of the nodes starts
at a least-squares line through the IMU samples of the END_FIT_S before the gap, evaluated at its
start (one sample's noise, held over 2 s, is a third of a degree; a mean would lag a ramp), and
ends at the first sample after it, as nav_interval_into's does: a fit there would need samples
the filter has not got at that time, and the causal solution would not be causal.
The body rolls with the lateral force (quasi-static, the suspension's roll gradient c), and a
roll the filter misses tilts gravity into f_y after the gap:

    w_x = w_x,lin + (rho - rho_lin),   rho = d/dt (c f_y,w / k)                      (B.4)

with c the least-squares slope of the gyro's w_x on the derivative of f_y before the gap (0 where
f_y did not vary). Between nodes the filter interpolates and grows Q per node interval as over any
gap (evade.nav.eskf.gap_noise_psd), so the node spacing also sets how much less the filter is told
it knows: 0.02 rad/s over 0.1-s intervals of a 2-s gap grows the heading's sigma by 0.5 deg
instead of 2.3 deg. The nodes are the filter's own: nav.parquet
has rows only at the IMU's samples. A gap the rows do not cover with finite rear wheel speeds
above ``nav.imu_bridge_min_speed_mps`` (a frozen or dropped signal, standstill) keeps the plain
interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from evade.nav.aid import vehicle_frame
from evade.nav.eskf import GAP_MIN_PERIODS
from evade.nav.ins import U_F, U_W

FIT_WINDOW_S = 30.0          # IMU samples before a gap the wheels' gain and the roll slope are fitted on
FIT_MIN_STD_RADPS = 0.02     # the gain only where the yaw rate's standard deviation there reaches this
GAIN_RANGE = (0.5, 1.5)      # a fitted gain outside is not trusted (1 instead)
FIT_MIN_STD_JERK = 1.0       # the roll slope only where the derivative of f_y varied this much [m/s^3]
ROLL_SLOPE_RANGE = (-0.02, 0.0)   # c of (B.4): the body rolls outwards, at most ~1 deg per m/s^2
END_FIT_S = 0.2              # the line of the nodes starts at a line fit of the IMU over this before the gap
SMOOTH_S = 0.05              # the wheel rows are averaged over +- this around each node and end
MAX_ROW_GAP_S = 0.1          # a longer pause between rows inside the gap: not covered


def rear_axle_yaw_rate_b(v_rl_mps: np.ndarray, v_rr_mps: np.ndarray, track_rear_m: float) -> np.ndarray:
    """Yaw rate about the FRD b-frame's z axis from the rear wheel speeds (B.1) [rad/s]."""
    return (v_rl_mps - v_rr_mps) / track_rear_m


def centripetal_specific_force_b(v_ra_mps: np.ndarray, w_z_radps: np.ndarray) -> np.ndarray:
    """Lateral (FRD y) specific force of a steady turn at speed v_ra and yaw rate w_z (B.2) [m/s^2]."""
    return v_ra_mps * w_z_radps


def shape_over_line(y: np.ndarray, y0: float, y1: float, s: np.ndarray) -> np.ndarray:
    """y minus the line from y0 to y1 at the fractions s of the gap: the part of (B.3) a linear
    interpolation misses."""
    return y - (y0 + (y1 - y0) * s)


def wheel_gain(w_z_imu: np.ndarray, w_z_wheels: np.ndarray) -> float:
    """k of (B.3): the least-squares slope of the wheels' yaw rate on the gyro's, when the gyro's
    varied by FIT_MIN_STD_RADPS and the slope is within GAIN_RANGE; else 1."""
    ok = np.isfinite(w_z_imu) & np.isfinite(w_z_wheels)
    if ok.sum() < 50 or np.std(w_z_imu[ok]) < FIT_MIN_STD_RADPS:
        return 1.0
    k = float(np.polyfit(w_z_imu[ok], w_z_wheels[ok], 1)[0])
    return k if GAIN_RANGE[0] <= k <= GAIN_RANGE[1] else 1.0


def end_value(t: np.ndarray, u: np.ndarray, rows: slice, t_end: float) -> np.ndarray:
    """The input at t_end from a least-squares line through the samples ``rows`` (each column)."""
    tt, uu = t[rows], u[rows]
    if len(tt) < 3:
        return uu[-1] if t_end >= tt[-1] else uu[0]
    a = np.stack([np.ones_like(tt), tt - t_end], axis=1)
    return np.linalg.lstsq(a, uu, rcond=None)[0][0]


def roll_slope(t: np.ndarray, w_x: np.ndarray, f_y: np.ndarray) -> float:
    """c of (B.4): the least-squares slope of w_x on d f_y / dt (both averaged over 0.1 s) where
    the derivative varied by FIT_MIN_STD_JERK and the slope is within ROLL_SLOPE_RANGE; else 0."""
    if len(t) < 50:
        return 0.0
    box = np.ones(10) / 10.0
    jerk = np.gradient(np.convolve(f_y, box, "same"), t)[10:-10]
    rate = np.convolve(w_x, box, "same")[10:-10]
    if len(jerk) < 30 or np.std(jerk) < FIT_MIN_STD_JERK:
        return 0.0
    c = float(np.polyfit(jerk, rate, 1)[0])
    return c if ROLL_SLOPE_RANGE[0] <= c <= ROLL_SLOPE_RANGE[1] else 0.0


@dataclass
class BridgedGap:
    t0: float        # last IMU sample before the gap [s]
    t1: float        # first after it [s]
    nodes: int       # nodes put into it
    gain: float      # k of (B.3)
    roll_slope: float  # c of (B.4) [rad/s per m/s^3]


@dataclass
class Bridge:
    """The IMU samples with the nodes put into the gaps the wheels cover (``node`` marks them)."""
    t: np.ndarray
    u: np.ndarray
    node: np.ndarray
    gaps: list[BridgedGap] = field(default_factory=list)


class _Wheels:
    """The rear wheel rows (as the aids read them, evade.nav.aid.vehicle_frame) as running sums,
    for the averages around a time."""

    def __init__(self, vehicle: pd.DataFrame, track_rear_m: float) -> None:
        v = vehicle_frame(vehicle)
        self.t = v["t"].to_numpy()
        rl, rr = v["wheel_speed_rl"].to_numpy(), v["wheel_speed_rr"].to_numpy()
        self.finite = np.isfinite(rl) & np.isfinite(rr)
        w_z = np.where(self.finite, rear_axle_yaw_rate_b(rl, rr, track_rear_m), 0.0)
        v_ra = np.where(self.finite, 0.5 * (rl + rr), 0.0)
        self._sums = [np.r_[0.0, np.cumsum(a)] for a in (self.finite.astype(float), w_z, v_ra,
                                                         centripetal_specific_force_b(v_ra, w_z))]
        self.t_finite, self.w_z_finite = self.t[self.finite], w_z[self.finite]

    def means(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(w_z,w, v_ra, f_y,w) averaged over the rows within +-SMOOTH_S of each t (NaN: none)."""
        lo = np.searchsorted(self.t, t - SMOOTH_S, side="left")
        hi = np.searchsorted(self.t, t + SMOOTH_S, side="right")
        n = self._sums[0][hi] - self._sums[0][lo]
        with np.errstate(invalid="ignore", divide="ignore"):
            return tuple(np.where(n > 0, (s[hi] - s[lo]) / n, np.nan) for s in self._sums[1:])

    def cover(self, t0: float, t1: float, min_speed_mps: float) -> bool:
        """Finite rows from t0 to t1 without a pause longer than MAX_ROW_GAP_S, above the speed."""
        i0, i1 = np.searchsorted(self.t, [t0 - SMOOTH_S, t1 + SMOOTH_S])
        tt = self.t[i0:i1]
        if len(tt) < 2 or not self.finite[i0:i1].all() or tt[0] > t0 or tt[-1] < t1:
            return False
        if np.diff(tt).max() > MAX_ROW_GAP_S:
            return False
        _, v_ra, _ = self.means(np.array([t0, t1]))
        return bool(np.all(v_ra >= min_speed_mps))


def bridge_imu_gaps(t: np.ndarray, u: np.ndarray, vehicle: pd.DataFrame | None, profile: Any,
                    dt_nominal: float) -> Bridge:
    """The IMU samples t (n,), u (n, 6) with nodes (B.3) in every gap (more than GAP_MIN_PERIODS
    nominal periods, at most nav.imu_gap_max_s) the vehicle table's rear wheel speeds cover, when
    nav.imu_bridge is "wheels"."""
    nav = profile["nav"]
    plain = Bridge(t, u, np.zeros(len(t), bool))
    if (nav["imu_bridge"] != "wheels" or vehicle is None or len(vehicle) < 2
            or not {"t", "wheel_speed_rl", "wheel_speed_rr"}.issubset(vehicle.columns)):
        return plain
    dt = np.diff(t)
    gaps = np.flatnonzero((dt > GAP_MIN_PERIODS * dt_nominal) & (dt <= float(nav["imu_gap_max_s"])))
    if not len(gaps):
        return plain
    wheels = _Wheels(vehicle, float(profile["vehicle"]["track_rear_m"]))
    node_s = float(nav["imu_bridge_node_s"])
    w_x, w_z = U_W, U_W + 2
    f_y = U_F + 1
    pieces_t, pieces_u, done = [], [], []
    for g in gaps:
        t0, t1 = float(t[g]), float(t[g + 1])
        n_nodes = min(int(np.ceil((t1 - t0) / node_s - 0.5)),     # node intervals stay gaps for Q
                      int((t1 - t0) / (1.2 * GAP_MIN_PERIODS * dt_nominal))) - 1
        if n_nodes < 1 or not wheels.cover(t0, t1, float(nav["imu_bridge_min_speed_mps"])):
            continue
        before = slice(np.searchsorted(t, t0 - FIT_WINDOW_S), g + 1)
        k = wheel_gain(u[before, w_z], np.interp(t[before], wheels.t_finite, wheels.w_z_finite))
        c = roll_slope(t[before], u[before, w_x], u[before, f_y])
        grid = t0 + (t1 - t0) * np.arange(n_nodes + 2) / (n_nodes + 1)   # t0, the nodes, t1
        tn, s = grid[1:-1], (grid[1:-1] - t0) / (t1 - t0)
        u0 = end_value(t, u, slice(np.searchsorted(t, t0 - END_FIT_S), g + 1), t0)
        u1 = u[g + 1]                           # causal: the first sample after the gap, as nav_interval_into
        un = u0 + (u1 - u0) * s[:, None]                                # u_lin
        w_zw, _, f_yw = wheels.means(grid)
        un[:, w_z] += shape_over_line(w_zw[1:-1], w_zw[0], w_zw[-1], s) / k          # (B.3)
        un[:, f_y] += shape_over_line(f_yw[1:-1], f_yw[0], f_yw[-1], s) / k
        rho = np.gradient(c * f_yw / k, grid)                                         # (B.4)
        un[:, w_x] += shape_over_line(rho[1:-1], rho[0], rho[-1], s)
        pieces_t.append(tn)
        pieces_u.append(un)
        done.append(BridgedGap(t0, t1, n_nodes, k, c))
    if not done:
        return plain
    t_all = np.concatenate([t, *pieces_t])
    order = np.argsort(t_all, kind="stable")
    node = np.r_[np.zeros(len(t), bool), np.ones(len(t_all) - len(t), bool)][order]
    return Bridge(t_all[order], np.concatenate([u, *pieces_u])[order], node, done)

