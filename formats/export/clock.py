"""The wall clock an exported logger stamps with: the drive's logger time -> GPS time (the time
pulse fit of the drive, ch. 3.5.2) -> UTC (GPS - leap seconds) -> plus a clock offset.

A real test vehicle's CAN logger PC and a ROS 2 computer stamp their records with their own system
clock, which is UTC give or take what NTP left: tens of milliseconds are common. The export writes
that clock as ``t_wall = UTC(GPS time of the sample) + offset_s``, so a packer that aligns the files
again must recover ``offset_s``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from evade.errors import DataError

NS_PER_S = 1_000_000_000


@dataclasses.dataclass(frozen=True)
class WallClock:
    """Drive logger time [s] -> the exporting logger's wall clock (UTC + ``offset_s``).

    ``gps``: the drive's GPS <-> logger clock map (:class:`evade.timesync.ClockMap`)."""

    gps: Any
    offset_s: float = 0.0

    @property
    def leap_s(self) -> int:
        """GPS - UTC [s] the UTC times are computed with."""
        return int(self.gps.leap_s)

    def utc_ns(self, t_log: np.ndarray) -> np.ndarray:
        """int64 ns since the Unix epoch on the wall clock: UTC of the GPS time of ``t_log`` plus
        the offset (rounded to the ns)."""
        t = np.asarray(t_log, dtype=np.float64)
        return self.gps.utc_ns(t) + np.int64(round(self.offset_s * NS_PER_S))

    def unix_s(self, t_log: np.ndarray) -> np.ndarray:
        """The same as float seconds since the Unix epoch (what python-can's messages carry)."""
        ns = self.utc_ns(t_log)
        whole = ns // NS_PER_S
        return whole.astype(np.float64) + (ns - whole * NS_PER_S).astype(np.float64) * 1e-9

    def gps_seconds(self, t_log: np.ndarray) -> np.ndarray:
        """GPS seconds since 1980-01-06 (GPS scale, no offset) of logger times ``t_log``."""
        from evade.timesync import WEEK_S

        tow, week = self.gps.gps_from_log(np.atleast_1d(np.asarray(t_log, dtype=np.float64)))
        return np.asarray(week, np.float64) * WEEK_S + np.asarray(tow, np.float64)


def wall_clock(drive: Any, offset_s: float) -> WallClock:
    """The :class:`WallClock` of an opened drive (:func:`evade.formats.drive.open_drive`); a
    DataError when the drive has no GPS time on its logger clock (no time pulse with TIM-TP)."""
    if getattr(drive, "clock", None) is None:
        raise DataError(f"{drive.path}: no GPS time on the logger clock (the drive needs /gnss/pps edges and "
                        "UBX TIM-TP to put its records on a UTC wall clock); cannot export it")
    if not np.isfinite(offset_s):
        raise DataError(f"clock offset {offset_s!r}: expected a finite number of seconds")
    return WallClock(gps=drive.clock, offset_s=float(offset_s))
