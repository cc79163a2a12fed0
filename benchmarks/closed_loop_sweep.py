"""Stability sweep of the closed loop over seeds (issue #6: "every scenario across 10 seeds: no
instability (no spin-out, |dy| < 1 m), no QP failure").

    nice -n 10 /work/venv/bin/python benchmarks/closed_loop_sweep.py [--seeds 0 1 ... 9]
        [--only-truth | --only-nav] [--cases dlc_auto_15_5:lateral-truth ...] [--jsonl out.jsonl]

Runs the sample-drive scenarios of sample_logs/scenarios/ closed loop with evade.closed_loop.run
(each scenario's own [profile] overlay, the seed replaces its [sim] seed) and prints one row per
run and a summary per scenario/controller. The OxTS-fed ('-truth') variants run first, the
navigation-filter-fed ones (the VSE is replayed at every controller step, 15-30 s per run) last.

Per run, over the controller's window (closed_loop_metrics: trigger until the end of the path or
v_CG < 2 m/s), against the simulator's truth:
  dy_max, dy_rmse   lateral deviation of the true CG from the path [m]
  est_max           largest |dy| the controller saw [m]
  v_rmse            v_CG - v_ref of ch. 6.3.1 (steering/braking only) [m/s]
  fail              QP failures
  beta_max          largest |sideslip angle| atan(v_y / v_x) at CG [deg]
  dpsi_max          largest |yaw of the true CG relative to the path tangent| [deg]
  unstable          spin-out or loss of the path: dy_max >= 1 m, beta_max >= 10 deg or dpsi_max >= 45 deg
Lateral-acceleration peaks (section "Peak lateral acceleration" of docs/control.md) [m/s^2]:
  ay_kin            kinematic a_y at CG in the vehicle frame (truth, no gravity)
  ay_path           v_CG^2 |kappa| of the path at the true CG's x^m, i.e. what the path asks at the driven speed
  ay_cg41           the thesis' a_y (4.1)-(4.2): IMU specific force (bias removed) moved to CG with w x (w x r) only
  ay_imu            the raw IMU specific force f_y at its mounting point (what closed_loop_metrics calls a_y_imu)
  ay_oxts_lvl       the RT3003's lateral acceleration in the level frame (roll/pitch removed) at its mounting point
  ay_oxts_cg        the same moved to CG with the full rigid-body terms (w_dot x r + w x (w x r))
  roll_max          largest |roll| (truth) [deg]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import subprocess
import time
from pathlib import Path

import numpy as np

from evade.closed_loop import closed_loop_metrics, run
from evade.control.path import curvature, path_from_profile, plan
from evade.nav import truth_m_frame
from evade.sim import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "sample_logs" / "scenarios"

# (scenario, controller); -truth first, nav-fed last
CASES = [
    ("dlc_auto_15_5", "lateral-truth"),
    ("dlc_auto_15_5", "lateral-distorted-adaptive-truth"),
    ("dlc_auto_15_5_snow", "lateral-truth"),
    ("dlc_auto_15_5_snow", "lateral-adaptive-truth"),
    ("evasion_brake_20", "combined-truth"),
    ("dlc_auto_15_5", "lateral"),
    ("evasion_brake_20", "combined"),
]
G = 9.80665


def _rot_level(roll: np.ndarray, pitch: np.ndarray, v_b: np.ndarray) -> np.ndarray:
    """FRD body vectors into the level (heading-aligned, horizontal) frame: R_y(pitch) R_x(roll) v."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    x, y, z = v_b[:, 0], v_b[:, 1], v_b[:, 2]
    y1 = cr * y - sr * z
    z1 = sr * y + cr * z
    return np.column_stack([cp * x + sp * z1, y1, -sp * x + cp * z1])


