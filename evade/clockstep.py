"""Logger-clock steps back in a drive's tables: detected per channel, repaired, counted.

A logger whose clock is stepped back (an NTP or RTC correction, a logger restart) stamps the
samples after the step earlier than those before it: in the rows of a channel, in the order they
were recorded, the time goes backwards by the step and then goes on at the channel's own rate. The
filters take their inputs as a time series; fed as they are, such rows give negative time steps
(or, sorted, two interleaved copies of the same half second and a channel shifted against the
others for the rest of the drive).

:func:`repair_clock_steps` looks at every table of a drive that has a logger-clock column ``t``
(``gnss``: ``t_avail``) in the order of its rows. A row whose stamp lies before its predecessor's
is either

* a **step** of the clock: the next row lies before the predecessor too (the channel goes on from
  the new, earlier time). With ``time.clock_step_back = "restamp"`` this row and every later one
  are shifted forward so that the step takes one sample interval of the channel (the median of its
  positive intervals): for a fixed-rate sensor the samples then lie on their true times, up to the
  sensor's jitter, and the channel agrees again with the channels whose time did not jump (GNSS
  time of validity from GPS time, see evade.timesync). With ``"drop"`` the rows up to the last
  stamp before the step are dropped (the half second the clock repeats is lost, and the later rows
  keep the stepped clock);
* an isolated **late row** (the next row is back after the predecessor): it is dropped.

Either way no row is handed on whose time goes backwards; each step is a warning in the run log
with its logger time, its size and the rows it moved or dropped (key ``clock_step_back``), and the
counters ``time.clock_steps``, ``time.rows_restamped``, ``time.rows_dropped_out_of_order``. A drive
without a backward stamp is returned as it is (the same table objects).

Not detected: a channel whose rows were already sorted by log time before they reach this module
(the formats sort a channel that the file holds out of log-time order): the step then shows as a
stretch of doubled sample density, not as a backward stamp.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pandas as pd

from evade.runlog import RunLog

STAGE = "time"
TIME_COLUMN = {"gnss": "t_avail"}       # the logger-clock column of a table, where it is not "t"
SKIP_TABLES = frozenset({"truth"})      # tables not on the logger clock
MODES = ("restamp", "drop")


@dataclass(frozen=True)
class ClockStep:
    """One backward stamp in a table: where, by how much, and what was done with the rows."""

    table: str
    row: int               # the first row whose stamp went backwards (position in the table)
    t_before_s: float      # the predecessor's stamp [s, logger clock]
    t_after_s: float       # the stamp of the backward row [s]
    kind: str              # "step" (the channel goes on from the earlier time) | "late row"
    shift_s: float         # restamp: added to this and every later row [s]; 0 otherwise
    rows_moved: int        # rows re-stamped (restamp) or dropped

    @property
    def back_s(self) -> float:
        return self.t_before_s - self.t_after_s


@dataclass(frozen=True)
class RepairedTimes:
    """A channel's stamps after the repair: the rows kept (positions) and their times."""

    keep: np.ndarray       # bool per original row
    t: np.ndarray          # the (re-stamped) times of every original row
    steps: tuple[ClockStep, ...]


def median_period_s(t: np.ndarray) -> float:
    """The channel's sample interval: the median of its positive stamp differences [s]."""
    d = np.diff(t[np.isfinite(t)])
    d = d[d > 0.0]
    return float(np.median(d)) if d.size else 0.0


def _first_back(t: np.ndarray, keep: np.ndarray, start: int) -> tuple[int, int]:
    """(previous kept row, first later kept row whose stamp lies before it), (-1, -1) if none."""
    idx = np.flatnonzero(keep[start:]) + start
    if idx.size < 2:
        return -1, -1
    tk = t[idx]
    run_max = np.maximum.accumulate(np.where(np.isfinite(tk), tk, -np.inf))
    bad = np.flatnonzero(tk[1:] < run_max[:-1])
    if not bad.size:
        return -1, -1
    j = int(bad[0]) + 1
    prev = int(idx[j - 1 - int(np.argmax(tk[:j][::-1] == run_max[j - 1]))])
    return prev, int(idx[j])


