"""``evade export DRIVE --to raw|ros2 -o OUT``: an evade drive as a real car's files."""

from __future__ import annotations

from pathlib import Path

import click

from evade.cli.common import Ctx, emit, pass_ctx

_CAN_FORMATS = ("blf", "asc", "trc", "log")


def _summary(result) -> str:  # noqa: ANN001 - an evade.formats.export.ExportResult
    m = result.manifest
    lines = [f"wrote {result.out} ({m['to']}, clock offset {m['clock']['offset_s']:+.6f} s, "
             f"leap seconds {m['clock']['leap_s']})"]
    if m["to"] == "raw":
        for name, what in m["files"].items():
            n = what.get("frames", what.get("bytes", what.get("rows", what.get("edges", ""))))
            unit = ("frames" if "frames" in what else "bytes" if "bytes" in what else
                    "rows" if "rows" in what else "edges")
            buses = ", ".join(f"{b} on channel {v['channel']}" for b, v in what.get("buses", {}).items())
            lines.append(f"  {name:16s} {n:>8} {unit}" + (f"  ({buses})" if buses else ""))
        lines.append("to pack them into a drive again: cd " + str(result.out) + " && " + " ".join(m["pack_command"]))
    else:
        for topic, what in m["topics"].items():
            lines.append(f"  {topic:22s} {what['messages']:>7} msgs  {what['type']}")
        if m["attachments"]:
            lines.append("  attachments: " + ", ".join(m["attachments"]))
    return "\n".join(lines)


@click.command("export")
@click.argument("drive", type=click.Path(exists=True, dir_okay=False))
@click.option("--to", "to", type=click.Choice(["raw", "ros2"]), required=True,
              help="raw: a directory of logger files; ros2: one ROS 2 bag (.mcap, cdr).")
@click.option("-o", "--output", required=True, type=click.Path(),
              help="The directory (raw) or .mcap file (ros2) to write.")
@click.option("--clock-offset", type=float, default=0.0, show_default=True, metavar="S",
              help="Error of the logger's wall clock: CAN/ROS times = UTC of the GPS time + S [s].")
@click.option("--can-format", type=click.Choice(_CAN_FORMATS), default="blf", show_default=True,
              help="raw: CAN trace format (Vector BLF/ASC, PCAN TRC, candump -L .log).")
@click.option("--can-layout", type=click.Choice(["single", "per-bus"]), default="single", show_default=True,
              help="raw: one trace can.blf with one channel per bus (one logger, one clock), or <bus>.blf each.")
@click.option("--with-pps", is_flag=True,
              help="raw: also pps.txt, the time-pulse edges on the CAN logger clock (many cars log none).")
@click.option("--with-ubx", is_flag=True, help="ros2: also the raw UBX byte stream on /ublox/ubx.")
@click.option("--gnss-from", type=click.Choice(["navpvt", "navsatfix", "ubx"]), default="navpvt", show_default=True,
              help="ros2: the GNSS topics the attached profile feeds evade's gnss table from (the others "
                   "ignored: the bag carries the fix several ways, as the u-blox driver publishes it).")
@click.option("--no-attach", is_flag=True,
              help="ros2: attach no DBC, profile.toml or truth.parquet (a bag as ROS 2 records it).")
@click.option("--force", is_flag=True, help="Replace an existing OUTPUT.")
@pass_ctx
def export(ctx: Ctx, drive: str, to: str, output: str, clock_offset: float, can_format: str, can_layout: str,
           with_pps: bool, with_ubx: bool, gnss_from: str, no_attach: bool, force: bool) -> None:
    """Write the evade DRIVE as the files a real test vehicle produces.

    \b
    --to raw   a logger's directory: gnss.ubx (the receiver's byte stream, no arrival
               times), can.blf (one channel per bus) stamped with the CAN logger's wall
               clock (UTC of the GPS time + --clock-offset), rt3003.ncom, <bus>.dbc,
               profile.toml, truth.parquet, pps.txt with --with-pps, export.json (with
               the `evade pack` command that assembles the files again).
    --to ros2  a ROS 2 bag: /imu/data (sensor_msgs/Imu, FLU), /ublox/fix (NavSatFix),
               /ublox/fix_velocity (TwistWithCovarianceStamped, ENU), /ublox/navpvt,
               /can/<bus> (can_msgs/Frame), /oxts/ncom; GNSS stamped at arrival.

    \b
    Examples:
      evade export sample_logs/dlc_manual_1g.mcap --to raw -o car/ --clock-offset 0.037
      evade export sample_logs/dlc_manual_1g.mcap --to raw -o car_asc/ --can-format asc --with-pps
      evade export sample_logs/dlc_manual_1g.mcap --to ros2 -o bag.mcap --clock-offset 0.02

    Written atomically; an existing OUTPUT is kept (usage error, exit 2) unless --force.
    """
    from evade.formats.export import RawExportOptions, Ros2ExportOptions, export_raw, export_ros2

    if to == "raw":
        if with_ubx or no_attach or gnss_from != "navpvt":
            raise click.UsageError("--with-ubx, --gnss-from and --no-attach are options of --to ros2")
        result = export_raw(drive, Path(output), RawExportOptions(
            clock_offset_s=clock_offset, can_format=f".{can_format}", can_layout=can_layout, with_pps=with_pps,
            force=force))
    else:
        if with_pps or can_format != "blf" or can_layout != "single":
            raise click.UsageError("--with-pps, --can-format and --can-layout are options of --to raw")
        result = export_ros2(drive, Path(output), Ros2ExportOptions(
            clock_offset_s=clock_offset, with_ubx=with_ubx, gnss_from=gnss_from, attach=not no_attach, force=force))
    emit(ctx, {"output": str(result.out), **result.manifest}, _summary(result))