def accel_figures(out, control, profile) -> dict[str, float]:
    """The lateral-acceleration peaks of the module docstring over the controller's window."""
    t0, t1 = float(control["t"].iloc[0]), float(control["t"].iloc[-1])
    truth = out.truth
    tw = truth[(truth["t"] >= t0) & (truth["t"] <= t1)]
    tm = truth_m_frame(truth, t0, profile)
    tm = tm[(tm["t"] >= t0) & (tm["t"] <= t1)]
    path = path_from_profile(profile)
    v2 = np.interp(tm["t"], tw["t"], tw["v_x"] ** 2 + tw["v_y"] ** 2)
    res = {"ay_kin": float(tw["a_y"].abs().max()),
           "ay_path": float(np.max(v2 * np.abs(curvature(path, tm["x_m"].to_numpy(float))))),
           "roll_max": math.degrees(float(tw["roll"].abs().max())),
           "v_at_ay_kin": float(np.hypot(tw["v_x"], tw["v_y"]).iloc[int(np.argmax(tw["a_y"].abs().to_numpy()))])}
    r_imu_cg = np.asarray(profile["mounting"]["r_imu_cg_b_m"], float)
    r_imu_oxts = np.asarray(profile["mounting"]["r_imu_oxts_b_m"], float)
    imu = out.streams.get("imu")
    if imu is not None and len(imu):
        im = imu[(imu["t"] >= t0) & (imu["t"] <= t1)]
        f = im[["f_x", "f_y", "f_z"]].to_numpy(float)
        w = im[["w_x", "w_y", "w_z"]].to_numpy(float)
        if "bias_f_y" in truth:
            f = f - np.column_stack([np.interp(im["t"], truth["t"], truth[f"bias_f_{a}"]) for a in "xyz"])
            w = w - np.column_stack([np.interp(im["t"], truth["t"], truth[f"bias_w_{a}"]) for a in "xyz"])
        f_cg = f + np.cross(w, np.cross(w, np.broadcast_to(r_imu_cg, w.shape)))      # (4.1)
        res["ay_cg41"] = float(np.abs(f_cg[:, 1]).max())                               # (4.2): a_y = -f_y
        res["ay_imu"] = float(im["f_y"].abs().max())
    ref = out.streams.get("reference")
    if ref is not None and len(ref) and {"f_x", "roll", "pitch"} <= set(ref.columns):
        rw = ref[(ref["t"] >= t0) & (ref["t"] <= t1)]
        f = rw[["f_x", "f_y", "f_z"]].to_numpy(float)
        w = rw[["w_x", "w_y", "w_z"]].to_numpy(float)
        roll, pitch = rw["roll"].to_numpy(float), rw["pitch"].to_numpy(float)
        res["ay_oxts_lvl"] = float(np.abs(_rot_level(roll, pitch, f)[:, 1]).max())
        # rigid body: a_CG = a_P + w_dot x r + w x (w x r), r from the RT3003 to CG
        r = np.broadcast_to(r_imu_cg - r_imu_oxts, w.shape)
        tt = rw["t"].to_numpy(float)
        wdot = np.gradient(w, tt, axis=0)
        k = np.ones(5) / 5.0                       # 50 ms moving average against the gyro noise
        wdot = np.column_stack([np.convolve(wdot[:, i], k, mode="same") for i in range(3)])
        f_cg = f + np.cross(wdot, r) + np.cross(w, np.cross(w, r))
        res["ay_oxts_cg"] = float(np.abs(_rot_level(roll, pitch, f_cg)[:, 1]).max())
    return res


def stability_figures(out, control, profile) -> dict[str, float]:
    """Sideslip and path-relative yaw of the true CG over the controller's window."""
    t0, t1 = float(control["t"].iloc[0]), float(control["t"].iloc[-1])
    truth = out.truth
    tw = truth[(truth["t"] >= t0) & (truth["t"] <= t1)]
    beta = np.degrees(np.arctan2(tw["v_y"].to_numpy(float), np.abs(tw["v_x"].to_numpy(float))))
    tm = truth_m_frame(truth, t0, profile)
    tm = tm[(tm["t"] >= t0) & (tm["t"] <= t1)]
    path = path_from_profile(profile)
    dpsi = np.array([plan(path, r.x_m, r.y_m, r.yaw_m, 15.0, 0.02, 1).dpsi
                     for r in tm[["x_m", "y_m", "yaw_m"]].itertuples()])
    return {"beta_max_deg": float(np.abs(beta).max()),
            "dpsi_max_deg": math.degrees(float(np.abs(np.angle(np.exp(1j * dpsi))).max()))}


def run_case(scen_name: str, ctl: str, seed: int) -> dict:
    scen = load_scenario((SCEN / f"{scen_name}.toml").read_text(), source=f"{scen_name}.toml")
    prof = scen.profile
    t_wall = time.time()
    out, table = run(scen, ctl, seed=seed)
    wall = time.time() - t_wall
    if len(table) == 0:
        return {"scenario": scen_name, "controller": ctl, "seed": seed, "wall_s": wall, "n": 0,
                "unstable": True, "why": "controller never ran"}
    m = closed_loop_metrics(out, table, prof, speed_reference=ctl.startswith("combined"))
    m.update(stability_figures(out, table, prof))
    m.update(accel_figures(out, table, prof))
    m.update(scenario=scen_name, controller=ctl, seed=seed, wall_s=wall,
             v0=float(np.hypot(out.truth["v_x"], out.truth["v_y"])[out.truth["t"] >= m["t0"]].iloc[0]))
    m["unstable"] = bool(m["dy_max_m"] >= 1.0 or m["beta_max_deg"] >= 10.0 or m["dpsi_max_deg"] >= 45.0)
    return m


