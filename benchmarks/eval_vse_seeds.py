"""State estimator over many noise realisations of the race-track lap (issue 20): adaptive vs nominal.

    python benchmarks/eval_vse_seeds.py [--seeds 5] [--first 1] [--scenario PATH] [--work DIR]
                                        [--set KEY=VALUE ...] [--plant KEY=VALUE ...] [--duration S]
                                        [--drives MCAP ...]

Simulates ``sample_logs/scenarios/track_lap.toml`` (a lap of a circuit at up to 1.1 g on a plant
that differs from the estimator's model in structure: per-axle tyre curves, roll and load
transfer, steering compliance, bank and grade; docs/sim-plant.md) with ``evade simulate --seed
N`` for N = first .. first+seeds-1, replays each drive twice through the real chain
(``evade.runner.replay``, stages nav + vse, the drive's own profile): adaptive (the profile as it
is) and nominal (``vse.adaptive = false``), and prints per seed the v_y RMSE against the
simulator's truth at CG over the whole run (every row the estimator is active) and where
|a_y| > 9 m/s^2 (the truth's kinematic lateral acceleration), with v_y = 0 as the floor to beat,
the share of rows where theta_Fy is judged observable, its 5/50/95 % percentiles and how often it
sits within 1 % of its clamp (vse.theta_min / theta_max).

``--set`` are profile overrides for both replays (e.g. ``--set vse.cond_threshold_fy=150``);
``--plant`` scenario overrides of the simulated car, JSON values (e.g. ``--plant
plant.steer_torsional_stiffness_nmprad=0`` switches the steering compliance off, ``--plant
'road.bank_s_m=[]' --plant 'road.bank_deg=[]'`` the bank); ``--duration`` another simulated time
(e.g. 215 s for two laps). Use a --work directory per plant set (drives are made once per seed).

The issue's target: adaptive <= nominal on every seed, in both columns.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from evade import runner
from evade.formats.drive import open_drive

SCENARIO = Path(__file__).resolve().parents[1] / "sample_logs" / "scenarios" / "track_lap.toml"
A_Y_HIGH_MPS2 = 9.0


def simulate(scenario: Path, drives: Path, seed: int, plant: list[str], duration: float | None) -> Path:
    """The drive of ``seed`` (made once; the scenario with the ``plant`` overrides), as
    ``evade simulate SCENARIO --seed N`` writes it."""
    from evade.formats.simdrive import write_drive
    from evade.sim import load_scenario
    from evade.sim import simulate as run_sim
    path = drives / f"{scenario.stem}_s{seed:03d}.mcap"
    if path.exists():
        return path
    overrides = {}
    for a in plant:
        key, sep, value = a.partition("=")
        if not sep:
            raise SystemExit(f"--plant {a!r}: expected SECTION.KEY=VALUE, e.g. plant.steer_trail_m=0")
        overrides[key.strip()] = json.loads(value) if value.strip()[:1] in "[{tf-0123456789." else value.strip()
    if duration is not None:
        overrides["sim.duration_s"] = float(duration)
    scen = load_scenario(scenario.read_text(encoding="utf-8"), scenario.name, overrides)
    write_drive(run_sim(scen, seed=seed), scen, path, seed=seed)
    return path


def rmse(err: np.ndarray) -> float:
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err ** 2))) if len(err) else math.nan


def vy_errors(drive: Path, sets: list[str]) -> dict:
    """Replay nav + vse; v_y error against the truth at CG, on the estimator's rows."""
    run = runner.replay(drive, stages=["vse"], sets=tuple(sets), report=False)
    vse = run.tables["vse"]
    truth = open_drive(drive).truth
    t = vse["t"].to_numpy()
    ok = vse["active"].to_numpy(bool) if "active" in vse else np.isfinite(vse["v_y"].to_numpy())
    tt = truth["t"].to_numpy()
    vy_true = np.interp(t, tt, truth["v_y"].to_numpy())
    ay_true = np.interp(t, tt, truth["a_y"].to_numpy())
    err = vse["v_y"].to_numpy() - vy_true
    high = ok & (np.abs(ay_true) > A_Y_HIGH_MPS2)
    prof = run.profile["vse"]
    theta = vse["theta_fy"].to_numpy()[ok] if "theta_fy" in vse else np.full(ok.sum(), np.nan)
    lo, hi = float(prof.get("theta_min", np.nan)), float(prof.get("theta_max", np.nan))
    at_clamp = (np.abs(theta - lo) <= 0.01 * abs(lo)) | (np.abs(theta - hi) <= 0.01 * abs(hi))
    obs_col = "obs_fy" if "obs_fy" in vse else None
    extra = _extra_errors(run.tables.get("nav"), vse, vy_true, ok, high)
    return {**extra, "all": rmse(err[ok]), "high": rmse(err[high]), "zero_all": rmse(vy_true[ok]),
            "zero_high": rmse(vy_true[high]), "n_high": int(high.sum()), "n": int(ok.sum()),
            "theta_median": float(np.nanmedian(theta)) if len(theta) else math.nan,
            "theta_p5": float(np.nanpercentile(theta, 5)) if len(theta) else math.nan,
            "theta_p95": float(np.nanpercentile(theta, 95)) if len(theta) else math.nan,
            "theta_clamp_share": float(np.mean(at_clamp)) if len(theta) else math.nan,
            "observable_share": float(np.mean(vse[obs_col].to_numpy(bool)[ok])) if obs_col else math.nan}


