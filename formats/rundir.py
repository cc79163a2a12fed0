"""The run directory of DRIVE-FORMAT.md: what ``evade replay`` writes and ``evade report`` reads.

``nav.parquet``, ``vse.parquet``, ``control.parquet`` (the stages that ran; with ``nav.smoother``
also ``nav_causal.parquet``, the causal solution the later stages read), ``reference_<name>.parquet``
files for the frames the metrics compared in (``ref_m``, ``truth_m``, ``gnss_m``, ``correvit_cg``,
``wheel_speed_vx``), ``metrics.json``, ``run.toml`` (effective profile, evade version, input hash,
command line) and ``run.log``. Every file is written atomically. Every column of every table
carries unit, frame and description in its Arrow field metadata (:func:`columns_meta`, listed for
users in docs/run-directory.md).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import pandas as pd
import tomli_w

from evade import __version__
from evade import stages as stage_table
from evade.errors import EvadeError
from evade.formats.parquet import read_table, write_table
from evade.formats.outdir import INCOMPLETE
from evade.schema import Col

# the stages' tables (<name>.parquet) and the tables a run may hold besides them -> the schema table
# their columns follow, as evade.stages.TABLE had them when this module was imported; the functions
# below read the table when they are called
STAGE_FILES = stage_table.table_files()
OPTIONAL_FILES = stage_table.optional_files()
REFERENCE_FILES = ("ref_m", "truth_m", "gnss_m", "correvit_cg", "wheel_speed_vx", "truth",
                   # the references only replay.reference brings in (evade.sources)
                   "gnss_reference_m", "external_m", "oxts_cg", "external_cg")


# ------------------------------------------------------------------------------ column metadata
# unit, frame and one-line description of every column of the run directory's tables, written
# into the Arrow field metadata (keys unit/frame/description, as formats.parquet does for the
# `evade import` tables). The contract behind them: docs/dev/interfaces.md (evade.nav, evade.vse,
# evade.control, evade.pipeline); the user-facing list is docs/run-directory.md.
_LC = "logger clock"
_NED = "n (NED)"
_B = "b (IMU, forward-right-down)"
_CG = "vehicle at CG (forward-left-up)"
_M = "m (manoeuvre frame at CG, forward-left-up, origin at CG at manoeuvre start)"
_VEH = "vehicle (positive left)"
_T_ROW = Col("s", _LC, "logger time of the row")


def _sig(unit: str, what: str) -> Col:
    return Col(unit, "-", f"1-sigma of {what} (square root of the covariance diagonal)")


NAV_COLUMNS: dict[str, Col] = {
    "t": Col("s", _LC, "logger time of the IMU sample the row belongs to (one row per IMU sample)"),
    "lat": Col("rad", "WGS84", "geodetic latitude of the IMU"),
    "lon": Col("rad", "WGS84", "geodetic longitude of the IMU"),
    "height": Col("m", "WGS84 ellipsoid", "ellipsoidal height of the IMU (up)"),
    "vel_n": Col("m/s", _NED, "north velocity of the IMU"),
    "vel_e": Col("m/s", _NED, "east velocity of the IMU"),
    "vel_d": Col("m/s", _NED, "down velocity of the IMU"),
    "roll": Col("rad", "n -> b", "roll angle of the b-frame (forward-right-down)"),
    "pitch": Col("rad", "n -> b", "pitch angle of the b-frame (forward-right-down)"),
    "yaw": Col("rad", "n -> b", "yaw angle of the b-frame, clockwise from north, in (-pi, pi]"),
    **{f"bias_f_{a}": Col("m/s^2", _B, f"estimated accelerometer bias, {a} axis") for a in "xyz"},
    **{f"bias_w_{a}": Col("rad/s", _B, f"estimated gyro bias, {a} axis") for a in "xyz"},
    **{f"sigma_pos_{a}": _sig("m", f"the position, {a} (NED)") for a in "ned"},
    **{f"sigma_vel_{a}": _sig("m/s", f"the velocity, {a} (NED)") for a in "ned"},
    **{f"sigma_{a}": _sig("rad", f"the attitude error, {a} component (in n)") for a in ("roll", "pitch", "yaw")},
    **{f"sigma_bias_f_{a}": _sig("m/s^2", f"the accelerometer bias, {a} axis (b)") for a in "xyz"},
    **{f"sigma_bias_w_{a}": _sig("rad/s", f"the gyro bias, {a} axis (b)") for a in "xyz"},
    "wheel_scale": Col("-", "-", "estimated rear-axle wheel-speed scale factor s_w, measured = (1 + s_w) true (only "
                                 "with nav.wheel_aiding and the drive's rear wheel speeds)"),
    "sigma_wheel_scale": _sig("-", "the wheel-speed scale factor (only with nav.wheel_aiding)"),
    "mode": Col("-", "-", "filter mode: init, nominal, lwm (low-weight GNSS in the manoeuvre) or dr (dead "
                          "reckoning); categorical, read it as df[\"mode\"] (df.mode is a pandas method)"),
    "maneuver_active": Col("-", "-", "manoeuvre flag used by the filter (bool)"),
    "gnss_update": Col("-", "-", "a GNSS epoch was processed at this row (its t_avail) (bool)"),
    "course_aided": Col("-", "-", "the GNSS course aided the yaw at this row (bool)"),
    **{f"innov_pos_{a}": Col("m", _NED, f"GNSS position residual, {a} (predicted - measured)") for a in "ned"},
    **{f"innov_vel_{a}": Col("m/s", _NED, f"GNSS velocity residual, {a} (predicted - measured)") for a in "ned"},
    "innov_course": Col("rad", _NED, "GNSS course residual (predicted - measured)"),
    "nis": Col("-", "-", "normalised innovation squared of the GNSS blocks used at this row"),
    "gated": Col("-", "-", "a GNSS block was rejected by the innovation gate (bool)"),
    "nis_all": Col("-", "-", "NIS of every GNSS block formed at this row, accepted or rejected, on their joint "
                             "innovation covariance (NaN: no epoch; evade.consistency)"),
    "nis_all_dof": Col("-", "-", "degrees of freedom of nis_all: the measurement rows formed"),
    "a_x_cg": Col("m/s^2", _CG, "longitudinal acceleration at CG, heading-level frame, no gravity (4.1-4.5)"),
    "a_y_cg": Col("m/s^2", _CG, "lateral acceleration at CG, heading-level frame, no gravity (4.1-4.5)"),
    "yaw_rate_cg": Col("rad/s", _CG, "yaw rate, positive to the left (4.3)"),
    "vel_n_cg": Col("m/s", _NED, "north velocity of CG"),
    "vel_e_cg": Col("m/s", _NED, "east velocity of CG"),
    "v_cg": Col("m/s", _CG, "horizontal speed of CG"),
    "a_cg_angular_acceleration": Col("-", "-", "a_x_cg/a_y_cg include the w_dot x r term of (4.1) (bool)"),
    "x_m": Col("m", _M, "CG position, forward; NaN before the first manoeuvre start"),
    "y_m": Col("m", _M, "CG position, left; NaN before the first manoeuvre start"),
    "yaw_m": Col("rad", _M, "yaw in the m-frame, positive to the left, in (-pi, pi]"),
}

VSE_COLUMNS: dict[str, Col] = {
    "t": Col("s", _LC, "logger time (nav's rows, 100 Hz)"),
    "v_x": Col("m/s", _CG, "estimated longitudinal velocity at CG; NaN where active is false"),
    "v_y": Col("m/s", _CG, "estimated lateral velocity at CG, positive to the left"),
    "yaw_rate": Col("rad/s", _CG, "estimated yaw rate, positive to the left"),
    "theta_fx": Col("-", "-", "adaptation state of the longitudinal tyre forces (1 = nominal tyres)"),
    "theta_fy": Col("-", "-", "adaptation state of the lateral tyre forces (1 = nominal tyres)"),
    "cond_fx": Col("-", "-", "condition number of O_LTI for theta_fx over its Table D.2 threshold (<= 1 observable)"),
    "cond_fy": Col("-", "-", "condition number of O_LTI for theta_fy over its Table D.2 threshold (<= 1 observable)"),
    "cond_fxy": Col("-", "-", "condition number of O_LTI for both together over its threshold (4.44); cond_* are "
                              "the adaptive filter's test on every row with the yardstick selector"),
    "obs_fx": Col("-", "-", "theta_fx judged observable and adapted (4.44-4.47) (bool)"),
    "obs_fy": Col("-", "-", "theta_fy judged observable and adapted (4.44-4.47) (bool)"),
    **{f"alpha_{w}": Col("rad", "wheel", f"tyre slip angle, {w.upper()} wheel, at the posterior (2.11)")
       for w in ("fl", "fr", "rl", "rr")},
    **{f"lambda_{w}": Col("-", "wheel", f"longitudinal tyre slip, {w.upper()} wheel, at the posterior (2.8)")
       for w in ("fl", "fr", "rl", "rr")},
    "innov_a_x": Col("m/s^2", _CG, "innovation y - h(x^-) of a_x (4.39)"),
    "innov_a_y": Col("m/s^2", _CG, "innovation y - h(x^-) of a_y (4.39)"),
    "innov_yaw_rate": Col("rad/s", _CG, "innovation y - h(x^-) of the yaw rate (4.39)"),
    "innov_v_cg": Col("m/s", _CG, "innovation y - h(x^-) of v_CG (4.39)"),
    "active": Col("-", "-", "the estimator ran at this row (bool)"),
    "inactive_reason": Col("-", "-", "why it paused (one of evade.vse.REASONS), empty when active"),
    "sigma_v_x": _sig("m/s", "v_x"),
    "sigma_v_y": _sig("m/s", "v_y"),
    "sigma_yaw_rate": _sig("rad/s", "the yaw rate"),
    "sigma_theta_fx": _sig("-", "theta_fx"),
    "sigma_theta_fy": _sig("-", "theta_fy"),
    # vse.adaptation = "guarded" (evade.vse.guard, docs/vse.md)
    "adapt_fx": Col("-", "-", "guarded adaptation: theta_fx free to move at this step (observable and (G4)-(G6)) (bool)"),
    "adapt_fy": Col("-", "-", "guarded adaptation: theta_fy free to move at this step (observable and (G4)-(G6)) (bool)"),
    "score_fx": Col("-", "-", "guarded adaptation: score statistic of theta_fx over the window (G4), ~chi^2_1 when right"),
    "score_fy": Col("-", "-", "guarded adaptation: score statistic of theta_fy over the window (G4), ~chi^2_1 when right"),
    "sigma_theta_fx_data": Col("-", "-", "guarded adaptation: the data's 1-sigma of theta_fx over the window, 1/sqrt(I) (G2)"),
    "sigma_theta_fy_data": Col("-", "-", "guarded adaptation: the data's 1-sigma of theta_fy over the window, 1/sqrt(I) (G2)"),
    "nominal_fallback": Col("-", "-", "guarded adaptation: restarted from the nominal filter at this row (G7) (bool)"),
    # vse.adaptation = "yardstick", vse.fused_v_y, vse.smoother_pseudo_v_y (evade.vse.yardstick, docs/vse.md)
    "adaptive_selected": Col("-", "-",
                             "yardstick selector: this row is the thesis-adaptive filter's, not the nominal one's (Y5) (bool)"),
    "theta_fy_adaptive": Col("-", "-",
                             "yardstick selector: theta_fy of the thesis-adaptive filter run beside the nominal one"),
    "yardstick_v_y": Col("m/s", _CG, "the navigation filter's lateral velocity at CG (Y1)"),
    "sigma_yardstick_v_y": Col("m/s", "-", "1-sigma of yardstick_v_y from nav's velocity and yaw sigmas (Y2)"),
    "yardstick_d": Col("-", "-",
                       "yardstick selector: forgetting sum of -2 log-likelihood differences adaptive - nominal (Y4)"),
    "v_y_fused": Col("m/s", _CG,
                     "causal v_y less its bias estimated against nav's lateral velocity, b_k|k of (Y6)-(Y8)"),
    "sigma_v_y_fused": _sig("m/s", "v_y_fused (sqrt P_bb,k|k)"),
    "v_y_smoothed_rts": Col("m/s", _CG, "RTS-smoothed lateral velocity at CG (R2), when v_y_smoothed uses nav's v_y"),
    "sigma_v_y_smoothed_rts": _sig("m/s", "v_y_smoothed_rts (R3)"),
    # vse.smoother = true (evade.vse.smoother): RTS-smoothed, offline (looks ahead)
    "v_x_smoothed": Col("m/s", _CG, "RTS-smoothed longitudinal velocity at CG (R2)"),
    "v_y_smoothed": Col("m/s", _CG, "RTS-smoothed lateral velocity at CG (R2)"),
    "yaw_rate_smoothed": Col("rad/s", _CG, "RTS-smoothed yaw rate (R2)"),
    "theta_fy_smoothed": Col("-", "-", "RTS-smoothed theta_fy (R2)"),
    "sigma_v_x_smoothed": _sig("m/s", "the smoothed v_x (R3)"),
    "sigma_v_y_smoothed": _sig("m/s", "the smoothed v_y (R3)"),
    "sigma_yaw_rate_smoothed": _sig("rad/s", "the smoothed yaw rate (R3)"),
    "sigma_theta_fy_smoothed": _sig("-", "the smoothed theta_fy (R3)"),
}

CONTROL_COLUMNS: dict[str, Col] = {
    "t": Col("s", _LC, "logger time of the controller step (50 Hz steering-only, 25 Hz steering/braking)"),
    "dy": Col("m", "path", "lateral deviation of CG from the eq. 6.1 path, positive left of it (5.63)"),
    "dpsi": Col("rad", "path", "heading error psi^m - path angle (5.59)"),
    "dy_est": Col("m", "path", "lateral deviation filtered by the disturbance estimator (5.77)"),
    "dpsi_est": Col("rad", "path", "heading error filtered by the disturbance estimator (5.77)"),
    "d_dy": Col("m/s", "path", "disturbance on the lateral-deviation rate estimated by the EKF (5.74)"),
    "kappa": Col("1/m", "path", "path curvature at the projected point, positive for a left turn (5.65)"),
    "x_bar": Col("m", _M, "x^m of the point of the path nearest to CG (5.60-5.62)"),
    "newton_iterations": Col("-", "-", "Newton iterations of that projection"),
    "v_cg": Col("m/s", _CG, "speed of CG from the estimator's v_x, v_y"),
    "theta_fy": Col("-", "-", "the VSE's lateral tyre adaptation state used by the step"),
    "x_m": Col("m", _M, "CG position (from the navigation solution the chain read)"),
    "y_m": Col("m", _M, "CG position, left"),
    "yaw_m": Col("rad", _M, "yaw, positive to the left (unwrapped)"),
    "v_x": Col("m/s", _CG, "longitudinal velocity the step used (VSE)"),
    "v_y": Col("m/s", _CG, "lateral velocity the step used (VSE), positive to the left"),
    "yaw_rate": Col("rad/s", _CG, "yaw rate the step used (VSE), positive to the left"),
    "v_ref": Col("m/s", _CG, "velocity reference of ch. 6.3.1 (NaN for the steering-only controller)"),
    "a_x_br": Col("m/s^2", _CG, "braking deceleration state a_x + F_y,f sin(delta)/m, < 0 braking (5.45); "
                                "NaN steering-only"),
    "a_x_br_ref": Col("m/s^2", _CG, "MPC input a_x,br,ref (5.44); NaN steering-only"),
    "stop_logic": Col("-", "-", "standstill within the horizon: deceleration held (ch. 6.3.1) (bool)"),
    "steer_angle_ref": Col("rad", _VEH, "recomputed demanded front wheel steering angle (MPC output)"),
    "accel_ref": Col("m/s^2", "vehicle (forward)", "recomputed demanded longitudinal acceleration (5.51), < 0 "
                                                  "brakes; 0 for the steering-only controller"),
    "steer_angle": Col("rad", _VEH, "measured front wheel steering angle (vehicle CAN)"),
    "fy_front": Col("N", "vehicle (positive left)", "front axle lateral force of the prediction model"),
    "slack_front": Col("rad", "-", "slack of the front slip-angle soft constraint (5.19l)"),
    "slack_rear": Col("rad", "-", "slack of the rear slip-angle soft constraint (5.19l)"),
    "alpha_front": Col("rad", "axle", "front axle slip angle now (model)"),
    "alpha_rear": Col("rad", "axle", "rear axle slip angle now (model)"),
    "alpha_pred_front": Col("rad", "axle", "front axle slip angle at the first predicted step"),
    "alpha_pred_rear": Col("rad", "axle", "rear axle slip angle at the first predicted step"),
    "alpha_min_front": Col("rad", "axle", "lower front slip-angle limit at the operating point (5.53-5.56)"),
    "alpha_max_front": Col("rad", "axle", "upper front slip-angle limit at the operating point (5.53-5.56)"),
    "alpha_min_rear": Col("rad", "axle", "lower rear slip-angle limit at the operating point (5.53-5.56)"),
    "alpha_max_rear": Col("rad", "axle", "upper rear slip-angle limit at the operating point (5.53-5.56)"),
    "dy_pred_1": Col("m", "path", "lateral deviation predicted for the next step"),
    "v_pred_1": Col("m/s", _CG, "v_CG predicted for the next step (NaN steering-only)"),
    "du_steer_0": Col("rad", _VEH, "first planned steering increment (per controller step)"),
    "active_steer_rate": Col("-", "-", "steering rate limit active in the plan (bool)"),
    "active_steer_limit": Col("-", "-", "steering angle limit active in the plan (bool)"),
    "active_accel_rate": Col("-", "-", "acceleration rate limit active in the plan (bool)"),
    "active_accel_limit": Col("-", "-", "acceleration limit active in the plan (bool)"),
    "active_alpha_front": Col("-", "-", "front slip-angle constraint active in the plan (bool)"),
    "active_alpha_rear": Col("-", "-", "rear slip-angle constraint active in the plan (bool)"),
    "slip_violation": Col("rad", "-", "largest excess of a slip angle over its limits now (>= 0)"),
    "a_x": Col("m/s^2", _CG, "longitudinal acceleration at CG the step used (nav a_x_cg)"),
    "a_y": Col("m/s^2", _CG, "lateral acceleration at CG (nav a_y_cg), logged only"),
    "a_hor": Col("m/s^2", _CG, "horizontal acceleration hypot(a_x, a_y)"),
    "status": Col("-", "-", "solved, or failed:<backend status> (then the previous plan shifted is applied)"),
    "solver_status": Col("-", "-", "the QP backend's own status word"),
    "failed": Col("-", "-", "the QP did not solve (bool)"),
    "iterations": Col("-", "-", "QP solver iterations"),
    "solve_ms": Col("ms", "wall clock", "QP solve time alone"),
    "step_ms": Col("ms", "wall clock", "whole MPC step: linearise + discretise + condense + solve (the first "
                                       "step includes the warm-up)"),
    "recorded_steer_angle_ref": Col("rad", _VEH, "steering demand recorded in the drive (commands table, zero-order "
                                                 "hold): the in-the-loop controller's, or a manual driver's"),
    "recorded_accel_ref": Col("m/s^2", "vehicle (forward)", "acceleration demand recorded in the drive (commands, "
                                                            "zero-order hold)"),
    "dy_ref": Col("m", "path", "lateral deviation from the path of the OxTS pose moved to CG (the recorded car)"),
}

_REF_M = {
    "t": Col("s", _LC, "logger time of the reference sample"),
    "x_m": Col("m", _M, "CG position, forward"),
    "y_m": Col("m", _M, "CG position, left"),
    "yaw_m": Col("rad", _M, "yaw, positive to the left, in (-pi, pi]"),
    "vel_n": Col("m/s", _NED, "north velocity moved to the IMU (comparable with nav.vel_n)"),
    "vel_e": Col("m/s", _NED, "east velocity moved to the IMU (comparable with nav.vel_e)"),
    "yaw": Col("rad", "n -> b", "yaw, clockwise from north"),
    "vel_n_cg": Col("m/s", _NED, "north velocity of CG (comparable with nav.vel_n_cg)"),
    "vel_e_cg": Col("m/s", _NED, "east velocity of CG (comparable with nav.vel_e_cg)"),
}

REFERENCE_COLUMNS: dict[str, dict[str, Col]] = {
    "ref_m": {k: Col(c.unit, c.frame, "OxTS RT3003: " + c.description) for k, c in _REF_M.items()},
    "truth_m": {k: Col(c.unit, c.frame, "simulator truth: " + c.description) for k, c in _REF_M.items()},
    "gnss_m": {
        "t": Col("s", _LC, "t_valid of the GNSS epoch"),
        "x_m": Col("m", _M, "receiver position moved to CG with the filter's attitude (GNSS-only baseline)"),
        "y_m": Col("m", _M, "receiver position moved to CG, left (GNSS-only baseline)"),
        "vel_n": Col("m/s", _NED, "receiver north velocity (at the antenna)"),
        "vel_e": Col("m/s", _NED, "receiver east velocity (at the antenna)"),
    },
    "correvit_cg": {
        "t": Col("s", _LC, "logger time (nav's rows)"),
        "v_x": Col("m/s", _CG, "Correvit velocity moved to CG, longitudinal"),
        "v_y": Col("m/s", _CG, "Correvit velocity moved to CG, lateral, positive to the left"),
        "yaw_rate": Col("rad/s", _CG, "OxTS yaw rate, positive to the left"),
    },
    "gnss_reference_m": {
        "t": Col("s", _LC, "t_valid of the reference receiver's epoch"),
        "x_m": Col("m", _M, "second (RTK) receiver's position moved to CG with the filter's attitude"),
        "y_m": Col("m", _M, "second (RTK) receiver's position moved to CG, left"),
        "vel_n": Col("m/s", _NED, "second receiver's north velocity moved to the IMU (comparable with nav.vel_n)"),
        "vel_e": Col("m/s", _NED, "second receiver's east velocity moved to the IMU (comparable with nav.vel_e)"),
    },
    "external_m": {k: Col(c.unit, c.frame, "external reference table: " + c.description) for k, c in _REF_M.items()},
    "oxts_cg": {
        "t": Col("s", _LC, "logger time of the OxTS sample"),
        "v_x": Col("m/s", _CG, "OxTS velocity moved to CG, longitudinal"),
        "v_y": Col("m/s", _CG, "OxTS velocity moved to CG, lateral, positive to the left"),
        "yaw_rate": Col("rad/s", _CG, "OxTS yaw rate about the vertical, positive to the left"),
    },
    "external_cg": {
        "t": Col("s", _LC, "logger time of the external reference's row"),
        "v_x": Col("m/s", _CG, "external reference velocity moved to CG, longitudinal"),
        "v_y": Col("m/s", _CG, "external reference velocity moved to CG, lateral, positive to the left"),
        "yaw_rate": Col("rad/s", _CG, "external reference yaw rate about the vertical, positive to the left"),
    },
    "wheel_speed_vx": {
        "t": Col("s", _LC, "logger time of the vehicle CAN sample"),
        "v_x": Col("m/s", _CG, "mean of the four wheel speeds (raw-sensor baseline for v_x)"),
    },
}

TABLE_COLUMNS: dict[str, dict[str, Col]] = {"nav": NAV_COLUMNS, "nav_causal": NAV_COLUMNS, "vse": VSE_COLUMNS,
                                            "control": CONTROL_COLUMNS}


def columns_meta(name: str) -> dict[str, Col]:
    """unit/frame/description of the columns of run-directory table `name` ("nav", "vse",
    "control", "nav_causal", or "reference_<name>")."""
    if name.startswith("reference_"):
        return REFERENCE_COLUMNS.get(name[len("reference_"):], {})
    if name in TABLE_COLUMNS:
        return TABLE_COLUMNS[name]
    stage = stage_table.stage_of_table(name)   # a stage that brings its columns' description
    return dict(stage.columns) if stage is not None else {}


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def write_text(path: Path, text: str) -> None:
    """Write a UTF-8 text file atomically (a hidden sibling renamed onto ``path``)."""
    _atomic_text(Path(path), text)


def write_json(path: Path, data: Any) -> None:
    _atomic_text(path, json.dumps(json_safe(data), indent=2, sort_keys=False, default=_default, allow_nan=False) + "\n")


def json_safe(o: Any) -> Any:
    """``o`` with every NaN/inf (Python or numpy float) as None and numpy scalars/arrays as plain
    Python values: json.dumps would write NaN/Infinity, which strict readers (jq, browsers,
    other languages) reject."""
    import math

    import numpy as np

    if isinstance(o, dict):
        return {k: json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return [json_safe(v) for v in o.tolist()]
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    return o


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def write_run(out_dir: str | Path, *, tables: Mapping[str, pd.DataFrame], references: Mapping[str, pd.DataFrame],
              metrics: Mapping[str, Any], profile_toml: str, run_meta: Mapping[str, Any], log_text: str) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    optional = stage_table.optional_files()
    for name, df in tables.items():
        write_table(df, out / f"{name}.parquet", table=optional.get(name, name), columns_meta=columns_meta(name))
    for name, df in references.items():
        if name == "truth":
            continue  # already in the drive; the m-frame version is what the metrics used
        write_table(df, out / f"reference_{name}.parquet", table=name, columns_meta=columns_meta(f"reference_{name}"))
    write_json(out / "metrics.json", metrics)
    meta = {"evade": {"version": __version__, **{k: v for k, v in run_meta.items() if v is not None}}}
    _atomic_text(out / "run.toml", tomli_w.dumps(meta) + "\n# effective profile\n" + profile_toml)
    _atomic_text(out / "run.log", log_text + ("\n" if log_text else ""))
    return out


@dataclass
class Run:
    """One replayed drive: its result tables (by run-directory name), the reference frames its
    metrics compared in, metrics.json, the run meta (evade version, drive, hashes, times), the
    effective profile, what it lacks, and where it was written (``path``; None for a replay that
    was not written). A run just replayed (evade.runner.replay) also carries its run log."""

    path: Path | None
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    references: dict[str, pd.DataFrame] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    profile: dict[str, Any] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    log: Any = None   # evade.runlog.RunLog of the replay; None when read from a directory

    @property
    def name(self) -> str:
        if self.path is not None:
            return self.path.name
        return Path(str(self.meta.get("drive", "run"))).stem


def read_run(path: str | Path) -> Run:
    """Read what a run directory holds; what is absent is listed in ``Run.missing``."""
    p = Path(path)
    if not p.is_dir():
        raise EvadeError(f"{p}: not a run directory (expected a folder written by `evade replay`)")
    if (p / INCOMPLETE).exists():
        raise EvadeError(f"{p}: an incomplete run (the replay writing it was interrupted; {INCOMPLETE} is left); "
                         "replay the drive into it again")
    run = Run(p)
    for name in stage_table.table_files():
        f = p / f"{name}.parquet"
        if f.exists():
            run.tables[name] = read_table(f)
        else:
            run.missing.append(f"{name}.parquet")
    for name in stage_table.optional_files():
        f = p / f"{name}.parquet"
        if f.exists():
            run.tables[name] = read_table(f)
    for name in REFERENCE_FILES:
        f = p / f"reference_{name}.parquet"
        if f.exists():
            run.references[name] = read_table(f)
    mf = p / "metrics.json"
    if mf.exists():
        try:
            run.metrics = json.loads(mf.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise EvadeError(f"{mf}: not valid JSON ({exc})") from None
    else:
        run.missing.append("metrics.json")
    rt = p / "run.toml"
    if rt.exists():
        try:
            doc = tomllib.loads(rt.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise EvadeError(f"{rt}: not valid TOML ({exc})") from None
        run.meta = doc.pop("evade", {})
        run.profile = doc
    else:
        run.missing.append("run.toml")
    if not run.tables and not run.metrics:
        raise EvadeError(f"{p}: holds neither stage tables nor metrics.json; is it a run directory?")
    return run
