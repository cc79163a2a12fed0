"""Navigation from another INS: an OxTS reference or a user's own solution (the "external" table of
docs/vse.md) turned into the columns the estimator and the controller read from nav.parquet.

An INS table describes one point of the car (the OxTS measurement point, or the point named by
the profile for an external table) with its position, NED velocity, attitude (FRD, the IMU's
axes), raw angular rates and specific force. :func:`navigation_from_ins` moves it to the IMU (lat,
lon, height, vel_n/e/d, as nav.parquet has them) and to CG ((4.1)-(4.5) through
:func:`evade.nav.maneuver.cg_outputs_offline` with the point's lever arm, no biases: an INS outputs
corrected samples), and puts it through the same m-frame transformation as the filter's solution.
:func:`logger_time` maps a table timed in GPS seconds or UTC onto the drive's logger clock through
the tables that carry both (the OxTS' gps_time_s, the GNSS epochs' week/iTOW, any table's utc).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.errors import DataError
from evade.geo import radii_of_curvature, wrap_angle
from evade.nav.maneuver import (cg_outputs_offline, dcm_b_n_rows, m_frame_segments, maneuver_flag,
                                maneuver_starts, move_velocity)
from evade.runlog import RunLog

STAGE = "navigation"
GPS_WEEK_S = 604800.0
# the columns of an INS table (canonical `reference` names; SI, radians, FRD body axes)
INS_COLUMNS = ("t", "lat", "lon", "height", "vel_n", "vel_e", "vel_d", "roll", "pitch", "heading",
               "w_x", "w_y", "w_z", "f_x", "f_y", "f_z")


@dataclass(frozen=True)
class TimePairs:
    """Simultaneous readings of the logger clock and another time scale, and where they came from."""

    t_log: np.ndarray
    other: np.ndarray
    source: str


def shift_position(lat: np.ndarray, lon: np.ndarray, height: np.ndarray,
                   d_n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The geodetic position displaced by the small NED vector ``d_n`` (n, 3) (3.70)-(3.72) inverted."""
    r_n, r_e = radii_of_curvature(lat)
    return (lat + d_n[:, 0] / (r_n + height), lon + d_n[:, 1] / ((r_e + height) * np.cos(lat)),
            height - d_n[:, 2])


def _gps_pairs(tables: Mapping[str, pd.DataFrame]) -> list[TimePairs]:
    out = []
    ref = tables.get("reference")
    if ref is not None and {"t", "gps_time_s"} <= set(ref.columns):
        out.append(TimePairs(ref["t"].to_numpy(float), ref["gps_time_s"].to_numpy(float), "the OxTS gps_time_s"))
    g = tables.get("gnss")
    if g is not None and {"t_valid", "itow", "week"} <= set(g.columns):
        week = g["week"].to_numpy(float)
        gps = np.where(week >= 0, week * GPS_WEEK_S + g["itow"].to_numpy(float), np.nan)
        out.append(TimePairs(g["t_valid"].to_numpy(float), gps, "the GNSS epochs' week and iTOW"))
    return out


def _utc_pairs(tables: Mapping[str, pd.DataFrame]) -> list[TimePairs]:
    out = []
    for name, df in tables.items():
        tcol = "t_valid" if name.startswith("gnss") else "t"
        if "utc" in df.columns and tcol in df.columns and len(df):
            ns = pd.to_datetime(df["utc"], utc=True)
            ok = ns.notna().to_numpy()
            sec = np.full(len(df), np.nan)
            sec[ok] = ns[ok].astype("int64").to_numpy() * 1e-9
            out.append(TimePairs(df[tcol].to_numpy(float), sec, f"the {name} table's utc"))
    return out


def _fit_clock(pairs: list[TimePairs], x: np.ndarray) -> np.ndarray | None:
    """t_log = a + b (x - x_mean) fitted to the first set of pairs with >= 2 finite readings."""
    for p in pairs:
        ok = np.isfinite(p.t_log) & np.isfinite(p.other)
        if ok.sum() >= 2 and np.ptp(p.other[ok]) > 0:
            x0 = float(np.mean(p.other[ok]))
            b, a = np.polyfit(p.other[ok] - x0, p.t_log[ok], 1)
            return a + b * (x - x0)
    return None


def logger_time(df: pd.DataFrame, tables: Mapping[str, pd.DataFrame], what: str) -> np.ndarray:
    """The logger time of each row of ``df``: its ``t`` as it is, else ``gps_time_s`` (seconds since
    1980-01-06) or ``utc`` (timestamps) mapped through the drive's tables; DataError (naming
    ``what``) when the drive carries no such time."""
    if "t" in df.columns:
        return df["t"].to_numpy(float)
    if "gps_time_s" in df.columns:
        t = _fit_clock(_gps_pairs(tables), df["gps_time_s"].to_numpy(float))
        scale = "GPS time (gps_time_s)"
    elif "utc" in df.columns:
        utc = pd.to_datetime(df["utc"], utc=True)
        t = _fit_clock(_utc_pairs(tables), utc.astype("int64").to_numpy() * 1e-9)
        scale = "UTC (utc)"
    else:
        raise DataError(f"{what}: no time column; expected t (logger seconds), gps_time_s or utc")
    if t is None:
        raise DataError(f"{what}: timed in {scale}, but the drive carries no such time to map it onto the "
                        "logger clock (no OxTS gps_time_s, no GNSS week/iTOW, no utc); give t in logger seconds")
    return t