def _extra_errors(nav, vse, vy_true, ok, high) -> dict:
    """v_y RMSE of nav's lateral velocity at CG alone (evade.vse.yardstick (Y1)), of the smoothed
    columns (vse.smoother, RTS and with the pseudo-measurement), and the selector's share
    (vse.adaptation = "yardstick"), where the run has them."""
    from evade.vse.yardstick import nav_lateral_velocity
    out = {}
    if nav is not None and len(nav) == len(vse):
        yard = nav_lateral_velocity(nav)
        e = yard.v_y_mps - vy_true
        out["nav_all"], out["nav_high"] = rmse(e[ok]), rmse(e[high])
        out["nav_sigma_median"] = float(np.nanmedian(np.sqrt(yard.var_mps2[ok])))
    for col, key in (("v_y_smoothed", "smoothed"), ("v_y_smoothed_rts", "rts"), ("v_y_fused", "fused")):
        if col in vse:
            e = vse[col].to_numpy() - vy_true
            out[f"{key}_all"], out[f"{key}_high"] = rmse(e[ok]), rmse(e[high])
    if "adaptive_selected" in vse:
        out["selected_share"] = float(np.mean(vse["adaptive_selected"].to_numpy(bool)[ok]))
        out["adapting_share"] = float(np.mean(vse["adapt_fy"].to_numpy(bool)[ok]))
    return out


def _print_extra(rows) -> None:
    """The columns of _extra_errors, per seed (whole run | |a_y| > 9 m/s^2)."""
    keys = [k for k in ("nav", "smoothed", "rts", "fused") if f"{k}_all" in rows[0]["adaptive"]]
    if not keys and "selected_share" not in rows[0]["adaptive"]:
        return
    print("\nper seed, whole run | |a_y| > 9: " + ", ".join(
        {"nav": "nav v_y at CG alone", "smoothed": "smoothed (adaptive / nominal run)",
         "rts": "RTS only (adaptive / nominal run)", "fused": "causal fused (adaptive / nominal run)"}[k]
        for k in keys)
          + ("; adaptive rows chosen, theta_Fy adapting" if "selected_share" in rows[0]["adaptive"] else ""))
    for r in rows:
        a, n = r["adaptive"], r["nominal"]
        parts = []
        for k in keys:
            if k == "nav":
                parts.append(f"nav {a['nav_all']:.3f}|{a['nav_high']:.3f} (sigma {a['nav_sigma_median']:.3f})")
            else:
                parts.append(f"{k} {a[k + '_all']:.3f}|{a[k + '_high']:.3f} / {n.get(k + '_all', math.nan):.3f}|"
                             f"{n.get(k + '_high', math.nan):.3f}")
        if "selected_share" in a:
            parts.append(f"chosen {a['selected_share']:.1%}, adapting {a['adapting_share']:.1%}")
        print(f"{r['seed']:>4} " + "; ".join(parts))


