"""Vehicle-motion aids off and on, against the truth, with the m-frame error taken apart (issue 16).

    python benchmarks/eval_nav_aid_decomposition.py [--set KEY=VALUE ...]   # the seven sample drives
    python benchmarks/eval_nav_aid_decomposition.py --decompose dlc_auto_15_5
    python benchmarks/eval_nav_aid_decomposition.py --drives 'W/drives/*.mcap' [--set KEY=VALUE ...]

The first form replays the navigation filter (one pass, causal and RTS-smoothed) on each sample
drive with its own profile, aids off (nav.wheel_aiding / nhc_aiding / zupt_aiding = false) and on
(the defaults), and prints the horizontal max / RMSE over the manoeuvre window against the
simulator's truth in the m-frame. ``--decompose`` prints, for the causal solution, the terms the
m-frame error at the window's end is made of: the yaw error at t0 (and the filter's own 1 sigma)
times the distance driven, the cross-track velocity error integrated over the window, and the
n-frame cross-track position change the GNSS updates bring (the rest). ``--drives`` runs the
Table 3.1 check of benchmarks/eval_nav_seeds.py on simulated drives (e.g. the ones
eval_nav_seeds.py --work W simulated), aids off, on, and on with the --set overrides, and prints
the filter's own 1 sigma (yaw at t0, horizontal velocity) next to the achieved errors. The
figures are recomputed here from nav tables (a quick stand-in for ``evade batch``; same windows
and bounds).
"""

from __future__ import annotations

import argparse
import glob
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DRIVES = ("dlc_manual_1g", "sine_manual_1g", "accel_dlc", "dlc_auto_15_5", "dlc_auto_15_5_snow", "evasion_brake_20",
          "track_lap")
OFF = ["nav.wheel_aiding=false", "nav.nhc_aiding=false", "nav.zupt_aiding=false"]
BOUNDS = {"max": 0.24, "rmse": 0.15, "step": 0.07, "vel": 0.06, "yaw": math.radians(0.29)}   # Table 3.1
EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class WindowErrors:
    """Errors of one nav table against the truth over the manoeuvre window (m-frame)."""

    max: float          # horizontal max [m]
    rmse: float         # horizontal RMSE [m]
    step: float         # largest jump of the horizontal error between samples [m]
    vel: float          # horizontal velocity RMSE [m/s]
    yaw: float          # yaw RMSE [rad]
    yaw_t0: float       # yaw error at t0 [rad]
    sigma_yaw_t0: float  # the filter's own 1 sigma of the yaw at t0 [rad]
    sigma_vel: float    # RMS of the filter's own horizontal velocity 1 sigma in the window [m/s]

    @property
    def within(self) -> bool:
        return all(getattr(self, k) <= b for k, b in BOUNDS.items())


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def window_errors(nav, truth, profile) -> WindowErrors:
    from evade import nav as nv

    t0 = nv.maneuver_origin_time(nav)
    tm = nv.truth_m_frame(truth, t0, profile)
    w = nav["maneuver_active"].to_numpy(bool) & np.isfinite(nav["x_m"].to_numpy(float))
    t = nav["t"].to_numpy(float)[w]
    ok = np.isfinite(tm["x_m"].to_numpy(float))

    def at(col):
        return np.interp(t, tm["t"][ok], tm[col][ok])

    ex, ey = nav["x_m"].to_numpy(float)[w] - at("x_m"), nav["y_m"].to_numpy(float)[w] - at("y_m")
    e = np.hypot(ex, ey)
    ev = np.hypot(nav["vel_n"].to_numpy(float)[w] - at("vel_n"), nav["vel_e"].to_numpy(float)[w] - at("vel_e"))
    eyaw = _wrap(nav["yaw"].to_numpy(float)[w] - np.interp(t, tm["t"], np.unwrap(tm["yaw"])))
    sv = np.hypot(nav["sigma_vel_n"].to_numpy(float)[w], nav["sigma_vel_e"].to_numpy(float)[w])
    k0 = int(np.flatnonzero(w)[0])
    return WindowErrors(float(e.max()), float(np.sqrt(np.mean(e ** 2))), float(np.hypot(np.diff(ex), np.diff(ey)).max()),
                        float(np.sqrt(np.mean(ev ** 2))), float(np.sqrt(np.mean(eyaw ** 2))), float(eyaw[0]),
                        float(nav["sigma_yaw"].iloc[k0]), float(np.sqrt(np.mean(sv ** 2))))


