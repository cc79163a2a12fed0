"""GNSS time on the logger clock: the time-pulse synchronisation of ch. 3.5.2.

The receiver's time pulse (PPS) leaves the receiver without delay; UBX-TIM-TP, sent before it,
announces its GNSS time (towMS + towSubMS, week). The logger stamps the pulse edge on its own clock
(channel ``/gnss/pps``). Pairs (GPS time of pulse k, logger time of edge k) define the map

    t_log = a + b * t_gps                      (logger clock vs GPS time; b - 1 is the drift)

which is fitted robustly and piecewise (continuous linear spline with knots every
``time.pps_fit_segment_s``), so a drift of tens of ppm and its slow change with temperature are
captured. Through it each GNSS solution, valid at GPS time iTOW, gets ``t_valid`` on the logger
clock, and the GNSS delay of (3.42) is ``T_t,GNSS = t_avail - t_valid``.

All times here are float64 seconds. GPS time is handled as (week, tow) and internally as seconds
relative to a reference pulse, so week rollovers (tow wrapping at 604800 s) are continuous and no
precision is lost to the ~1.4e9 s since the GPS epoch.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.lowpass import running_median
from evade.runlog import RunLog

STAGE = "timesync"
WEEK_S = 604800.0
GPS_EPOCH_UNIX_S = 315964800          # 1980-01-06T00:00:00Z in Unix seconds
# TIM-TP refInfo.timeRefGnss (when flags.timeBase = GNSS): offset of that system's week number
# and time of week to GPS (u-blox 8 / M8 Receiver Description, TIM-TP; BDT = GPS - 14 s since
# 2006-01-01 = GPS week 1356; Galileo GST weeks start at GPS week 1024)
_GNSS_TO_GPS = {0: ("GPS", 0, 0.0), 2: ("BeiDou", 1356, 14.0), 3: ("Galileo", 1024, 0.0)}


# --------------------------------------------------------------------------------------------
# GPS time arithmetic
# --------------------------------------------------------------------------------------------
def gps_rel_s(tow_s, week, week0: int, tow0_s: float) -> np.ndarray:
    """GPS time relative to the reference (week0, tow0) [s]; continuous across week rollovers."""
    return (np.asarray(week, np.float64) - week0) * WEEK_S + (np.asarray(tow_s, np.float64) - tow0_s)


def split_week(total_rel_s, week0: int, tow0_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Relative GPS seconds -> (tow [s], week) with tow in [0, 604800)."""
    t = np.asarray(total_rel_s, np.float64) + tow0_s
    k = np.floor(t / WEEK_S)
    return t - k * WEEK_S, (week0 + k).astype(np.int64)


def utc_to_gps_seconds(year, month, day, hour, minute, sec, frac_s=0.0) -> np.ndarray:
    """UTC calendar fields -> seconds since 1980-01-06T00:00 on the UTC scale (no leap seconds
    added); NaN where the fields are not a valid date."""
    df = pd.DataFrame({"year": np.asarray(year), "month": np.asarray(month),
                       "day": np.asarray(day), "hour": np.asarray(hour),
                       "minute": np.asarray(minute), "second": np.asarray(sec)})
    dt = pd.to_datetime(df, errors="coerce")
    out = (dt - pd.Timestamp("1980-01-06")).dt.total_seconds().to_numpy(np.float64)
    return out + np.asarray(frac_s, np.float64)


# UTC dates from which GPS - UTC was n seconds (IERS Bulletin C; none announced after 2017-01-01)
LEAP_SECOND_DATES_UTC = ("1981-07-01", "1982-07-01", "1983-07-01", "1985-07-01", "1988-01-01", "1990-01-01",
                         "1991-01-01", "1992-07-01", "1993-07-01", "1994-07-01", "1996-01-01", "1997-07-01",
                         "1999-01-01", "2006-01-01", "2009-01-01", "2012-07-01", "2015-07-01", "2017-01-01")


def leap_seconds_at_gps(gps_s) -> np.ndarray:
    """GPS - UTC [s] at GPS times given as seconds since the GPS epoch (1980-01-06, GPS scale),
    from :data:`LEAP_SECOND_DATES_UTC`: GPS - UTC is n from GPS time (the n-th date - GPS epoch) + n,
    the end of the inserted second 23:59:60 (inside it, n - 1)."""
    n = np.arange(1, len(LEAP_SECOND_DATES_UTC) + 1)
    starts = (pd.to_datetime(list(LEAP_SECOND_DATES_UTC)) - pd.Timestamp("1980-01-06")).total_seconds().to_numpy() + n
    return np.searchsorted(starts, np.asarray(gps_s, np.float64), side="right").astype(np.int64)