def run() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first", type=int, default=1, help="first seed")
    ap.add_argument("--scenario", default=str(SCENARIO))
    ap.add_argument("--work", default=None, help="working directory (default: a new temporary one, kept)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="profile override for both replays")
    ap.add_argument("--plant", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override of the simulated drives, JSON value (e.g. plant.steer_trail_m=0)")
    ap.add_argument("--duration", type=float, default=None, help="simulated time [s] (default: the scenario's)")
    ap.add_argument("--json", default=None, help="also write the per-seed figures to this file")
    ap.add_argument("--drives", nargs="*", default=None, metavar="MCAP",
                    help="replay these drives (with a truth table, e.g. sample_logs/*.mcap) instead of "
                         "simulating seeds")
    args = ap.parse_args()
    scenario = Path(args.scenario)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="evade-vse-seeds-"))
    drives = work / "drives"
    drives.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows = []
    todo = ([(i, Path(p)) for i, p in enumerate(args.drives)] if args.drives else
            [(seed, None) for seed in range(args.first, args.first + args.seeds)])
    for seed, drive in todo:
        if drive is None:
            drive = simulate(scenario, drives, seed, args.plant, args.duration)
        else:
            print(f"drive {seed}: {drive}")
        ada = vy_errors(drive, args.sets)
        nom = vy_errors(drive, [*args.sets, "vse.adaptive=false"])
        rows.append({"seed": seed, "adaptive": ada, "nominal": nom})
        print(f"seed {seed}: adaptive {ada['all']:.3f} / {ada['high']:.3f}, nominal {nom['all']:.3f} / "
              f"{nom['high']:.3f} m/s", flush=True)
    print(f"\n{scenario.stem}, seeds {rows[0]['seed']}..{rows[-1]['seed']}"
          + (f", --set {' '.join(args.sets)}" if args.sets else "")
          + (f", --plant {' '.join(args.plant)}" if args.plant else ""))
    print(f"v_y RMSE against the truth at CG [m/s]: whole run | where |a_y| > {A_Y_HIGH_MPS2:g} m/s^2")
    head = (f"{'seed':>4} {'v_y=0':>13} {'nominal':>13} {'adaptive':>13} {'ada<=nom':>9} "
            f"{'theta_Fy p5|med|p95':>20} {'at clamp':>8} {'observable':>10} {'rows>9':>7}")
    print(head)
    for r in rows:
        a, n = r["adaptive"], r["nominal"]
        ok = a["all"] <= n["all"] and a["high"] <= n["high"]
        print(f"{r['seed']:>4} {a['zero_all']:6.3f}|{a['zero_high']:6.3f} {n['all']:6.3f}|{n['high']:6.3f} "
              f"{a['all']:6.3f}|{a['high']:6.3f} {'yes' if ok else 'no':>9} "
              f"{a['theta_p5']:6.3f}|{a['theta_median']:6.3f}|{a['theta_p95']:6.3f} "
              f"{a['theta_clamp_share']:8.1%} {a['observable_share']:10.1%} {a['n_high']:>7}")
    for agg, fn in (("mean", np.mean), ("worst", np.max)):
        col = lambda case, k: fn([r[case][k] for r in rows])   # noqa: E731
        print(f"{agg:>5} {col('adaptive', 'zero_all'):5.3f}|{col('adaptive', 'zero_high'):6.3f} "
              f"{col('nominal', 'all'):6.3f}|{col('nominal', 'high'):6.3f} "
              f"{col('adaptive', 'all'):6.3f}|{col('adaptive', 'high'):6.3f}")
    _print_extra(rows)
    n_ok = sum(r["adaptive"]["all"] <= r["nominal"]["all"] and r["adaptive"]["high"] <= r["nominal"]["high"]
               for r in rows)
    print(f"adaptive <= nominal (both columns) on {n_ok} of {len(rows)} seeds; "
          f"{time.perf_counter() - t0:.0f} s wall; work dir {work}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    run()
