"""The figures behind every table: error statistics of an estimate against a reference.

Errors are always taken on the estimate's time base (the reference interpolated onto the
estimate's timestamps, never the other way round), over a window (the manoeuvre by default), with
the reference named. :func:`compute` turns a replay result into the content of ``metrics.json``;
the keys are documented in docs/metrics.md and read by users' CI scripts.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade import __version__
from evade.geo import wrap_angle  # (-pi, pi]; evade.reports.plots imports it from here


def interp_onto(t_est: np.ndarray, t_ref: np.ndarray, ref: np.ndarray, angle: bool = False) -> np.ndarray:
    """Reference values at the estimate's timestamps (linear; NaN outside the reference's span
    and across reference gaps larger than 5 sample periods)."""
    t_ref = np.asarray(t_ref, dtype=float)
    ref = np.asarray(ref, dtype=float)
    ok = np.isfinite(t_ref) & np.isfinite(ref)
    t_ref, ref = t_ref[ok], ref[ok]
    out = np.full(len(t_est), np.nan)
    if len(t_ref) < 2:
        return out
    vals = np.unwrap(ref) if angle else ref
    out = np.interp(t_est, t_ref, vals, left=np.nan, right=np.nan)
    dt = np.diff(t_ref)
    gap_limit = 5.0 * float(np.median(dt))
    idx = np.clip(np.searchsorted(t_ref, t_est) - 1, 0, len(dt) - 1)
    out[dt[idx] > gap_limit] = np.nan
    return wrap_angle(out) if angle else out


def window_mask(t: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if window is None or not all(np.isfinite(window[:2])):
        return np.isfinite(t)
    return (t >= window[0]) & (t <= window[1])


def error_stats(err: np.ndarray) -> dict[str, float | int | None]:
    """max |e|, RMSE, mean, 95th percentile of |e|, sample count (NaNs ignored)."""
    e = np.asarray(err, dtype=float)
    e = e[np.isfinite(e)]
    if len(e) == 0:
        return {"max": None, "rmse": None, "mean": None, "p95": None, "n": 0}
    a = np.abs(e)
    return {"max": float(a.max()), "rmse": float(math.sqrt(np.mean(e * e))), "mean": float(e.mean()),
            "p95": float(np.percentile(a, 95)), "n": int(len(e))}


def step_max(ex: np.ndarray, ey: np.ndarray | None = None) -> float | None:
    """Largest change of the (horizontal) error between consecutive samples: the position jumps
    the thesis bounds by 0.1 m (ch. 3.2)."""
    dx = np.diff(np.asarray(ex, dtype=float))
    d = np.abs(dx) if ey is None else np.hypot(dx, np.diff(np.asarray(ey, dtype=float)))
    d = d[np.isfinite(d)]
    return float(d.max()) if len(d) else None


def compare(est: pd.DataFrame, ref: pd.DataFrame, pairs: Mapping[str, tuple[str, str, bool]],
            window: tuple[float, float] | None, t_est: str = "t", t_ref: str = "t") -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Per quantity (name -> (estimate column, reference column, is_angle)) the error stats on the
    estimate's time base within the window; also returns the error arrays."""
    t = est[t_est].to_numpy(float)
    m = window_mask(t, window)
    out: dict[str, Any] = {}
    errs: dict[str, np.ndarray] = {}
    for name, (ce, cr, angle) in pairs.items():
        if ce not in est or cr not in ref:
            continue
        r = interp_onto(t[m], ref[t_ref].to_numpy(float), ref[cr].to_numpy(float), angle=angle)
        e = est[ce].to_numpy(float)[m] - r
        e = wrap_angle(e) if angle else e
        errs[name] = e
        out[name] = error_stats(e)
    return out, errs


NAV_PAIRS = {
    "pos_x": ("x_m", "x_m", False),
    "pos_y": ("y_m", "y_m", False),
    # n-frame velocity at the IMU, as in Table 3.1 (the reference tables carry it moved there)
    "vel_n": ("vel_n", "vel_n", False),
    "vel_e": ("vel_e", "vel_e", False),
    "yaw": ("yaw", "yaw", True),
}


