"""Driver models for the manually driven manoeuvres (and the fallback of autonomous scenarios).

* Path following: a preview (pure-pursuit) driver. It looks ``max(min, T_p v)`` ahead along the
  path, steers onto the circle through that point, and adds a learned understeer correction
  (delta = (l + K_us v^2) kappa_demand). It reacts every 10 ms like the ECU tasks.
* Speed: follows the scenario's speed profile v_ref(t) with feed-forward of dv_ref/dt and PI on the
  speed error; the acceleration demand goes to the engine (positive) or the brake booster's
  deceleration controller (negative), like a driver's pedals.

The functions are compiled; their state (path index, integrator) lives in the loop's arrays.
"""

from __future__ import annotations

import math

import numpy as np

from evade.jit import kernel


@kernel
def path_nearest_index(px: float, py: float, idx: int, xs: np.ndarray, ys: np.ndarray, closed: bool,
                       window: int) -> int:
    """Index of the path point nearest to (px, py), searched around the previous index."""
    n = xs.shape[0]
    best = idx
    best_d = 1e300
    for k in range(idx - window, idx + window + 1):
        j = k % n if closed else min(max(k, 0), n - 1)
        d = (xs[j] - px) ** 2 + (ys[j] - py) ** 2
        if d < best_d:
            best_d = d
            best = j
    return best


@kernel
def path_point_ahead(idx: int, dist: float, ss: np.ndarray, xs: np.ndarray, ys: np.ndarray,
                     closed: bool) -> tuple[float, float]:
    """Point at station s[idx] + dist, linearly interpolated (wraps on closed paths; beyond the end
    of an open path, extrapolates along the last tangent)."""
    n = ss.shape[0]
    length = ss[n - 1]
    s = ss[idx] + dist
    if closed:
        s = s % length
    elif s >= length:
        hx = xs[n - 1] - xs[n - 2]
        hy = ys[n - 1] - ys[n - 2]
        hn = math.sqrt(hx * hx + hy * hy)
        return xs[n - 1] + hx / hn * (s - length), ys[n - 1] + hy / hn * (s - length)
    j = np.searchsorted(ss, s) - 1
    j = min(max(j, 0), n - 2)
    f = (s - ss[j]) / (ss[j + 1] - ss[j])
    return xs[j] + f * (xs[j + 1] - xs[j]), ys[j] + f * (ys[j + 1] - ys[j])


@kernel
def preview_steering(px: float, py: float, heading: float, v: float, target_x: float, target_y: float,
                     wheelbase: float, understeer_gain: float) -> float:
    """Pure-pursuit steering onto the target point: curvature 2 y_v / d^2 of the circle through
    the target in the vehicle frame, times (l + K_us v^2)."""
    dxg = target_x - px
    dyg = target_y - py
    ch, sh = math.cos(heading), math.sin(heading)
    xv = ch * dxg + sh * dyg
    yv = -sh * dxg + ch * dyg
    d2 = max(xv * xv + yv * yv, 1e-6)
    kappa = 2.0 * yv / d2
    return (wheelbase + understeer_gain * v * v) * kappa


@kernel
def speed_reference(t: float, ts: np.ndarray, vs: np.ndarray) -> tuple[float, float]:
    """Piecewise-linear speed profile: (v_ref, dv_ref/dt) at time t (held beyond the ends)."""
    n = ts.shape[0]
    if n == 1 or t <= ts[0]:
        return vs[0], 0.0
    if t >= ts[n - 1]:
        return vs[n - 1], 0.0
    j = np.searchsorted(ts, t) - 1
    j = min(max(j, 0), n - 2)
    slope = (vs[j + 1] - vs[j]) / (ts[j + 1] - ts[j])
    return vs[j] + slope * (t - ts[j]), slope


@kernel
def speed_controller(v: float, v_ref: float, a_ff: float, integ: float, dt: float, kp: float,
                     ki: float, a_min: float, a_max: float) -> tuple[float, float]:
    """Driver's pedal demand: a = a_ff + kp (v_ref - v) + integral, clipped to [a_min, a_max];
    the integral is frozen while the demand saturates. Returns (a_demand, integrator)."""
    err = v_ref - v
    a = a_ff + kp * err + integ
    if a_min < a < a_max:
        integ += ki * err * dt
    return min(max(a, a_min), a_max), integ
