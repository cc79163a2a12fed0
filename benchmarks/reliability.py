"""Sensor faults in a replay: the table of docs/reliability.md.

A drive is simulated (evade.sim, the manual double lane change scenario stretched to --duration
seconds of driving), decoded as `evade replay` decodes it, and each fault below is written into
its canonical tables (or, for the time pulse, into the drive's messages); then the navigation
filter and the vehicle state estimator are replayed on the damaged tables and compared with the
simulator's truth. Per fault and seed: did the replay raise (a crash), do the estimators emit NaN
or a non-positive / non-finite 1-sigma (covariance diagonal) where the undamaged replay does not
(data lost beyond the damaged span), the worst horizontal position and v_y error the fault adds
after its end (over the undamaged replay's error at the same time), and how long after the end of
the fault the added position error takes to fall below RECOVERED_M (0.5 m) for good (the
recovery time).

    python benchmarks/reliability.py                      # 1 seed, 90 s drive (about 15 min on 2 busy cores)
    python benchmarks/reliability.py --seeds 3 --duration 120 --markdown
    python benchmarks/reliability.py --seeds 5 --set vse.adaptive=false   # a profile key changed
    python benchmarks/reliability.py --seeds 5 --control --check-covariance   # + the MPC, the P check

With --control the open-loop MPC (the control stage) is replayed as well, and the table gains the
worst lateral-deviation error over the manoeuvre: |dy - dy_true| (the MPC's lateral deviation from
the path, from the damaged estimates, against the simulator's true CG pose relative to the same
path, in that replay's own m-frame: its origin at the replay's navigation's first row with
m-frame coordinates), beyond the undamaged replay's at the same time. With --check-covariance every replay runs
with debug.check_covariance = true (evade.covcheck): a covariance that is not finite, symmetric
and positive definite after any filter step is a crash. The last column lists the fault events
(evade.faults kinds, with their number) the damaged replay's run log has beyond the undamaged one's.

Faults (times relative to the start of the drive; the manoeuvre of the scenario starts at about
13 s and is stretched with --duration):
gnss outage 5 / 15 / 60 s; position jumps of 5 / 20 / 100 m for 2 s; a receiver reporting 1 cm
accuracy while 3 m off for 10 s; IMU dropouts of 50 ms and 2 s; frozen wheel speeds and frozen
steering for 10 s; NaN and out-of-range CAN values (wheel speeds, steering) for 5 s; the time pulse
lost for 30 s; the logger clock jumping back 0.5 s in the IMU and vehicle tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
EARTH_R_M = 6_378_137.0
RECOVERED_M = 0.5     # recovered: the position error within this of the undamaged replay's, for good


@dataclass(frozen=True)
class Fault:
    """One fault: its name, the span it damages [s after the start], and how it edits the tables."""

    name: str
    start_s: float
    length_s: float
    apply: Callable[[dict[str, pd.DataFrame], float, float], None]
    raw: bool = False      # applied to the drive's messages instead (the time pulse)


def _span(df: pd.DataFrame, col: str, t0: float, t1: float) -> np.ndarray:
    t = df[col].to_numpy(float)
    return (t >= t0) & (t < t1)


def gnss_outage(tables, t0, t1):
    g = tables["gnss"]
    tables["gnss"] = g[~_span(g, "t_avail", t0, t1)].reset_index(drop=True)


def position_jump(metres: float, reported_acc_m: float | None = None):
    def apply(tables, t0, t1):
        g = tables["gnss"].copy()
        m = _span(g, "t_avail", t0, t1)
        g.loc[m, "lat"] += metres / EARTH_R_M            # north
        if reported_acc_m is not None:
            g.loc[m, "h_acc"] = reported_acc_m
            g.loc[m, "v_acc"] = reported_acc_m
        tables["gnss"] = g
    return apply


def imu_dropout(tables, t0, t1):
    imu = tables["imu"]
    tables["imu"] = imu[~_span(imu, "t", t0, t1)].reset_index(drop=True)


def frozen(columns: tuple[str, ...]):
    def apply(tables, t0, t1):
        v = tables["vehicle"].copy()
        m = _span(v, "t", t0, t1)
        if m.any():
            first = int(np.flatnonzero(m)[0])
            for c in columns:
                v.loc[m, c] = v[c].iloc[max(first - 1, 0)]
        tables["vehicle"] = v
    return apply


WHEELS = ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")


def bad_can_values(tables, t0, t1):
    v = tables["vehicle"].copy()
    m = np.flatnonzero(_span(v, "t", t0, t1))
    half = len(m) // 2
    for c in WHEELS + ("steer_angle",):
        v.loc[m[:half], c] = np.nan                     # NaN (a signal's "invalid" code decoded as NaN)
        v.loc[m[half:], c] = 1e4 if c != "steer_angle" else 50.0   # out of range: 10 km/s, 50 rad
    tables["vehicle"] = v


def clock_jump_back(tables, t0, t1):
    for name in ("imu", "vehicle"):
        df = tables[name].copy()
        m = df["t"].to_numpy(float) >= t0
        df.loc[m, "t"] -= 0.5
        tables[name] = df


def no_pulse(_tables, _t0, _t1):   # raw: the /gnss/pps messages of the span are left out
    pass


def faults(duration_s: float) -> list[Fault]:
    mid = 0.3 * duration_s                  # a straight stretch before the manoeuvre window
    return [
        Fault("none (the undamaged replay)", mid, 0.0, lambda tables, t0, t1: None),
        Fault("GNSS outage 5 s", mid, 5.0, gnss_outage),
        Fault("GNSS outage 15 s", mid, 15.0, gnss_outage),
        Fault("GNSS outage 60 s", 10.0, min(60.0, duration_s - 20.0), gnss_outage),
        Fault("GNSS jump 5 m", mid, 2.0, position_jump(5.0)),
        Fault("GNSS jump 20 m", mid, 2.0, position_jump(20.0)),
        Fault("GNSS jump 100 m", mid, 2.0, position_jump(100.0)),
        Fault("GNSS 3 m off, reports 1 cm", mid, 10.0, position_jump(3.0, 0.01)),
        Fault("IMU dropout 50 ms", mid, 0.05, imu_dropout),
        Fault("IMU dropout 2 s", mid, 2.0, imu_dropout),
        Fault("wheel speeds frozen", mid, 10.0, frozen(WHEELS)),
        Fault("steering frozen", mid, 10.0, frozen(("steer_angle",))),
        Fault("CAN NaN / out of range", mid, 5.0, bad_can_values),
        Fault("time pulse lost 30 s", 10.0, min(30.0, duration_s - 20.0), no_pulse, raw=True),
        Fault("log_time jumps back 0.5 s", mid, 0.0, clock_jump_back),
    ]


# ------------------------------------------------------------------------------------- drives
def simulate(duration_s: float, seed: int, directory: Path) -> Path:
    from evade import sim
    from evade.formats.simdrive import write_drive

    src = ROOT / "sample_logs" / "scenarios" / "dlc_manual_1g.toml"
    scen = sim.load_scenario(src.read_text(encoding="utf-8"), source=str(src),
                             overrides={"sim.duration_s": duration_s})
    out = sim.simulate(scen, seed=seed)
    return write_drive(out, scen, directory / f"drive_{seed}.mcap")


def without_pulses(path: Path, t0_s: float, t1_s: float, out: Path) -> Path:
    """The drive with its /gnss/pps messages between t0 and t1 (logger clock) left out."""
    from evade.formats import mcap as fm

    r = fm.DriveReader(path)
    with fm.DriveWriter(out) as w:
        ids = {ch.topic: w.add_channel(ch.topic) for ch in r.channels}
        for ch, t_ns, data in r.iter_messages():
            if ch.topic == "/gnss/pps" and t0_s <= t_ns * 1e-9 < t1_s:
                continue
            w.write(ids[ch.topic], t_ns, bytes(data))
        for name, data in r.attachments.items():
            w.attach(name, bytes(data))
        for name, meta in r.metadata.items():
            w.add_metadata(name, meta)
    return out


# ------------------------------------------------------------------------------------ scoring
@dataclass
class Outcome:
    crashed: str = ""
    nan_rows: int = 0          # rows with a NaN estimate or a bad sigma outside the damaged span
    worst_pos_m: float = math.nan
    worst_vy_mps: float = math.nan
    recovery_s: float = math.nan
    events: str = ""
    worst_dy_m: float = math.nan     # --control: the extra lateral-deviation error over the manoeuvre
    fault_kinds: str = ""            # evade.faults kinds (count) beyond the undamaged replay's


def _pos_error(nav: pd.DataFrame, truth_imu: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(t, horizontal position error at the IMU [m]) against the truth moved to the IMU."""
    from evade.tuning import horizontal_error_n_m

    d_n, d_e = horizontal_error_n_m(nav, truth_imu)
    return nav["t"].to_numpy(float), np.hypot(d_n, d_e)


