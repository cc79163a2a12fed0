"""``evade pack SOURCES... -o drive.mcap``: a logger's raw files -> one drive MCAP on GPS time."""

from __future__ import annotations

from pathlib import Path

import click

from evade.cli.common import Ctx, emit, parse_dbc_overrides, pass_ctx, show_runlog
from evade.errors import ConfigError


def _offsets(items: tuple[str, ...]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, _, value = item.rpartition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            name = ""
        if not name.strip():
            raise click.BadParameter(f"{item!r}: expected SOURCE=SECONDS, e.g. trace.blf=-0.137", param_hint="--offset")
    return out


def _formats(items: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for item in items:
        name, _, kind = item.rpartition("=")
        if not name or kind not in ("ubx", "can", "ncom"):
            raise click.BadParameter(f"{item!r}: expected FILE=ubx|can|ncom", param_hint="--format")
        out[Path(name).name] = kind
    return out


def _table(doc: dict) -> str:
    """The clock offsets as a table: one row per estimate, then the offset used per trace."""
    rows = [f"{doc['output']}: time base GPS, log time 0 = GPS {doc['gps_time_at_log_zero_s']} s",
            f"  {'source':<16} {'reference':<16} {'quantity':<26} {'offset_s':>10} {'sigma_ms':>9} {'corr':>6}"]
    for o in doc["clock_offsets"]:
        for p in o["pairs"]:
            if p["offset_s"] is None:
                rows.append(f"  {p['source']:<16} {p['reference']:<16} {p['quantity']:<26} failed: {p['error']}")
            else:
                rows.append(f"  {p['source']:<16} {p['reference']:<16} {p['quantity']:<26} {p['offset_s']:>10.4f} "
                            f"{p['sigma_s'] * 1e3:>9.2f} {p['correlation']:>6.3f}")
        sigma = f"{o['sigma_s'] * 1e3:.2f} ms" if o["sigma_s"] is not None else "-"
        rows.append(f"  {o['source']:<16} offset used {o['offset_s']:+.4f} s (sigma {sigma}, {o['method']})")
    rows.append("channels: " + ", ".join(f"{t} {n}" for t, n in doc["channels"].items()))
    return "\n".join(rows)


@click.command("pack")
@click.argument("sources", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The drive MCAP to write.")
@click.option("--dbc", "dbcs", multiple=True, metavar="BUS=FILE", help="The DBC of a CAN bus (repeatable, one per bus).")
@click.option("--bus", "buses", multiple=True, metavar="FILE[:CHANNEL]=BUS",
              help="The bus of a CAN file, or of one channel of it (as the file names it: 1, 2 in .blf/.asc/.trc, "
                   "can0 in candump); default: the file's stem when it names a --dbc bus, or the only --dbc bus.")
@click.option("--profile", "profile", type=click.Path(exists=True, dir_okay=False),
              help="Vehicle profile (its [signals] decode the CAN quantities the clocks are aligned on); attached.")
@click.option("--offset", "offsets", multiple=True, metavar="SOURCE=SECONDS",
              help="Fix the clock offset of a CAN file by hand (added to its times on GPS time; no estimate).")
@click.option("--pps", "pps", metavar="FILE[:SOURCE]",
              help="Time-pulse/event log: one edge time [s] per line on the clock of CAN file SOURCE; each edge is "
                   "a whole GPS second (exact alignment of that file; the edges become /gnss/pps).")
@click.option("--format", "formats", multiple=True, metavar="FILE=KIND",
              help="Override the detected format of a file: ubx, can or ncom.")
@click.option("--max-offset", "max_lag_s", default=2.0, show_default=True, type=click.FloatRange(min=0.01),
              metavar="SECONDS",
              help="Largest residual clock offset [s] the cross-correlation searches.")
@click.option("--force", is_flag=True, help="Replace OUTPUT if it exists.")
@pass_ctx
def pack(ctx: Ctx, sources: tuple[str, ...], output: str, dbcs: tuple[str, ...], buses: tuple[str, ...],
         profile: str | None, offsets: tuple[str, ...], pps: str | None, formats: tuple[str, ...], max_lag_s: float,
         force: bool) -> None:
    """Assemble a drive MCAP in evade's layout from a logger's raw files.

    \b
    SOURCES: u-blox captures (.ubx, a bare byte stream), CAN logs (Vector .blf/.asc, PCAN .trc,
    candump -L .log; several channels per file with --bus), an OxTS NCOM log (.ncom). The drive is
    written on GPS time: UBX chunks at their epoch's NAV-PVT time, NCOM packets at their GPS time;
    each CAN file from its absolute clock (UTC -> GPS with the leap seconds), then the residual
    offset estimated by cross-correlation (yaw rate and f_x vs the NCOM, rear wheel speed vs the
    GNSS speed) and reported with its sigma and correlation; --offset fixes one by hand. The DBCs
    and the profile are attached, the source files' sha256 and the offsets are in the metadata
    record evade.drive. Nothing is written when anything fails.

    \b
    Examples:
      evade pack gnss.ubx rt3003.ncom drive.blf testrig.asc -o drive.mcap \\
          --dbc imu=imu.dbc --dbc vehicle=vehicle.dbc --dbc testrig=testrig.dbc \\
          --bus drive.blf:1=imu --bus drive.blf:2=vehicle --profile car.toml \\
          --offset testrig.asc=0
      evade pack gnss.ubx rt3003.ncom imu.blf -o drive.mcap --dbc imu=imu.dbc --pps pulses.txt:imu.blf
    """
    from evade.formats.pack import PackRequest, pack_drive, parse_bus_option

    pps_path, pps_source = None, None
    if pps:
        p, _, src = pps.rpartition(":") if ":" in pps and not Path(pps).exists() else (pps, "", "")
        pps_path, pps_source = Path(p), src or None
        if not pps_path.is_file():
            raise ConfigError(f"--pps {pps}: no such file")
    req = PackRequest(sources=tuple(Path(s) for s in sources), output=Path(output),
                      dbcs={b: Path(f) for b, f in parse_dbc_overrides(dbcs, file_names=True).items()},
                      buses=tuple(parse_bus_option(b) for b in buses), profile=Path(profile) if profile else None,
                      offsets=_offsets(offsets), pps=pps_path, pps_source=pps_source, formats=_formats(formats),
                      max_lag_s=max_lag_s, force=force)
    res = pack_drive(req)
    doc = res.as_dict()
    emit(ctx, doc, _table(doc))
    show_runlog(ctx, res.log)
