"""Frozen vehicle signals: a wheel speed or steering angle that stops changing while the car moves.

A CAN signal whose sender has hung keeps its last value: the decoded table shows it bit-identical
(or within ``faults.frozen_tolerance``) for longer than ``faults.frozen_min_s`` while the IMU
says the value cannot be right. That is decided per signal:

- a wheel speed is frozen when it holds a value of at least ``faults.frozen_moving_mps`` (a
  turning wheel's speed signal jitters by its quantisation), or when the IMU says the car turned
  (the yaw rate's range over the span, smoothed over FILTER_S, above
  ``faults.frozen_yaw_rate_change_rad_s``); a wheel speed frozen at zero while the car drives
  straight at a constant speed is not told from a car at rest (the IMU's specific force does not
  tell them apart without the navigation solution);
- a steering angle is frozen when the IMU says the car's yaw rate changed over the span (the
  same smoothed range): a held steering wheel on a straight or in a steady curve is not a fault.

The signal is then treated as missing from the first row the evidence contradicts
(:func:`first_contradicted_row`) to the span's end: those values are set to NaN in the vehicle
table the stages read, so the navigation filter's wheel aid and the state estimator skip them (as
they skip a CAN dropout), and one ``frozen_signal`` fault with the span is logged (evade.faults).
Where the freeze began inside a held span nothing in the data says, so the rows that agree with
the evidence are kept:

- a steering angle, up to the moment the IMU yaw rate starts to move: the first time its
  trailing FILTER_S average leaves a band of a quarter of ``faults.frozen_yaw_rate_change_rad_s``
  around its value at the span's start, less FILTER_S and the car's yaw response YAW_RESPONSE_S.
  A kept row's steering angle is then off by at most what turns the yaw rate by that quarter
  (at 17 m/s and a 2.7-m wheelbase about 0.1 deg of road-wheel angle); before, a straight's
  quantised zero held for a while before the freeze was thrown away with it;
- a wheel speed, for as many rows as the signal repeats a value by itself elsewhere in the drive
  while moving (:func:`natural_repeat_rows`, the 99th percentile of its run lengths): a turning
  wheel's quantised speed may repeat for a sample or two, and the freeze is not told from that.

A value held beyond the physical range (evade.faults' WHEEL_SPEED_MAX_MPS, STEER_MAX_RAD) is a
``can_out_of_range`` fault instead, not a frozen one. ``faults.frozen_min_s = 0`` switches the
detection off.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pandas as pd

from evade.faults import FROZEN_SIGNAL, STEER_MAX_RAD, WHEEL_SPEED_MAX_MPS, FaultEvent
from evade.runlog import RunLog

WHEEL_SIGNALS = ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")
STEER_SIGNAL = "steer_angle"
FILTER_S = 0.5          # moving average of the IMU yaw rate before its range is taken [s]
YAW_RESPONSE_S = 0.3    # delay of a passenger car's yaw rate behind its steering (rise time, ~0.1-0.3 s) [s]
ONSET_BAND = 0.25       # the yaw rate has started to move: its average left this share of the threshold
NATURAL_QUANTILE = 99.0  # percentile of a signal's own run lengths that counts as its natural repeat


@dataclass(frozen=True)
class FrozenConfig:
    """The [faults] keys of the detection."""

    min_s: float
    tolerance: float
    moving_mps: float
    yaw_rate_change_rad_s: float

    @classmethod
    def from_profile(cls, profile) -> "FrozenConfig":
        f = profile["faults"]
        return cls(float(f["frozen_min_s"]), float(f["frozen_tolerance"]), float(f["frozen_moving_mps"]),
                   float(f["frozen_yaw_rate_change_rad_s"]))


@dataclass(frozen=True)
class Held:
    """A span over which a signal held its value: first and last row of the vehicle table."""

    first: int
    last: int


def held_spans(t: np.ndarray, x: np.ndarray, tolerance: float, min_s: float) -> list[Held]:
    """Spans of at least ``min_s`` over which the finite values of ``x`` stay within ``tolerance``
    of each other (max - min <= tolerance; 0: bit-identical)."""
    out: list[Held] = []
    n = x.size
    if n < 2:
        return out
    if tolerance <= 0.0:
        same = (x[1:] == x[:-1]) & np.isfinite(x[1:])
        edges = np.diff(np.concatenate([[0], same.astype(np.int8), [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            if t[b] - t[a] >= min_s:        # rows a .. b hold the value of row a
                out.append(Held(int(a), int(b)))
        return out
    start = 0
    lo = hi = x[0]
    for k in range(1, n + 1):
        v = x[k] if k < n else np.nan
        if k < n and np.isfinite(v) and max(hi, v) - min(lo, v) <= tolerance:
            lo, hi = min(lo, v), max(hi, v)
            continue
        if k - 1 > start and t[k - 1] - t[start] >= min_s and np.isfinite(x[start]):
            out.append(Held(start, k - 1))
        start = k
        lo = hi = v
    return out


@dataclass(frozen=True)
class ImuMotion:
    """What the IMU says over a span: the range of the smoothed yaw rate."""

    yaw_rate_range_rad_s: float


def smoothed_yaw_rate(imu: pd.DataFrame, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The IMU yaw rate over [t0, t1] as a FILTER_S moving average: (times, average, window
    length k), average[i] covering times[i] .. times[i + k - 1]; None with fewer than two samples."""
    t = imu["t"].to_numpy(float)
    inside = (t >= t0) & (t <= t1)
    if inside.sum() < 2:
        return None
    ti = t[inside]
    wz = imu["w_z"].to_numpy(float)[inside]
    dt = float(np.median(np.diff(ti)))
    k = max(1, min(int(round(FILTER_S / max(dt, 1e-6))), wz.size))
    return ti, np.convolve(wz, np.ones(k) / k, mode="valid"), k


