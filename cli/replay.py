"""``evade replay DRIVE -o RUN``: the thesis pipeline replayed offline on one drive."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from evade import stages as stage_table
from evade.cli.common import Ctx, drive_options, emit, parse_dbc_overrides, pass_ctx, progress, show_runlog

NAVIGATION_KINDS = ("filter", "reference")
REFERENCE_KINDS = ("auto", "oxts", "correvit", "gnss")


def _table_set(key: str, value: str) -> str:
    path = Path(value)
    if not path.is_file():
        raise click.BadParameter(f"{value}: neither one of the names nor a file (a Parquet or CSV table)",
                                 param_hint=f"--{key}")
    return f"replay.{key}_table={json.dumps(str(path.resolve()))}"


def source_sets(navigation: str | None, reference: str | None) -> tuple[str, ...]:
    """--navigation / --reference as profile assignments: a name sets replay.navigation /
    replay.reference, a file sets "external" and the table's absolute path."""
    out: list[str] = []
    for key, value, kinds in (("navigation", navigation, NAVIGATION_KINDS), ("reference", reference, REFERENCE_KINDS)):
        if value is None:
            continue
        if value in kinds:
            out.append(f"replay.{key}={value}")
        else:
            out += [f"replay.{key}=external", _table_set(key, value)]
    return tuple(out)


@click.command("replay")
@click.argument("drive", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Run directory to write (default: runs/<drive name>).")
@click.option("--stages", default=",".join(stage_table.names()), show_default=True,
              help=f"Comma-separated stages to run, some of {', '.join(stage_table.names())}; later stages need the "
                   "earlier ones.")
@click.option("--no-report", is_flag=True, help="Do not write report.md/report.html and plots.")
@click.option("--navigation", "navigation", default=None, metavar="NAME|FILE",
              help="What the state estimator and the MPC read: filter (the navigation filter), reference (the "
                   "drive's OxTS) or an external table FILE (Parquet/CSV, columns in docs/vse.md); sets "
                   "replay.navigation (and replay.navigation_table).")
@click.option("--reference", "reference", default=None, metavar="NAME|FILE",
              help="What the errors are computed against: auto, oxts, correvit, gnss (a second receiver on "
                   "/gnss/ubx_reference) or an external table FILE; sets replay.reference (and "
                   "replay.reference_table).")
@click.option("--check-covariance", is_flag=True,
              help="Check every step's covariance of the navigation filter and the state estimator (finite, "
                   "symmetric, positive definite) and stop at the first that fails; sets "
                   "debug.check_covariance=true. Slower; for debugging.")
@drive_options
@pass_ctx
def replay(ctx: Ctx, drive: str, out_dir: str | None, stages: str, no_report: bool, navigation: str | None,
           reference: str | None, check_covariance: bool, dbcs: tuple[str, ...], profiles: tuple[str, ...],
           sets: tuple[str, ...]) -> None:
    """Replay navigation filter -> vehicle state estimator -> MPC on DRIVE, open loop.

    \b
    Writes the run directory: nav.parquet, vse.parquet, control.parquet, metrics.json (every
    figure of the report, keys in docs/metrics.md), run.toml (effective profile, evade version,
    input hash, command line), run.log, and report.md / report.html with plots unless --no-report.
    The reference is the OxTS solution (and the simulator's truth on simulated drives) over the
    manoeuvre window. With --set nav.smoother=rts, nav.parquet is the offline RTS-smoothed
    solution and nav_causal.parquet the causal one the estimator and the MPC read.

    \b
    Re-running into an existing run directory replaces the earlier run: the files evade
    writes there (tables, reference_*.parquet, metrics.json, run.*, report and its plots,
    cache.json) are removed before the new run is written, so nothing stale is left (e.g.
    the old report after --no-report). Files evade did not write are kept and named in a
    warning. The directory is only touched once the replay has succeeded.

    \b
    Before any stage runs, every car-specific profile value the requested stages read and the
    profile leaves unset (nan, as `evade profile init --from` writes them) is named, one line
    each, and the replay stops (exit 2, nothing written); a stage that does not read it runs.

    \b
    DRIVE may be a ROS 2 bag (MCAP, cdr) with sensor_msgs/msg/Imu, NavSatFix (+ a
    TwistWithCovarianceStamped velocity) or ublox_msgs/msg/NavPVT, can_msgs/msg/Frame per bus
    and oxts_msgs/msg/Ncom: the profile's [channels.topics] says which topic feeds what (`evade
    info` shows it), --dbc BUS=FILE gives each bus its DBC. A drive with no IMU data is one
    error line (exit 2), nothing written.

    \b
    Examples:
      evade replay sample_logs/dlc_manual_1g.mcap -o runs/dlc
      evade replay drive.mcap -o runs/dr --set nav.maneuver_mode=dr
      evade replay drive.mcap -o runs/na --set vse.adaptive=false --stages nav,vse
      evade replay drive.mcap -o runs/rts --set nav.smoother=rts
      evade replay drive.mcap -o runs/dbg --check-covariance
      evade replay drive.mcap -o runs/ins --navigation ins.parquet --stages vse,control
      evade replay drive.mcap -o runs/ox --navigation reference
      evade replay drive.mcap -o runs/rtk --reference gnss
      evade replay bag.mcap --profile car.toml --dbc vehicle=vehicle.dbc -o runs/bag

    \b
    --navigation reference|FILE feeds the estimator and the MPC from the OxTS or from your own
    INS table instead of the navigation filter (which then runs only when its stage is asked
    for: leave nav out of --stages to skip it); metrics.json names the source
    (navigation_source) and the reference the errors are computed against (reference_source).
    """
    from evade.cli.jobs import parse_stages
    from evade.runner import replay as replay_run

    stage_list = parse_stages(stages)
    sets = tuple(sets) + source_sets(navigation, reference) + (("debug.check_covariance=true",) if check_covariance else ())
    out = Path(out_dir) if out_dir else Path("runs") / Path(drive).stem

    with progress(ctx, "replaying") as bar:
        run = replay_run(drive, profiles, stage_list, out, sets=sets, dbc=parse_dbc_overrides(dbcs),
                         report=not no_report, command_line=" ".join(["evade"] + sys.argv[1:]), progress=bar)
    metrics, log = run.metrics, run.log
    from evade.reports.tables import summary_lines

    emit(ctx, {"run": str(out), "metrics": {k: metrics.get(k) for k in ("window", "nav", "vse", "control")}},
         "\n".join([f"run directory: {out}"] + summary_lines(metrics)))
    show_runlog(ctx, log)
