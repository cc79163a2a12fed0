"""run_vse (a whole drive) and StreamingVSE (the same filter fed piece by piece)."""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np
import pandas as pd

from evade.covcheck import check_stack, covcheck_on
from evade.errors import DataError
from evade.frames import frame_of_columns, frame_of_pieces
from evade.runlog import RunLog
from evade.tyre import WHEELS
from evade.vse.ekf import noise_matrices
from evade.vse.inputs import (NAV_INPUTS, R_DIVERGED, R_OK, REASONS, STAGE, VEHICLE_INPUTS, PauseLog,
                              _input_reasons, align_to, angular_term_rows, input_reasons)
from evade.vse.kernel import FilterState, NominalRows, StepInputs, estimator_config, no_nominal_rows, run_steps
from evade.vse.layout import (NU, U_AX, U_AY, U_STEER, X_THETA_FX, X_THETA_FY, X_VX, X_VY, X_YAW_RATE, Y_AX,
                              Y_AY, Y_V_CG, Y_YAW_RATE)
from evade.vse.model import pack_parameters
from evade.vse.smoother import smooth_rows
from evade.vse import yardstick as yd

# run_vse's filters run over pieces of this many steps (11 min at 100 Hz): per piece, their
# per-step rows are 14 MB a filter; over a four-hour drive's 1.44 M steps they were 311 MB
VSE_PIECE_STEPS = 65536

# the states the smoother's columns give (name in vse.parquet, index in x)
SMOOTHED_STATES = (("v_x", X_VX), ("v_y", X_VY), ("yaw_rate", X_YAW_RATE), ("theta_fy", X_THETA_FY))

def run_vse(tables: dict[str, pd.DataFrame], nav: pd.DataFrame, profile, log: RunLog,
            progress: Callable[[int, int, str], None] | None = None) -> pd.DataFrame:
    """Replay the vehicle state estimator on a drive (vse.parquet rows, one per nav step).

    ``tables["vehicle"]`` (wheel speeds [m/s], steer_angle [rad]) is interpolated onto nav's t;
    nav supplies a_x_cg, a_y_cg, yaw_rate_cg, v_cg (4.1)-(4.5) and, for the reverse check,
    vel_n_cg, vel_e_cg, yaw. Columns: t, v_x, v_y, yaw_rate, theta_fx, theta_fy, cond_fx, cond_fy,
    cond_fxy (condition numbers normalised by their Table D.2 thresholds, (4.45)), obs_fx, obs_fy,
    alpha_fl..rr, lambda_fl..rr, innov_a_x, innov_a_y, innov_yaw_rate, innov_v_cg, active,
    inactive_reason, sigma_v_x, sigma_v_y, sigma_yaw_rate, sigma_theta_fx, sigma_theta_fy.
    Estimates are NaN exactly where ``active`` is false. ``progress(done, total, "vse")`` is
    called before and after the compiled loop (a 30 s drive takes well under a second).
    """
    if "vehicle" not in tables or tables["vehicle"] is None or len(tables["vehicle"]) == 0:
        raise DataError("vse: no 'vehicle' table (wheel speeds, steer_angle) in the drive; "
                        "check the [signals] mapping of the profile")
    veh = tables["vehicle"]
    _check_columns(veh, nav)
    gap = profile["vse"]["input_max_gap_s"]
    t = nav["t"].to_numpy(np.float64)
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise DataError("vse: nav 't' is not strictly increasing")
    tv = veh["t"].to_numpy(np.float64)
    u = np.empty((t.size, NU))
    for i, col in enumerate(VEHICLE_INPUTS):
        u[:, U_STEER + i] = align_to(t, tv, veh[col].to_numpy(np.float64), gap)
    y = _nav_measurements(nav, u)

    reason = input_reasons(t, u, y, nav, profile, tv)
    est = _Estimator(profile)
    if progress is not None:
        progress(0, t.size, STAGE)
    yard = yd.nav_lateral_velocity(nav, yd.sigma_unstated(profile["vse"]))
    tan_on = angular_term_rows(nav, profile)
    # the filters run over consecutive pieces of the drive (their state carried from one to the
    # next, the same numbers as one call): their per-step rows, 27 columns each, are then held for
    # one piece, not for the whole drive; the smoother reads the whole drive's rows at once
    piece = t.size if profile["vse"]["smoother"] else VSE_PIECE_STEPS
    pieces = []
    for i0 in range(0, max(t.size, 1), max(piece, 1)):
        s = slice(i0, i0 + piece)
        pieces.append(est.run(t[s], u[s], y[s], reason[s], tan_on[s],
                              yd.NavLateralVelocity(yard.v_y_mps[s], yard.var_mps2[s])))
        if progress is not None and t.size > piece:
            progress(min(i0 + piece, t.size), t.size, STAGE)
    out = frame_of_pieces(pieces)
    if profile["vse"]["smoother"]:
        out = with_smoothed_columns(out, est.last_rows, est.smoothed_choice())
        if profile["vse"]["smoother_pseudo_v_y"] == "nav":
            out = with_pseudo_measured_v_y(out, yard, nav["a_y_cg"].to_numpy(np.float64),
                                           yd.bias_model(profile["vse"]))
    pauses = PauseLog(log)
    pauses.feed(t, reason)
    pauses.close()
    if est.diverged_steps:
        log.count("vse.diverged_steps", est.diverged_steps)
    gaps = step_gaps(t, reason, float(profile["vse"]["step_max_s"]))
    if gaps:
        log.count("vse.step_gap_reinit", gaps)
    if progress is not None:
        progress(t.size, t.size, STAGE)
    return out