def utc_ns_from_gps_seconds(gps_s, leap_s) -> np.ndarray:
    """Seconds since the GPS epoch (1980-01-06T00:00Z, GPS scale) -> UTC as int64 ns since the
    Unix epoch (NaN -> the int64 NaT value): UTC = GPS - leap seconds (a number or an array)."""
    g = np.asarray(gps_s, np.float64)
    ns = np.rint((g + GPS_EPOCH_UNIX_S - leap_s) * 1e9)
    return np.where(np.isfinite(ns), ns, np.iinfo(np.int64).min).astype(np.int64)


def _leap_from_utc_fields(itow_s, utc_since_gps_epoch_s) -> np.ndarray:
    """GPS - UTC [s] from a GPS time of week and the UTC time of the same instant (mod one week)."""
    d = np.asarray(itow_s, np.float64) - np.mod(utc_since_gps_epoch_s, WEEK_S)
    return np.rint(np.mod(d + WEEK_S / 2, WEEK_S) - WEEK_S / 2)


def leap_seconds(messages: Mapping[str, pd.DataFrame] | None, profile, log: RunLog) -> tuple[int, str]:
    """GPS - UTC leap seconds from the receiver's own messages, else the profile default.

    Sources in order: NAV-TIMEUTC (validUTC, UTC date at iTOW), NAV-PVT (validDate, validTime,
    fullyResolved), NAV-TIMEGPS (leapSValid). The most frequent value wins; which source was used
    is written to the run log.
    """
    messages = messages or {}
    for name in ("NAV-TIMEUTC", "NAV-PVT", "NAV-TIMEGPS"):
        df = messages.get(name)
        if df is None or df.empty:
            continue
        if name == "NAV-TIMEGPS":
            ok = df[df["leapSValid"].astype(bool)]
            vals = ok["leapS"].to_numpy(np.float64)
        else:
            flags = ["validUTC", "validTOW"] if name == "NAV-TIMEUTC" else \
                ["validDate", "validTime", "fullyResolved"]
            ok = df[np.logical_and.reduce([df[f].astype(bool).to_numpy() for f in flags])]
            utc = utc_to_gps_seconds(ok["year"], ok["month"], ok["day"], ok["hour"], ok["min"],
                                     ok["sec"], ok["nano"])
            vals = _leap_from_utc_fields(ok["iTOW"].to_numpy(), utc)
        vals = vals[np.isfinite(vals) & (np.abs(vals) < 100)]
        if vals.size:
            uniq, cnt = np.unique(vals.astype(np.int64), return_counts=True)
            leap = int(uniq[np.argmax(cnt)])
            log.info(STAGE, f"leap seconds GPS-UTC = {leap} s from {name} ({vals.size} messages)",
                     key="leap_seconds")
            return leap, name
    leap = int(profile["time"]["leap_seconds_fallback"])
    log.info(STAGE, f"leap seconds GPS-UTC = {leap} s assumed (time.leap_seconds_fallback): the "
             "drive has no NAV-TIMEUTC/NAV-PVT/NAV-TIMEGPS with valid UTC", key="leap_seconds")
    return leap, "default"


