"""The 15-s GNSS outage from 3 s before the manual double lane change, per seed, taken apart (issue 16).

    python benchmarks/eval_nav_outage_dlc.py [--seeds 10] [--first 1] [--work DIR] [--variant NAME=KEY=VALUE,...]

Simulates ``sample_logs/scenarios/dlc_manual_1g.toml`` with the wheel-speed errors of
docs/sim-wheel-speeds.md and the GNSS out from 9.94 s for 15 s (the manoeuvre starts at 12.94 s, so
the outage begins 3 s before it and lasts past the drive's end), replays the causal filter with the
sample vehicle's tuning (aids on, the defaults, plus each ``--variant``) and prints per seed the
horizontal max over the manoeuvre window against the truth (issue 16's bound: 0.35 m on every seed)
and the errors at t0 that the m-frame error is made of, each next to the filter's own 1 sigma:

- ``yaw``: the yaw error at t0. The m-frame is anchored at the filter's own pose at t0, so a yaw
  error alone only rotates the frame; it enters where the n-frame velocity does not follow the
  yaw (``v_lat``);
- ``v_lon``, ``v_lat``: the velocity error at t0 in the filter's own body axes (v_lat: the error of
  the velocity's direction against the filter's heading, i.e. what turns the dead-reckoned path
  inside the m-frame; v_lon: the along-track error);
- ``v_lat - v yaw``: v_lat less the yaw error's share (the speed times the yaw error): the error of
  the velocity's direction against the truth's body axes. With the NHC before the window the
  filter's velocity turns with its yaw, so v_lat ~ v x yaw and this is ~0: a yaw error at t0 then
  rotates the m-frame and the dead-reckoned path alike and leaves no m-frame error;
- ``f_x``, ``f_y``: the error of the specific force the filter integrates at t0 along and across
  (accelerometer bias error and g x the pitch or roll error), which bend the path by 0.5 f T^2
  over the window;
- ``w_z``: the gyro z bias error, which turns the path by 0.5 w_z v T^2;
- ``end lon / lat``: the m-frame error at the window's end, split into its x and y parts.

Variants are named profile overrides, e.g. ``--variant nhcwin=nav.nhc_in_maneuver=true,nav.nhc_sideslip=model``.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evade.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
SENSORS = ["vehicle.wheel_radius_error_max=0.015", "vehicle.wheel_teeth=48", "gnss.outage_start_s=9.94",
           "gnss.outage_duration_s=15"]
BOUND_M = 0.35
GRAVITY = 9.81


@dataclass(frozen=True)
class OutageDiagnosis:
    """One causal replay of one drive: the window's horizontal max and the errors at t0 (own 1 sigma)."""

    hor_max_m: float
    yaw_deg: tuple[float, float]
    v_lon_mps: tuple[float, float]
    v_lat_mps: tuple[float, float]
    v_lat_body_mps: float
    f_x_mps2: tuple[float, float]
    f_y_mps2: tuple[float, float]
    w_z_dps: tuple[float, float]
    end_lon_m: float
    end_lat_m: float


def simulate(work: Path, seeds: list[int]) -> list[Path]:
    import sys
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from eval_nav_seeds import scenario_with_sensors

    scen = scenario_with_sensors(work, SENSORS)
    out = []
    for seed in seeds:
        path = work / "drives" / f"dlc_manual_1g_s{seed:03d}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        if not path.exists():
            rc = main(["-q", "simulate", str(scen), "-o", str(path), "--seed", str(seed)])
            if rc:
                raise SystemExit(f"evade simulate {scen} --seed {seed} failed (exit {rc})")
        out.append(path)
    return out