HEAD = (f"{'scenario':<19} {'controller':<33} seed  dy_max dy_rmse est_max v_rmse fail beta_max dpsi_max unst "
        f"ay_kin ay_path ay_cg41 ay_imu ay_oxL ay_oxCG roll  wall")


def fmt(m: dict) -> str:
    if m.get("n", 0) == 0:
        return f"{m['scenario']:<19} {m['controller']:<33} {m['seed']:>4}  {m.get('why', 'no run')}"
    v = f"{m['v_rmse_mps']:6.2f}" if "v_rmse_mps" in m else "     -"
    g = lambda k: f"{m[k]:6.2f}" if k in m else "     -"   # noqa: E731
    return (f"{m['scenario']:<19} {m['controller']:<33} {m['seed']:>4}  {m['dy_max_m']:6.3f} {m['dy_rmse_m']:7.3f} "
            f"{m['dy_est_max_m']:7.3f} {v} {m['qp_failures']:>4} {m['beta_max_deg']:8.2f} {m['dpsi_max_deg']:8.2f} "
            f"{'YES' if m['unstable'] else 'no':>4} {g('ay_kin')} {g('ay_path')}  {g('ay_cg41')} {g('ay_imu')} "
            f"{g('ay_oxts_lvl')} {g('ay_oxts_cg')} {m['roll_max']:4.1f} {m['wall_s']:4.0f}s")


def summary(rows: list[dict]) -> None:
    print("\nsummary per scenario / controller (over the seeds)")
    print(f"{'scenario':<19} {'controller':<33} runs unstable  dy_max(max)  dy_rmse(mean/max)  v_rmse(max) "
          f"fails  beta_max(max)  ay_kin(min..max)  ay_cg41(min..max)")
    keys = []
    for r in rows:
        if (r["scenario"], r["controller"]) not in keys:
            keys.append((r["scenario"], r["controller"]))
    for sc, ctl in keys:
        rs = [r for r in rows if r["scenario"] == sc and r["controller"] == ctl and r.get("n", 0)]
        bad = sum(1 for r in rows if r["scenario"] == sc and r["controller"] == ctl and r["unstable"])
        if not rs:
            print(f"{sc:<19} {ctl:<33} no completed run")
            continue
        a = lambda k: np.array([r[k] for r in rs if k in r], float)   # noqa: E731
        v = f"{a('v_rmse_mps').max():11.2f}" if len(a("v_rmse_mps")) else "          -"
        print(f"{sc:<19} {ctl:<33} {len(rs):>4} {bad:>8}  {a('dy_max_m').max():11.3f}  "
              f"{a('dy_rmse_m').mean():8.3f}/{a('dy_rmse_m').max():.3f}   {v} {int(a('qp_failures').sum()):>6} "
              f"{a('beta_max_deg').max():14.2f}  {a('ay_kin').min():7.2f}..{a('ay_kin').max():.2f}  "
              f"{a('ay_cg41').min():8.2f}..{a('ay_cg41').max():.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    grp = ap.add_mutually_exclusive_group()
    grp.add_argument("--only-truth", action="store_true", help="only the OxTS-fed (-truth) controllers")
    grp.add_argument("--only-nav", action="store_true", help="only the navigation-filter-fed controllers")
    ap.add_argument("--cases", nargs="+", default=None, metavar="SCENARIO:CONTROLLER",
                    help="run these instead of the built-in list")
    ap.add_argument("--jsonl", type=Path, default=None, help="append one JSON line per run to this file")
    args = ap.parse_args()
    cases = [tuple(c.split(":", 1)) for c in args.cases] if args.cases else CASES
    if args.only_truth:
        cases = [c for c in cases if c[1].endswith("-truth")]
    if args.only_nav:
        cases = [c for c in cases if not c[1].endswith("-truth")]
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=False).stdout.strip()
    except OSError:
        rev = "?"
    print(f"# {_dt.datetime.now(_dt.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {rev}, seeds {args.seeds}")
    print(HEAD, flush=True)
    rows = []
    for sc, ctl in cases:
        for seed in args.seeds:
            m = run_case(sc, ctl, seed)
            rows.append(m)
            print(fmt(m), flush=True)
            if args.jsonl:
                with args.jsonl.open("a") as fh:
                    fh.write(json.dumps({k: v for k, v in m.items() if isinstance(v, (int, float, str, bool))}) + "\n")
    summary(rows)


if __name__ == "__main__":
    main()