def _bad_rows(df: pd.DataFrame, cols: list[str]) -> np.ndarray:
    x = df[cols].to_numpy(float)
    sig = [i for i, c in enumerate(cols) if c.startswith("sigma_")]
    bad = ~np.isfinite(x).all(axis=1)
    if sig:
        bad |= (x[:, sig] <= 0).any(axis=1)
    return bad


STAGES = ("nav", "vse")      # main() adds "control" with --control


def replay(tables, truth, profile):
    from evade import pipeline
    from evade.runlog import RunLog

    log = RunLog()
    res = pipeline.replay(tables, truth, profile, log, stages=STAGES)
    return res.tables(), log


def lateral_deviation_error(control: pd.DataFrame, truth: pd.DataFrame, profile, t0: float) -> pd.Series:
    """|dy - dy_true| per control row: the MPC's lateral deviation from the path against the true
    CG pose's, both in the m-frame with its origin at the manoeuvre start t0 (evade.closed_loop)."""
    from evade.closed_loop import true_displacement
    from evade.control.chain import ControlChain

    t = control["t"].to_numpy(float)
    dy_true = true_displacement(truth, np.r_[t0, t], ControlChain(profile), profile)[1:]
    return pd.Series(np.abs(control["dy"].to_numpy(float) - dy_true), index=t)