def solutions(drive, sets):
    from evade.nav.replay import run_nav_solutions
    from evade.runlog import RunLog

    prof = drive.profile.with_set(sets)
    return prof, run_nav_solutions(drive.tables, prof, RunLog(), smoother="rts")


def sample_drives(sets: list[str]) -> None:
    """The sample drives' table; with ``sets`` two more columns, aids on with the overrides."""
    from evade.formats.drive import open_drive

    variants = [("off", OFF), ("on", [])] + ([("set", sets)] if sets else [])
    keys = [(sol, label) for sol in ("c", "s") for label, _ in variants]
    names = {"c": "causal", "s": "RTS", "off": "off", "on": "on", "set": "on " + " ".join(sets)}
    print("| drive | " + " | ".join(f"{names[sol]} {names[lab]}" for sol, lab in keys) + " |\n|"
          + " --- |" * (len(keys) + 1))
    for name in DRIVES:
        d = open_drive(ROOT / "sample_logs" / f"{name}.mcap")
        cells = {}
        for label, v in variants:
            prof, (causal, smoothed) = solutions(d, v)
            cells[("c", label)] = window_errors(causal, d.truth, prof)
            cells[("s", label)] = window_errors(smoothed, d.truth, prof)
        print(f"| {name} | " + " | ".join(f"{cells[k].max:.3f} / {cells[k].rmse:.3f}" for k in keys) + " |", flush=True)


def decompose(name: str) -> None:
    """The causal m-frame lateral error at the window's end, taken apart (module docstring)."""
    from evade import nav as nv
    from evade.formats.drive import open_drive
    from evade.nav.maneuver import truth_at_imu

    d = open_drive(ROOT / "sample_logs" / f"{name}.mcap")
    for label, sets in (("off", OFF), ("on", [])):
        prof, (nav, _) = solutions(d, sets)
        tr = truth_at_imu(d.truth, prof)
        t = nav["t"].to_numpy(float)
        w = np.flatnonzero(nav["maneuver_active"].to_numpy(bool) & np.isfinite(nav["x_m"].to_numpy(float)))
        t0 = nv.maneuver_origin_time(nav)
        psi0 = float(np.interp(t0, tr["t"], np.unwrap(tr["yaw"])))
        lat0 = float(nav["lat"].iloc[w[0]])
        e_n = (nav["lat"].to_numpy(float) - np.interp(t, tr["t"], tr["lat"])) * EARTH_RADIUS_M
        e_e = (nav["lon"].to_numpy(float) - np.interp(t, tr["t"], tr["lon"])) * EARTH_RADIUS_M * math.cos(lat0)
        v_n = nav["vel_n"].to_numpy(float) - np.interp(t, tr["t"], tr["vel_n"])
        v_e = nav["vel_e"].to_numpy(float) - np.interp(t, tr["t"], tr["vel_e"])
        cross_p = -e_n * math.sin(psi0) + e_e * math.cos(psi0)
        cross_v = -v_n * math.sin(psi0) + v_e * math.cos(psi0)
        d_cross = cross_p[w[-1]] - cross_p[w[0]]
        int_v = float(np.sum(cross_v[w[:-1]] * np.diff(t[w])))
        we = window_errors(nav, d.truth, prof)
        tm = nv.truth_m_frame(d.truth, t0, prof)
        dist = float(np.interp(t[w[-1]], tm["t"][np.isfinite(tm["x_m"])], tm["x_m"][np.isfinite(tm["x_m"])]))
        ey_end = float(nav["y_m"].iloc[w[-1]] - np.interp(t[w[-1]], tm["t"][np.isfinite(tm["y_m"])],
                                                          tm["y_m"][np.isfinite(tm["y_m"])]))
        print(f"{name} causal, aids {label}: yaw error at t0 {math.degrees(we.yaw_t0):+.3f} deg (own 1 sigma "
              f"{math.degrees(we.sigma_yaw_t0):.3f}), x distance {dist:.1f} m = {we.yaw_t0 * dist:+.3f} m; "
              f"cross-track velocity error integrated {int_v:+.3f} m, n-frame cross-track position change "
              f"{d_cross:+.3f} m (GNSS updates {d_cross - int_v:+.3f} m); m-frame lateral error at the end "
              f"{ey_end:+.3f} m; window max {we.max:.3f} m")


