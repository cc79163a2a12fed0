"""Closed-loop figures of Table 6.3 on the simulator (evade.sim), against truth.

    nice /work/venv/bin/python benchmarks/closed_loop_figures.py [--seeds 0 1 2] [--names lateral ...]
        [--set mpc.combined.brake_dead_time_s=0.12 ...] [--profile thesis] [--jobs 2] [--jsonl out.jsonl]

Runs the issue's scenarios with their own profiles (the sim-matched [profile.nav] of the simulated
sensors): the steering-only double lane change (sample_logs/scenarios/dlc_auto_15_5.toml, 15.5 m/s),
the distorted-tyre pair of ch. 6.2.2 on the same scenario at 15.9 m/s (nominal vs adaptive) and the
steering/braking evasion (evasion_brake_20.toml, 20 m/s), each with the OxTS-fed ('-truth') and the
navigation-filter-fed chains. Prints max/RMSE of the true lateral deviation, the largest deviation
the controller saw, velocity tracking, peaks, slip angles, QP failures, solver step time, and the
error of the CG position the chain was fed (pose_max / pose_end, m-frame, against truth).

``--jobs N`` runs the (case, seed) runs in N worker processes (rows print as they finish);
``--jsonl`` appends one JSON line per run, ``--summarize`` prints the rows and summary of such
files without running anything (e.g. of seeds split over several processes). At the end a summary per case counts the seeds within
Table 6.3 (steering-only: max <= 0.33 m, RMSE <= 0.18 m; steering/braking: <= 0.41 / 0.20 m and
v RMSE <= 1.0 m/s) and, for the distorted pairs, the adaptive-vs-nominal gain per seed.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from evade.closed_loop import closed_loop_metrics, run
from evade.profile import named_overlay
from evade.sim import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "sample_logs" / "scenarios"
DISTORTED = {"speed.v_mps": [15.9]}   # ch. 6.2.2 drove the distorted-model DLC at 15.9 m/s

CASES = [
    ("dlc_auto_15_5.toml", {}, "lateral-truth", {}),
    ("dlc_auto_15_5.toml", {}, "lateral", {}),
    ("dlc_auto_15_5.toml", DISTORTED, "lateral-distorted-truth", {}),
    ("dlc_auto_15_5.toml", DISTORTED, "lateral-distorted-adaptive-truth", {}),
    ("dlc_auto_15_5.toml", DISTORTED, "lateral-distorted", {}),
    ("dlc_auto_15_5.toml", DISTORTED, "lateral-distorted-adaptive", {}),
    ("evasion_brake_20.toml", {}, "combined-truth", {"path": {"end_x_m": 150.0}}),
    ("evasion_brake_20.toml", {}, "combined", {"path": {"end_x_m": 150.0}}),
]
# Table 6.3 (max, RMSE [m], v RMSE [m/s]) per controller family
BOUNDS = {"lateral": (0.33, 0.18, None), "combined": (0.41, 0.20, 1.0)}
# (nominal, adaptive) pairs of ch. 6.2.2: the adaptive controller lowers max and RMSE by >= 17 %
PAIRS = [("lateral-distorted-truth", "lateral-distorted-adaptive-truth"),
         ("lateral-distorted", "lateral-distorted-adaptive")]
HEAD = (f"{'scenario':<24} {'controller':<34} seed  dy_max  dy_rmse  est_max  v_rmse  a_y_pk  a_h_pk "
        f"af_max  ar_max  fail  step_med  a_y_imu  pose_max  pose_end  wall")


def run_one(case: tuple, seed: int, named: str | None, sets: list[str]) -> dict:
    """One closed-loop run of a CASES entry on one seed: closed_loop_metrics plus its labels."""
    scen_name, overrides, ctl, overlay = case
    scen = load_scenario((SCEN / scen_name).read_text(), source=scen_name, overrides=overrides)
    prof = scen.profile.overlay(overlay, "figures") if overlay else scen.profile
    if named:
        prof = prof.overlay(named_overlay(named), f"named profile {named}")
    prof = prof.with_set(sets)
    t0 = time.time()
    out, table = run(scen, ctl, seed=seed, profile=prof)
    m = closed_loop_metrics(out, table, prof, speed_reference=ctl.startswith("combined"))
    m.update(scenario=scen_name.removesuffix(".toml") + (" v15.9" if overrides else ""), controller=ctl,
             seed=seed, wall_s=time.time() - t0)
    return m


def fmt(m: dict) -> str:
    v = f"{m['v_rmse_mps']:6.2f}" if "v_rmse_mps" in m else "     -"
    return (f"{m['scenario']:<24} {m['controller']:<34} {m['seed']:>4}  {m['dy_max_m']:6.3f}  {m['dy_rmse_m']:7.3f}  "
            f"{m['dy_est_max_m']:7.3f}  {v}  {m['a_y_peak_mps2']:6.2f}  {m['a_h_peak_mps2']:6.2f} "
            f"{m['alpha_front_max_rad']:7.4f} {m['alpha_rear_max_rad']:7.4f}  {m['qp_failures']:>4}  "
            f"{m['step_ms_median']:8.3f}  {m.get('a_y_imu_peak_mps2', float('nan')):7.2f}  "
            f"{m['pose_err_max_m']:8.3f}  {m['pose_err_end_m']:8.3f}  {m['wall_s']:4.0f}s")


def within_table_6_3(m: dict) -> bool:
    """The run meets Table 6.3's bounds of its controller family, with no QP failure."""
    dmax, drms, vrms = BOUNDS["combined" if m["controller"].startswith("combined") else "lateral"]
    ok = m["dy_max_m"] <= dmax and m["dy_rmse_m"] <= drms and m["qp_failures"] == 0
    return ok and (vrms is None or m["v_rmse_mps"] <= vrms)