def nav_metrics(nav: pd.DataFrame, ref: pd.DataFrame, window: tuple[float, float] | None) -> dict[str, Any]:
    """Table 3.1: m-frame position x, y, horizontal, largest step; n-frame velocity; yaw."""
    stats, errs = compare(nav, ref, NAV_PAIRS, window)
    if "pos_x" in errs and "pos_y" in errs:
        stats["pos_hor"] = error_stats(np.hypot(errs["pos_x"], errs["pos_y"]))
        stats["pos_step_max"] = step_max(errs["pos_x"], errs["pos_y"])
    if "vel_n" in errs and "vel_e" in errs:
        stats["vel_hor"] = error_stats(np.hypot(errs["vel_n"], errs["vel_e"]))
    return stats


VSE_PAIRS = {"vx": ("v_x", "v_x", False), "vy": ("v_y", "v_y", False), "yaw_rate": ("yaw_rate", "yaw_rate", False)}


def vse_metrics(vse: pd.DataFrame, ref: pd.DataFrame, window: tuple[float, float] | None) -> dict[str, Any]:
    est = vse[vse["active"]] if "active" in vse else vse
    stats, _ = compare(est, ref, VSE_PAIRS, window)
    return stats


def adaptation_metrics(vse: pd.DataFrame, window: tuple[float, float] | None) -> dict[str, Any]:
    """The guarded adaptation's figures (vse.adaptation = "guarded", columns adapt_fy,
    sigma_theta_fy_data): share of the active rows in the window where theta_Fy moved, and the
    data's standard deviation of theta_Fy (1/sqrt(I), evade.vse.guard) at the end; {} otherwise."""
    if "adapt_fy" not in vse:
        return {}
    m = window_mask(vse["t"].to_numpy(float), window) & vse["active"].to_numpy(bool)
    share = float(vse["adapt_fy"].to_numpy(bool)[m].mean()) if m.any() else None
    return {"theta_fy_adapting_share": share, "theta_fy_sigma_data": _at_end(vse, "sigma_theta_fy_data", window)}


def _at_end(df: pd.DataFrame, col: str, window: tuple[float, float] | None) -> float | None:
    if col not in df:
        return None
    m = window_mask(df["t"].to_numpy(float), window)
    v = df[col].to_numpy(float)[m]
    v = v[np.isfinite(v)]
    return float(v[-1]) if len(v) else None


def _window(result: Any) -> tuple[float, float] | None:
    t0, t1, _ = result.window
    return (t0, t1) if np.isfinite(t0) and np.isfinite(t1) else None


# the reference frames of the nav section (evade.stages._nav_references) -> the name metrics.json gives
NAV_REFERENCE_NAMES = {"ref_m": "oxts", "gnss_reference_m": "gnss", "external_m": "external", "truth_m": "truth"}
_NAV_FRAME = {v: k for k, v in NAV_REFERENCE_NAMES.items()}
VSE_REFERENCE_NAMES = {"correvit_cg": "correvit", "oxts_cg": "oxts", "external_cg": "external", "truth": "truth"}
_VSE_FRAME = {v: k for k, v in VSE_REFERENCE_NAMES.items()}


def _nav_primary(refs: Mapping[str, Any], choice: Any) -> str | None:
    """The reference frame the nav section is computed against: replay.reference's choice
    (evade.sources.ReferenceChoice), without one the OxTS, else the truth."""
    if choice is None or choice.chosen == "auto":
        return next((f for f in ("ref_m", "gnss_reference_m", "truth_m") if f in refs), None)
    frame = _NAV_FRAME.get(choice.nav) if choice.nav else None
    return frame if frame in refs else None


def _vse_primary(refs: Mapping[str, Any], choice: Any) -> str | None:
    """The reference the vse section is computed against: the chosen one, else (auto) the
    Correvit, else the truth."""
    if choice is None or choice.chosen == "auto":
        return "correvit_cg" if "correvit_cg" in refs else ("truth" if "truth" in refs else None)
    frame = _VSE_FRAME.get(choice.vse) if choice.vse else None
    return frame if frame in refs else None


