"""``evade tune-covariances``: tune filter noise and thresholds over many drives."""

from __future__ import annotations

import ast
import concurrent.futures as cf
import json
import math
import re
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import click

from evade.cli.common import Ctx, emit, pass_ctx
from evade.errors import ConfigError, EvadeError

STAGE_OF = {"nav": ("nav",), "vse": ("nav", "vse"), "disturbance": ("nav", "vse", "control")}
DEFAULT_OBJECTIVE = {
    "nav": "nav.pos_hor.rmse + nav.pos_hor.max",  # Table 3.1 criteria
    "vse": "vse.vy.rmse",                         # ch. 4.7: the quantity no series sensor measures
    "disturbance": "control.dy.rmse",
}
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)+")


class Objective:
    """A safe arithmetic expression over metric keys (+ - * / **, numbers, min/max/abs/sqrt)."""

    FUNCS = {"min": min, "max": max, "abs": abs, "sqrt": math.sqrt}

    def __init__(self, expr: str) -> None:
        from evade.cli.jobs import METRIC_KEY

        self.expr = expr
        self.keys = sorted(set(_KEY_RE.findall(expr)))
        for k in self.keys:
            if not METRIC_KEY.match(k):
                raise ConfigError(f"--objective {expr!r}: unknown metric key '{k}' (see docs/metrics.md)")
        if not self.keys:
            raise ConfigError(f"--objective {expr!r}: names no metric key, e.g. nav.pos_hor.rmse")
        code = expr
        self.names = {k: f"m{i}" for i, k in enumerate(self.keys)}
        for k in sorted(self.keys, key=len, reverse=True):
            code = code.replace(k, self.names[k])
        try:
            tree = ast.parse(code, mode="eval")
        except SyntaxError as exc:
            raise ConfigError(f"--objective {expr!r}: not an arithmetic expression ({exc.msg})") from None
        allowed = (ast.Expression, ast.BinOp, ast.UnaryOp, ast.Constant, ast.Name, ast.Load, ast.Call,
                   ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.USub, ast.UAdd)
        for node in ast.walk(tree):
            if not isinstance(node, allowed) or (isinstance(node, ast.Name) and node.id not in self.FUNCS
                                                 and node.id not in self.names.values()):
                raise ConfigError(f"--objective {expr!r}: only metric keys, numbers, + - * / ** and "
                                  f"min/max/abs/sqrt are allowed")
        self.code = compile(tree, "<objective>", "eval")

    def __call__(self, values: Mapping[str, Any]) -> float:
        env = dict(self.FUNCS)
        for k, n in self.names.items():
            v = values.get(k)
            env[n] = float("nan") if v is None else float(v)
        return float(eval(self.code, {"__builtins__": {}}, env))  # noqa: S307 - validated AST


# -------------------------------------------------------------- per-worker evaluation of one drive
_DRIVES: dict[tuple, Any] = {}
_CACHED: dict[tuple, dict] = {}


def evaluate_drive(drive: str, profiles: Sequence[str], sets: Sequence[str], overlay: Mapping[str, Any],
                   stage: str) -> dict[str, Any]:
    """Metric values of one drive replayed with ``overlay``; the stages before ``stage`` are
    computed once per worker with the base profile and reused."""
    from evade import pipeline
    from evade.cli.jobs import metric_values
    from evade.formats.drive import open_drive
    from evade.profile import parse_set, deep_merge
    from evade.reports import metrics as metrics_mod
    from evade.runlog import RunLog

    key = (drive, tuple(profiles), tuple(sets))
    if key not in _DRIVES:
        _DRIVES[key] = open_drive(drive, profiles=profiles, sets=sets)
    d = _DRIVES[key]
    stages = STAGE_OF[stage]
    if key not in _CACHED and stage != "nav":
        base = pipeline.replay(d.tables, d.truth, d.profile, RunLog(), stages=stages[:-1] if stage == "vse" else ("nav", "vse"))
        _CACHED[key] = {k: v for k, v in (("nav", base.nav), ("vse", base.vse if stage == "disturbance" else None)) if v is not None}
    doc: dict[str, Any] = {}
    for k, v in overlay.items():
        doc = deep_merge(doc, parse_set(f"{k}={v!r}" if not isinstance(v, str) else f"{k}={v}"))
    prof = d.profile.overlay(doc, "tuning")
    res = pipeline.replay(d.tables, d.truth, prof, RunLog(), stages=stages, cached=_CACHED.get(key))
    return metric_values(metrics_mod.compute(res))


