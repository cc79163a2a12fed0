"""The replay of a drive's canonical tables through :class:`evade.nav.filter.NavigationFilter`:
:func:`run_nav` returns the ``nav.parquet`` table (causal, or RTS-smoothed with nav.smoother),
:func:`run_nav_solutions` both; IMU, GNSS and vehicle rows are fed in time order, the manoeuvre
flag from the commands table selects the mode (ch. 3.7.2), and :func:`nav_table` adds the m-frame
and CG outputs (3.63)-(3.75), (4.1)-(4.5).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from evade.errors import ConfigError, DataError
from evade.faults import IMU_GAP, M_FRAME_UNCONVERGED, FaultEvent
from evade.frames import frame_of_columns
from evade.nav.aid import WHEEL_COLUMNS, event_order, vehicle_row, vehicle_row_table, vehicle_table_arrays
from evade.nav.bridge import Bridge, bridge_imu_gaps
from evade.nav.eskf import E_SW, N_MEAS
from evade.nav.filter import ERR_NAMES, IMU_ERR_NAMES, SCALE_NAME, STAGE, NavigationFilter
from evade.nav.ins import I_BA, I_BW, I_HEIGHT, I_LAT, I_LON, I_Q, I_SFA, I_SW, I_VEL, U_F, U_W
from evade.nav.maneuver import cg_outputs_offline, dcm_b_n_rows, m_frame_segments, maneuver_flag, maneuver_starts
from evade.runlog import RunLog


def quat_to_euler_rows(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) rows from quaternion rows (C.8), yaw in (-pi, pi]."""
    a, b, c, d = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r20 = 2.0 * (b * d - a * c)
    r21 = 2.0 * (c * d + a * b)
    r22 = a * a - b * b - c * c + d * d
    r10 = 2.0 * (b * c + a * d)
    r00 = a * a + b * b - c * c - d * d
    return np.arctan2(r21, r22), -np.arcsin(np.clip(r20, -1.0, 1.0)), np.arctan2(r10, r00)


# ---------------------------------------------------------------------- replay

def _maneuver_flag(commands: pd.DataFrame | None, t: np.ndarray, log: RunLog) -> np.ndarray:
    if commands is None or len(commands) == 0 or "maneuver_active" not in commands:
        log.warning(STAGE, "no manoeuvre flag (commands.maneuver_active) in the drive: the whole drive "
                    "is run in nominal mode and no m-frame is produced", key="no_maneuver_flag")
        return np.zeros(len(t), bool)
    flag = maneuver_flag(commands, t)
    if not flag.any():
        log.info(STAGE, "the manoeuvre flag is never set in this drive: nominal mode throughout, no m-frame",
                 key="no_maneuver")
    return flag


