"""``evade tune-covariances``: tune filter noise and thresholds over many drives."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import click

from evade import stages as stage_table
from evade.cli.common import Ctx, diag, emit, pass_ctx
from evade.errors import ConfigError, EvadeError

# what --stage accepts, its objectives and the stages it replays: the tuning entries of
# evade.stages.TABLE (as the table was when this module was imported; click needs the choices then)
STAGE_OF = stage_table.tuning_stages()
DEFAULT_OBJECTIVE = {t.name: t.objective for t in (s.tuning for s in stage_table.all_stages()) if t is not None}
# --objective consistency: every normalised error squared per dimension pulled towards 1
CONSISTENCY_OBJECTIVE = {t.name: t.consistency for t in (s.tuning for s in stage_table.all_stages())
                         if t is not None and t.consistency}


def __getattr__(name: str) -> Any:
    """The objective, the per-drive evaluation and the search live in the library (evade.tuning,
    evade.runner, beside the batch executor the replays run on); their old import paths, resolved
    on use so that `evade --help` does not import scipy (evade.tuning's optimiser)."""
    if name == "Objective":
        from evade.tuning import Objective

        return Objective
    if name == "evaluate_drive":
        from evade.runner import evaluate_drive

        return evaluate_drive
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@click.command("tune-covariances")
@click.argument("drives", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--stage", type=click.Choice(sorted(STAGE_OF)), required=True, help="The stage whose parameters are tuned.")
@click.option("--param", "params", multiple=True, required=True, metavar="KEY[=LO:HI]",
              help="Profile key to tune (repeatable). Positive values are searched in log space; default bounds "
                   "start/100..start*100. A list-valued key (e.g. nav.sigma_pos_lw_m) is tuned as one scale "
                   "factor on the whole vector (start 1, LO:HI bound the factor); KEY[i]=LO:HI tunes element i.")
@click.option("--objective", default=None,
              help="Expression over metric keys, averaged over drives (default per stage); 'consistency' for "
                   "the NEES/NIS objective (consistency.* keys, see the description).")
@click.option("--validate", "validation", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Held-out drives: reported before/after, not optimised on.")
@click.option("-o", "--output", "out_path", required=True, type=click.Path(dir_okay=False), help="Overlay TOML to write.")
@click.option("--profile", "profiles", multiple=True, type=click.Path(dir_okay=False), help="Base profile/overlay.")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE", help="Base profile override.")
@click.option("--method", type=click.Choice(["auto", "nelder-mead", "powell", "differential-evolution"]), default="auto",
              show_default=True)
@click.option("--max-evals", default=60, show_default=True, type=click.IntRange(1),
              help="Objective evaluations (each replays every drive).")
@click.option("--jobs", "-j", default=2, show_default=True, type=click.IntRange(1),
              help="Worker processes replaying drives in parallel.")
@click.option("--seed", default=0, show_default=True)
@pass_ctx
def tune_covariances(ctx: Ctx, drives: tuple[str, ...], stage: str, params: tuple[str, ...], objective: str | None,
                     validation: tuple[str, ...], out_path: str, profiles: tuple[str, ...], sets: tuple[str, ...],
                     method: str, max_evals: int, jobs: int, seed: int) -> None:
    """Optimise profile parameters of STAGE to minimise an objective over DRIVES.

    \b
    The objective is computed from each drive's replay metrics and averaged over the drives;
    by default the thesis' criteria for the stage (nav: horizontal RMSE + max, vse: v_y RMSE).
    Besides the keys of docs/metrics.md it may use the consistency keys (mean normalised error
    squared per dimension, ideal 1; NEES needs a simulated drive's truth):
      consistency.nav.nis, .nis_nominal, .nis_lwm   GNSS innovations (R_nom / R_lw)
      consistency.nav.nees_pos, .nees_pos_window    horizontal position vs truth
      consistency.nav.nis_all, .nis_in_95_share     every GNSS epoch, rejected ones too
      consistency.nav.rejection_ratio, .reject_run_max   rejections vs the gate's probability
      consistency.nav.nees_pos_in_95_share          share inside the 95 % bound (truth)
      consistency.vse.nees_vy                       v_y vs truth
    (the consistency.nav.* epoch keys are metrics.json's nav.consistency.*, docs/metrics.md)
    '--objective consistency' is abs(log(NEES)) + abs(log(NIS)) (nav) or abs(log(NEES v_y)) (vse).

    \b
    Every drive is replayed on exactly the profile `evade replay` would use for it: the
    defaults, the drive's attached profile.toml, --profile, --set. Its "before" figures are
    that replay (no tuned key changed), so they equal `evade replay`'s. The search starts from
    the first tuning drive's values of the tuned keys and writes one value for all drives; when
    the drives' own profiles give different start values, or differ in other keys (per-drive
    base), a warning names them and the report lists each drive's base. The overlay records
    the bases' fingerprints: `evade replay --profile OUTPUT` warns when it is applied on top
    of a different base (e.g. without the --profile/--set used here, or on another vehicle).
    Stages before the tuned one are replayed once and cached. A drive that fails with its
    own profile is excluded and named in the report. The run is resumable: the trace
    (OUTPUT.trace.jsonl) is read back and its evaluations are not repeated.

    \b
    Writes OUTPUT (an overlay with only the tuned keys, commented), OUTPUT.report.md
    (before/after per drive and on --validate drives) and OUTPUT.trace.png.

    \b
    Example:
      evade tune-covariances d1.mcap d2.mcap d3.mcap --stage nav \\
          --param nav.sigma_pos_lw_m --param nav.sigma_pos_nom_m=0.1:10 --validate d4.mcap -o nav_tuned.toml
    """
    setup = _setup(ctx, drives, stage, params, objective, validation, out_path, profiles, sets)
    search = _search(ctx, setup, method, max_evals, jobs, seed)
    _write_outputs(ctx, setup, search, seed)


@dataclass(frozen=True)
class _Setup:
    """Everything checked before the first replay: the drives and each one's base profile, the
    searched parameters, the objective and where the outputs go."""

    stage: str
    drives: tuple[str, ...]
    validation: tuple[str, ...]
    all_drives: tuple[str, ...]
    profiles: tuple[str, ...]
    sets: tuple[str, ...]
    plist: tuple[Any, ...]
    obj: Objective
    out: Path
    trace_path: Path
    memo: Mapping[tuple, float]
    base_errors: Mapping[str, str]
    starts: Mapping[str, Any]
    fingerprints: Mapping[str, str]


def _setup(ctx: Ctx, drives: Sequence[str], stage: str, params: Sequence[str], objective: str | None,
           validation: Sequence[str], out_path: str, profiles: Sequence[str], sets: Sequence[str]) -> _Setup:
    """Usage errors first (--profile/--set, --param, --objective, -o), then each drive's base."""
    from evade.formats.drive import read_profile_attachment
    from evade.profile import load_profile
    from evade.runner import read_trace
    from evade.tuning import base_fingerprint, check_params, parse_param, start_values

    fallback = load_profile(profiles, sets=sets)   # --profile/--set are usage errors before anything else
    all_drives = list(drives) + list(validation)
    # each drive's base: the profile `evade replay` would use for it
    bases: dict[str, Any] = {}
    base_errors: dict[str, str] = {}
    for d in dict.fromkeys(all_drives):
        try:
            bases[d] = load_profile(profiles, attachment=read_profile_attachment(d), sets=sets)
        except EvadeError as exc:   # unreadable drive or invalid attached profile: excluded, named
            base_errors[d] = str(exc).splitlines()[0]
    ref_drive = next((d for d in drives if d in bases), None)
    base = bases[ref_drive] if ref_drive is not None else fallback
    plist = [parse_param(p, base) for p in params]
    check_params(plist)
    _check_stage(plist, stage)
    tuned_keys = sorted({p.profile_key for p in plist})
    if objective is not None and objective.strip() == "consistency":
        if stage not in CONSISTENCY_OBJECTIVE:
            raise ConfigError(f"--objective consistency: not defined for stage {stage}; "
                              f"write an expression over metric keys")
        objective = CONSISTENCY_OBJECTIVE[stage]
    from evade.tuning import Objective

    obj = Objective(objective or DEFAULT_OBJECTIVE[stage])
    both = sorted(set(drives) & set(validation))
    if both:
        raise ConfigError(f"--validate {both[0]}: also a tuning drive; held-out drives must not be tuned on")
    out = Path(out_path)
    if not out.parent.is_dir():
        raise ConfigError(f"-o {out}: directory {out.parent} does not exist")
    trace_path = out.with_name(out.name + ".trace.jsonl")
    memo = read_trace(trace_path, obj, plist, list(drives))
    if memo:
        diag(ctx, f"resuming: {len(memo)} evaluations read from {trace_path}")
    starts = {d: start_values(bases[d], tuned_keys) for d in all_drives if d in bases}
    fingerprints = {d: base_fingerprint(bases[d], tuned_keys) for d in all_drives if d in bases}
    if ref_drive is not None:
        _warn_bases(ctx, drives, all_drives, ref_drive, bases, starts, fingerprints, tuned_keys)
    return _Setup(stage, tuple(drives), tuple(validation), tuple(all_drives), tuple(profiles), tuple(sets),
                  tuple(plist), obj, out, trace_path, memo, base_errors, starts, fingerprints)


def _warn_bases(ctx: Ctx, drives: Sequence[str], all_drives: Sequence[str], ref_drive: str, bases: Mapping[str, Any],
                starts: Mapping[str, Any], fingerprints: Mapping[str, str], tuned_keys: Sequence[str]) -> None:
    """Warnings when the drives' own profiles give other start values or another base."""
    from evade.tuning import base_differences

    ref_start = starts[ref_drive]
    differ = [d for d in drives if d in starts and starts[d] != ref_start]
    if differ:
        diag(ctx, "warning: the drives' own profiles give different start values for the tuned keys: "
                  + "; ".join(f"{Path(d).name}: {_fmt_vals(starts[d])}" for d in [ref_drive] + differ)
                  + f"; the search starts from {Path(ref_drive).name}'s and the overlay sets one value for all"
                    " of them (each drive's 'before' is its own replay)")
    other = [d for d in all_drives if d in fingerprints and fingerprints[d] != fingerprints[ref_drive]]
    for d in other:
        keys = base_differences(bases[ref_drive], bases[d], tuned_keys)
        diag(ctx, f"warning: {Path(d).name} is replayed on a different base profile than {Path(ref_drive).name} "
                  f"(its attached profile differs in {', '.join(keys[:6])}{' ...' if len(keys) > 6 else ''}); "
                  "each drive keeps its own base, as evade replay does")


def _search(ctx: Ctx, su: _Setup, method: str, max_evals: int, jobs: int, seed: int) -> Any:
    """Replay every drive on its own profile, then search (evade.runner.tune_search, on the
    executor evade batch uses: a process pool with --jobs > 1)."""
    from evade import runner

    drives = runner.TuneDrives(su.drives, su.validation, su.all_drives, su.profiles, su.sets, su.base_errors)
    return runner.tune_search(drives, su.stage, su.plist, su.obj, su.trace_path, method=method, max_evals=max_evals,
                              jobs=jobs, seed=seed, memo=su.memo, say=lambda msg: diag(ctx, msg),
                              progress=lambda start: _TuneProgress(ctx, max_evals, start, su.plist))


def _write_outputs(ctx: Ctx, su: _Setup, se: Any, seed: int) -> None:
    """The overlay, its report and trace plot, and the command's result on stdout."""
    from evade.formats.rundir import write_text
    from evade.tuning import BASE_TAG, overlay_toml, profile_values

    result, plist, obj, out = se.result, su.plist, su.obj, su.out
    best_profile = profile_values(plist, result.best.values)
    start_profile = profile_values(plist, {p.key: p.start for p in plist})
    comments = {}
    for k, v in best_profile.items():
        scale = next((f"; scale factor {result.best.values[p.key]:.4g} on the start vector" for p in plist
                      if p.is_scale and p.profile_key == k), "")
        comments[k] = (f"tuned by evade tune-covariances ({result.method}, {result.evaluations} evaluations, "
                       f"seed {seed}, objective '{obj.expr}' {se.start_objective:.5g} -> {result.best.objective:.5g} "
                       f"over {', '.join(Path(d).name for d in se.good)}); start {_fmt(start_profile[k])}{scale}")
    options = " ".join([f"--profile {p}" for p in su.profiles] + [f"--set {a}" for a in su.sets])
    used_fps = sorted({su.fingerprints[d] for d in se.good if d in su.fingerprints})
    header = [f"{BASE_TAG} {' '.join(used_fps)} (fingerprints of the tuning drives' profiles without the tuned keys:"
              " defaults + attached profile.toml + the options below; evade replay warns on another base)",
              "# tuned with: " + (options + " (give these to evade replay too)" if options else "no --profile/--set")]
    write_text(out, overlay_toml(best_profile, comments, header))
    bases = {d: (su.fingerprints[d], su.starts[d]) for d in su.all_drives if d in su.fingerprints}
    report = _report(su.stage, obj, plist, start_profile, best_profile, result, su.all_drives, su.validation, se.bad,
                     se.before, se.after, bases)
    write_text(out.with_name(out.name + ".report.md"), report)
    _trace_plot(result, out.with_name(out.name + ".trace.png"), obj.expr)
    emit(ctx, {"overlay": str(out), "best": best_profile, "objective_start": se.start_objective,
               "objective": result.best.objective, "evaluations": result.evaluations, "method": result.method,
               "excluded": se.bad,
               "base": {d: {"fingerprint": fp, "start": sv} for d, (fp, sv) in bases.items()},
               "before": {d: obj(r) for d, r in se.before.items() if "error" not in r},
               "after": {d: obj(r) for d, r in se.after.items() if "error" not in r}},
         f"wrote {out}: objective {se.start_objective:.5g} -> {result.best.objective:.5g} after "
         f"{result.evaluations} evaluations" + (f"; excluded {', '.join(se.bad)}" if se.bad else ""))


def _check_stage(plist: Sequence[Any], stage: str) -> None:
    """A key read only by another stage would be tuned for nothing: ConfigError naming it. The
    sections each stage may tune are its Tuning.sections in evade.stages.TABLE; a key of a stage
    before the tuned one is cached, of a stage after it not run."""
    tunings = [s.tuning for s in stage_table.all_stages() if s.tuning is not None]
    order = [t.name for t in tunings]
    owners = {section: t.name for t in tunings for section in t.sections}
    for p in plist:
        owner = owners.get(p.profile_key.partition(".")[0])
        if owner is None or owner == stage:
            continue
        why = ("is replayed once with the base profile and cached" if order.index(owner) < order.index(stage)
               else "is not run")
        raise ConfigError(f"--param {p.key}: has no effect with --stage {stage} (the {owner} stage {why}); "
                          f"use --stage {owner}")


def _fmt_vals(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} = {_fmt(v)}" for k, v in values.items())


def _fmt(v: Any) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else f"{v:.4g}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


class _TuneProgress:
    """Callback of optimise(): a rich bar (evaluations, last and best objective) on an interactive
    stderr, else one line per evaluation (unless -q)."""

    def __init__(self, ctx: Ctx, total: int, start: float, plist: Sequence[Any]) -> None:
        self.ctx, self.total, self.start = ctx, total, start
        self.scale = {p.key for p in plist if p.is_scale}
        self._p = None

    def __enter__(self) -> "_TuneProgress":
        if self.ctx.show_progress:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._p = Progress(TextColumn("tuning"), BarColumn(bar_width=20), MofNCompleteColumn(), TimeElapsedColumn(),
                               TextColumn("{task.fields[info]}"), console=Console(stderr=True))
            self._p.__enter__()
            self._task = self._p.add_task("tuning", total=self.total, info=f"start {self.start:.5g}")
        return self

    def __call__(self, ev: Any, best: Any) -> None:
        info = f"best {best.objective:.5g} (start {self.start:.5g}, last {ev.objective:.5g})"
        if self._p is not None:
            self._p.update(self._task, completed=min(ev.index + 1, self.total), info=info)
            return
        info += " at " + " ".join(f"{k}={'x' if k in self.scale else ''}{v:.4g}" for k, v in best.values.items())
        if self.ctx.verbosity >= 0 and not self.ctx.json:
            click.echo(f"eval {ev.index + 1}/{self.total}: {info}", err=True)

    def __exit__(self, *exc: Any) -> None:
        if self._p is not None:
            self._p.__exit__(*exc)


def _report(stage: str, obj: Objective, plist: Sequence[Any], start: Mapping[str, Any], best: Mapping[str, Any],
            result: Any, all_drives: Sequence[str], validation: Sequence[str], bad: Mapping[str, str],
            before: Mapping[str, dict], after: Mapping[str, dict],
            bases: Mapping[str, tuple[str, Mapping[str, Any]]] | None = None) -> str:
    keys = [] if obj.expr.strip() in obj.keys else list(obj.keys)   # a lone key is the objective column
    lines = [f"# tune-covariances: stage {stage}", "",
             f"objective: `{obj.expr}` (mean over the tuning drives); {result.method}, "
             f"{result.evaluations} evaluations", "", "| parameter | start | tuned |", "|---|---|---|"]
    lines += [f"| {k} | {_fmt(start[k])} | {_fmt(best[k])} |" for k in best]
    head = "".join(f" {k} before | {k} after |" for k in keys)
    lines += ["", f"| drive | set | objective before | objective after |{head}",
              "|---|---|---:|---:|" + "---:|" * (2 * len(keys))]

    def g(r: Mapping[str, Any], k: str) -> str:
        v = r.get(k)
        return "" if v is None else f"{v:.5g}"

    for d in all_drives:
        role = "validation" if d in validation else "tuning"
        if d in bad:
            lines.append(f"| {d} | {role}, excluded | {_cell(bad[d])} | |" + "  |" * (2 * len(keys)))
            continue
        a = after.get(d, {})
        oa = f"{obj(a):.5g}" if "error" not in a and a else _cell(a.get("error", ""))
        cols = "".join(f" {g(before[d], k)} | {g(a, k)} |" for k in keys)
        lines.append(f"| {d} | {role} | {obj(before[d]):.5g} | {oa} |{cols}")
    if bases:
        lines += ["", "Base profile of each drive (what `evade replay` uses: defaults + attached profile.toml + "
                      "--profile + --set; 'before' is its replay, fingerprint without the tuned keys):", "",
                  "| drive | base fingerprint | start values |", "|---|---|---|"]
        lines += [f"| {d} | {fp} | {_cell(_fmt_vals(sv))} |" for d, (fp, sv) in bases.items()]
    if bad:
        lines += ["", "Excluded drives (failed to replay with their own profile, or the objective is undefined):"]
        lines += [f"- {d}: {why}" for d, why in bad.items()]
    return "\n".join(lines) + "\n"


def _trace_plot(result: Any, path: Path, expr: str) -> None:
    from evade.reports.plots import tune_trace

    fig = tune_trace([e.objective for e in result.trace], expr, result.method)   # a Figure of its own (Agg)
    fig.savefig(path, bbox_inches="tight", dpi=100, metadata={"Software": None})
