"""``evade batch``: replay an archive of drives, with gates, baselines, JUnit, cache and Dask."""

from __future__ import annotations

import os
import sys

import click

from evade import stages as stage_table
from evade.cli.common import Ctx, emit, pass_ctx
from evade.errors import BatchPartialFailure, GateFailure


@click.command("batch")
@click.argument("inputs", nargs=-1, required=True)
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False), help="Batch output directory.")
@click.option("--gates", "gates_file", type=click.Path(dir_okay=False), help="gates.toml with metric thresholds.")
@click.option("--baseline", type=click.Path(dir_okay=False), help="summary.json of an earlier batch to compare against.")
@click.option("--update-baseline", is_flag=True, help="Write this batch's summary as the new --baseline file.")
@click.option("--junit", type=click.Path(dir_okay=False), help="Write JUnit XML (one testsuite per drive).")
@click.option("--jobs", "-j", default=1, show_default=True, help="Local worker processes.")
@click.option("--scheduler", envvar="DASK_SCHEDULER_ADDRESS", default=None,
              help="Dask scheduler address (tcp://host:8786); also DASK_SCHEDULER_ADDRESS.")
@click.option("--local-cluster", type=int, default=None, help="Start a Dask LocalCluster with N worker processes.")
@click.option("--profile", "profiles", multiple=True, type=click.Path(dir_okay=False), help="Profile/overlay for every drive.")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE", help="Override one profile key.")
@click.option("--stages", default=",".join(stage_table.names()), show_default=True,
              help=f"Stages to replay, some of {', '.join(stage_table.names())}.")
@click.option("--force", is_flag=True, help="Ignore the cache and replay every drive.")
@click.option("--report/--no-report", default=False, show_default=True, help="Write each run's report too.")
@pass_ctx
def batch(ctx: Ctx, inputs: tuple[str, ...], out_dir: str, gates_file: str | None, baseline: str | None,
          update_baseline: bool, junit: str | None, jobs: int, scheduler: str | None, local_cluster: int | None,
          profiles: tuple[str, ...], sets: tuple[str, ...], stages: str, force: bool, report: bool) -> None:
    """Replay every drive of INPUTS (files, directories, globs) into OUTPUT/runs/<drive>/.

    \b
    Writes summary.parquet/.md/.json (one row per drive: every metric of docs/metrics.md,
    status, error) and run.json (evade version, input hashes, profile hash, times, exit status).
    Unchanged drives (same input hash, effective profile and evade version) are served from
    their run directory; --force replays them anyway.

    \b
    gates.toml:
      gates = ["nav.pos_hor.max <= 0.5", "vse.vy.rmse <= 0.15", "control.dy.max <= 0.4"]
      [baseline]
      rel_tol = 0.10               # allowed regression against --baseline, per key overridable
      "nav.pos_hor.rmse" = 0.05

    \b
    Exit codes: 0 all pass, 2 bad arguments/gates/scheduler (before any work),
                3 a gate failed, 4 a drive could not be replayed (its row says why).

    \b
    Examples:
      evade batch archive/ -o out --gates gates.toml --junit junit.xml -j 2
      evade batch 'archive/**/*.mcap' -o out --scheduler tcp://dask:8786
    """
    from evade.cli.jobs import parse_stages
    from evade.runner import batch as run_batch

    stage_list = parse_stages(stages)
    live = ctx.show_progress and not os.environ.get("CI")
    display = _Display(ctx, live)
    try:
        res = run_batch(inputs, out_dir, profile=profiles, sets=sets, stages=stage_list, gates=gates_file,
                        baseline=baseline, update_baseline=update_baseline, junit=junit, jobs=jobs,
                        scheduler=scheduler, local_cluster=local_cluster, force=force, report=report,
                        on_start=display.start, on_row=display.add, command_line=" ".join(["evade"] + sys.argv[1:]))
    finally:
        display.close()
    _finish(ctx, res)


class _Display:
    """Each finished drive on stderr: a live table on an interactive terminal (outside CI), else
    one line per drive with its failed checks."""

    def __init__(self, ctx: Ctx, live: bool) -> None:
        self.ctx, self.live = ctx, live
        self.table: _LiveTable | None = None
        self.rows: list[dict] = []

    def start(self, total: int) -> None:
        if self.live:
            self.table = _LiveTable(total)

    def add(self, row: dict, total: int) -> None:
        self.rows.append(row)
        if self.table is not None:
            self.table.add(row)
        elif self.ctx.verbosity >= 0:
            head = (f"[{len(self.rows)}/{total}] {row['name']}: {row['status']}"
                    f"{' (cached)' if row.get('cached') else ''} {row['seconds']:.1f} s")
            if row.get("gate_failures"):
                n = len(row["gate_failures"])
                click.echo(f"{head} - {n} check{'s' if n != 1 else ''} failed:", err=True)
                for msg in row["gate_failures"]:
                    click.echo(f"  {msg}", err=True)
            else:
                click.echo(f"{head}{' - ' + row['error'] if row['error'] else ''}", err=True)

    def close(self) -> None:
        if self.table is not None:
            self.table.close()
            for row in self.rows:   # the live table shows no messages: the failed checks once, one per line
                for msg in row.get("gate_failures") or []:
                    click.echo(f"{row['name']}: {msg}", err=True)


def _finish(ctx: Ctx, res) -> None:  # noqa: ANN001 - evade.runner.BatchResult
    """The batch's line on stdout, and its exit status as the error the CLI maps to 3 or 4."""
    rows, failed, gated, out = res.rows, res.failed, res.gate_failed, res.out_dir
    emit(ctx, {"output": str(out), "drives": len(rows), "failed": len(failed), "gate_failed": len(gated),
               "cached": res.cached, "exit_status": res.exit_status},
         f"{len(rows)} drives: {len(rows) - len(failed) - len(gated)} passed, {len(gated)} failed gates, "
         f"{len(failed)} could not be replayed ({res.cached} from cache); see {out / 'summary.md'}")
    if failed:
        raise BatchPartialFailure(f"{len(failed)} of {len(rows)} drives could not be replayed: "
                                  + ", ".join(r["name"] for r in failed))
    if gated:
        n_checks = sum(len(r.get("gate_failures") or [1]) for r in gated)
        names = ", ".join(r["name"] for r in gated[:5]) + (f" and {len(gated) - 5} more" if len(gated) > 5 else "")
        raise GateFailure(f"{n_checks} gate check(s) failed on {len(gated)} of {len(rows)} drive(s) ({names}); "
                          f"see {out / 'summary.md'}")


class _LiveTable:
    def __init__(self, total: int) -> None:
        from rich.console import Console
        from rich.live import Live
        from rich.table import Table

        self.total = total
        self.rows: list[dict] = []
        self._Table = Table
        self.live = Live(self._render(), console=Console(stderr=True), refresh_per_second=4)
        self.live.__enter__()

    def _render(self):
        t = self._Table(title=f"evade batch: {len(self.rows)}/{self.total}")
        for c in ("drive", "status", "pos_hor.max", "vy.rmse", "dy.max", "s"):
            t.add_column(c)
        for r in self.rows[-20:]:
            m = r.get("metrics") or {}
            f = lambda k: "–" if m.get(k) is None else f"{m[k]:.3f}"  # noqa: E731
            t.add_row(r["name"], r["status"] + (" (cache)" if r.get("cached") else ""), f("nav.pos_hor.max"),
                      f("vse.vy.rmse"), f("control.dy.max"), f"{r['seconds']:.1f}")
        return t

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self.live.update(self._render())

    def close(self) -> None:
        self.live.__exit__(None, None, None)