def m_frame_origin_t(nav: pd.DataFrame, control: pd.DataFrame) -> float:
    """The time of the m-frame origin the control rows are planned in: the last navigation row
    with m-frame coordinates that starts a manoeuvre segment at or before the first control row."""
    t = nav["t"].to_numpy(float)
    inside = np.isfinite(nav["x_m"].to_numpy(float))
    starts = t[inside & ~np.r_[False, inside[:-1]]]
    before = starts[starts <= float(control["t"].iloc[0]) + 1e-9]
    return float(before[-1]) if len(before) else float(control["t"].iloc[0])


def fault_kinds(log, base_log) -> str:
    """The fault kinds of ``log`` (with their number) beyond those of the undamaged replay."""
    from collections import Counter

    extra = Counter(f.kind for f in log.faults)
    extra.subtract(Counter(f.kind for f in base_log.faults))
    return ", ".join(f"{k} {n}" for k, n in sorted(extra.items()) if n > 0)


def score(fault: Fault, t_start: float, got, base, truth) -> Outcome:
    (tabs, log), (btabs, _) = got, base
    t0, t1 = t_start + fault.start_s, t_start + fault.start_s + fault.length_s
    o = Outcome()
    nav, bnav = tabs["nav"], btabs["nav"]
    cols = [c for c in ("lat", "lon", "height", "vel_n", "vel_e", "vel_d", "roll", "pitch", "yaw") if c in nav]
    cols += [c for c in nav.columns if c.startswith("sigma_pos_") or c.startswith("sigma_vel_")]
    outside = lambda df: (df["t"].to_numpy(float) < t0) | (df["t"].to_numpy(float) >= t1 + 1.0)  # noqa: E731
    o.nan_rows = int((_bad_rows(nav, cols) & outside(nav)).sum()) - int((_bad_rows(bnav, cols) & outside(bnav)).sum())
    from evade.nav import truth_at_imu

    truth_imu = truth_at_imu(truth, PROFILE[0])
    t, err = _pos_error(nav, truth_imu)
    tb, berr = _pos_error(bnav, truth_imu)
    extra = err - np.interp(t, tb, berr)          # the error the fault adds to the undamaged replay's
    after = t >= t1
    if after.any():
        o.worst_pos_m = float(np.nanmax(extra[after]))
        bad = np.flatnonzero(after & ~(extra <= RECOVERED_M))
        o.recovery_s = 0.0 if not len(bad) else float(t[bad[-1]] - t1) if bad[-1] + 1 < len(t) else math.inf
    vse, bvse = tabs.get("vse"), btabs.get("vse")
    if vse is not None and len(vse) and "v_y" in vse and bvse is not None and len(bvse):
        tv, tvb = vse["t"].to_numpy(float), bvse["t"].to_numpy(float)
        ev = np.abs(vse["v_y"].to_numpy(float) - np.interp(tv, truth["t"], truth["v_y"]))
        evb = np.abs(bvse["v_y"].to_numpy(float) - np.interp(tvb, truth["t"], truth["v_y"]))
        ex = ev - np.interp(tv, tvb, evb)
        m = (tv >= t1) & np.isfinite(ex)
        o.worst_vy_mps = float(np.max(ex[m])) if m.any() else math.nan
        vcols = [c for c in ("v_x", "v_y", "yaw_rate") if c in vse]
        o.nan_rows += int((_bad_rows(vse, vcols) & outside(vse)).sum()) - int(
            (_bad_rows(base[0]["vse"], vcols) & outside(base[0]["vse"])).sum())
    control, bcontrol = tabs.get("control"), btabs.get("control")
    if control is not None and len(control) and bcontrol is not None and len(bcontrol):
        # each replay's own m-frame origin (its navigation's first row with m-frame coordinates; the
        # path is planned in that frame): after an IMU gap over the manoeuvre's start it is the first
        # row after the gap, and the base's origin would shift the path by the gap's last metres
        e = lateral_deviation_error(control, truth, PROFILE[0], m_frame_origin_t(nav, control))
        eb = lateral_deviation_error(bcontrol, truth, PROFILE[0], m_frame_origin_t(bnav, bcontrol))
        extra_dy = e.to_numpy() - np.interp(e.index.to_numpy(), eb.index.to_numpy(), eb.to_numpy())
        o.worst_dy_m = float(np.nanmax(extra_dy)) if np.isfinite(extra_dy).any() else math.nan
    o.fault_kinds = fault_kinds(log, base[1])
    base_keys = {e.key for e in base[1].events if e.key}
    keys = sorted({e.key for e in log.events if e.key and e.level != "info"} - base_keys)
    o.events = ", ".join(keys[:4])     # warnings the undamaged replay does not have
    return o