def compute(result: Any, log: Any = None, tables: Mapping[str, pd.DataFrame] | None = None,
            profile: Any = None) -> dict[str, Any]:
    """metrics.json for a replay result (see docs/metrics.md). ``tables``: the drive's canonical
    tables; their ``commands`` (at the recording rate) tell a controller's demands from a
    driver's (:func:`recorded_drive`). ``profile``: the replay's, for nav.consistency (the gate's
    probability, the truth moved to the IMU); without it that section is left out."""
    win = _window(result)
    out: dict[str, Any] = {
        "evade_version": __version__,
        "window": {"t0": result.window[0] if win else None, "t1": result.window[1] if win else None,
                   "source": result.window[2]},
        "stages": {},
        "missing": dict(result.missing),
    }
    for stage, sec in result.stage_seconds.items():
        out["stages"][stage] = {"seconds": sec,
                                "real_time_factor": (result.drive_seconds / sec) if sec > 0 else None}
    refs = result.references
    choice = getattr(result, "reference_choice", None)
    source = getattr(result, "navigation_source", None)
    out["navigation_source"] = (source.as_dict() if source is not None else
                                {"kind": "filter", "table": "nav filter", "lever_arm_b_m": None,
                                 "rows": None, "span_s": None})
    if choice is not None:
        out["reference_source"] = choice.as_dict()
    if result.nav is not None:
        sec: dict[str, Any] = {}
        primary = _nav_primary(refs, choice)
        if primary:
            sec = nav_metrics(result.nav, refs[primary], win)
            sec["reference"] = NAV_REFERENCE_NAMES[primary]
        else:
            sec["reference"] = None
        if "truth_m" in refs and primary != "truth_m":
            sec["vs_truth"] = nav_metrics(result.nav, refs["truth_m"], win)
        causal = getattr(result, "nav_causal", None)
        sec["solution"] = "causal" if causal is None else "smoothed"
        if causal is not None and primary:
            # the real-time filter's own figures beside the smoothed ones (the same filter pass)
            sec["causal"] = nav_metrics(causal, refs[primary], win)
            if "truth_m" in refs and primary != "truth_m":
                sec["causal"]["vs_truth"] = nav_metrics(causal, refs["truth_m"], win)
        if primary and primary != "truth_m" and "truth_m" in refs:
            # the reference's own error (simulated drives): the part of every nav.* figure that
            # is the OxTS' (or the other reference's), not the filter's
            sec["reference_vs_truth"] = nav_metrics(refs[primary], refs["truth_m"], win)
        if "gnss_m" in refs and primary:
            sec["baseline_gnss"] = nav_metrics(refs["gnss_m"], refs[primary], win)
        if "gnss_update" in result.nav:
            sec["gnss_updates"] = int(result.nav["gnss_update"].sum())
        if "gated" in result.nav:
            sec["gnss_rejected"] = int(result.nav["gated"].sum())
        if profile is not None and "nis_all" in result.nav:
            from evade.consistency import consistency_section

            sec["consistency"] = consistency_section(result.nav, refs.get("truth"), profile)
        out["nav"] = sec
    if result.vse is not None:
        sec = {}
        ref_name = _vse_primary(refs, choice)
        if ref_name:
            sec = vse_metrics(result.vse, refs[ref_name], win)
            sec["reference"] = VSE_REFERENCE_NAMES[ref_name]
        else:
            sec["reference"] = None
        if "truth" in refs and sec.get("reference") != "truth":
            sec["vs_truth"] = vse_metrics(result.vse, refs["truth"], win)
        if "wheel_speed_vx" in refs and ref_name:
            sec["baseline_wheel_speed"] = compare(refs["wheel_speed_vx"], refs[ref_name],
                                                  {"vx": ("v_x", "v_x", False)}, win)[0]
        sec["theta_fx"] = _at_end(result.vse, "theta_fx", win)
        sec["theta_fy"] = _at_end(result.vse, "theta_fy", win)
        sec.update(adaptation_metrics(result.vse, win))
        if ref_name and "v_y_smoothed" in result.vse:
            # vse.smoother = true: the RTS-smoothed states against the same reference
            sm = result.vse.drop(columns=["v_x", "v_y", "yaw_rate"]).rename(
                columns={"v_x_smoothed": "v_x", "v_y_smoothed": "v_y", "yaw_rate_smoothed": "yaw_rate"})
            sec["smoothed"] = vse_metrics(sm, refs[ref_name], win)
        if ref_name and "v_y_fused" in result.vse:
            # vse.fused_v_y: the causal v_y less its bias estimated against nav's (evade.vse.yardstick)
            est = result.vse[result.vse["active"]] if "active" in result.vse else result.vse
            sec["fused"] = compare(est, refs[ref_name], {"vy": ("v_y_fused", "v_y", False)}, win)[0]
        out["vse"] = sec
    if result.control is not None:
        chain_nav = result.nav if result.nav is not None else getattr(result, "nav_for_chain", None)
        out["control"] = control_metrics(result.control, refs, win, nav=chain_nav,
                                         commands=(tables or {}).get("commands"))
    from evade import stages as stage_table

    for stage in stage_table.all_stages():  # stages that bring their own metrics section
        table = result.get(stage.table) if stage.metrics is not None and hasattr(result, "get") else None
        if table is not None:
            out[stage.section] = stage.metrics(table, result)
    return out