def imu_motion(imu: pd.DataFrame, t0: float, t1: float) -> ImuMotion:
    sm = smoothed_yaw_rate(imu, t0, t1)
    if sm is None:
        return ImuMotion(0.0)
    return ImuMotion(float(np.nanmax(sm[1]) - np.nanmin(sm[1])))


def steer_contradiction_onset_s(imu: pd.DataFrame, t0: float, t1: float, cfg: FrozenConfig) -> float:
    """The time from which the IMU contradicts a steering angle held since t0 (see the module
    docstring): the first time the trailing FILTER_S average of the yaw rate leaves a band of
    ONSET_BAND x faults.frozen_yaw_rate_change_rad_s around its first value, less FILTER_S and
    YAW_RESPONSE_S; t0 where the IMU cannot tell."""
    sm = smoothed_yaw_rate(imu, t0, t1)
    if sm is None:
        return t0
    ti, avg, k = sm
    moved = np.flatnonzero(np.abs(avg - avg[0]) > ONSET_BAND * cfg.yaw_rate_change_rad_s)
    if not moved.size:
        return t0
    return max(t0, float(ti[moved[0] + k - 1]) - FILTER_S - YAW_RESPONSE_S)


def natural_repeat_rows(x: np.ndarray, spans: list[Held], moving_mps: float, tolerance: float) -> int:
    """How many rows a wheel speed repeats a value by itself while moving: the NATURAL_QUANTILE
    percentile of the lengths of its runs of equal values (within ``tolerance``) at or above
    ``moving_mps``, outside its held spans; 1 where it has none."""
    keep = np.isfinite(x) & (np.abs(x) >= moving_mps)
    for h in spans:
        keep[h.first:h.last + 1] = False
    idx = np.flatnonzero(keep)
    if idx.size < 2:
        return 1
    v = x[idx]
    new_run = np.r_[True, (np.diff(idx) != 1) | (np.abs(np.diff(v)) > tolerance)]
    starts = np.flatnonzero(new_run)
    lengths = np.diff(np.r_[starts, v.size])
    return max(1, int(np.percentile(lengths, NATURAL_QUANTILE)))