def step_gaps(t: np.ndarray, reason: np.ndarray, step_max_s: float) -> int:
    """Rows where the estimator re-initialises because the interval from the previous row, both
    with good input, is longer than vse.step_max_s (see evade.vse.kernel.run_steps)."""
    ok = reason == 0
    return int(np.count_nonzero(ok[1:] & ok[:-1] & (np.diff(t) > step_max_s)))


def with_smoothed_columns(out: pd.DataFrame, rows, choice=None) -> pd.DataFrame:
    """vse rows plus the RTS-smoothed states (evade.vse.smoother): <state>_smoothed and
    sigma_<state>_smoothed for v_x, v_y, yaw_rate, theta_fy. ``choice`` (vse.adaptation =
    "yardstick"): (nominal filter's rows, per row whether the adaptive filter's is the output);
    each row's smoothed states are those of the filter whose row it is."""
    sm = smooth_rows(rows)
    if choice is not None:
        nominal_rows, adaptive = choice
        sn = smooth_rows(nominal_rows)
        sm = type(sm)(np.where(adaptive[:, None], sm.x, sn.x), np.where(adaptive[:, None, None], sm.p, sn.p))
    cols = {}
    for name, i in SMOOTHED_STATES:
        cols[f"{name}_smoothed"] = sm.x[:, i]
    for name, i in SMOOTHED_STATES:
        cols[f"sigma_{name}_smoothed"] = np.sqrt(np.maximum(sm.p[:, i, i], 0.0))
    return pd.concat([out, pd.DataFrame(cols, index=out.index)], axis=1)


class FusionCarry(NamedTuple):
    """vse.fused_v_y across the pieces of a drive: the forward filter's state and whether the
    last row was active (a stretch continues only then)."""

    state: yd.FusionState | None
    last_ok: bool