def announced_pulse_gps(tim_tp: pd.DataFrame, leap_s: int, log: RunLog | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GPS (tow [s], week) announced by each TIM-TP row, and a mask of rows that can be used.

    TIM-TP gives the pulse time in its configured time base: GNSS (GPS, Galileo, BeiDou; refInfo)
    or UTC, which is shifted by the leap seconds. GLONASS/unknown bases and UTC-based rows
    without UTC are not used (counted in the log).
    """
    tow = tim_tp["towMS"].to_numpy(np.float64) + tim_tp["towSubMS"].to_numpy(np.float64)
    week = tim_tp["week"].to_numpy(np.int64).copy()
    base_utc = tim_tp["timeBase"].to_numpy(bool) if "timeBase" in tim_tp else np.zeros(len(tow), bool)
    ref = tim_tp["timeRefGnss"].to_numpy(np.int64) if "timeRefGnss" in tim_tp else np.zeros(len(tow), np.int64)
    has_utc = tim_tp["utc"].to_numpy(bool) if "utc" in tim_tp else np.ones(len(tow), bool)
    ok = np.ones(len(tow), bool)
    shift = np.zeros(len(tow))
    ok &= ~base_utc | has_utc
    shift[base_utc] = float(leap_s)
    gnss = ~base_utc
    for code in np.unique(ref[gnss]):
        sel = gnss & (ref == code)
        if int(code) in _GNSS_TO_GPS:
            _, dweek, dtow = _GNSS_TO_GPS[int(code)]
            week[sel] += dweek
            shift[sel] = dtow
        else:
            ok[sel] = False
    if log is not None and (~ok).any():
        log.warning(STAGE, f"{int((~ok).sum())} TIM-TP messages skipped: time base GLONASS/unknown "
                    "or UTC not yet available", key="tim_tp_unusable")
        log.count("timesync.tim_tp_unusable", int((~ok).sum()))
    t = tow + shift
    k = np.floor(t / WEEK_S)
    return t - k * WEEK_S, week + k.astype(np.int64), ok


def pair_pulses(t_announce: np.ndarray, t_edge: np.ndarray, window_s: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(edge index, announcement index) pairs: each edge with the latest TIM-TP received before it,
    if that was at most ``window_s`` earlier. Announcements must be sorted by time."""
    t_edge = np.asarray(t_edge, np.float64)
    i = np.searchsorted(t_announce, t_edge, side="right") - 1
    ok = (i >= 0)
    gap = np.where(ok, t_edge - t_announce[np.clip(i, 0, None)] if len(t_announce) else np.inf, np.inf)
    ok &= gap <= window_s
    return np.flatnonzero(ok), i[ok]


# --------------------------------------------------------------------------------------------
# the fit
# --------------------------------------------------------------------------------------------
def _median_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Robust clock rate dt_log/dt_gps from consecutive pairs (1 when fewer than two pairs)."""
    dx, dy = np.diff(x), np.diff(y)
    m = dx > 0
    return float(np.median(dy[m] / dx[m])) if m.any() else 1.0


def _running_median(v: np.ndarray, n: int) -> np.ndarray:
    """scipy.ndimage.median_filter(v, size=n, mode="nearest"), in numpy (evade.lowpass)."""
    return running_median(v, n)


def _fit_linear_spline(x: np.ndarray, o: np.ndarray, segment_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares continuous piecewise-linear o(x) with knots every segment_s [s].

    A weak second-difference penalty bridges segments without pulses (there the map is the
    straight continuation of its neighbours). Returns (knots, values).

    The normal equations (B'B + 1e-3 D'D) c = B'o are assembled and solved densely with numpy:
    there is one unknown per knot (a 4-h drive has 241 at the default 60 s), and scipy.sparse's
    import alone cost 0.2 s of every replay and import (the same c to round-off: tested against
    scipy.sparse.linalg.spsolve)."""
    x0, x1 = float(x.min()), float(x.max())
    n_seg = max(1, int(np.ceil((x1 - x0) / segment_s)))
    knots = x0 + segment_s * np.arange(n_seg + 1) if n_seg > 1 else np.array([x0, max(x1, x0 + 1.0)])
    if x.size == 1 or np.ptp(x) == 0:                  # one epoch: an offset only
        return knots, np.full(len(knots), float(np.mean(o)))
    n = len(knots)
    h = np.diff(knots)
    j = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, n - 2)
    w = (x - knots[j]) / h[j]
    # B has the two hat-function weights (1 - w, w) in columns j, j + 1 of each pair's row
    a = np.zeros((n, n))
    np.add.at(a, (j, j), (1.0 - w) ** 2)
    np.add.at(a, (j + 1, j + 1), w ** 2)
    np.add.at(a, (j, j + 1), (1.0 - w) * w)
    np.add.at(a, (j + 1, j), (1.0 - w) * w)
    rhs = np.bincount(j, (1.0 - w) * o, minlength=n) + np.bincount(j + 1, w * o, minlength=n)
    if n > 2:
        d = np.zeros((n - 2, n))
        k = np.arange(n - 2)
        d[k, k], d[k, k + 1], d[k, k + 2] = 1.0, -2.0, 1.0
        a += 1e-3 * (d.T @ d)
    return knots, np.linalg.solve(a, rhs)