def first_contradicted_row(col: str, h: Held, t: np.ndarray, imu: pd.DataFrame | None, cfg: FrozenConfig,
                           natural_rows: int) -> int:
    """The first row of held span ``h`` of ``col`` that is treated as missing (module docstring):
    the rows before it agree with the evidence. At least the span's second row, so the last good
    value is kept, and at most its last row."""
    if col == STEER_SIGNAL and imu is not None and len(imu):
        onset = steer_contradiction_onset_s(imu, float(t[h.first]), float(t[h.last]), cfg)
        k = h.first + int(np.searchsorted(t[h.first:h.last + 1], onset, side="left"))
    else:
        k = h.first + natural_rows
    return int(min(max(k, h.first + 1), h.last))


def _implausible(col: str, value: float, motion: ImuMotion, cfg: FrozenConfig) -> str:
    """Why a held value cannot be right ("" when it may be)."""
    turned = motion.yaw_rate_range_rad_s > cfg.yaw_rate_change_rad_s
    if col == STEER_SIGNAL:
        return f"while the yaw rate changed by {motion.yaw_rate_range_rad_s:.3f} rad/s" if turned else ""
    if abs(value) >= cfg.moving_mps:
        return f"at {value:.2f} m/s"
    if turned:
        return f"while the yaw rate changed by {motion.yaw_rate_range_rad_s:.3f} rad/s"
    return ""


def frozen_faults(vehicle: pd.DataFrame, imu: pd.DataFrame | None,
                  cfg: FrozenConfig) -> list[tuple[str, Held, int, FaultEvent]]:
    """Every frozen span of the wheel speeds and the steering angle: (column, span, first row
    treated as missing, fault)."""
    out = []
    t = vehicle["t"].to_numpy(float)
    for col in (STEER_SIGNAL,) + WHEEL_SIGNALS:
        if col not in vehicle:
            continue
        x = vehicle[col].to_numpy(float)
        spans = held_spans(t, x, cfg.tolerance, cfg.min_s)
        natural = (natural_repeat_rows(x, spans, cfg.moving_mps, cfg.tolerance)
                   if spans and col != STEER_SIGNAL else 1)
        for h in spans:
            motion = imu_motion(imu, t[h.first], t[h.last]) if imu is not None and len(imu) else ImuMotion(0.0)
            if abs(x[h.first]) > (STEER_MAX_RAD if col == STEER_SIGNAL else WHEEL_SPEED_MAX_MPS):
                continue        # beyond the physical range: a can_out_of_range fault (evade.faults)
            why = _implausible(col, float(x[h.first]), motion, cfg)
            if not why:
                continue
            k = first_contradicted_row(col, h, t, imu, cfg, natural)
            msg = (f"{col} frozen at {x[h.first]:.4g} for {t[h.last] - t[h.first]:.2f} s {why}: "
                   f"treated as missing from t={t[k]:.3f} s")
            out.append((col, h, k, FaultEvent(FROZEN_SIGNAL, f"vehicle.{col}", float(t[h.first]), float(t[h.last]),
                                           h.last - h.first + 1, msg, "faults")))
    return out


def mask_frozen(tables: Mapping[str, pd.DataFrame], profile, log: RunLog) -> Mapping[str, pd.DataFrame]:
    """``tables`` with the frozen spans of the vehicle signals set to NaN (from each span's first
    contradicted row on), each span logged as a fault (a warning line and the fault record)."""
    cfg = FrozenConfig.from_profile(profile)
    vehicle = tables.get("vehicle")
    if cfg.min_s <= 0.0 or vehicle is None or "t" not in vehicle or len(vehicle) < 2:
        return tables
    found = frozen_faults(vehicle, tables.get("imu"), cfg)
    if not found:
        return tables
    vehicle = vehicle.copy()
    for col, h, k, fault in found:
        vehicle.iloc[k:h.last + 1, vehicle.columns.get_loc(col)] = np.nan
        log.fault(fault, level="warning")
    out = dict(tables)
    out["vehicle"] = vehicle
    return out
