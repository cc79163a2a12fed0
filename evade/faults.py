"""Fault events: every fault a replay meets, with its time span, in one small record.

A stage that meets a fault (a GNSS outage, a rejected run of GNSS epochs, an IMU gap, NaN or
out-of-range CAN values, a frozen signal, the logger clock jumping back, a diverged estimator, an
MPC fallback, an m-frame taken from an unconverged heading) appends a :class:`FaultEvent` to the run log (:meth:`evade.runlog.RunLog.fault`).
The run log writes them to ``run.log`` (``[fault]`` lines), to ``metrics.json``
(``run_log.faults``, ``run_log.fault_totals``) and the report lists them and shades their spans
on the time plots. The scans below find the faults that are visible in the tables themselves
(the canonical input tables before the stages, the result tables after them); the filters
append the faults only they see (an outage, an IMU gap that re-initialises, a forced
re-admission, a paused estimator) where they see them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

if TYPE_CHECKING:      # the tables' type only: every command's set-up imports this module (through
    import pandas as pd   # evade.runlog), and `evade --help` need not wait 0.25 s for pandas

# kinds (the machine keys of docs/metrics.md "Fault events")
GNSS_OUTAGE = "gnss_outage"
GNSS_REJECTED = "gnss_rejected"
GNSS_FORCED = "gnss_forced"
IMU_GAP = "imu_gap"
CAN_NAN = "can_nan"
CAN_OUT_OF_RANGE = "can_out_of_range"
FROZEN_SIGNAL = "frozen_signal"
TIME_PULSE_LOST = "time_pulse_lost"
LOG_TIME_BACK = "log_time_back"
VSE_DIVERGED = "vse_diverged"
VSE_PAUSED = "vse_paused"
MPC_FALLBACK = "mpc_fallback"
M_FRAME_UNCONVERGED = "m_frame_unconverged"

# physical bounds of the vehicle signals (beyond them a value is a decoding or sensor fault)
WHEEL_SPEED_MAX_MPS = 150.0
STEER_MAX_RAD = 1.5
VEHICLE_SIGNALS = ("steer_angle", "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")
PPS_GAP_S = 1.5          # a time pulse is expected every second


@dataclass(frozen=True)
class FaultEvent:
    """One fault: its kind, the channel or signal, the span on the drive's clock [s], how many
    samples, epochs or steps it concerns, and a one-line message."""

    kind: str
    channel: str
    t_start_s: float
    t_end_s: float
    count: int
    message: str
    stage: str = ""

    @property
    def seconds(self) -> float:
        return max(self.t_end_s - self.t_start_s, 0.0)

    def format(self) -> str:
        return (f"[fault] {self.kind} {self.channel} t={self.t_start_s:.3f}..{self.t_end_s:.3f}s "
                f"(n={self.count}): {self.message}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Run:
    """A run of consecutive flagged samples: first and last index."""

    first: int
    last: int


def runs(flag: np.ndarray) -> list[Run]:
    """The runs of True in ``flag`` (first, last index of each)."""
    f = np.asarray(flag, bool).astype(np.int8)
    if not f.size:
        return []
    edges = np.diff(np.concatenate([[0], f, [0]]))
    return [Run(int(a), int(b) - 1) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))]


def totals(faults: list[FaultEvent]) -> dict[str, dict[str, float]]:
    """Per kind: events, count (samples/epochs/steps) and seconds (the sum of the spans)."""
    out: dict[str, dict[str, float]] = {}
    for f in faults:
        s = out.setdefault(f.kind, {"events": 0, "count": 0, "seconds": 0.0})
        s["events"] += 1
        s["count"] += f.count
        s["seconds"] += f.seconds
    return dict(sorted(out.items()))


# ------------------------------------------------------------------------ scans of the input tables
def time_going_back(table: pd.DataFrame, name: str, tcol: str = "t") -> list[FaultEvent]:
    """One event per step back of the logger clock in ``table`` (``t`` decreasing between rows)."""
    if tcol not in table or len(table) < 2:
        return []
    t = table[tcol].to_numpy(float)
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0.0)
    if not back.size:
        return []
    step = float(np.median(dt[dt > 0.0])) if (dt > 0.0).any() else 0.0   # the clock's own step
    return [FaultEvent(LOG_TIME_BACK, name, float(t[i + 1]), float(t[i]), 1,
                       f"{name}: the logger clock jumps back {t[i] - t[i + 1] + step:.3f} s", "faults")
            for i in back[:50]]


def vehicle_value_faults(vehicle: pd.DataFrame) -> list[FaultEvent]:
    """NaN and out-of-range runs of the vehicle CAN signals (wheel speeds, steering angle)."""
    out = []
    t = vehicle["t"].to_numpy(float)
    for col in VEHICLE_SIGNALS:
        if col not in vehicle:
            continue
        x = vehicle[col].to_numpy(float)
        bound = STEER_MAX_RAD if col == "steer_angle" else WHEEL_SPEED_MAX_MPS
        for kind, flag, what in ((CAN_NAN, ~np.isfinite(x), "NaN (invalid or missing)"),
                                 (CAN_OUT_OF_RANGE, np.isfinite(x) & (np.abs(x) > bound),
                                  f"out of range (|x| > {bound:g})")):
            for r in runs(flag)[:50]:
                out.append(FaultEvent(kind, f"vehicle.{col}", float(t[r.first]), float(t[r.last]),
                                      r.last - r.first + 1, f"{col} {what}", "faults"))
    return out


def pulse_gaps(pps: pd.DataFrame) -> list[FaultEvent]:
    """Spans of more than PPS_GAP_S without a time-pulse edge."""
    tcol = "t_log" if "t_log" in pps else "t"
    if tcol not in pps or len(pps) < 2:
        return []
    t = np.sort(pps[tcol].to_numpy(float))
    gaps = np.flatnonzero(np.diff(t) > PPS_GAP_S)
    return [FaultEvent(TIME_PULSE_LOST, "pps", float(t[i]), float(t[i + 1]), int(round(t[i + 1] - t[i])) - 1,
                       f"no time pulse for {t[i + 1] - t[i]:.1f} s", "faults") for i in gaps]


def scan_inputs(tables: Mapping[str, pd.DataFrame]) -> list[FaultEvent]:
    """The faults visible in the canonical input tables themselves."""
    out: list[FaultEvent] = []
    for name, tcol in (("imu", "t"), ("vehicle", "t"), ("gnss", "t_avail")):
        df = tables.get(name)
        if df is not None:
            out += time_going_back(df, name, tcol)
    veh = tables.get("vehicle")
    if veh is not None and "t" in veh:
        out += vehicle_value_faults(veh)
    pps = tables.get("pps")
    if pps is not None:
        out += pulse_gaps(pps)
    return out


# ----------------------------------------------------------------------- scans of the result tables
def gnss_rejections(nav: pd.DataFrame) -> list[FaultEvent]:
    """Runs of consecutive GNSS epochs of which the innovation gate rejected a part (nav.parquet
    ``gated``; an epoch between them that passes the gate ends the run)."""
    if not {"t", "gated", "gnss_update"}.issubset(nav.columns) or not len(nav):
        return []
    gated = nav["gated"].to_numpy(bool)
    epoch = np.flatnonzero(gated | nav["gnss_update"].to_numpy(bool))
    if not epoch.size:
        return []
    t = nav["t"].to_numpy(float)
    out = []
    for r in runs(gated[epoch]):
        i0, i1 = epoch[r.first], epoch[r.last]
        n = r.last - r.first + 1
        out.append(FaultEvent(GNSS_REJECTED, "gnss", float(t[i0]), float(t[i1]), n,
                              f"{n} consecutive GNSS epochs (partly) rejected by the innovation gate", "nav"))
    return out


def mpc_fallbacks(control: pd.DataFrame) -> list[FaultEvent]:
    """Runs of controller steps that failed and applied a fallback (control ``status`` failed:*)."""
    if not {"t", "status"}.issubset(control.columns) or not len(control):
        return []
    status = control["status"].astype(str).to_numpy()
    failed = np.char.startswith(status.astype(str), "failed")
    t = control["t"].to_numpy(float)
    out = []
    for r in runs(failed):
        reasons = sorted(set(status[r.first:r.last + 1]))
        n = r.last - r.first + 1
        out.append(FaultEvent(MPC_FALLBACK, "control", float(t[r.first]), float(t[r.last]), n,
                              f"{n} MPC steps without a solution ({', '.join(reasons)[:80]}): fallback applied",
                              "control"))
    return out


def scan_results(results: Mapping[str, pd.DataFrame]) -> list[FaultEvent]:
    """The faults visible in the result tables (nav: gated epochs; control: fallbacks)."""
    out: list[FaultEvent] = []
    nav = results.get("nav_causal", results.get("nav"))
    if nav is not None:
        out += gnss_rejections(nav)
    control = results.get("control")
    if control is not None:
        out += mpc_fallbacks(control)
    return out