def with_fused_v_y(out: pd.DataFrame, yard: yd.NavLateralVelocity, a_y: np.ndarray, model: yd.BiasModel,
                   carry: FusionCarry) -> tuple[pd.DataFrame, FusionCarry]:
    """vse.fused_v_y: v_y_fused, sigma_v_y_fused = the causal v_y less b_k|k of (Y6)-(Y8) on the
    navigation filter's lateral velocity (evade.vse.yardstick.filter_bias), continuing ``carry``."""
    base = out["v_y"].to_numpy(np.float64)
    ok, start = _stretches(out, base, carry.last_ok)
    t = out["t"].to_numpy(np.float64)
    fb = yd.filter_bias(t[ok], (base - yard.v_y_mps)[ok], yard.var_mps2[ok], a_y[ok], start[ok], model,
                        state=carry.state)
    v_y, sig = np.full(len(out), np.nan), np.full(len(out), np.nan)
    v_y[ok] = base[ok] - fb.bias                                                          # (Y9), causal
    sig[ok] = np.sqrt(np.maximum(fb.var, 0.0))
    out = out.copy()
    out["v_y_fused"] = v_y
    out["sigma_v_y_fused"] = sig
    last_ok = bool(ok[-1]) if len(ok) else carry.last_ok
    return out, FusionCarry(fb.state if ok.any() else carry.state, last_ok)


def _stretches(out, base, last_ok=False):
    """Rows the bias filter runs on (active, finite v_y) and where a new stretch begins."""
    ok = np.isfinite(base) & out["active"].to_numpy(bool)
    start = ok & ~np.concatenate([[last_ok], ok[:-1]])
    return ok, start


def _bias_removed(out, base, yard, a_y, model, estimate):
    """base - b of ``estimate`` (smooth_bias) over each stretch of active rows, and sqrt(P_bb);
    NaN elsewhere."""
    ok, start = _stretches(out, base)
    t = out["t"].to_numpy(np.float64)
    sb = estimate(t[ok], (base - yard.v_y_mps)[ok], yard.var_mps2[ok], a_y[ok], start[ok], model)
    v_y, sig = np.full(len(out), np.nan), np.full(len(out), np.nan)
    v_y[ok] = base[ok] - sb.bias                                                          # (Y9)
    sig[ok] = np.sqrt(np.maximum(sb.var, 0.0))
    return v_y, sig


def with_pseudo_measured_v_y(out: pd.DataFrame, yard: yd.NavLateralVelocity, a_y: np.ndarray,
                             model: yd.BiasModel) -> pd.DataFrame:
    """vse.smoother_pseudo_v_y = "nav": v_y_smoothed and sigma_v_y_smoothed with the navigation
    filter's lateral velocity as a pseudo-measurement (evade.vse.yardstick, (Y6)-(Y9)); the RTS
    values move to v_y_smoothed_rts, sigma_v_y_smoothed_rts."""
    base = out["v_y_smoothed"].to_numpy(np.float64)
    v_y, sig = _bias_removed(out, base, yard, a_y, model, yd.smooth_bias)
    out = out.copy()
    out["v_y_smoothed_rts"] = base
    out["sigma_v_y_smoothed_rts"] = out["sigma_v_y_smoothed"]
    out["v_y_smoothed"] = v_y
    out["sigma_v_y_smoothed"] = sig
    return out


def _check_columns(veh: pd.DataFrame | None, nav: pd.DataFrame | None) -> None:
    if veh is not None:
        missing = [c for c in ("t",) + VEHICLE_INPUTS if c not in veh.columns]
        if missing:
            raise DataError(f"vse: vehicle table lacks column(s) {', '.join(missing)}; "
                            "expected t, steer_angle, wheel_speed_fl/fr/rl/rr")
    if nav is not None:
        missing = [c for c in ("t",) + NAV_INPUTS if c not in nav.columns]
        if missing:
            raise DataError(f"vse: nav table lacks CG output column(s) {', '.join(missing)} (4.1)-(4.5)")


def _nav_measurements(nav: pd.DataFrame, u: np.ndarray) -> np.ndarray:
    """u[:, U_ACCEL] = a_x, a_y at CG (inputs (4.22)); returns y = [a_x, a_y, psi', v_CG] (4.23)-(4.26)."""
    u[:, U_AX] = nav["a_x_cg"].to_numpy(np.float64)
    u[:, U_AY] = nav["a_y_cg"].to_numpy(np.float64)
    return np.column_stack([nav["a_x_cg"], nav["a_y_cg"], nav["yaw_rate_cg"], nav["v_cg"]]).astype(np.float64)