def drives_table(pattern: str, sets: list[str], hor_bound: float | None = None) -> None:
    from evade.formats.drive import open_drive

    files = sorted(glob.glob(pattern))
    variants = [("off", OFF), ("on", [])] + ([("on " + " ".join(sets), sets)] if sets else [])
    res: dict[tuple[str, str], list[WindowErrors]] = {}
    for f in files:
        d = open_drive(f)
        for label, v in variants:
            prof, (causal, smoothed) = solutions(d, v)
            res.setdefault((label, "causal"), []).append(window_errors(causal, d.truth, prof))
            res.setdefault((label, "RTS"), []).append(window_errors(smoothed, d.truth, prof))
    print(f"{len(files)} drives ({pattern}), against the truth, Table 3.1 bounds")
    if hor_bound is not None:
        for (label, sol), lst in sorted(res.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            print(f"{sol} aids {label}: horizontal max <= {hor_bound} m on {sum(e.max <= hor_bound for e in lst)}/"
                  f"{len(lst)}; per drive " + " ".join(f"{e.max:.2f}" for e in lst))
    print("| solution | aids | within | hor max mean / worst [m] | hor RMSE mean / worst [m] | step worst [m] "
          "| vel RMSE RMS / own sigma [m/s] | yaw at t0 RMS / own sigma [deg] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for (label, sol), lst in sorted(res.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        rms = lambda a: math.sqrt(float(np.mean(np.square(a))))   # noqa: E731
        print(f"| {sol} | {label} | {sum(e.within for e in lst)}/{len(lst)} "
              f"| {np.mean([e.max for e in lst]):.3f} / {max(e.max for e in lst):.3f} "
              f"| {np.mean([e.rmse for e in lst]):.3f} / {max(e.rmse for e in lst):.3f} | {max(e.step for e in lst):.3f} "
              f"| {rms([e.vel for e in lst]):.3f} / {rms([e.sigma_vel for e in lst]):.3f} "
              f"| {math.degrees(rms([e.yaw_t0 for e in lst])):.3f} / {math.degrees(rms([e.sigma_yaw_t0 for e in lst])):.3f} |")


def run() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--decompose", metavar="DRIVE", default=None, help="a sample drive's name")
    ap.add_argument("--drives", metavar="GLOB", default=None, help="simulated drives (MCAP files with a truth)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="profile override of a third, aided variant (--drives, and the sample drives' table)")
    ap.add_argument("--hor-bound", type=float, default=None, metavar="M",
                    help="also count the drives whose horizontal max is within M (--drives; issue 16's outage: 0.35)")
    args = ap.parse_args()
    if args.decompose:
        decompose(args.decompose)
    elif args.drives:
        drives_table(args.drives, args.sets, args.hor_bound)
    else:
        sample_drives(args.sets)


if __name__ == "__main__":
    run()