def run(seeds: int, duration_s: float, settings: tuple[str, ...] = ()) -> list[tuple[Fault, list[Outcome]]]:
    from evade.formats.drive import open_drive

    table = [(f if START is None else dataclasses.replace(f, start_s=START), []) for f in faults(duration_s)
             if not ONLY or f.name.startswith("none") or f.name.startswith(ONLY)]
    with tempfile.TemporaryDirectory() as d:
        for seed in range(seeds):
            t_sim = time.time()
            path = simulate(duration_s, seed, Path(d))
            drive = open_drive(path)
            if settings:
                drive.profile = drive.profile.with_set(list(settings))
            t_start = float(drive.tables["imu"]["t"].iloc[0])
            profile = drive.profile.overlay(OVERLAY, "benchmarks/reliability.py") if OVERLAY else drive.profile
            PROFILE[:] = [profile]
            base = replay({k: v.copy() for k, v in drive.tables.items()}, drive.truth, profile)
            print(f"seed {seed}: simulated and replayed in {time.time() - t_sim:.0f} s", file=sys.stderr)
            for fault, outcomes in table:
                t0 = time.time()
                try:
                    if fault.raw:
                        damaged = open_drive(without_pulses(path, t_start + fault.start_s,
                                                            t_start + fault.start_s + fault.length_s,
                                                            Path(d) / f"nopps_{seed}.mcap"))
                        tables = damaged.tables
                    else:
                        tables = {k: v.copy() for k, v in drive.tables.items()}
                        fault.apply(tables, t_start + fault.start_s, t_start + fault.start_s + fault.length_s)
                    got = replay(tables, drive.truth, profile)
                except Exception as exc:  # noqa: BLE001 - a benchmark counts every crash, whatever it is
                    outcomes.append(Outcome(crashed=f"{type(exc).__name__}: {exc}"[:120]))
                else:
                    outcomes.append(score(fault, t_start, got, base, drive.truth))
                print(f"  {fault.name}: {time.time() - t0:.0f} s", file=sys.stderr)
    return table