def check_rows(t: np.ndarray, rows) -> None:
    """debug.check_covariance: every prior and posterior covariance of the steps the estimator ran
    (not those where it diverged: the divergence check re-initialises them, and says so)."""
    ran = rows.active & ~rows.diverged
    pred = ran & rows.predicted
    check_stack(rows.p_prior[pred], t[pred], STAGE, "time update (prior)")
    check_stack(rows.p_post[ran], t[ran], STAGE, "measurement update (posterior)")


class _Estimator:
    """The profile's compiled parameters and the filter state: runs consecutive pieces of a drive."""

    def __init__(self, profile, covariances_read_outside: bool = False, observability_test: bool = True) -> None:
        self.par, self.tp = pack_parameters(profile, angular_term=True)
        self.noise = noise_matrices(profile)
        self.check_cov = covcheck_on(profile)        # debug.check_covariance (evade.covcheck)
        # the per-step covariances (StepRows.p_prior, f_k, p_post) only where something reads them
        keep = (bool(profile["vse"]["smoother"]) or self.check_cov or covariances_read_outside)
        self.cfg = estimator_config(profile, keep_covariances=keep, observability_test=observability_test)
        self.state = FilterState(self.cfg.p0_diag)
        self.diverged_steps = 0
        self.guarded = self.cfg.guarded
        # the last run's StepRows, for the smoother or a guarded filter's look at its nominal one;
        # else not kept: two filters' rows are about 170 MB for an hour, held beside their tables
        self.keep_rows = bool(profile["vse"]["smoother"]) or covariances_read_outside
        self.last_rows = None
        # vse.adaptation = "yardstick": this filter follows the thesis rule, a nominal one runs
        # beside it and nav's lateral velocity chooses per step (evade.vse.yardstick)
        self.selector = (yd.selector_settings(profile["vse"])
                         if self.cfg.adaptive and profile["vse"]["adaptation"] == "yardstick" else None)
        self.selector_state = yd.new_selector_state()
        self.last_choice = None
        # vse.fused_v_y: the forward filter of (Y6)-(Y8) on the output rows, carried across pieces
        self.fusion = yd.bias_model(profile["vse"]) if profile["vse"]["fused_v_y"] else None
        self.fusion_carry = FusionCarry(None, False)
        # the guarded adaptation compares itself with a nominal filter on the same inputs (G7); that
        # filter never adapts and its rows never show its observability test (4.42)-(4.47): the
        # adaptive filter's test, the one that decides, fills cond_* on every row (_run_selected)
        nominal_keys = {"adaptive": False, "adaptation": "thesis", "fused_v_y": False}
        self.nominal = (_Estimator(profile.overlay({"vse": nominal_keys}, "the nominal filter beside the adaptive one"),
                                   covariances_read_outside=self.guarded, observability_test=False)
                        if self.guarded or self.selector is not None else None)

    def smoothed_choice(self):
        """(nominal filter's rows, adaptive chosen per row) of the last run for the smoother, or None."""
        if self.selector is None or self.last_choice is None:
            return None
        return self.nominal.last_rows, self.last_choice

    def run(self, t: np.ndarray, u: np.ndarray, y: np.ndarray, reason: np.ndarray,
            tan_on: np.ndarray, yard: yd.NavLateralVelocity | None = None) -> pd.DataFrame:
        """vse.parquet rows for the steps t; ``reason`` (input_reasons) gets R_DIVERGED where the
        state diverged; ``yard`` nav's lateral velocity (vse.adaptation = "yardstick", vse.fused_v_y)."""
        if yard is None:
            yard = yd.NavLateralVelocity(np.full(len(t), np.nan), np.full(len(t), np.nan))
        if self.selector is not None:
            out = self._run_selected(t, u, y, reason, tan_on, yard)
        else:
            out = self._run_own(t, u, y, reason, tan_on)
        if self.fusion is not None:
            out, self.fusion_carry = with_fused_v_y(out, yard, u[:, U_AY], self.fusion, self.fusion_carry)
        return out

    def _run_selected(self, t, u, y, reason, tan_on, yard) -> pd.DataFrame:
        """(Y3)-(Y5): the thesis-adaptive rows where the selector chooses them, the nominal
        filter's elsewhere, with the selector's columns. The nominal filter's columns are copied
        out of its rows (which then go), the adaptive filter's chosen rows written into them, and
        one table made of them: the adaptive filter's rows are never a table of their own (about
        115 MB for an hour, at the estimator's peak)."""
        reason_nom = reason.copy()
        out = {c: np.array(v) for c, v in self.nominal._own_columns(t, u, y, reason_nom, tan_on).items()}
        own = self._own_columns(t, u, y, reason, tan_on)
        floor = self.selector.sigma_floor_mps
        l_ada = yd.yardstick_nll(own["v_y"], own["sigma_v_y"] ** 2, yard, floor)
        l_nom = yd.yardstick_nll(out["v_y"], out["sigma_v_y"] ** 2, yard, floor)
        both = own["active"] & out["active"]
        sel = yd.select_rows(t, l_ada, l_nom, self.selector, self.selector_state, both)
        self.selector_state = sel.state
        chosen = sel.adaptive & own["active"]
        self.last_choice = chosen
        if chosen.any():
            for c, v in out.items():
                v[chosen] = own[c][chosen]
        nominal_columns = tuple(out)
        reason[:] = np.where(chosen, reason, reason_nom)
        for c in ("cond_fx", "cond_fy", "cond_fxy"):     # the test that decides the adaptation
            out[c] = own[c]
        out["adaptive_selected"] = chosen
        out["adapt_fx"] = chosen & own["obs_fx"]
        out["adapt_fy"] = chosen & own["obs_fy"]
        out["theta_fy_adaptive"] = own["theta_fy"]
        out["sigma_theta_fy_data"] = out["sigma_theta_fy"]
        out["yardstick_v_y"] = yard.v_y_mps
        out["sigma_yardstick_v_y"] = np.sqrt(yard.var_mps2)
        out["yardstick_d"] = sel.d
        take = [c for c in nominal_columns if not c.startswith("cond_")]
        return frame_of_columns(out, take=take + ["adaptive_selected", "adapt_fx", "adapt_fy", "sigma_yardstick_v_y"])

    def _run_own(self, t, u, y, reason, tan_on) -> pd.DataFrame:
        return frame_of_columns(self._own_columns(t, u, y, reason, tan_on), take=("inactive_reason",))

    def _own_columns(self, t, u, y, reason, tan_on) -> dict[str, np.ndarray]:
        """This filter's vse.parquet columns over the steps t, as arrays (most of them views of
        its StepRows)."""
        inp = StepInputs(t, u, y, reason == R_OK, tan_on)
        nominal = no_nominal_rows()
        if self.guarded:
            self.nominal._own_columns(t, u, y, reason.copy(), tan_on)
            nr = self.nominal.last_rows
            nominal = NominalRows(nr.x_prior, nr.p_prior, nr.nll, nr.active)
        rows, self.state.clock = run_steps(inp, self.par, self.tp, self.noise, self.cfg, self.state.arrays,
                                           self.state.clock, nominal)
        xs, sig, conds, obs, alph, lams, innov = (rows.x, rows.sigma, rows.cond, rows.obs, rows.alpha,
                                                  rows.lam, rows.innov)
        self.last_rows = rows if self.keep_rows else None
        if self.check_cov:
            check_rows(t, rows)
        active, diverged = rows.active, rows.diverged
        reason[diverged] = R_DIVERGED
        self.diverged_steps += int(diverged.sum())
        out = {"t": t, "v_x": xs[:, X_VX], "v_y": xs[:, X_VY], "yaw_rate": xs[:, X_YAW_RATE],
               "theta_fx": xs[:, X_THETA_FX], "theta_fy": xs[:, X_THETA_FY],
               "cond_fx": conds[:, 0], "cond_fy": conds[:, 1], "cond_fxy": conds[:, 2],
               "obs_fx": obs[:, 0], "obs_fy": obs[:, 1]}
        for i, w in enumerate(WHEELS):
            out[f"alpha_{w}"] = alph[:, i]
        for i, w in enumerate(WHEELS):
            out[f"lambda_{w}"] = lams[:, i]
        for i, name in zip((Y_AX, Y_AY, Y_YAW_RATE, Y_V_CG), ("a_x", "a_y", "yaw_rate", "v_cg")):
            out[f"innov_{name}"] = innov[:, i]
        out["active"] = active
        out["inactive_reason"] = np.array(REASONS, dtype=object)[reason]
        for i, name in zip((X_VX, X_VY, X_YAW_RATE, X_THETA_FX, X_THETA_FY),
                           ("v_x", "v_y", "yaw_rate", "theta_fx", "theta_fy")):
            out[f"sigma_{name}"] = sig[:, i]
        if self.guarded:
            # the guarded adaptation (evade.vse.guard): where theta moved, the score statistics
            # (G4) and the data's standard deviation of theta in the window, 1/sqrt(I) (G2)
            out["adapt_fx"] = rows.adapt[:, 0]
            out["adapt_fy"] = rows.adapt[:, 1]
            out["score_fx"] = rows.guard_stat[:, 0]
            out["score_fy"] = rows.guard_stat[:, 1]
            out["sigma_theta_fx_data"] = rows.guard_stat[:, 2]
            out["sigma_theta_fy_data"] = rows.guard_stat[:, 3]
            out["nominal_fallback"] = rows.fallback
        return out