@dataclasses.dataclass
class ClockMap:
    """Piecewise-linear map between GPS time and the logger clock (fitted by :func:`fit_clock`).

    t_log(x) = rate0 * x + offset(x), x = GPS seconds since (week0, tow0); offset piecewise linear
    over ``knots`` (linear continuation beyond the first/last knot).
    """

    week0: int
    tow0: float
    rate0: float
    knots: np.ndarray            # GPS seconds relative to (week0, tow0)
    offsets: np.ndarray          # offset at the knots [s]
    leap_s: int
    leap_source: str
    stats: dict[str, Any]        # see quality()
    pairs: pd.DataFrame          # t_log, tow_pulse, week, residual_s, used (one row per pair)

    def quality(self) -> dict[str, Any]:
        """Fit quality for ``evade info``: pulses used/rejected/paired, edges_unpaired, residual
        rms/max [s], drift [ppm] (mean and per-segment min/max), span [s], leap seconds and their
        source, and after :func:`assign_t_valid` the GNSS delay (3.42) mean/min/max [s]."""
        return dict(self.stats)

    # ---------------------------------------------------------------- maps
    def _knot_log(self) -> np.ndarray:
        return self.rate0 * self.knots + self.offsets

    @staticmethod
    def _interp_extrap(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
        y = np.interp(x, xp, fp)
        lo, hi = x < xp[0], x > xp[-1]
        if lo.any():
            y[lo] = fp[0] + (x[lo] - xp[0]) * (fp[1] - fp[0]) / (xp[1] - xp[0])
        if hi.any():
            y[hi] = fp[-1] + (x[hi] - xp[-1]) * (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
        return y

    def resolve_week(self, tow_s, week) -> np.ndarray:
        """Weeks, with unknown ones (< 0) replaced by the week that puts tow nearest to the pulses."""
        tow_s = np.asarray(tow_s, np.float64)
        week = np.broadcast_to(np.asarray(week, np.int64), tow_s.shape).copy()
        unknown = week < 0
        if unknown.any():
            mid = 0.5 * (self.knots[0] + self.knots[-1])
            week[unknown] = self.week0 + np.rint((mid - (tow_s[unknown] - self.tow0)) / WEEK_S).astype(np.int64)
        return week

    def log_from_gps(self, tow_s, week) -> np.ndarray:
        """Logger time [s] of GPS time (tow [s], week); week < 0 means unknown (nearest week)."""
        tow_s = np.asarray(tow_s, np.float64)
        x = np.atleast_1d(gps_rel_s(tow_s, self.resolve_week(tow_s, week), self.week0, self.tow0))
        y = self.rate0 * x + self._interp_extrap(x, self.knots, self.offsets)
        return y.reshape(np.shape(tow_s)) if np.ndim(tow_s) else y[0]

    def gps_from_log(self, t_log) -> tuple[np.ndarray, np.ndarray]:
        """GPS (tow [s], week) of logger time(s) t_log [s] (the exact inverse of log_from_gps)."""
        t = np.atleast_1d(np.asarray(t_log, np.float64))
        x = self._interp_extrap(t, self._knot_log(), self.knots)
        tow, week = split_week(x, self.week0, self.tow0)
        if np.ndim(t_log) == 0:
            return tow[0], week[0]
        return tow.reshape(np.shape(t_log)), week.reshape(np.shape(t_log))

    def utc_ns(self, t_log) -> np.ndarray:
        """UTC of logger time(s) as int64 ns since the Unix epoch (GPS - leap seconds)."""
        tow, week = self.gps_from_log(t_log)
        sec = np.floor(tow)
        ns = (np.asarray(week, np.int64) * int(WEEK_S) + sec.astype(np.int64) + GPS_EPOCH_UNIX_S
              - self.leap_s) * 1_000_000_000 + np.rint((tow - sec) * 1e9).astype(np.int64)
        return ns


@dataclasses.dataclass(frozen=True)
class GpsTimeBase:
    """The clock of a drive written on GPS time (``evade pack``; metadata ``evade.drive`` with
    ``time_base = "gps"``): log time t [s] is GPS time - ``gps_zero_s`` exactly, no drift, no
    pulses. The same methods as :class:`ClockMap` (log_from_gps, gps_from_log, utc_ns, quality);
    utc uses the leap seconds at each instant (:func:`leap_seconds_at_gps`).

    ``gnss_arrival``: "unknown" when the UBX came from a capture without arrival times (then the
    GNSS table's t_avail = t_valid + ``delay_s``, time.gnss_delay_fallback_s)."""

    gps_zero_s: int              # GPS seconds since 1980-01-06 at log time 0 (a whole GPS minute)
    gnss_arrival: str = "unknown"
    delay_s: float = 0.18

    def resolve_week(self, tow_s, week) -> np.ndarray:
        """Weeks, with unknown ones (< 0) replaced by the week that puts tow nearest log time 0."""
        tow_s = np.asarray(tow_s, np.float64)
        week = np.broadcast_to(np.asarray(week, np.int64), tow_s.shape).copy()
        unknown = week < 0
        if unknown.any():
            week[unknown] = np.rint((self.gps_zero_s - tow_s[unknown]) / WEEK_S).astype(np.int64)
        return week

    def log_from_gps(self, tow_s, week) -> np.ndarray:
        """Log time [s] of GPS time (tow [s], week); week < 0 means unknown (nearest week)."""
        tow_s = np.asarray(tow_s, np.float64)
        week = self.resolve_week(tow_s, week)
        return (week * int(WEEK_S) - self.gps_zero_s).astype(np.float64) + tow_s

    def gps_from_log(self, t_log) -> tuple[np.ndarray, np.ndarray]:
        """GPS (tow [s], week) of log time(s) t_log [s] (the exact inverse of log_from_gps)."""
        t = np.asarray(t_log, np.float64)
        week = np.floor((self.gps_zero_s + t) / WEEK_S).astype(np.int64)
        tow = (self.gps_zero_s - week * int(WEEK_S)).astype(np.float64) + t
        return tow, week

    def gps_seconds(self, t_log) -> np.ndarray:
        """GPS seconds since 1980-01-06 of log time(s) t_log [s]."""
        return self.gps_zero_s + np.asarray(t_log, np.float64)

    def utc_ns(self, t_log) -> np.ndarray:
        """UTC of log time(s) as int64 ns since the Unix epoch (GPS - leap seconds at that time)."""
        t = np.asarray(t_log, np.float64)
        gps_ns = np.int64(self.gps_zero_s) * 1_000_000_000 + np.rint(t * 1e9).astype(np.int64)
        leap = leap_seconds_at_gps(self.gps_zero_s + t)
        return gps_ns + (GPS_EPOCH_UNIX_S - leap) * 1_000_000_000

    def quality(self) -> dict[str, Any]:
        """What ``evade info`` prints about the time base."""
        return {"mode": "gps time base", "gps_time_at_log_zero_s": int(self.gps_zero_s),
                "leap_s": int(leap_seconds_at_gps(self.gps_zero_s)), "gnss_arrival": self.gnss_arrival,
                "delay_s": float(self.delay_s), "delay_source": "profile"}


def gps_time_base(metadata: Mapping[str, Mapping[str, str]], profile) -> GpsTimeBase | None:
    """The GPS time base a drive's metadata record ``evade.drive`` declares (None without
    ``time_base = "gps"``)."""
    rec = (metadata or {}).get("evade.drive") or {}
    if rec.get("time_base") != "gps":
        return None
    zero = float(rec["gps_time_at_log_zero_s"])
    return GpsTimeBase(gps_zero_s=int(round(zero)), gnss_arrival=rec.get("gnss_arrival", "unknown"),
                       delay_s=float(profile["time"]["gnss_delay_fallback_s"]))


def assign_t_valid_gps(gnss_df: pd.DataFrame, base: GpsTimeBase, log: RunLog) -> pd.DataFrame:
    """A copy of the canonical gnss table of a drive on GPS time: t_valid from (itow, week)
    exactly; with unknown arrival t_avail = t_valid + base.delay_s (time.gnss_delay_fallback_s)."""
    out = gnss_df.copy()
    if len(out) == 0:
        out["t_valid"] = np.zeros(0)
        return out
    week = out["week"].to_numpy(np.int64) if "week" in out else np.full(len(out), -1)
    out["t_valid"] = base.log_from_gps(out["itow"].to_numpy(np.float64), week)
    if base.gnss_arrival == "unknown":
        out["t_avail"] = out["t_valid"].to_numpy() + base.delay_s
        log.info(STAGE, f"time base: GPS time (packed); GNSS arrival times unknown: t_avail = t_valid + "
                 f"{base.delay_s:g} s (time.gnss_delay_fallback_s)", key="gnss_delay_fallback")
    return out


def fit_clock(tim_tp_df: pd.DataFrame, pps_t_log, profile, log: RunLog, *,
              messages: Mapping[str, pd.DataFrame] | None = None) -> ClockMap | None:
    """Fit the GPS -> logger clock map from TIM-TP announcements and PPS edges (ch. 3.5.2).

    Each edge is paired with the latest TIM-TP received before it (within time.pps_match_window_s).
    Outlier edges (|residual| > time.pps_outlier_s against the fit) are rejected iteratively and
    counted. ``messages`` (decode_ubx(...).messages) provides the leap seconds (needed for UTC-based
    TIM-TP and for :meth:`ClockMap.utc_ns`). Returns None, with a warning, when nothing pairs.
    """
    p = profile["time"]
    edges = np.sort(np.asarray(pps_t_log, np.float64).ravel())
    n_tp = 0 if tim_tp_df is None else len(tim_tp_df)
    if n_tp == 0 or edges.size == 0:
        what = "no TIM-TP messages" if n_tp == 0 else "no /gnss/pps edges"
        log.warning(STAGE, f"no time-pulse synchronisation: {what} "
                    f"({n_tp} TIM-TP, {edges.size} pulse edges)", key="no_time_pulse")
        return None
    leap, leap_src = leap_seconds(messages, profile, log)
    tp = tim_tp_df.sort_values("t_avail", kind="stable")
    tow, week, usable = announced_pulse_gps(tp, leap, log)
    t_ann = tp["t_avail"].to_numpy(np.float64)[usable]
    tow, week = tow[usable], week[usable]
    ie, ia = pair_pulses(t_ann, edges, float(p["pps_match_window_s"]))
    if ie.size == 0:
        log.warning(STAGE, f"no time-pulse edge follows a TIM-TP within time.pps_match_window_s = "
                    f"{p['pps_match_window_s']} s ({n_tp} TIM-TP, {edges.size} edges)",
                    key="no_time_pulse")
        return None
    week0, tow0 = int(week[ia[0]]), float(tow[ia[0]])
    x = gps_rel_s(tow[ia], week[ia], week0, tow0)
    y = edges[ie]

    # robust start: detrend with the median rate, screen with a running median of the offsets
    rate0 = _median_slope(x, y)
    o = y - rate0 * x
    thr = float(p["pps_outlier_s"])
    used = np.abs(o - _running_median(o, int(p["pps_median_window"]))) <= thr
    seg = float(p["pps_fit_segment_s"])
    for _ in range(10):
        if not used.any():
            break
        knots, offs = _fit_linear_spline(x[used], o[used], seg)
        resid = y - (rate0 * x + ClockMap._interp_extrap(x, knots, offs))
        new_used = np.abs(resid) <= thr
        if np.array_equal(new_used, used):
            break
        used = new_used
    if not used.any():
        log.warning(STAGE, f"all {ie.size} time-pulse pairs rejected as outliers "
                    f"(time.pps_outlier_s = {thr} s)", key="no_time_pulse")
        return None
    knots, offs = _fit_linear_spline(x[used], o[used], seg)
    resid = y - (rate0 * x + ClockMap._interp_extrap(x, knots, offs))

    n_rej = int((~used).sum())
    r = resid[used]
    seg_rates = rate0 + np.diff(offs) / np.diff(knots)
    span = float(x[used].max() - x[used].min())
    mean_rate = rate0 + ((offs[-1] - offs[0]) / (knots[-1] - knots[0]))
    quality = {
        "mode": "time pulse",
        "pps_edges": int(edges.size),
        "tim_tp": int(n_tp),
        "pulses_paired": int(ie.size),
        "pulses_used": int(used.sum()),
        "pulses_rejected": n_rej,
        "edges_unpaired": int(edges.size - ie.size),
        "residual_rms_s": float(np.sqrt(np.mean(r ** 2))),
        "residual_max_s": float(np.max(np.abs(r))),
        "drift_ppm": float((mean_rate - 1.0) * 1e6),
        "drift_ppm_min": float((seg_rates.min() - 1.0) * 1e6),
        "drift_ppm_max": float((seg_rates.max() - 1.0) * 1e6),
        "span_s": span,
        "segments": int(len(knots) - 1),
        "leap_s": leap,
        "leap_source": leap_src,
    }
    pt, pw = split_week(x, week0, tow0)
    pairs = pd.DataFrame({"t_log": y, "tow_pulse": pt, "week": pw, "residual_s": resid, "used": used})
    clock = ClockMap(week0=week0, tow0=tow0, rate0=rate0, knots=knots, offsets=offs, leap_s=leap,
                     leap_source=leap_src, stats=quality, pairs=pairs)
    if n_rej:
        log.count("timesync.pps_rejected", n_rej)
        bad = y[~used]
        log.warning(STAGE, f"{n_rej} time-pulse edges rejected as outliers (|residual| > "
                    f"{thr * 1e3:g} ms), first at t={bad[0]:.3f} s", t=float(bad[0]),
                    key="pps_rejected")
    log.info(STAGE, f"clock map from {quality['pulses_used']} pulses over {span:.0f} s: drift "
             f"{quality['drift_ppm']:.2f} ppm, residual rms {quality['residual_rms_s'] * 1e9:.0f} ns, "
             f"max {quality['residual_max_s'] * 1e9:.0f} ns", key="clock_map")
    return clock


# --------------------------------------------------------------------------------------------
# t_valid, pps table, quality
# --------------------------------------------------------------------------------------------
def gnss_delay_s(t_avail, t_valid) -> np.ndarray:
    """GNSS measurement delay T_t,GNSS = t_avail - t_valid [s].  # (3.42)"""
    return np.asarray(t_avail, np.float64) - np.asarray(t_valid, np.float64)


def assign_t_valid(gnss_df: pd.DataFrame, clock: ClockMap, profile, log: RunLog) -> pd.DataFrame:
    """A copy of the canonical gnss table with t_valid = clock.log_from_gps(itow, week) on the
    logger clock. Without a clock t_valid stays NaN and ``formats.gnss_delay`` sets it once, after
    all decoders (constant or estimated delay). Delay statistics (3.42) go into
    ``clock.quality()`` (delay_mean_s, delay_min_s, delay_max_s)."""
    out = gnss_df.copy()
    if len(out) == 0:
        out["t_valid"] = np.zeros(0)
        return out
    week = out["week"].to_numpy(np.int64) if "week" in out else np.full(len(out), -1)
    out["t_valid"] = clock.log_from_gps(out["itow"].to_numpy(np.float64), week)
    delay = gnss_delay_s(out["t_avail"], out["t_valid"])
    ok = np.isfinite(delay)
    if ok.any():
        clock.stats.update(delay_mean_s=float(np.mean(delay[ok])), delay_min_s=float(np.min(delay[ok])),
                             delay_max_s=float(np.max(delay[ok])))
        if np.mean(delay[ok]) <= 0 or np.mean(delay[ok]) > 1.0:
            log.warning(STAGE, f"implausible mean GNSS delay t_avail - t_valid = "
                        f"{np.mean(delay[ok]) * 1e3:.1f} ms (expected 0..1000 ms): TIM-TP and pulse "
                        "edges may be paired one pulse apart", key="gnss_delay_implausible")
        else:
            log.info(STAGE, f"GNSS delay t_avail - t_valid (3.42): mean {np.mean(delay[ok]) * 1e3:.1f} ms, "
                     f"min {np.min(delay[ok]) * 1e3:.1f} ms, max {np.max(delay[ok]) * 1e3:.1f} ms",
                     key="gnss_delay")
    return out


def pps_table(tim_tp_df: pd.DataFrame, pps_t_log, clock: ClockMap | None, profile=None,
              log: RunLog | None = None) -> pd.DataFrame:
    """The canonical ``pps`` table: one row per pulse edge, with the GPS time of the pulse from its
    TIM-TP (tow_pulse NaN, week -1 where no TIM-TP pairs the edge or it was rejected as outlier)."""
    edges = np.sort(np.asarray(pps_t_log, np.float64).ravel())
    tow = np.full(edges.size, np.nan)
    week = np.full(edges.size, -1, np.int64)
    if clock is not None:
        used = clock.pairs[clock.pairs["used"]]
        t_used = used["t_log"].to_numpy()
        idx = np.clip(np.searchsorted(edges, t_used), 0, max(edges.size - 1, 0))
        same = (edges.size > 0) & (edges[idx] == t_used) if edges.size else np.zeros(0, bool)
        tow[idx[same]] = used["tow_pulse"].to_numpy()[same]
        week[idx[same]] = used["week"].to_numpy()[same]
    elif tim_tp_df is not None and len(tim_tp_df) and edges.size:
        if profile is None:
            from evade.profile import defaults
            profile = defaults()
        log = log or RunLog()
        leap, _ = leap_seconds(None, profile, log)
        tp = tim_tp_df.sort_values("t_avail", kind="stable")
        t, w, ok = announced_pulse_gps(tp, leap, log)
        ie, ia = pair_pulses(tp["t_avail"].to_numpy(np.float64)[ok], edges,
                             float(profile["time"]["pps_match_window_s"]))
        tow[ie], week[ie] = t[ok][ia], w[ok][ia]
    return pd.DataFrame({"t_log": edges, "tow_pulse": tow, "week": week})


def sync_quality(clock: ClockMap | None, profile) -> dict[str, Any]:
    """What ``evade info`` prints about the time base."""
    if clock is None:
        return {"mode": "constant delay", "gnss_delay_fallback_s": float(profile["time"]["gnss_delay_fallback_s"])}
    return clock.quality()


# --------------------------------------------------------------------------------------------
# online variant (closed loop)
# --------------------------------------------------------------------------------------------
class OnlineClock:
    """Causal GPS -> logger clock map for a closed loop: a least-squares line over the last
    time.pps_online_window pulses, outlier edges rejected against the current prediction.

    Feed ``add_tim_tp`` with the announced GPS time of the next pulse (already in GPS time, e.g.
    from :func:`announced_pulse_gps`) and ``add_pulse`` with each edge; ``log_from_gps`` is NaN
    until the first pulse has been paired.
    """

    def __init__(self, profile) -> None:
        p = profile["time"]
        self.window_s = float(p["pps_match_window_s"])
        self.outlier_s = float(p["pps_outlier_s"])
        self.max_rejects = int(p["pps_online_max_rejects"])
        self._pairs: deque[tuple[float, float]] = deque(maxlen=int(p["pps_online_window"]))
        self._ref: tuple[int, float] | None = None
        self._pending: tuple[float, float] | None = None   # (t_avail, x)
        self._a = np.nan        # t_log at x = 0
        self._b = 1.0
        self.n_used = 0
        self.n_rejected = 0
        self.n_restarts = 0
        self._consecutive_rejects = 0

    @property
    def ready(self) -> bool:
        return bool(self._pairs)

    def add_tim_tp(self, t_avail: float, tow_s: float, week: int) -> None:
        if self._ref is None:
            self._ref = (int(week), float(tow_s))
        self._pending = (float(t_avail), float(gps_rel_s(tow_s, week, *self._ref)))

    def add_pulse(self, t_log: float) -> bool:
        """Use one edge; returns True when it was paired and accepted."""
        if self._pending is None:
            return False
        t_avail, x = self._pending
        if not (0.0 <= t_log - t_avail <= self.window_s):
            return False
        if self._pairs and abs(t_log - (self._a + self._b * x)) > self.outlier_s:
            if self._consecutive_rejects + 1 < self.max_rejects:
                self.n_rejected += 1         # the announcement stays pending for the next edge
                self._consecutive_rejects += 1
                return False
            self._pairs.clear()              # the earlier pulses were the bad ones: start again
            self.n_restarts += 1
        self._pending = None
        self._consecutive_rejects = 0
        self._pairs.append((x, float(t_log)))
        self.n_used += 1
        self._refit()
        return True

    def _refit(self) -> None:
        xs = np.array([p[0] for p in self._pairs])
        ys = np.array([p[1] for p in self._pairs])
        if xs.size >= 2 and np.ptp(xs) > 0:
            xm, ym = xs.mean(), ys.mean()
            self._b = float(np.sum((xs - xm) * (ys - ym)) / np.sum((xs - xm) ** 2))
            self._a = float(ym - self._b * xm)
        else:
            self._b = 1.0
            self._a = float(ys[-1] - xs[-1])

    def log_from_gps(self, tow_s: float, week: int) -> float:
        if self._ref is None or not self._pairs:
            return float("nan")
        return float(self._a + self._b * gps_rel_s(tow_s, week, *self._ref))

    def gps_from_log(self, t_log: float) -> tuple[float, int]:
        if self._ref is None or not self._pairs:
            return float("nan"), -1
        tow, week = split_week((t_log - self._a) / self._b, *self._ref)
        return float(tow), int(week)
