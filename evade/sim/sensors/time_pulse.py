"""The receiver's time pulse (ch. 3.5.2): the 1 Hz edges the logger time-stamps (``pps``) and the
TIM-TP messages announcing the GPS time of the next edge (``tim_tp``)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.sim.sensors.gps_time import WEEK_S

TIM_TP_FRAME_BYTES = 24      # 6 + 16 + 2


def tim_tp_columns(tow: np.ndarray, week: np.ndarray, t_avail_pvt: np.ndarray, cfg: Mapping[str, Any],
                   rng_qerr: np.random.Generator) -> dict[str, np.ndarray] | None:
    """TIM-TP raw columns for the NAV-PVT epochs (``tow``, ``week``, arrival ``t_avail_pvt``) of
    the full seconds: each follows its NAV-PVT on the serial line and announces the next pulse.
    None when no epoch falls on a full second."""
    whole = np.abs(tow - np.round(tow)) < 1e-6
    if not whole.any():
        return None
    nxt = np.round(tow[whole]) + 1.0
    wk = week[whole].copy()
    wrap = nxt >= WEEK_S
    nxt[wrap] -= WEEK_S
    wk[wrap] += 1
    m = int(whole.sum())
    qerr = rng_qerr.normal(0.0, cfg["pps_qerr_s"], m)
    return {
        "towMS": nxt, "towSubMS": np.zeros(m), "qErr": qerr, "week": wk,
        "flags": np.full(m, 0x02, dtype=np.int64),   # timeBase 0 = GNSS, utc = 1 (UTC known)
        "refInfo": np.zeros(m, dtype=np.int64),     # timeRefGnss 0 = GPS
        "t_avail": t_avail_pvt[whole] + TIM_TP_FRAME_BYTES * 10.0 / cfg["baud"],
    }


def pps_rows(a: dict[str, np.ndarray], gs: np.ndarray, week0: int, cfg: Mapping[str, Any],
             rng: np.random.Generator) -> pd.DataFrame:
    """The time-pulse edges at the full GPS seconds ``gs`` (continuous GPS axis from ``week0``) as
    the logger stamps them: ``t_log`` with jitter, ``tow_pulse``, ``week``."""
    n = len(gs)
    t_log = np.interp(gs, a["gps"], a["t_log"]) + rng.normal(0.0, 1.0, n) * cfg["pps_jitter_s"]
    week = week0 + np.floor(gs / WEEK_S + 1e-12).astype(np.int64)
    tow = np.round(gs - (week - week0) * WEEK_S)
    return pd.DataFrame({"t_log": t_log, "tow_pulse": tow, "week": week})
