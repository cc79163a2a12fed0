"""GPS time as the u-blox receiver reports it: weeks, leap seconds and NAV-PVT's UTC fields."""

from __future__ import annotations

import numpy as np

GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ns")
# GPS - UTC leap seconds [s] from the GPS time [s since the GPS epoch] they took effect (IERS)
GPS_UTC_LEAPS = ((0.0, 0), (46828800.0, 1), (78364801.0, 2), (109900802.0, 3), (173059203.0, 4),
                 (252028804.0, 5), (315187205.0, 6), (346723206.0, 7), (393984007.0, 8),
                 (425520008.0, 9), (457056009.0, 10), (504489610.0, 11), (551750411.0, 12),
                 (599184012.0, 13), (820108813.0, 14), (914803214.0, 15), (1025136015.0, 16),
                 (1119744016.0, 17), (1167264017.0, 18))
WEEK_S = 604800.0


def gps_utc_leap_s(gps_s: np.ndarray) -> np.ndarray:
    """GPS - UTC [s] at GPS time ``gps_s`` (s since the GPS epoch)."""
    starts = np.array([s for s, _ in GPS_UTC_LEAPS])
    leaps = np.array([n for _, n in GPS_UTC_LEAPS])
    return leaps[np.searchsorted(starts, np.asarray(gps_s, dtype=np.float64), side="right") - 1]


def gps_to_utc_fields(week: np.ndarray, tow: np.ndarray) -> dict[str, np.ndarray]:
    """NAV-PVT's UTC date and time fields for GPS week/time of week (with the leap seconds then)."""
    gps_s = week.astype(np.float64) * WEEK_S + tow
    ns = np.round((gps_s - gps_utc_leap_s(gps_s)) * 1e9).astype(np.int64)
    # u-blox rounds the UTC time to the nearest second and gives the rest in 'nano' (may be < 0)
    whole_ns = np.floor_divide(ns + 500_000_000, 1_000_000_000) * 1_000_000_000
    nano = (ns - whole_ns) * 1e-9
    t = GPS_EPOCH + whole_ns.astype("timedelta64[ns]")
    day = t.astype("datetime64[D]")
    month = t.astype("datetime64[M]")
    year = t.astype("datetime64[Y]")
    sod = ((t - day) // np.timedelta64(1, "s")).astype(np.int64)
    return {"year": year.astype(np.int64) + 1970, "month": (month - year).astype(np.int64) + 1,
            "day": (day - month.astype("datetime64[D]")).astype(np.int64) + 1,
            "hour": sod // 3600, "min": (sod // 60) % 60, "sec": sod % 60, "nano": nano}

