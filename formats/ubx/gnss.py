"""The canonical ``gnss`` table from the decoded UBX messages (:func:`gnss_table`)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from evade.formats.ubx.decode import UbxResult
from evade.schema import TABLES
from evade.timesync import utc_to_gps_seconds

_WEEK_S = 604800
# Leap seconds GPS - UTC assumed only to find the GPS week from a NAV-PVT UTC date when no
# NAV-SOL/NAV-TIMEGPS week is present; an error of a few seconds does not change the week
# because the week is rounded against iTOW.
_LEAP_FOR_WEEK_S = 18


def _itow_key(itow_s: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(itow_s, np.float64) * 1000.0).astype(np.int64)


def _lookup(keys: np.ndarray, src_keys: np.ndarray, src_vals: np.ndarray, fill) -> np.ndarray:
    """src_vals at the row of src_keys equal to each key (last occurrence), else fill."""
    out = np.full(keys.shape, fill, dtype=np.result_type(src_vals.dtype, np.asarray(fill).dtype))
    if src_keys.size == 0 or keys.size == 0:
        return out
    s = pd.Series(np.asarray(src_vals), index=src_keys)
    s = s[~s.index.duplicated(keep="last")]
    found = s.reindex(keys)
    m = found.notna().to_numpy()
    out[m] = found.to_numpy()[m]
    return out


def _week_from_utc(pvt: pd.DataFrame) -> np.ndarray:
    """GPS week of NAV-PVT rows from their UTC date and iTOW (-1 without a valid date/time)."""
    week = np.full(len(pvt), -1, np.int64)
    ok = (pvt["validDate"] & pvt["validTime"]).to_numpy()
    if not ok.any():
        return week
    p = pvt[ok]
    since = utc_to_gps_seconds(p["year"], p["month"], p["day"], p["hour"], p["min"], p["sec"],
                               p["nano"]) + _LEAP_FOR_WEEK_S
    w = np.rint((since - p["iTOW"].to_numpy()) / _WEEK_S)
    good = np.isfinite(w) & (w >= 0)
    week[np.flatnonzero(ok)[good]] = w[good].astype(np.int64)
    return week


def _week_for(itow: np.ndarray, res: UbxResult) -> np.ndarray:
    """GPS week of epochs at iTOW from NAV-SOL (wknSet) or NAV-TIMEGPS (weekValid); -1 if none."""
    keys = _itow_key(itow)
    week = np.full(keys.shape, -1, np.int64)
    for name, flag in (("NAV-TIMEGPS", "weekValid"), ("NAV-SOL", "wknSet")):
        src = res.messages.get(name)
        if src is None or src.empty:
            continue
        src = src[src[flag]]
        w = _lookup(keys, _itow_key(src["iTOW"]), src["week"].to_numpy(np.int64), -1)
        week = np.where(week < 0, w, week)
    return week


def gnss_table(res: UbxResult) -> pd.DataFrame:
    """The canonical ``gnss`` table (schema.TABLES["gnss"]) with t_valid NaN (set by timesync).

    From NAV-PVT when the receiver sent it; otherwise NAV-POSLLH + NAV-VELNED matched on iTOW
    (epochs present in both; POSLLH alone with NaN velocity when the receiver sent no VELNED),
    with fix type, satellites and gnssFixOK from NAV-SOL (or NAV-STATUS) at the same iTOW
    (fix_type/num_sv -1 and valid False where neither is present). ``week`` comes from NAV-SOL /
    NAV-TIMEGPS at the same iTOW, else from the NAV-PVT UTC date, else -1.
    """
    cols = list(TABLES["gnss"])
    pvt = res.messages.get("NAV-PVT")
    if pvt is not None and not pvt.empty:
        itow = pvt["iTOW"].to_numpy()
        week = _week_for(itow, res)
        week = np.where(week < 0, _week_from_utc(pvt), week)
        out = pd.DataFrame({
            "t_valid": np.full(len(pvt), np.nan), "t_avail": pvt["t_avail"].to_numpy(),
            "itow": itow, "week": week,
            "lat": pvt["lat"].to_numpy(), "lon": pvt["lon"].to_numpy(),
            "height": pvt["height"].to_numpy(),
            "vel_n": pvt["velN"].to_numpy(), "vel_e": pvt["velE"].to_numpy(),
            "vel_d": pvt["velD"].to_numpy(), "course": pvt["headMot"].to_numpy(),
            "h_acc": pvt["hAcc"].to_numpy(), "v_acc": pvt["vAcc"].to_numpy(),
            "s_acc": pvt["sAcc"].to_numpy(), "course_acc": pvt["headAcc"].to_numpy(),
            "fix_type": pvt["fixType"].to_numpy(np.int64), "num_sv": pvt["numSV"].to_numpy(np.int64),
            "valid": pvt["gnssFixOK"].to_numpy(bool),
        })
        return out[cols].reset_index(drop=True)

    pos = res.messages.get("NAV-POSLLH")
    if pos is None or pos.empty:
        return pd.DataFrame({c: pd.Series(dtype=_GNSS_DTYPES[c]) for c in cols})
    vel = res.messages.get("NAV-VELNED")
    pkey = _itow_key(pos["iTOW"])
    if vel is not None and not vel.empty:
        vkey = _itow_key(vel["iTOW"])
        keep = np.isin(pkey, vkey)
        pos, pkey = pos[keep], pkey[keep]

        def v(c):
            return _lookup(pkey, vkey, vel[c].to_numpy(np.float64), np.nan)
    else:
        def v(c):
            return np.full(len(pos), np.nan)
    fix = np.full(len(pos), -1, np.int64)
    nsv = np.full(len(pos), -1, np.int64)
    ok = np.zeros(len(pos), bool)
    for name in ("NAV-SOL", "NAV-STATUS"):
        src = res.messages.get(name)
        if src is None or src.empty:
            continue
        skey = _itow_key(src["iTOW"])
        f = _lookup(pkey, skey, src["gpsFix"].to_numpy(np.int64), -1)
        have = (fix < 0) & (f >= 0)
        fix = np.where(have, f, fix)
        ok = np.where(have, _lookup(pkey, skey, src["gpsFixOk"].to_numpy(bool), False), ok)
        if "numSV" in src:
            n = _lookup(pkey, skey, src["numSV"].to_numpy(np.int64), -1)
            nsv = np.where(nsv < 0, n, nsv)
    itow = pos["iTOW"].to_numpy()
    out = pd.DataFrame({
        "t_valid": np.full(len(pos), np.nan), "t_avail": pos["t_avail"].to_numpy(),
        "itow": itow, "week": _week_for(itow, res),
        "lat": pos["lat"].to_numpy(), "lon": pos["lon"].to_numpy(),
        "height": pos["height"].to_numpy(),
        "vel_n": v("velN"), "vel_e": v("velE"), "vel_d": v("velD"), "course": v("heading"),
        "h_acc": pos["hAcc"].to_numpy(), "v_acc": pos["vAcc"].to_numpy(),
        "s_acc": v("sAcc"), "course_acc": v("cAcc"),
        "fix_type": fix, "num_sv": nsv, "valid": ok.astype(bool),
    })
    return out[cols].reset_index(drop=True)


_GNSS_DTYPES = {c: "float64" for c in TABLES["gnss"]}
_GNSS_DTYPES.update(week="int64", fix_type="int64", num_sv="int64", valid="bool")