def slip_violation(ctl: pd.DataFrame) -> np.ndarray:
    """Excess of the front/rear slip angle over its operating-point limits (5.52-5.56), >= 0 [rad]."""
    v = np.zeros(len(ctl))
    for axle in ("front", "rear"):
        a, lo, hi = (f"alpha_{axle}", f"alpha_min_{axle}", f"alpha_max_{axle}")
        if a in ctl and lo in ctl and hi in ctl:
            al = ctl[a].to_numpy(float)
            v = np.fmax(v, np.fmax(al - ctl[hi].to_numpy(float), ctl[lo].to_numpy(float) - al))
    return np.maximum(v, 0.0)


# a controller in the loop keeps the car within this of the path (ch. 3.2: maximum admissible
# lateral error 1 m; Table 6.3: 0.22-0.74 m); a recorded car further away was not driven by it
PATH_DEVIATION_LIMIT_M = 1.0


def _hold_runs(v: np.ndarray) -> np.ndarray:
    """Lengths (samples) of the runs of equal consecutive values, the first and last run left out
    (they are cut by the window)."""
    change = np.flatnonzero(np.diff(v) != 0)
    return np.diff(change)


def recorded_drive(ctl: pd.DataFrame, commands: pd.DataFrame | None, win: tuple[float, float] | None,
                   dy_ref_max: float | None) -> dict[str, Any]:
    """Was the recorded drive driven by a controller along the eq. 6.1 path (so that the open-loop
    replay is comparable with Table 6.3), or manually? ``closed_loop``: True, False or None
    (cannot tell); ``basis``: why, in words.

    False when the drive recorded no steering demands, when the recorded car (OxTS) left the path
    by more than PATH_DEVIATION_LIMIT_M, or when the recorded steering demand changes at every
    sample of the commands table (a driver's continuous demand; a sampled controller holds its
    output over its sample time, >= 2 samples of the recording). True when it is held so."""
    rec = ctl["recorded_steer_angle_ref"].to_numpy(float) if "recorded_steer_angle_ref" in ctl else np.array([])
    rec = rec[np.isfinite(rec)]
    out: dict[str, Any] = {"closed_loop": None, "basis": "", "commands_hold_s": None, "commands_period_s": None}
    if len(rec) == 0 or np.all(np.abs(rec) < 1e-4):
        out.update(closed_loop=False, basis="the drive recorded no steering commands in the manoeuvre")
        return out
    if dy_ref_max is not None and dy_ref_max > PATH_DEVIATION_LIMIT_M:
        out.update(closed_loop=False, basis=f"the recorded car (OxTS) deviated up to {dy_ref_max:.2f} m from the eq. 6.1 "
                                            f"path, more than the {PATH_DEVIATION_LIMIT_M:g} m admissible for a controller in the "
                                            f"loop, ch. 3.2")
    if commands is not None and len(commands) > 3 and "steer_angle_ref" in commands:
        t = commands["t"].to_numpy(float)
        m = window_mask(t, win)
        if "maneuver_active" in commands:
            m &= commands["maneuver_active"].to_numpy(bool)
        v = commands["steer_angle_ref"].to_numpy(float)[m]
        runs = _hold_runs(v[np.isfinite(v)])
        if len(t[m]) > 3 and len(runs) >= 5:
            period = float(np.median(np.diff(t[m])))
            hold = float(np.median(runs)) * period
            out.update(commands_hold_s=hold, commands_period_s=period)
            if np.median(runs) < 1.5:
                if out["closed_loop"] is None:
                    out.update(closed_loop=False, basis=f"the recorded steering demand changes at every "
                                                        f"{period * 1e3:.0f} ms sample, as a driver's does; a sampled "
                                                        f"controller holds its output over its sample time")
            elif out["closed_loop"] is None:
                out.update(closed_loop=True, basis=f"the recorded steering demand is held for {hold * 1e3:.0f} ms, "
                                                   f"as a sampled controller's output is")
    if out["closed_loop"] is None:
        out["basis"] = ("the drive recorded steering demands, but evade could not tell whether a controller or a "
                        "driver made them: the commands table at its recording rate was not available")
    return out