def _parse_param(text: str, profile: Any) -> Any:
    from evade.tuning import Param, default_bounds

    key, _, rng = text.partition("=")
    key = key.strip()
    try:
        start = profile.get(key)
    except EvadeError:
        raise ConfigError(f"--param {text!r}: unknown profile key '{key}' (see `evade profile show --doc`)") from None
    if isinstance(start, bool) or not isinstance(start, (int, float)):
        raise ConfigError(f"--param {text!r}: '{key}' = {start!r} is not a scalar number")
    log = start > 0
    if rng:
        try:
            lo, hi = (float(x) for x in rng.split(":"))
        except ValueError:
            raise ConfigError(f"--param {text!r}: expected KEY=LO:HI, e.g. nav.sigma_pos_lw_m=0.1:100") from None
    else:
        lo, hi = default_bounds(float(start), log)
    if not lo <= start <= hi:
        raise ConfigError(f"--param {text!r}: bounds {lo:g}:{hi:g} do not contain the start value {start:g}")
    if log and lo <= 0:
        log = False
    return Param(key, lo, hi, float(start), log)


@click.command("tune-covariances")
@click.argument("drives", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--stage", type=click.Choice(sorted(STAGE_OF)), required=True, help="The stage whose parameters are tuned.")
@click.option("--param", "params", multiple=True, required=True, metavar="KEY[=LO:HI]",
              help="Profile key to tune (repeatable); variances/std devs are searched in log space; default bounds x/100..x100.")
@click.option("--objective", default=None, help="Expression over metric keys, averaged over drives (default per stage).")
@click.option("--validate", "validation", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Held-out drives: reported before/after, not optimised on.")
@click.option("-o", "--output", "out_path", required=True, type=click.Path(dir_okay=False), help="Overlay TOML to write.")
@click.option("--profile", "profiles", multiple=True, type=click.Path(dir_okay=False), help="Base profile/overlay.")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE", help="Base profile override.")
@click.option("--method", type=click.Choice(["auto", "nelder-mead", "powell", "differential-evolution"]), default="auto",
              show_default=True)
@click.option("--max-evals", default=60, show_default=True, help="Objective evaluations (each replays every drive).")
@click.option("--jobs", "-j", default=2, show_default=True, help="Worker processes replaying drives in parallel.")
@click.option("--seed", default=0, show_default=True)
@pass_ctx
def tune_covariances(ctx: Ctx, drives: tuple[str, ...], stage: str, params: tuple[str, ...], objective: str | None,
                     validation: tuple[str, ...], out_path: str, profiles: tuple[str, ...], sets: tuple[str, ...],
                     method: str, max_evals: int, jobs: int, seed: int) -> None:
    """Optimise profile parameters of STAGE to minimise an objective over DRIVES.

    \b
    The objective is computed from each drive's replay metrics and averaged over the drives;
    by default the thesis' criteria for the stage (nav: horizontal RMSE + max, vse: v_y RMSE).
    Stages before the tuned one are replayed once and cached. The run is resumable: the trace
    (OUTPUT.trace.jsonl) is read back and its evaluations are not repeated.

    \b
    Writes OUTPUT (an overlay with only the tuned keys, commented), OUTPUT.report.md
    (before/after per drive and on --validate drives) and OUTPUT.trace.png.

    \b
    Example:
      evade tune-covariances d1.mcap d2.mcap d3.mcap --stage nav \\
          --param nav.sigma_pos_lw_m --param nav.sigma_pos_nom_m --validate d4.mcap -o nav_tuned.toml
    """
    from evade.profile import load_profile
    from evade.tuning import Param, optimise, overlay_toml

    base = load_profile(profiles, sets=sets)
    plist = [_parse_param(p, base) for p in params]
    obj = Objective(objective or DEFAULT_OBJECTIVE[stage])
    out = Path(out_path)
    trace_path = out.with_name(out.name + ".trace.jsonl")
    memo: dict[tuple, float] = {}
    if trace_path.exists():
        for line in trace_path.read_text().splitlines():
            rec = json.loads(line)
            if rec.get("objective_expr") == obj.expr and sorted(rec["values"]) == sorted(p.key for p in plist):
                memo[tuple(round(rec["values"][p.key], 12) for p in plist)] = rec["objective"]
        if memo and ctx.verbosity >= 0:
            click.echo(f"resuming: {len(memo)} evaluations read from {trace_path}", err=True)
    pool = cf.ProcessPoolExecutor(max_workers=max(1, jobs))
    all_drives = list(drives) + list(validation)
    try:
        def per_drive(values: Mapping[str, float], which: Sequence[str]) -> dict[str, dict]:
            futs = {d: pool.submit(evaluate_drive, d, list(profiles), list(sets), dict(values), stage) for d in which}
            res = {}
            for d, f in futs.items():
                try:
                    res[d] = f.result()
                except Exception as exc:  # noqa: BLE001 - reported, drive excluded
                    res[d] = {"error": f"{type(exc).__name__}: {exc}"}
            return res

        start_vals = {p.key: p.start for p in plist}
        before = per_drive(start_vals, all_drives)
        bad = {d: r["error"] for d, r in before.items() if "error" in r}
        good = [d for d in drives if d not in bad]
        for d, why in bad.items():
            click.echo(f"excluded {d}: {why}", err=True)
        if not good:
            raise EvadeError("no drive could be replayed: " + "; ".join(f"{d}: {w}" for d, w in bad.items()))

        def f(values: Mapping[str, float]) -> float:
            res = per_drive(values, good)
            scores = [obj(r) for r in res.values() if "error" not in r]
            val = float(sum(scores) / len(scores)) if scores else float("inf")
            with trace_path.open("a") as fh:
                fh.write(json.dumps({"values": dict(values), "objective": val, "objective_expr": obj.expr,
                                     "time": time.time()}) + "\n")
            return val

        def progress_cb(ev, best) -> None:
            if ctx.verbosity >= 0:
                click.echo(f"eval {ev.index + 1}/{max_evals}: {ev.objective:.5g}  best {best.objective:.5g} "
                           + " ".join(f"{k}={v:.4g}" for k, v in best.values.items()), err=True)

        result = optimise(f, plist, method=method, max_evals=max_evals, seed=seed, callback=progress_cb, memo=memo)
        after = per_drive(result.best.values, [d for d in all_drives if d not in bad])
    finally:
        pool.shutdown()
    comments = {k: f"tuned by evade tune-covariances ({result.method}, {result.evaluations} evaluations, objective "
                   f"'{obj.expr}' over {len(good)} drives); default {next(p.start for p in plist if p.key == k):g}"
                for k in result.best.values}
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(overlay_toml(result.best.values, comments), encoding="utf-8")
    tmp.replace(out)
    lines = [f"# tune-covariances: stage {stage}", "", f"objective: `{obj.expr}` (mean over drives)", "",
             "| drive | set | objective before | objective after |", "|---|---|---:|---:|"]
    for d in all_drives:
        if d in bad:
            lines.append(f"| {d} | excluded | {bad[d]} | |")
            continue
        role = "validation" if d in validation else "tuning"
        lines.append(f"| {d} | {role} | {obj(before[d]):.5g} | {obj(after[d]):.5g} |")
    out.with_name(out.name + ".report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    _trace_plot(result, out.with_name(out.name + ".trace.png"))
    emit(ctx, {"overlay": str(out), "best": result.best.values, "objective": result.best.objective,
               "evaluations": result.evaluations, "excluded": bad,
               "before": {d: obj(r) for d, r in before.items() if "error" not in r},
               "after": {d: obj(r) for d, r in after.items() if "error" not in r}},
         f"wrote {out}: objective {obj(before[good[0]]) if len(good) == 1 else '':}"
         f" best {result.best.objective:.5g} after {result.evaluations} evaluations")


def _trace_plot(result: Any, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    vals = np.array([e.objective for e in result.trace])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(np.arange(1, len(vals) + 1), vals, ".", label="evaluation")
    ax.plot(np.arange(1, len(vals) + 1), np.minimum.accumulate(vals), "-", label="best so far")
    ax.set_xlabel("evaluation [-]"); ax.set_ylabel("objective [metric units]"); ax.set_yscale("log" if (vals > 0).all() else "linear")
    ax.grid(alpha=0.3); ax.legend(); ax.set_title("tune-covariances trace")
    fig.savefig(path, bbox_inches="tight", dpi=100, metadata={"Software": None})
    plt.close(fig)