def navigation_from_ins(ins: pd.DataFrame, r_imu_point_b, commands: pd.DataFrame | None, profile: Any,
                        log: RunLog, what: str = "the INS table") -> pd.DataFrame:
    """nav.parquet's columns from an INS table (INS_COLUMNS at the point ``r_imu_point_b`` from the
    IMU, b-frame): t, lat, lon, height, vel_n, vel_e, vel_d (at the IMU), roll, pitch, yaw, mode
    ("nominal"), maneuver_active (commands' flag), a_x_cg, a_y_cg, yaw_rate_cg,
    a_cg_angular_acceleration, vel_n_cg, vel_e_cg, v_cg (4.1)-(4.5), x_m, y_m, yaw_m (CG, m-frame
    re-origined at each rise of the flag). Rows with a non-finite value (or an OxTS nav_status
    other than 4, locked) are dropped and counted (run log ``navigation.rows_dropped``)."""
    missing = [c for c in INS_COLUMNS if c not in ins.columns]
    if missing:
        raise DataError(f"{what}: lacks column(s) {', '.join(missing)}; expected {', '.join(INS_COLUMNS)}")
    df = ins.sort_values("t", kind="stable")
    good = np.isfinite(df[list(INS_COLUMNS)].to_numpy(float)).all(axis=1)
    if "nav_status" in df.columns:
        good &= df["nav_status"].to_numpy(float) == 4
    good &= np.concatenate([[True], np.diff(df["t"].to_numpy(float)) > 0])
    if (~good).any():
        log.count("navigation.rows_dropped", int((~good).sum()))
        log.info(STAGE, f"{what}: {int((~good).sum())} of {len(df)} rows without a usable navigation solution "
                 "dropped", key="navigation_rows_dropped")
    df = df[good]
    if len(df) < 3:
        raise DataError(f"{what}: fewer than 3 rows with a usable navigation solution")
    t = df["t"].to_numpy(float)
    lat, lon, h = (df[c].to_numpy(float) for c in ("lat", "lon", "height"))
    roll, pitch, heading = (df[c].to_numpy(float) for c in ("roll", "pitch", "heading"))
    f_b = df[["f_x", "f_y", "f_z"]].to_numpy(float)
    w_b = df[["w_x", "w_y", "w_z"]].to_numpy(float)
    vel = df[["vel_n", "vel_e", "vel_d"]].to_numpy(float)
    r_point = np.asarray(r_imu_point_b, float)
    r_point_cg = np.asarray(profile["mounting"]["r_imu_cg_b_m"], float) - r_point
    r_bn = dcm_b_n_rows(roll, pitch, heading)
    lat_i, lon_i, h_i = shift_position(lat, lon, h, r_bn @ -r_point)
    v_imu = move_velocity(vel, r_bn, w_b, -r_point)
    zero = np.zeros_like(f_b)
    cg = cg_outputs_offline(t, f_b, w_b, zero, zero, vel, r_bn, profile, r_point_cg_b=r_point_cg)
    flag = maneuver_flag(commands, t)
    out = pd.DataFrame({"t": t, "lat": lat_i, "lon": lon_i, "height": h_i, "vel_n": v_imu[:, 0],
                        "vel_e": v_imu[:, 1], "vel_d": v_imu[:, 2], "roll": roll, "pitch": pitch,
                        "yaw": wrap_angle(heading)})
    out["mode"] = pd.Categorical(np.full(len(t), "nominal"), categories=["init", "nominal", "lwm", "dr"])
    out["maneuver_active"] = flag
    for c, v in cg.items():
        out[c] = v
    starts = maneuver_starts(flag, np.ones(len(t), bool))
    out["x_m"], out["y_m"], out["yaw_m"] = m_frame_segments(t, lat, lon, h, roll, pitch, heading, starts, r_point_cg)
    for s in starts:
        log.info(STAGE, f"manoeuvre start: m-frame origin at CG, heading {math.degrees(heading[s]):.1f} deg ({what})",
                 t=float(t[s]), key="maneuver_start")
    return out


def vehicle_velocities(nav: pd.DataFrame) -> pd.DataFrame:
    """t, v_x, v_y (CG, vehicle frame FLU: the n-frame CG velocity rotated by the heading) and
    yaw_rate (yaw_rate_cg) of a navigation table: what a VSE reference compares (4.5)."""
    yaw = nav["yaw"].to_numpy(float)
    vn, ve = nav["vel_n_cg"].to_numpy(float), nav["vel_e_cg"].to_numpy(float)
    return pd.DataFrame({"t": nav["t"].to_numpy(float), "v_x": vn * np.cos(yaw) + ve * np.sin(yaw),
                         "v_y": vn * np.sin(yaw) - ve * np.cos(yaw),
                         "yaw_rate": nav["yaw_rate_cg"].to_numpy(float)})