def _timing(s: np.ndarray, first_in: bool) -> dict[str, float | None]:
    """median/p99/max over all steps (max includes the first step, whose time holds the solver's
    warm-up), plus ``first`` (that step's time, None when the window starts later) and
    ``max_after_first``."""
    out: dict[str, float | None] = {"median": float(np.median(s)), "p99": float(np.percentile(s, 99)),
                                    "max": float(s.max())}
    rest = s[1:] if first_in else s
    out["first"] = float(s[0]) if first_in else None
    out["max_after_first"] = float(rest.max()) if len(rest) else None
    return out


def control_metrics(ctl: pd.DataFrame, refs: Mapping[str, pd.DataFrame], win: tuple[float, float] | None,
                    nav: pd.DataFrame | None = None, commands: pd.DataFrame | None = None) -> dict[str, Any]:
    """Table 6.3: lateral deviation (against the estimate and, where known, the reference/truth),
    velocity tracking, accelerations, slip-constraint violation, solver timing and failures; the
    recomputed commands against the recorded ones and whether the recorded drive was driven by a
    controller at all (``recorded_drive``)."""
    m = window_mask(ctl["t"].to_numpy(float), win)
    c = ctl[m]
    sec: dict[str, Any] = {}
    if "dy" in c:
        sec["dy"] = error_stats(c["dy"].to_numpy(float))
    for col, key in (("dy_true", "dy_true"), ("dy_ref", "dy_ref")):
        if col in c:
            sec[key] = error_stats(c[col].to_numpy(float))
    if "v_ref" in c and "v_cg" in c:
        sec["v_cg"] = error_stats((c["v_cg"] - c["v_ref"]).to_numpy(float))
    if nav is not None and {"a_x_cg", "a_y_cg"} <= set(nav) and len(c):
        n = nav[window_mask(nav["t"].to_numpy(float), (float(c["t"].iloc[0]), float(c["t"].iloc[-1])))]
        if len(n):
            sec["a_y_peak"] = float(np.nanmax(np.abs(n["a_y_cg"].to_numpy(float))))
            sec["a_hor_peak"] = float(np.nanmax(np.hypot(n["a_x_cg"].to_numpy(float), n["a_y_cg"].to_numpy(float))))
    if len(c) and any(f"alpha_max_{a}" in c for a in ("front", "rear")):
        sec["slip_violation_max"] = float(np.nanmax(slip_violation(c)))
    first_in = bool(len(c)) and bool(m[0])   # the chain's first step (solver warm-up) is in the window
    for col in ("solve_ms", "step_ms"):  # the QP solve alone / the whole MPC step
        if col in c and len(c):
            s = c[col].to_numpy(float)
            ok = np.isfinite(s)
            if ok.any():
                sec[col] = _timing(s[ok], first_in and bool(ok[0]))
    if "failed" in c:
        sec["qp_failures"] = int(c["failed"].astype(bool).sum())
    elif "status" in c:
        sec["qp_failures"] = int((c["status"].astype(str) != "solved").sum())
    sec["steps"] = int(len(c))
    if "v_ref" in c:
        sec["controller"] = "combined" if np.isfinite(c["v_ref"].to_numpy(float)).any() else "lateral"
    vs: dict[str, Any] = {}
    for col in ("steer_angle_ref", "accel_ref"):
        if col == "accel_ref" and sec.get("controller") == "lateral":
            continue  # the steering-only controller demands no acceleration (accel_ref = 0)
        if col in c and f"recorded_{col}" in c:
            e = (c[col] - c[f"recorded_{col}"]).to_numpy(float)
            if np.isfinite(e).any():
                vs[col] = error_stats(e)
    if vs:
        sec["vs_recorded"] = vs
    if len(c):
        sec["recorded_drive"] = recorded_drive(c, commands, win, (sec.get("dy_ref") or {}).get("max"))
    return sec