def diagnose(drive, sets: list[str]) -> OutageDiagnosis:
    from evade import nav as nv
    from evade.nav.maneuver import truth_at_imu
    from evade.nav.replay import run_nav_solutions
    from evade.runlog import RunLog

    prof = drive.profile.with_set(["nav.smoother=none", *sets])
    nav, _ = run_nav_solutions(drive.tables, prof, RunLog())
    tr = truth_at_imu(drive.truth, prof)
    t = nav["t"].to_numpy(float)
    w = np.flatnonzero(nav["maneuver_active"].to_numpy(bool) & np.isfinite(nav["x_m"].to_numpy(float)))
    k0 = int(w[0])
    t0 = float(t[k0])

    def truth(col, angle=False):
        v = tr[col].to_numpy(float)
        return float(np.interp(t0, tr["t"], np.unwrap(v) if angle else v))

    def row(col):
        return float(nav[col].iloc[k0])

    yaw = row("yaw")
    e_yaw = math.remainder(yaw - truth("yaw", True), 2 * math.pi)
    dvn, dve = row("vel_n") - truth("vel_n"), row("vel_e") - truth("vel_e")
    c, s = math.cos(yaw), math.sin(yaw)
    sn, se = row("sigma_vel_n"), row("sigma_vel_e")
    v_lon, v_lat = c * dvn + s * dve, -s * dvn + c * dve
    sig_lon, sig_lat = math.hypot(c * sn, s * se), math.hypot(s * sn, c * se)   # diagonal part only
    e_roll = math.remainder(row("roll") - truth("roll", True), 2 * math.pi)
    e_by = row("bias_f_y") - truth("bias_f_y") if "bias_f_y" in tr else math.nan
    e_fy = -e_by + GRAVITY * e_roll          # f* = f~ - b^: a bias over-estimate lowers f*, a roll error adds g
    sig_fy = math.hypot(row("sigma_bias_f_y"), GRAVITY * row("sigma_roll"))
    e_pitch = math.remainder(row("pitch") - truth("pitch", True), 2 * math.pi)
    e_fx = -(row("bias_f_x") - truth("bias_f_x")) - GRAVITY * e_pitch
    sig_fx = math.hypot(row("sigma_bias_f_x"), GRAVITY * row("sigma_pitch"))
    speed = math.hypot(truth("vel_n"), truth("vel_e"))
    e_wz = row("bias_w_z") - truth("bias_w_z") if "bias_w_z" in tr else math.nan
    tm = nv.truth_m_frame(drive.truth, t0, prof)
    ok = np.isfinite(tm["x_m"].to_numpy(float))
    tw = t[w]
    ex = nav["x_m"].to_numpy(float)[w] - np.interp(tw, tm["t"][ok], tm["x_m"][ok])
    ey = nav["y_m"].to_numpy(float)[w] - np.interp(tw, tm["t"][ok], tm["y_m"][ok])
    return OutageDiagnosis(float(np.hypot(ex, ey).max()), (math.degrees(e_yaw), math.degrees(row("sigma_yaw"))),
                           (v_lon, sig_lon), (v_lat, sig_lat), v_lat - speed * e_yaw, (e_fx, sig_fx), (e_fy, sig_fy),
                           (math.degrees(-e_wz), math.degrees(row("sigma_bias_w_z"))), float(ex[-1]), float(ey[-1]))


def _fmt(pair, prec=3) -> str:
    return f"{pair[0]:+.{prec}f} ({pair[1]:.{prec}f})"


def run() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=1)
    ap.add_argument("--work", default=None)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE,...")
    ap.add_argument("--no-default", action="store_true", help="skip the default (aids on) variant")
    args = ap.parse_args()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="evade-nav-outage-dlc-"))
    work.mkdir(parents=True, exist_ok=True)
    from evade.formats.drive import open_drive

    variants = [] if args.no_default else [("default", [])]
    for v in args.variant:
        name, _, sets = v.partition("=")
        variants.append((name, [s for s in sets.split(",") if s]))
    drives = simulate(work, list(range(args.first, args.first + args.seeds)))
    print(f"15-s GNSS outage from 3 s before the manoeuvre, causal, against the truth at t0 (own 1 sigma); work {work}")
    print(f"{'variant':>10} {'seed':>4} {'max [m]':>8} {'yaw [deg]':>16} {'v_lon [m/s]':>16} {'v_lat [m/s]':>16} "
          f"{'-v yaw':>7} {'f_x [m/s2]':>16} {'f_y [m/s2]':>16} {'w_z [deg/s]':>18} {'end x':>7} {'end y':>7}")
    res: dict[str, list[float]] = {}
    for path in drives:
        d = open_drive(path)
        seed = int(path.stem.rsplit("_s", 1)[1])
        for name, sets in variants:
            r = diagnose(d, sets)
            res.setdefault(name, []).append(r.hor_max_m)
            print(f"{name:>10} {seed:>4} {r.hor_max_m:8.3f} {_fmt(r.yaw_deg):>16} {_fmt(r.v_lon_mps):>16} "
                  f"{_fmt(r.v_lat_mps):>16} {r.v_lat_body_mps:+7.3f} {_fmt(r.f_x_mps2, 4):>16} "
                  f"{_fmt(r.f_y_mps2, 4):>16} {_fmt(r.w_z_dps, 4):>18} "
                  f"{r.end_lon_m:+7.3f} {r.end_lat_m:+7.3f}", flush=True)
    for name, maxes in res.items():
        print(f"{name}: horizontal max <= {BOUND_M} m on {sum(m <= BOUND_M for m in maxes)}/{len(maxes)}; "
              "per seed " + " ".join(f"{m:.2f}" for m in maxes))


if __name__ == "__main__":
    run()