def _imu_arrays(imu: pd.DataFrame | None, log: RunLog) -> tuple[np.ndarray, np.ndarray]:
    if imu is None or len(imu) == 0:
        raise DataError("nav: the drive has no 'imu' table (no IMU channel decoded; check the imu_* "
                        "entries of [signals] and the IMU bus' DBC): the navigation filter needs it")
    cols = ["t", "f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]
    missing = [c for c in cols if c not in imu]
    if missing:
        raise DataError(f"nav: imu table lacks column(s) {', '.join(missing)}; expected {', '.join(cols)}")
    df = imu[cols].sort_values("t", kind="stable")
    arr = df.to_numpy(float)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        log.warning(STAGE, f"{int(bad.sum())} IMU rows with non-finite values skipped", key="imu_nonfinite")
        log.count("nav.imu_nonfinite", int(bad.sum()))
        arr = arr[~bad]
    if len(arr) < 2:
        raise DataError("nav: the imu table has fewer than 2 usable rows")
    return arr[:, 0].copy(), np.ascontiguousarray(arr[:, 1:7])


def _gnss_rows(gnss: pd.DataFrame | None, profile: Any, log: RunLog) -> list[dict[str, Any]]:
    if gnss is None or len(gnss) == 0:
        raise DataError("nav: the drive has no 'gnss' table (no UBX NAV-PVT / POSLLH+VELNED decoded): "
                        "the navigation filter cannot be initialised without GNSS")
    g = gnss.copy()
    if "t_valid" not in g or g["t_valid"].isna().all():
        delay = profile["time"]["gnss_delay_fallback_s"]
        log.warning(STAGE, f"GNSS rows carry no t_valid: assuming a constant delay of {delay} s "
                    "(time.gnss_delay_fallback_s)", key="gnss_no_t_valid")
        g["t_valid"] = g["t_avail"] - delay
    g = g.sort_values("t_avail", kind="stable")
    # plain floats/bools for the per-epoch code (decoders may hand nullable or integer dtypes)
    for c in g.columns:
        if c == "valid":
            g[c] = g[c].astype("boolean").fillna(False).astype(bool)
        elif pd.api.types.is_numeric_dtype(g[c]):
            g[c] = pd.to_numeric(g[c], errors="coerce").astype(float)
    keep = [c for c in g.columns if c == "valid" or pd.api.types.is_float_dtype(g[c])]
    return g[keep].to_dict("records")


def run_nav(tables: Mapping[str, pd.DataFrame], profile: Any, log: RunLog,
            progress: Callable[[int, int, str], None] | None = None,
            smoother: str | None = None) -> pd.DataFrame:
    """Replay the navigation filter over a drive's canonical tables -> the nav.parquet table
    (columns in docs/dev/interfaces.md, one row per IMU sample). ``smoother`` overrides
    ``nav.smoother`` ("none": the causal solution, e.g. for the open-loop MPC replay; "rts")."""
    causal, smoothed = run_nav_solutions(tables, profile, log, progress, smoother)
    return causal if smoothed is None else smoothed


def run_nav_solutions(tables: Mapping[str, pd.DataFrame], profile: Any, log: RunLog,
                      progress: Callable[[int, int, str], None] | None = None,
                      smoother: str | None = None,
                      history_out: dict[str, Any] | None = None) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """(causal, smoothed) nav.parquet tables of one filter pass: the causal solution a real-time
    filter publishes, and with ``nav.smoother = "rts"`` (or ``smoother``) the RTS-smoothed one of
    the same pass (None otherwise). ``history_out``, for offline analysis of the filter's own
    covariance (benchmarks/eval_nav_outage_dlc.py --information): filled with the filter's
    per-sample posterior history (NavigationFilter.history_arrays: t, x, P, u, seg) and what its
    propagation used (q_psd, bias_rate_per_s, dt_nominal, gap_var), as the RTS smoother gets them."""
    t, u = _imu_arrays(tables.get("imu"), log)
    rows = _gnss_rows(tables.get("gnss"), profile, log)
    smoother = profile["nav"]["smoother"] if smoother is None else smoother
    if smoother not in ("none", "rts"):
        raise ConfigError(f"nav.smoother = {smoother!r}: expected one of none | rts")
    dt_nominal = float(profile["nav"]["sample_time_s"])
    dt_med = float(np.median(np.diff(t)))
    if abs(dt_med / dt_nominal - 1.0) > 0.2:
        log.info(STAGE, f"IMU sample interval {dt_med * 1e3:.2f} ms differs from nav.sample_time_s = "
                 f"{dt_nominal * 1e3:.2f} ms: using the drive's for gap detection", key="imu_rate")
        dt_nominal = dt_med
    bridge = bridge_imu_gaps(t, u, tables.get("vehicle"), profile, dt_nominal)
    _log_bridged_gaps(bridge, profile, log)
    t, u = bridge.t, bridge.u
    flag = _maneuver_flag(tables.get("commands"), t, log)
    n = len(t)
    vtab = vehicle_row_table(tables.get("vehicle"), profile, log)
    row_t, row_v = vehicle_table_arrays(vtab)     # the CAN rows the aids read, as arrays (vehicle_row: one as a dict)
    scale_state = (bool(profile["nav"]["wheel_aiding"]) and len(row_t) > 0
                   and all(c in vtab.columns for c in WHEEL_COLUMNS))
    nf = NavigationFilter(profile, log, record_history=smoother == "rts" or history_out is not None,
                          sample_time_s=dt_nominal, scale_state=scale_state)
    nf.set_bridge_nodes(t[bridge.node])
    out_x = np.full((n, nf.setup.n_state), np.nan)
    out_sig = np.full((n, nf.setup.n_err), np.nan)
    innov = np.full((n, N_MEAS), np.nan)
    nis = np.full(n, np.nan)
    # every processed epoch's NIS over all its formed blocks, accepted or rejected, and its dimension
    epoch_nis = {"nis_all": np.full(n, np.nan), "nis_all_dof": np.full(n, np.nan)}
    gated = np.zeros(n, bool)
    upd = np.zeros(n, bool)
    course = np.zeros(n, bool)
    t_avail = np.array([r["t_avail"] for r in rows], float)
    events = event_order(t_avail, row_t)
    ends = np.searchsorted(t, np.concatenate([t_avail, row_t]), side="right")
    # the CAN rows between two GNSS epochs go to the filter in one compiled call where it can take
    # them (NavigationFilter.feed_imu_with_vehicle), else one event at a time
    n_g = len(rows)
    row_flag = flag[np.maximum(ends[n_g:] - 1, 0)] if len(row_t) else np.zeros(0, bool)
    is_gnss = events < n_g
    next_gnss = np.searchsorted(np.flatnonzero(is_gnss), np.arange(len(events)))
    next_gnss = np.append(np.flatnonzero(is_gnss), len(events))[next_gnss]    # position of the next GNSS event
    i = 0
    pos = 0
    while pos < len(events):
        j = int(events[pos])
        if j >= n_g and i > 0 and nf.vehicle_batches():
            batch = events[pos:next_gnss[pos]] - n_g
            e_rows = ends[batch + n_g]
            e = int(ends[events[next_gnss[pos]]]) if next_gnss[pos] < len(events) else n   # up to the epoch
            done, rows_done = nf.feed_imu_with_vehicle(t[i:e], u[i:e], out_x[i:e], out_sig[i:e], e_rows - i,
                                                       row_t[batch], row_v[batch], row_flag[batch])
            i += done
            pos += rows_done
            if rows_done == len(batch):
                continue
            j = int(events[pos])
        pos += 1
        e = int(ends[j])
        if e > i:
            nf.feed_imu(t[i:e], u[i:e], out_x[i:e], out_sig[i:e])
            i = e
        if i == 0:
            continue
        nf.set_maneuver(bool(flag[i - 1]))
        if j >= n_g:
            nf.on_vehicle(vehicle_row(row_t, row_v, j - n_g))
            continue
        row = rows[j]
        rep = nf.on_gnss(row)
        if rep is not None:
            r = i - 1
            gated[r] |= rep["gated"]
            if rep["n_formed"]:
                epoch_nis["nis_all"][r] = rep["nis_formed"]
                epoch_nis["nis_all_dof"][r] = rep["n_formed"]
            if rep.get("updated"):
                upd[r] = True
                nis[r] = rep["nis"]
                course[r] = rep["course_aided"]
            innov[r] = rep["innov"]
        if progress is not None and j % 500 == 0:
            progress(i, n, "nav")
    if i < n:
        nf.feed_imu(t[i:], u[i:], out_x[i:], out_sig[i:])
    if progress is not None:
        progress(n, n, "nav")
    if not nf.initialised and np.isnan(out_x[:, I_LAT]).all():
        log.warning(STAGE, "the navigation filter never initialised (GNSS never showed a valid fix at "
                    f"speed >= nav.init_speed_mps = {profile['nav']['init_speed_mps']} m/s)", key="never_initialised")
    if bridge.node.any():          # nav.parquet has rows at the IMU's own samples only
        t, u, out_x, out_sig, flag, innov, nis, gated, upd, course, epoch_nis = _without_nodes(
            bridge.node, t, u, out_x, out_sig, flag, innov, nis, gated, upd, course, epoch_nis)
    # the run log describes the evaluated solution (the smoothed one when there is one)
    causal = nav_table(t, u, out_x, out_sig, flag, innov, nis, gated, upd, course, profile,
                       log if smoother != "rts" else RunLog(), epoch_nis)
    if nf.history is not None:
        nf.flush_history()
    if history_out is not None:
        history_out.update(nf.history_arrays(), q_psd=nf.setup.q_psd, bias_rate_per_s=nf.setup.bias_rate_per_s,
                           dt_nominal=nf.setup.dt_nominal, gap_var=nf.setup.gap_var)
    if smoother != "rts":
        return causal, None
    out_x, out_sig = _rts_outputs(nf, t, out_x, out_sig, log)
    return causal, nav_table(t, u, out_x, out_sig, flag, innov, nis, gated, upd, course, profile, log, epoch_nis)


def _log_bridged_gaps(bridge: Bridge, profile: Any, log: RunLog) -> None:
    """A fault event per IMU gap evade.nav.bridge put nodes into (the filter logs the others)."""
    for g in bridge.gaps:
        log.fault(FaultEvent(IMU_GAP, "imu", g.t0, g.t1, 1,
                             f"IMU gap of {g.t1 - g.t0:.3f} s bridged (<= nav.imu_gap_max_s = "
                             f"{profile['nav']['imu_gap_max_s']} s): the input interpolated and shaped by the "
                             f"rear wheels' yaw rate ({g.nodes} nodes, gain {g.gain:.2f}, roll slope "
                             f"{g.roll_slope * 1e3:.2f} mrad/s per m/s^3), the covariance grown by "
                             "nav.imu_gap_sigma_* per node interval", STAGE))
        log.count("nav.imu_gaps_bridged")
        log.count("nav.imu_gaps_bridged_by_wheels")


def _without_nodes(node: np.ndarray, t, u, out_x, out_sig, flag, innov, nis, gated, upd, course,
                   epoch_nis: dict[str, np.ndarray]):
    """The per-sample arrays without the bridge's nodes; a GNSS epoch's report at a node moves to
    the first IMU sample after it (as an epoch inside a plain gap reports at the sample before it)."""
    keep = np.flatnonzero(~node)
    at = np.flatnonzero(node & (np.isfinite(innov).any(axis=1) | gated | upd))
    to = keep[np.minimum(np.searchsorted(keep, at), len(keep) - 1)]
    for a, b in zip(at, to):
        if not (np.isfinite(innov[b]).any() or gated[b] or upd[b]):
            innov[b], nis[b], gated[b], upd[b], course[b] = innov[a], nis[a], gated[a], upd[a], course[a]
            for v in epoch_nis.values():
                v[b] = v[a]
    return (t[keep], u[keep], out_x[keep], out_sig[keep], flag[keep], innov[keep], nis[keep], gated[keep],
            upd[keep], course[keep], {k: v[keep] for k, v in epoch_nis.items()})


def _rts_outputs(nf: NavigationFilter, t: np.ndarray, out_x: np.ndarray, out_sig: np.ndarray,
                 log: RunLog) -> tuple[np.ndarray, np.ndarray]:
    """nav.smoother = "rts": the rows' states and sigmas replaced by the RTS-smoothed ones
    (evade.nav.smoother) of the filter's final (flushed) history; rows without a propagated sample
    of their own (skipped IMU samples) take the previous sample's, as the causal output does."""
    from evade.nav.smoother import smooth_history

    hist = nf.history_arrays()
    if len(hist["t"]) == 0:
        log.warning(STAGE, "nav.smoother = rts: the filter never ran, nothing to smooth", key="smoother")
        return out_x, out_sig
    xs, sig, worst = smooth_history(hist, nf.setup.q_psd, nf.setup.bias_rate_per_s, nf.setup.dt_nominal,
                                   nf.setup.gap_var)
    rows = np.isfinite(out_x[:, I_LAT])
    idx = np.searchsorted(hist["t"], t[rows], side="right") - 1
    ok = idx >= 0
    sel = np.flatnonzero(rows)[ok]
    out_x, out_sig = out_x.copy(), out_sig.copy()
    out_x[sel] = xs[idx[ok]]
    out_sig[sel] = sig[idx[ok]]
    n_seg = int(len(np.unique(hist["seg"])))
    log.info(STAGE, f"nav.smoother = rts: navigation columns are the Rauch-Tung-Striebel smoothed solution "
             f"({len(hist['t'])} samples, {n_seg} segment(s); history replay mismatch {worst:.1e}), not the "
             "causal one a real-time filter publishes", key="smoother")
    log.count("nav.smoothed_samples", int(len(hist["t"])))
    return out_x, out_sig


def _check_m_frame_heading(t0: float, sigma_yaw_rad: float, flag_before: bool, bound_rad: float, log: RunLog) -> None:
    """A fault event when the m-frame's origin heading is not converged (nav.m_frame_max_sigma_yaw_rad):
    every m-frame quantity (x_m, y_m, the MPC's lateral deviation) inherits that heading error."""
    if not sigma_yaw_rad > bound_rad:
        return
    late = (" The manoeuvre flag was already set: the filter was (re-)initialising when the manoeuvre began, "
            "so its m-frame starts late, at the first initialised row.") if flag_before else ""
    msg = (f"m-frame origin at t = {t0:.2f} s with a heading 1 sigma of {math.degrees(sigma_yaw_rad):.2f} deg "
           f"(> nav.m_frame_max_sigma_yaw_rad = {math.degrees(bound_rad):.2f} deg): 100 m on, its lateral axis is "
           f"uncertain by {100.0 * math.tan(sigma_yaw_rad):.2f} m (1 sigma), and so is every m-frame figure of this "
           f"manoeuvre.{late}")
    log.fault(FaultEvent(M_FRAME_UNCONVERGED, "nav", t0, t0, 1, msg, STAGE), level="warning",
              key="m_frame_unconverged", t=t0)


def nav_table(t, u, out_x, out_sig, flag, innov, nis, gated, upd, course, profile, log,
              epoch_nis: Mapping[str, np.ndarray] | None = None) -> pd.DataFrame:
    """Assemble nav.parquet: states, sigmas, modes, innovations, CG and m-frame outputs;
    ``epoch_nis``: further per-epoch columns (nis_all, nis_all_dof) after ``gated``."""
    init = np.isfinite(out_x[:, I_LAT])
    roll, pitch, yaw = quat_to_euler_rows(np.nan_to_num(out_x[:, I_Q:I_Q + 4], nan=0.0))
    for a in (roll, pitch, yaw):
        a[~init] = np.nan
    modes = ["init", "nominal", "lwm", "dr"]
    mm = profile["nav"]["maneuver_mode"]
    in_mode = modes.index(mm) if mm in ("lwm", "dr") else 1
    mode_code = np.where(~init, 0, np.where(flag, in_mode, 1)).astype(np.int8)
    cols = {"t": t, "lat": out_x[:, I_LAT], "lon": out_x[:, I_LON], "height": out_x[:, I_HEIGHT],
            "vel_n": out_x[:, I_VEL], "vel_e": out_x[:, I_VEL + 1], "vel_d": out_x[:, I_VEL + 2],
            "roll": roll, "pitch": pitch, "yaw": yaw}
    for j, c in enumerate(("bias_f_x", "bias_f_y", "bias_f_z")):
        cols[c] = out_x[:, I_BA + j]
    for j, c in enumerate(("bias_w_x", "bias_w_y", "bias_w_z")):
        cols[c] = out_x[:, I_BW + j]
    for j, c in enumerate(ERR_NAMES):
        cols[f"sigma_{c}"] = out_sig[:, j]
    if out_x.shape[1] == I_SW + 1 or (out_x.shape[1] > I_SW and profile["nav"]["wheel_aiding"]):
        cols[SCALE_NAME] = out_x[:, I_SW]        # nav.wheel_aiding: the rear-axle scale factor
        cols[f"sigma_{SCALE_NAME}"] = out_sig[:, E_SW]
    for j in range(out_x.shape[1] - I_SFA):    # nav.imu_error_states (evade.nav.imu_model)
        cols[IMU_ERR_NAMES[j]] = out_x[:, I_SFA + j]
        cols[f"sigma_{IMU_ERR_NAMES[j]}"] = out_sig[:, I_SFA + j - 1]
    cols["mode"] = pd.Categorical.from_codes(mode_code, categories=modes)
    cols["maneuver_active"] = flag
    cols["gnss_update"] = upd
    cols["course_aided"] = course
    for j, c in enumerate(("innov_pos_n", "innov_pos_e", "innov_pos_d", "innov_vel_n", "innov_vel_e",
                           "innov_vel_d", "innov_course")):
        cols[c] = innov[:, j]
    cols["nis"] = nis
    cols["gated"] = gated
    for c, v in (epoch_nis or {}).items():
        cols[c] = v
    r_bn = dcm_b_n_rows(np.nan_to_num(roll), np.nan_to_num(pitch), np.nan_to_num(yaw))
    cg = cg_outputs_offline(t, u[:, U_F:U_F + 3], u[:, U_W:U_W + 3], np.nan_to_num(out_x[:, I_BA:I_BA + 3]),
                            np.nan_to_num(out_x[:, I_BW:I_BW + 3]), out_x[:, I_VEL:I_VEL + 3], r_bn, profile)
    for c, v in cg.items():
        v = v.copy()
        v[~init] = np.nan
        cols[c] = v
    starts = maneuver_starts(flag, init)
    # r_bn of the rows before the initialisation is the identity's (NaN angles as 0): those rows'
    # positions are NaN, and so are their m-frame coordinates either way
    x_m, y_m, yaw_m = m_frame_segments(t, out_x[:, I_LAT], out_x[:, I_LON], out_x[:, I_HEIGHT], roll, pitch, yaw,
                                       starts, profile["mounting"]["r_imu_cg_b_m"], r_bn=r_bn)
    sigma_yaw = out_sig[:, ERR_NAMES.index("yaw")]
    for s in starts:
        log.info(STAGE, f"manoeuvre start: m-frame origin at CG, heading {math.degrees(yaw[s]):.1f} deg",
                 t=float(t[s]), key="maneuver_start")
        _check_m_frame_heading(float(t[s]), float(sigma_yaw[s]), bool(flag[s - 1]) if s else False,
                               profile["nav"]["m_frame_max_sigma_yaw_rad"], log)
    cols["x_m"], cols["y_m"], cols["yaw_m"] = x_m, y_m, yaw_m
    return frame_of_columns(cols, take=("roll", "pitch", "yaw", "mode", *cg, "x_m", "y_m", "yaw_m"))