def repair_times(table: str, t: np.ndarray, mode: str) -> RepairedTimes:
    """The stamps of one channel, in recorded order, with every backward stamp repaired (module
    docstring); rows with a non-finite stamp are left to the filters' own checks."""
    t = np.asarray(t, np.float64).copy()
    keep = np.ones(t.size, bool)
    period = median_period_s(t)
    steps: list[ClockStep] = []
    start = 0
    while True:
        prev, i = _first_back(t, keep, start)
        if i < 0:
            break
        t_prev, t_i = float(t[prev]), float(t[i])
        later = np.flatnonzero(keep[i + 1:]) + i + 1
        is_step = later.size > 0 and t[later[0]] < t_prev
        if not is_step:
            keep[i] = False
            steps.append(ClockStep(table, i, t_prev, t_i, "late row", 0.0, 1))
        elif mode == "restamp":
            shift = t_prev + period - t_i
            t[i:] += shift
            steps.append(ClockStep(table, i, t_prev, t_i, "step", shift, int(t.size - i)))
        else:
            past = np.flatnonzero(t[i:] > t_prev)       # the channel is back after the step's start
            end = i + int(past[0]) if past.size else t.size
            drop = np.flatnonzero(keep[i:end]) + i
            keep[drop] = False
            steps.append(ClockStep(table, i, t_prev, t_i, "step", 0.0, int(drop.size)))
        start = prev
    return RepairedTimes(keep, t, tuple(steps))


def _log_step(step: ClockStep, mode: str, log: RunLog) -> None:
    where = (f"table {step.table}: the logger time goes back {step.back_s:.3f} s at t = {step.t_before_s:.3f} s "
             f"(row {step.row}, stamped {step.t_after_s:.3f} s)")
    if step.kind == "late row":
        log.warning(STAGE, f"{where}: an isolated late row, dropped", t=step.t_before_s, key="clock_step_back")
        log.count("time.rows_dropped_out_of_order", 1)
        return
    log.count("time.clock_steps")
    if mode == "restamp":
        log.warning(STAGE, f"{where}, then the channel goes on at its rate: a clock step; the "
                    f"{step.rows_moved} rows from it re-stamped by +{step.shift_s:.3f} s (one sample interval "
                    f"across the step; time.clock_step_back = restamp)", t=step.t_before_s, key="clock_step_back")
        log.count("time.rows_restamped", step.rows_moved)
    else:
        log.warning(STAGE, f"{where}, then the channel goes on at its rate: a clock step; the "
                    f"{step.rows_moved} rows stamped before {step.t_before_s:.3f} s dropped, the later rows keep "
                    "the stepped clock (time.clock_step_back = drop)", t=step.t_before_s, key="clock_step_back")
        log.count("time.rows_dropped_out_of_order", step.rows_moved)


def repair_clock_steps(tables: Mapping[str, pd.DataFrame], mode: str, log: RunLog) -> dict[str, pd.DataFrame]:
    """The drive's tables with every backward logger stamp repaired (module docstring); tables
    without one are the same objects."""
    if mode not in MODES:
        raise ValueError(f"time.clock_step_back = {mode!r}: expected one of {' | '.join(MODES)}")
    out = dict(tables)
    for name, df in tables.items():
        col = TIME_COLUMN.get(name, "t")
        if name in SKIP_TABLES or not isinstance(df, pd.DataFrame) or col not in df.columns or len(df) < 2:
            continue
        t = pd.to_numeric(df[col], errors="coerce").to_numpy(np.float64)
        with np.errstate(invalid="ignore"):
            if not (np.diff(t) < 0).any():
                continue
        rep = repair_times(name, t, mode)
        for step in rep.steps:
            _log_step(step, mode, log)
        fixed = df.copy()
        fixed[col] = rep.t
        out[name] = fixed[rep.keep].reset_index(drop=True)
    return out