def summary(rows: list[dict]) -> list[str]:
    """Per controller: seeds within Table 6.3 (and the misses), worst figures, step p50; per pair: gains."""
    lines = ["", f"{'controller':<34} within  worst dy_max  worst dy_rmse  worst v_rmse  fails  step_p50(max)  misses"]
    for ctl in dict.fromkeys(r["controller"] for r in rows):
        rs = sorted((r for r in rows if r["controller"] == ctl), key=lambda r: r["seed"])
        ok = [within_table_6_3(r) for r in rs]
        v = f"{max(r['v_rmse_mps'] for r in rs):12.2f}" if "v_rmse_mps" in rs[0] else "           -"
        miss = " ".join(str(r["seed"]) for r, o in zip(rs, ok) if not o) or "-"
        lines.append(f"{ctl:<34} {sum(ok):>2}/{len(rs):<3} {max(r['dy_max_m'] for r in rs):12.3f}  "
                     f"{max(r['dy_rmse_m'] for r in rs):13.3f}  {v}  {sum(r['qp_failures'] for r in rs):>5}  "
                     f"{max(r['step_ms_median'] for r in rs):13.3f}  {miss}")
    by_seed = {(r["controller"], r["seed"]): r for r in rows}
    for nom, ada in PAIRS:
        seeds = sorted(s for (c, s) in by_seed if c == nom and (ada, s) in by_seed)
        if not seeds:
            continue
        lines.append(_gain_line(f"gain {ada} over {nom}", by_seed, nom, ada, seeds, "dy_max_m", "dy_rmse_m"))
        if all("dy_est_rmse_m" in by_seed[(c, s)] for c in (nom, ada) for s in seeds):
            # the same gain on the deviation the controller saw (its fed pose): the navigation
            # error, common to both runs of a seed, left out
            lines.append(_gain_line("  on the controller-seen deviation", by_seed, nom, ada, seeds,
                                    "dy_est_max_m", "dy_est_rmse_m"))
    return lines


def _gain_line(label: str, by_seed: dict, nom: str, ada: str, seeds: list[int], key_max: str, key_rms: str) -> str:
    """Adaptive over nominal, 1 - adaptive / nominal per seed, of the maximum and the RMSE (the
    thesis' 17.6 % / 17.1 %, ch. 6.2.2), with the seeds under 17 % in either."""
    g_max = np.array([1 - by_seed[(ada, s)][key_max] / by_seed[(nom, s)][key_max] for s in seeds])
    g_rms = np.array([1 - by_seed[(ada, s)][key_rms] / by_seed[(nom, s)][key_rms] for s in seeds])
    under = " ".join(str(s) for s, a, b in zip(seeds, g_max, g_rms) if min(a, b) < 0.17) or "-"
    return (f"{label}: max {100 * g_max.min():.0f}..{100 * g_max.max():.0f} % (mean {100 * g_max.mean():.0f}), "
            f"RMSE {100 * g_rms.min():.0f}..{100 * g_rms.max():.0f} % (mean {100 * g_rms.mean():.0f}); "
            f"seeds under 17 %: {under}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--names", nargs="+", default=None, help="run only these controller names")
    ap.add_argument("--set", dest="sets", nargs="+", default=[], metavar="SECTION.KEY=VALUE",
                    help="profile keys over each scenario's own profile, e.g. mpc.combined.brake_dead_time_s=0.12")
    ap.add_argument("--profile", dest="named", default=None, help="a named profile laid over it first (e.g. thesis)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes for the (case, seed) runs")
    ap.add_argument("--jsonl", type=Path, default=None, help="append one JSON line per run to this file")
    ap.add_argument("--summarize", type=Path, nargs="+", default=None, metavar="JSONL",
                    help="run nothing: print the rows and the summary of these --jsonl files (runs split over processes)")
    args = ap.parse_args()
    if args.summarize:
        rows = [json.loads(line) for p in args.summarize for line in p.read_text().splitlines() if line.strip()]
        rows = [r for r in rows if not args.names or r["controller"] in args.names]
        print(HEAD)
        print("\n".join(fmt(r) for r in rows))
        print("\n".join(summary(rows)))
        return
    tasks = [(case, seed) for case in CASES if not args.names or case[2] in args.names for seed in args.seeds]
    print(f"# seeds {args.seeds}, profile {args.named or 'defaults'}, set {' '.join(args.sets) or '-'}")
    print(HEAD, flush=True)
    rows = []

    def done(m: dict) -> None:
        rows.append(m)
        print(fmt(m), flush=True)
        if args.jsonl:
            with args.jsonl.open("a") as fh:
                fh.write(json.dumps({k: v for k, v in m.items() if isinstance(v, (int, float, str, bool))},
                                    sort_keys=True) + "\n")

    if args.jobs <= 1:
        for case, seed in tasks:
            done(run_one(case, seed, args.named, args.sets))
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(run_one, case, seed, args.named, args.sets) for case, seed in tasks]
            for fut in as_completed(futures):
                done(fut.result())
    print("\n".join(summary(rows)))


if __name__ == "__main__":
    main()
