"""``evade report RUN [RUN...]``: thesis-style tables and figures for replayed drives."""

from __future__ import annotations

from pathlib import Path

import click

from evade.cli.common import Ctx, emit, pass_ctx


@click.command("report")
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Where to write (default: the run directory for one run, ./report for several).")
@click.option("--no-plots", is_flag=True, help="Tables only (faster).")
@pass_ctx
def report(ctx: Ctx, runs: tuple[str, ...], out_dir: str | None, no_plots: bool) -> None:
    """Write report.md, a self-contained report.html, CSV/JSON tables and PNG figures.

    \b
    One RUN: the thesis' Table 3.1 (navigation), the state-estimation and Table 6.3 (control)
    tables against the reference sensors, and the figures of ch. 3, 4 and 6 for that drive.
    Several RUNs (e.g. LWM vs DR, adaptive vs nominal, two evade versions): the same tables
    side by side and overlaid plots. A run from an older evade or with a stage missing is
    reported for what it has, and the report says what is missing.

    \b
    Examples:
      evade report runs/dlc
      evade report runs/lwm runs/dr -o compare/
    """
    paths = [Path(r) for r in runs]
    out = Path(out_dir) if out_dir else (paths[0] if len(paths) == 1 else Path("report"))
    from evade.reports.report import write_report

    res = write_report(paths, out, plots_enabled=not no_plots)
    emit(ctx, res, "\n".join([f"wrote {out / w}" for w in res["written"] if w.startswith("report")] +
                              [f"missing: {m}" for m in res["missing"]]))
