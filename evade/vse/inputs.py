"""The estimator's inputs: alignment onto nav's time, plausibility checks and the reasons to pause
(ch. 4.6.1), and the run-log events of the pauses."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from evade.faults import VSE_DIVERGED, VSE_PAUSED, FaultEvent
from evade.jit import kernel
from evade.runlog import RunLog
from evade.vse.layout import U_STEER, U_WHEELS, Y_V_CG

STAGE = "vse"

REASONS = ("", "low speed", "wheel speed dropout", "wheel speed implausible", "reverse driving",
           "steering angle out of range", "navigation outputs missing", "estimator diverged",
           "outside the vehicle CAN data", "navigation filter initialising")
(R_OK, R_LOW_SPEED, R_WHEEL_DROPOUT, R_WHEEL_IMPLAUSIBLE, R_REVERSE, R_STEER, R_NAV, R_DIVERGED,
 R_NO_VEHICLE, R_NAV_INIT) = range(10)
INFO_REASONS = (R_LOW_SPEED, R_NO_VEHICLE, R_NAV_INIT)   # normal operation: info, not warnings


NAV_INPUTS = ("a_x_cg", "a_y_cg", "yaw_rate_cg", "v_cg")
# the columns of the vehicle table giving u[U_STEER], u[U_WHEEL_FL .. U_WHEEL_RR], in that order
VEHICLE_INPUTS = ("steer_angle", "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")


def align_to(t_grid: np.ndarray, t_src: np.ndarray, values: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Linear interpolation of ``values`` onto ``t_grid``; NaN where the bracketing samples are
    further apart than ``max_gap_s`` or outside the source span (never extrapolated or bridged)."""
    good = np.isfinite(t_src) & np.isfinite(values)
    ts, vs = t_src[good], values[good]
    out = np.full(t_grid.shape, np.nan)
    if ts.size < 2:
        return out
    order = np.argsort(ts, kind="stable")
    ts, vs = ts[order], vs[order]
    j = np.searchsorted(ts, t_grid, side="right")
    inside = (j > 0) & (j < ts.size)
    inside |= (j == ts.size) & (t_grid == ts[-1])
    jj = np.clip(j, 1, ts.size - 1)
    t0, t1 = ts[jj - 1], ts[jj]
    gap_ok = ((t1 - t0) <= max_gap_s) | (t_grid == t0)      # a sample exactly on the grid is kept
    w = np.where(t1 > t0, (t_grid - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    val = vs[jj - 1] + w * (vs[jj] - vs[jj - 1])
    ok = inside & gap_ok
    out[ok] = val[ok]
    return out


@kernel
def speed_hysteresis(v_cg, v_off, v_on):
    """True where the speed gate is open: closes below v_off, opens again above v_on (ch. 4.6.1)."""
    return speed_gate(v_cg, v_off, v_on, False)[0]


@kernel
def speed_gate(v_cg, v_off, v_on, on):
    """speed_hysteresis continuing from the gate state ``on``: (open per row, state after the last)."""
    n = v_cg.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        v = v_cg[k]
        if not np.isfinite(v):
            on = False
        elif on and v < v_off:
            on = False
        elif not on and v > v_on:
            on = True
        out[k] = on
    return out, on


def input_reasons(t: np.ndarray, u: np.ndarray, y: np.ndarray, nav: pd.DataFrame, profile,
                  t_vehicle: np.ndarray | None = None) -> np.ndarray:
    """Per-step reason code (REASONS) why the estimator must not run; 0 where the input is good."""
    return _input_reasons(t, u, y, nav, profile, t_vehicle, False)[0]


def _input_reasons(t, u, y, nav, profile, t_vehicle, gate_on):
    """input_reasons continuing the speed gate from ``gate_on``: (reasons, gate state after)."""
    c = profile["vse"]
    n = t.size
    reason = np.zeros(n, dtype=np.int64)

    def mark(mask, code):
        sel = mask & (reason == R_OK)
        reason[sel] = code

    if t_vehicle is not None:
        tv = t_vehicle[np.isfinite(t_vehicle)]
        if tv.size:
            mark((t < tv.min()) | (t > tv.max()), R_NO_VEHICLE)

    nav_missing = ~np.all(np.isfinite(y), axis=1)
    if "mode" in nav.columns:
        nav_init = nav["mode"].to_numpy() == "init"
        mark(nav_init, R_NAV_INIT)
        nav_missing |= nav_init
    mark(nav_missing, R_NAV)
    v_cg = y[:, Y_V_CG]
    gate, gate_on = speed_gate(np.where(nav_missing, np.nan, v_cg), c["v_off_mps"], c["v_on_mps"], gate_on)
    mark(~gate, R_LOW_SPEED)
    if {"vel_n_cg", "vel_e_cg", "yaw"}.issubset(nav.columns):
        yaw = nav["yaw"].to_numpy(float)
        v_long = nav["vel_n_cg"].to_numpy(float) * np.cos(yaw) + nav["vel_e_cg"].to_numpy(float) * np.sin(yaw)
        mark(v_long < 0.0, R_REVERSE)
    wheels = u[:, U_WHEELS]
    mark(~np.all(np.isfinite(wheels), axis=1), R_WHEEL_DROPOUT)
    mark(np.any(wheels < 0.0, axis=1), R_REVERSE)
    mark(wheel_speeds_implausible(wheels, v_cg, c["wheel_speed_max_rel_dev"]), R_WHEEL_IMPLAUSIBLE)
    steer = u[:, U_STEER]
    mark(~np.isfinite(steer), R_STEER)
    mark(np.abs(np.nan_to_num(steer)) > c["steer_max_rad"], R_STEER)
    return reason, bool(gate_on)


def wheel_speeds_implausible(wheels_mps: np.ndarray, v_cg_mps: np.ndarray, max_rel_dev: float) -> np.ndarray:
    """Rows where a wheel speed is off the median of the four by more than ``max_rel_dev`` of it (a
    sensor against its peers: a stuck or spiking sensor), or the median is off the navigation's
    v_CG by as much (all four wrong: a scaling of the CAN signal, a speed the navigation does not
    share). Not in the thesis. The peers decide for one wheel, so a wheel that spins up or locks is
    judged by the other wheels alone, whatever the navigation filter's speed is within its
    millimetres per second."""
    with np.errstate(invalid="ignore", divide="ignore"):
        median = np.median(wheels_mps, axis=1)
        off_peers = np.any(np.abs(wheels_mps - median[:, None]) > max_rel_dev * median[:, None], axis=1)
        off_nav = np.abs(median - v_cg_mps) > max_rel_dev * v_cg_mps
    return off_peers | off_nav


class PauseLog:
    """One run-log event per paused interval, when and why (low speed is info, the rest
    warnings), from the per-step reasons fed in consecutive pieces; ``close`` ends the last one."""

    MAX_EVENTS = 50

    def __init__(self, log: RunLog) -> None:
        self.log = log
        self.shown: dict[int, int] = {}
        self.code = R_OK           # the open interval: reason, first and last time, steps
        self.t0 = self.t1 = math.nan
        self.steps = 0

    def feed(self, t: np.ndarray, reason: np.ndarray) -> None:
        if reason.size == 0:
            return
        change = np.flatnonzero(np.diff(reason) != 0) + 1
        for s, e in zip(np.concatenate([[0], change]), np.concatenate([change, [reason.size]])):
            code = int(reason[s])
            if code != self.code:
                self._end(float(t[s]))
                self.code, self.t0, self.steps = code, float(t[s]), 0
            self.t1 = float(t[e - 1])
            self.steps += int(e - s)

    def close(self) -> None:
        self._end(None)
        self.code = R_OK
        for code, cnt in self.shown.items():
            if cnt > self.MAX_EVENTS:
                self.log.warning(STAGE, f"{cnt - self.MAX_EVENTS} further pauses for '{REASONS[code]}' not listed",
                                 key=f"vse_{REASONS[code].replace(' ', '_')}")
        self.shown.clear()

    def _end(self, t_resume: float | None) -> None:
        code = self.code
        if code == R_OK or self.steps == 0:
            return
        name = REASONS[code].replace(' ', '_')
        self.log.count(f"vse.paused.{name}", self.steps)
        self.shown[code] = self.shown.get(code, 0) + 1
        if self.shown[code] > self.MAX_EVENTS:
            return
        resume = f", re-initialised at t={t_resume:.3f}s" if t_resume is not None else ", not resumed before the end"
        span = (f"at {self.t0:.3f} s (1 step)" if self.steps == 1
                else f"{self.t0:.3f}-{self.t1:.3f} s ({self.steps} steps)")
        msg = f"estimator paused {span}: {REASONS[code]}{resume}"
        if code in INFO_REASONS:
            self.log.info(STAGE, msg, t=self.t0, key=f"vse_{name}")
        else:
            kind = VSE_DIVERGED if code == R_DIVERGED else VSE_PAUSED
            self.log.fault(FaultEvent(kind, f"vse.{name}", self.t0, self.t1, self.steps, msg, STAGE),
                           level="warning", key=f"vse_{name}")


def angular_term_rows(nav: pd.DataFrame, profile) -> np.ndarray:
    """1.0 for the rows whose a_x_cg, a_y_cg lack the angular-acceleration term of the CG transfer
    (the measurement model then adds psi'' x r with psi'' = f_3), else 0.0: from the nav column
    a_cg_angular_acceleration (evade.nav writes it), else vse.accel_without_angular_acceleration."""
    n = len(nav)
    if "a_cg_angular_acceleration" in nav.columns:
        have = nav["a_cg_angular_acceleration"].to_numpy()
        have = np.asarray(np.nan_to_num(have.astype(np.float64), nan=1.0) > 0.5)
        return np.where(have, 0.0, 1.0)
    return np.full(n, 1.0 if profile["vse"]["accel_without_angular_acceleration"] else 0.0)
