"""Demo and figures of `evade tune-covariances` (issue 8, "Show").

1. Navigation: start from a profile whose low-weight GNSS position noise R_lw (nav.sigma_pos_lw_m)
   and nominal GNSS position noise R_nom (nav.sigma_pos_nom_m) are off by 10x, tune both (one
   log-space scale factor per vector) over three simulated double lane changes (seeds 1-3, stage
   nav only) and compare, on the held-out seed 4, the horizontal m-frame position RMSE of the
   start, the tuned and the thesis-tuned (default) profile. Target: tuned within 10 % of default.
2. Vehicle state estimator: the same with the adaptation noise sigma_Q,theta_Fx/Fy off by 10x and
   the observability thresholds c_Fy,thld, c_FxFy,thld tuned as well, on the sinusoidal drives;
   held-out v_y RMSE.

Every figure is measured here: drives are simulated with `evade simulate` (same seed, same bytes),
the tuning runs the real command in a subprocess, the default/start/tuned figures of the held-out
drive come from the same replay function the command uses. Prints a table; no assertions.

    python benchmarks/bench_tune.py [--workdir DIR] [--max-evals 24] [--jobs 2] [--off F] [--stage nav|vse]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

DEMOS = {
    "nav": {
        "scenario": "sample_logs/scenarios/dlc_manual_1g.toml",
        "stem": "dlc",
        # each searched as one scale factor on its vector (start 1 = the 10x-off vector)
        "params": ["nav.sigma_pos_lw_m", "nav.sigma_pos_nom_m"],
        "off": ["nav.sigma_pos_lw_m", "nav.sigma_pos_nom_m"],
        "factor": 0.1,   # GNSS trusted 10x too much (x10 costs little here: LWM already ignores most GNSS)
        "metric": "nav.pos_hor.rmse",
        "unit": "m",
        # the thesis' way: fixed R from the profile (the sample vehicle itself takes the receiver's
        # accuracies, which would make R_nom irrelevant)
        "base": ["nav.gnss_noise=fixed"],
    },
    "vse": {
        "scenario": "sample_logs/scenarios/sine_manual_1g.toml",
        "stem": "sine",
        "params": ["vse.sigma_q_theta_fx", "vse.sigma_q_theta_fy", "vse.cond_threshold_fy", "vse.cond_threshold_fxfy"],
        "off": ["vse.sigma_q_theta_fx", "vse.sigma_q_theta_fy"],
        "factor": 10.0,  # adaptation 10x too nervous (/10 is no worse than the default on these drives)
        "metric": "vse.vy.rmse",
        "unit": "m/s",
        "base": [],
    },
}


def simulate(scenario: str, out: Path, seed: int, duration: float | None) -> Path:
    if not out.exists():
        cmd = [sys.executable, "-m", "evade.cli", "simulate", str(REPO / scenario), "-o", str(out), "--seed", str(seed)]
        if duration:
            cmd += ["--duration", str(duration)]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def off_sets(keys: list[str], factor: float) -> list[str]:
    """--set arguments putting each key at factor x its default."""
    from evade.profile import defaults

    prof = defaults()
    sets = []
    for k in keys:
        v = prof.get(k)
        v = [x * factor for x in v] if isinstance(v, list) else v * factor
        sets.append(f"{k}={json.dumps(v)}")
    return sets


def held_out_metric(drive: Path, stage: str, overlay: dict, metric: str, base: list[str]) -> float:
    from evade.cli.tune import evaluate_drive

    return float(evaluate_drive(str(drive), [], base, overlay, stage)[metric])


def run_demo(stage: str, work: Path, args: argparse.Namespace) -> dict:
    from evade.profile import defaults

    d = DEMOS[stage]
    drives = [simulate(d["scenario"], work / f"{d['stem']}{s}.mcap", s, args.duration) for s in (1, 2, 3, 4)]
    tune, held = drives[:3], drives[3]
    out = work / f"{stage}_tuned.toml"
    for suffix in ("", ".trace.jsonl", ".report.md", ".trace.png"):
        Path(str(out) + suffix).unlink(missing_ok=True)   # a fresh run, not a resumed one
    sets = off_sets(d["off"], args.off or d["factor"])
    cmd = [sys.executable, "-m", "evade.cli", "--json", "-q", "tune-covariances", *map(str, tune),
           "--validate", str(held), "--stage", stage, "--max-evals", str(args.max_evals), "-j", str(args.jobs),
           "-o", str(out)]
    for p in d["params"]:
        cmd += ["--param", p]
    for s in d["base"] + sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"tune-covariances failed ({proc.returncode}): {proc.stderr.strip()}")
    res = json.loads(proc.stdout)
    prof = defaults()
    default_vals = {k.partition("[")[0]: prof.get(k.partition("[")[0]) for k in d["params"]}
    start_vals = {s.partition("=")[0]: json.loads(s.partition("=")[2]) for s in sets}
    m = d["metric"]
    fig = {
        "default": held_out_metric(held, stage, default_vals, m, d["base"]),
        "start": held_out_metric(held, stage, {**default_vals, **start_vals}, m, d["base"]),
        "tuned": held_out_metric(held, stage, {**default_vals, **res["best"]}, m, d["base"]),
    }
    fig["tuned_vs_default"] = fig["tuned"] / fig["default"]
    from evade.cli.tune import DEFAULT_OBJECTIVE, Objective, evaluate_drive

    obj = Objective(DEFAULT_OBJECTIVE[stage])
    fig["objective_default"] = sum(obj(evaluate_drive(str(x), [], d["base"], default_vals, stage))
                                   for x in tune) / len(tune)
    return {"stage": stage, "metric": m, "unit": d["unit"], "fig": fig, "wall_s": wall, "res": res,
            "default_vals": default_vals, "start_vals": start_vals, "report": str(out) + ".report.md"}


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else f"{v:.4g}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/evade_bench_tune"))
    ap.add_argument("--max-evals", type=int, default=24)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--off", type=float, default=None,
                    help="factor on the default of the 'off' keys (default: nav 0.1, vse 10)")
    ap.add_argument("--duration", type=float, default=None, help="simulate shorter drives [s]")
    ap.add_argument("--stage", choices=sorted(DEMOS), action="append", help="only this demo (repeatable)")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    for stage in args.stage or list(DEMOS):
        r = run_demo(stage, args.workdir, args)
        f, res = r["fig"], r["res"]
        print(f"== {stage}: {len(res['before']) - 1} tuning drives, {res['evaluations']} evaluations ({res['method']}), "
              f"wall {r['wall_s']:.1f} s (jobs {args.jobs}); report {r['report']}")
        print(f"   objective on the tuning drives: start {res['objective_start']:.4g} -> tuned {res['objective']:.4g} "
              f"(default profile {f['objective_default']:.4g})")
        for k, v in res["best"].items():
            print(f"   {k}: default {r['default_vals'][k]}  start {r['start_vals'].get(k, r['default_vals'][k])}  "
                  f"tuned {_fmt(v)}")
        print(f"   held-out {r['metric']} [{r['unit']}]: default {f['default']:.4f}  start (off) {f['start']:.4f}  "
              f"tuned {f['tuned']:.4f}  tuned/default {f['tuned_vs_default']:.3f} "
              f"-> {'within' if f['tuned_vs_default'] <= 1.10 else 'NOT within'} 10 % of the default")


if __name__ == "__main__":
    main()