PROFILE: list = []     # the drive's profile, for the lateral-deviation scoring
OVERLAY: dict = {}     # --check-covariance: the profile overlay of every replay
ONLY: tuple = ()       # --only: the faults to run (besides the undamaged replay)
START: float | None = None   # --start: one start time for every fault


def _fmt(x: float, unit: str = "") -> str:
    if x == math.inf:
        return "not recovered"
    return "–" if not math.isfinite(x) else f"{x:.2f}{unit}"


def markdown(table) -> str:
    lines = ["| fault | cases | crashes | data lost beyond the span (rows) | worst extra position error after [m] "
             "| worst extra v_y error after [m/s] | recovery [s] | run-log events |"
             + (" worst extra lateral-deviation error [m] |" if "control" in STAGES else "")
             + " fault events |",
             "|---|---:|---:|---:|---:|---:|---:|---|" + ("---:|" if "control" in STAGES else "") + "---|"]
    for fault, outs in table:
        ok = [o for o in outs if not o.crashed]
        worst = lambda attr: max((getattr(o, attr) for o in ok if math.isfinite(getattr(o, attr))),  # noqa: E731
                                 default=math.nan)
        rec = [o.recovery_s for o in ok if not math.isnan(o.recovery_s)]
        lines.append(f"| {fault.name} | {len(outs)} | {len(outs) - len(ok)} | {sum(max(o.nan_rows, 0) for o in ok)} "
                     f"| {_fmt(worst('worst_pos_m'))} | {_fmt(worst('worst_vy_mps'))} "
                     f"| {_fmt(max(rec) if rec else math.nan)} | {'; '.join(sorted({o.events for o in ok if o.events}))} |"
                     + (f" {_fmt(worst('worst_dy_m'))} |" if "control" in STAGES else "")
                     + f" {'; '.join(sorted({o.fault_kinds for o in ok if o.fault_kinds}))} |")
    crashes = [f"- {f.name}: {o.crashed}" for f, outs in table for o in outs if o.crashed]
    return "\n".join(lines + ([""] + crashes if crashes else [])) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--duration", type=float, default=90.0, help="seconds of simulated driving")
    ap.add_argument("--markdown", action="store_true", help="(the default output; kept for scripts)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a profile key for every replay, as evade's --set (repeatable)")
    ap.add_argument("--control", action="store_true",
                    help="replay the open-loop MPC too: the lateral-deviation error column")
    ap.add_argument("--check-covariance", action="store_true",
                    help="debug.check_covariance = true in every replay (a failed check is a crash)")
    ap.add_argument("--start", type=float, default=None,
                    help="start every fault at this time [s after the drive's start] (default: 0.3 x --duration, "
                         "and 10 s for the 60-s outage and the lost time pulse); the scenario's lane change is "
                         "at 13-19 s, so e.g. --start 11 puts the faults into it, where the MPC acts")
    ap.add_argument("--only", default="", help="comma-separated fault names (prefixes) to run, e.g. 'GNSS outage'")
    args = ap.parse_args(argv)
    global STAGES, OVERLAY, ONLY, START
    START = args.start
    if args.control:
        STAGES = ("nav", "vse", "control")
    if args.check_covariance:
        OVERLAY = {"debug": {"check_covariance": True}}
    ONLY = tuple(x.strip() for x in args.only.split(",") if x.strip())
    print(markdown(run(args.seeds, args.duration, tuple(args.set))), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