class StreamingVSE:
    """The estimator fed piece by piece, e.g. by a closed loop at every controller step.

    ``feed(nav_rows, vehicle_rows)`` takes the new rows of both inputs (the columns run_vse
    reads; either may be None or empty) and returns the vse.parquet rows that became final, in
    time order; concatenated over all calls and ``finish()`` they equal run_vse on all the data,
    bit for bit. A nav row becomes final once the vehicle CAN data brackets its time (a sample
    after it has arrived, or it lies beyond ``vse.input_max_gap_s`` of the last one), since the
    inputs are interpolated onto nav's time (align_to): the estimate lags the newest CAN sample
    by at most one CAN period. ``latest`` is the newest final row (a Series) or None.
    Both inputs must arrive in time order (nav strictly increasing, CAN non-decreasing);
    vehicle rows are kept only as far back as the interpolation of the pending rows needs.
    """

    def __init__(self, profile, log: RunLog | None = None) -> None:
        self.profile = profile
        self.log = log if log is not None else RunLog()
        self._est = _Estimator(profile)
        self._pauses = PauseLog(self.log)
        self._gap = float(profile["vse"]["input_max_gap_s"])
        self._nav = pd.DataFrame()
        self._veh = np.empty((0, 1 + len(VEHICLE_INPUTS)))     # t and VEHICLE_INPUTS per CAN row
        self._veh_t_first = math.nan
        self._nav_t_last = -math.inf
        self._gate_on = False
        self._finished = False
        self.latest: pd.Series | None = None

    def feed(self, nav_rows: pd.DataFrame | None, vehicle_rows: pd.DataFrame | None = None) -> pd.DataFrame:
        if self._finished:
            raise DataError("vse: StreamingVSE.feed after finish()")
        _check_columns(vehicle_rows if vehicle_rows is not None and len(vehicle_rows) else None,
                       nav_rows if nav_rows is not None and len(nav_rows) else None)
        if vehicle_rows is not None and len(vehicle_rows):
            rows = vehicle_rows[["t", *VEHICLE_INPUTS]].to_numpy(np.float64)
            tv = rows[:, 0]
            t_before = float(self._veh[-1, 0]) if len(self._veh) else -math.inf
            if np.any(np.diff(tv) < 0) or tv[0] < t_before:
                raise DataError(f"vse: vehicle rows out of time order (t={tv.min():.3f}s after "
                                f"t={t_before:.3f}s); StreamingVSE needs the CAN data in time order")
            if math.isnan(self._veh_t_first):
                self._veh_t_first = float(np.nanmin(tv)) if np.isfinite(tv).any() else math.nan
            self._veh = np.concatenate([self._veh, rows])
        if nav_rows is not None and len(nav_rows):
            tn = nav_rows["t"].to_numpy(np.float64)
            if not (np.all(np.diff(tn) > 0) and tn[0] > self._nav_t_last):
                raise DataError("vse: nav 't' is not strictly increasing across the fed rows")
            self._nav_t_last = float(tn[-1])
            self._nav = pd.concat([self._nav, nav_rows], ignore_index=True) if len(self._nav) \
                else nav_rows.reset_index(drop=True)
        return self._process(self._n_final())

    def finish(self) -> pd.DataFrame:
        """The remaining rows as run_vse gives them at the end of the data (no more CAN data
        comes: rows beyond it are paused 'outside the vehicle CAN data'); closes the pause log."""
        out = self._process(len(self._nav))
        self._pauses.close()
        if self._est.diverged_steps:
            self.log.count("vse.diverged_steps", self._est.diverged_steps)
        self._finished = True
        return out

    def _n_final(self) -> int:
        """How many of the pending nav rows the vehicle data received so far decides."""
        if not len(self._nav) or not len(self._veh):
            return 0
        t = self._nav["t"].to_numpy(np.float64)
        tv = self._veh[:, 0]
        n = int(np.searchsorted(t, np.nanmax(tv), side="left"))      # rows before the newest CAN sample
        for i in range(len(VEHICLE_INPUTS)):
            v = self._veh[:, 1 + i]
            good = np.isfinite(tv) & np.isfinite(v)
            if not good.any():
                continue                     # all NaN so far: NaN for every row (dropout) unless more comes
            t_good = tv[good]
            t_last = t_good[-1]
            # a row after the last finite sample is decided only if that sample lies beyond the gap
            undecided = (t >= t_last) & ~(t - t_last > self._gap)
            if undecided[:n].any():
                n = int(np.argmax(undecided))
        return n

    def _process(self, n: int) -> pd.DataFrame:
        if n == 0:
            return pd.DataFrame()
        nav = self._nav.iloc[:n].reset_index(drop=True)
        self._nav = self._nav.iloc[n:].reset_index(drop=True)
        t = nav["t"].to_numpy(np.float64)
        tv = self._veh[:, 0]
        u = np.empty((n, NU))
        for i in range(len(VEHICLE_INPUTS)):
            u[:, U_STEER + i] = align_to(t, tv, self._veh[:, 1 + i], self._gap)
        y = _nav_measurements(nav, u)
        t_span = (np.array([self._veh_t_first, np.nanmax(tv)]) if tv.size and np.isfinite(tv).any()
                  else None)
        reason, self._gate_on = _input_reasons(t, u, y, nav, self.profile, t_span, self._gate_on)
        out = self._est.run(t, u, y, reason, angular_term_rows(nav, self.profile),
                            yd.nav_lateral_velocity(nav, yd.sigma_unstated(self.profile["vse"])))
        self._pauses.feed(t, reason)
        self.latest = out.iloc[-1]
        self._trim_vehicle(float(t[-1]))
        return out

    def _trim_vehicle(self, t_done: float) -> None:
        """Drop the CAN rows no pending nav row (t > t_done) interpolates from: keep, per signal,
        from its last finite sample at or before t_done."""
        if len(self._veh) < 2:
            return
        tv = self._veh[:, 0]
        keep = tv.size
        for i in range(len(VEHICLE_INPUTS)):
            v = self._veh[:, 1 + i]
            idx = np.flatnonzero(np.isfinite(tv) & np.isfinite(v) & (tv <= t_done))
            keep = min(keep, int(idx[-1]) if idx.size else 0)
        if keep > 0:
            self._veh = self._veh[keep:]
