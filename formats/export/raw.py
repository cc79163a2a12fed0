"""``evade export DRIVE --to raw``: an evade drive as the files a test vehicle's loggers leave.

============== ===============================================================================
``gnss.ubx``   the receiver's serial byte stream, the drive's ``/gnss/ubx`` chunks concatenated
               (a u-center / str2str capture: no arrival times)
``can.blf``    one CAN trace with one channel per bus (buses in name order; or ``<bus>.blf`` per
               bus), ``.asc``, ``.trc`` or candump ``.log`` selectable, stamped with the CAN
               logger's wall clock: the GPS time of the frame as UTC plus ``clock_offset_s``
               (:mod:`.clock`)
``rt3003.ncom`` the OxTS packets (they carry their own GPS time)
``<bus>.dbc``  the drive's DBC attachments; ``profile.toml``; ``truth.parquet`` (simulated drives:
               with ``gps_time_s``, seconds since 1980-01-06 on the GPS scale, to re-time it)
``pps.txt``    only with ``with_pps``: the time-pulse edges on the CAN logger clock
``export.json`` what was written, the clock offset applied, the channel of each bus, and the
               ``evade pack`` command line that assembles the files into a drive again
============== ===============================================================================
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from evade.errors import DataError
from evade.formats.export.can_trace import TraceBus, channel_label, check_kind, write_trace
from evade.formats.export.clock import NS_PER_S, WallClock, wall_clock
from evade.formats.export.output import atomic_path, check_target
from evade.formats.export.source import DrivePayloads, read_payloads
from evade.formats.outdir import safe_file_name

FORMAT_VERSION = 1
CAN_LAYOUTS = ("single", "per-bus")
UBX_FILE, NCOM_FILE, PPS_FILE, MANIFEST = "gnss.ubx", "rt3003.ncom", "pps.txt", "export.json"


@dataclasses.dataclass(frozen=True)
class RawExportOptions:
    clock_offset_s: float = 0.0     # CAN logger wall clock - UTC [s]
    can_format: str = ".blf"        # ".blf" | ".asc" | ".trc" | ".log"
    can_layout: str = "single"      # one trace can.blf with one channel per bus (one logger, one clock),
                                    # or "per-bus": <bus>.blf each
    with_pps: bool = False          # write pps.txt (time-pulse edges on the CAN logger clock)
    force: bool = False             # replace an existing OUT


@dataclasses.dataclass(frozen=True)
class ExportResult:
    out: Path
    manifest: dict[str, Any]        # the content of export.json (raw) or of the bag's evade.export record

    @property
    def files(self) -> dict[str, dict[str, Any]]:
        return self.manifest.get("files", {})


def ns_text(ns: int) -> str:
    """int ns since the Unix epoch as exact decimal seconds ('1380715184.007963664')."""
    return f"{ns // NS_PER_S}.{ns % NS_PER_S:09d}"


def _write_can(tmp: Path, out: Path, payloads: DrivePayloads, clock: WallClock, opts: RawExportOptions,
               dbcs: set[str]) -> dict[str, dict[str, Any]]:
    kind = check_kind(opts.can_format)
    buses = [TraceBus(bus=bus, frames=fr, t_wall_s=clock.unix_s(fr.t), channel=k if opts.can_layout == "single" else 0)
             for k, (bus, fr) in enumerate(sorted(payloads.can.items()))]
    # file names from bus names (topics of the drive): plain names inside the output (formats.outdir)
    groups = ([(f"can{kind}", buses)] if opts.can_layout == "single"
              else [(safe_file_name(f"{b.bus}{kind}"), [b]) for b in buses])
    files: dict[str, dict[str, Any]] = {}
    for name, group in groups:
        if not any(len(b.frames.t) for b in group):
            continue
        n = write_trace(tmp / name, kind, group, shown_path=out / name)
        first = min(float(b.t_wall_s[0]) for b in group if len(b.t_wall_s))
        files[name] = {
            "what": "CAN trace on the CAN logger's wall clock (UTC + clock offset)", "frames": n,
            "first_frame_unix_s": first,
            "buses": {b.bus: {"channel": channel_label(kind, b.channel), "frames": int(len(b.frames.t)),
                              "dbc": safe_file_name(f"{b.bus}.dbc") if f"{b.bus}.dbc" in dbcs else None}
                          for b in group}}
    return files


def _truth_bytes(truth: Any, clock: WallClock) -> bytes:
    """truth.parquet with ``gps_time_s`` (GPS seconds since 1980-01-06 of its logger times ``t``)."""
    import pyarrow as pa

    from evade.formats.parquet import table_bytes

    df = truth.copy()
    df["gps_time_s"] = clock.gps_seconds(df["t"].to_numpy(np.float64))
    return table_bytes(pa.Table.from_pandas(df, preserve_index=False))


def _write_pps(path: Path, pps_t: np.ndarray, clock: WallClock) -> dict[str, Any]:
    ns = clock.utc_ns(pps_t) if len(pps_t) else np.empty(0, np.int64)
    lines = ["# evade export: the GNSS receiver's time-pulse edges as the CAN logger stamped them",
             f"# Unix seconds on the CAN logger clock (UTC {clock.offset_s:+.6f} s), one edge per line"]
    path.write_text("\n".join(lines + [ns_text(int(v)) for v in ns]) + "\n", encoding="ascii")
    return {"what": "time-pulse edges on the CAN logger clock [Unix s]", "edges": int(len(ns))}


def _write_attachments(tmp: Path, payloads: DrivePayloads, drive: Any, clock: WallClock) -> dict[str, dict[str, Any]]:
    files: dict[str, dict[str, Any]] = {}
    for name, data in sorted(payloads.attachments.items()):
        if name.endswith(".dbc") or name == "profile.toml":
            name = safe_file_name(name)   # an attachment's name from the drive: never a path out of tmp
            (tmp / name).write_bytes(data)
            files[name] = {"what": "DBC of bus " + name[:-4] if name.endswith(".dbc") else "vehicle profile",
                           "bytes": len(data)}
    if drive.truth is not None and len(drive.truth):
        (tmp / "truth.parquet").write_bytes(_truth_bytes(drive.truth, clock))
        files["truth.parquet"] = {"what": "the simulated plant's true states: t on the drive's logger clock, "
                                          "gps_time_s = GPS seconds since 1980-01-06", "rows": int(len(drive.truth))}
    return files


def pack_command(files: dict[str, dict[str, Any]], with_pps: bool) -> list[str]:
    """The ``evade pack`` arguments that assemble the exported files into a drive ``drive.mcap``."""
    traces = [n for n, f in files.items() if "buses" in f]
    args = ["evade", "pack", *[n for n in (UBX_FILE, NCOM_FILE) if n in files], *traces, "-o", "drive.mcap"]
    for name in traces:
        for bus, b in files[name]["buses"].items():
            if b["dbc"]:
                args += ["--dbc", f"{bus}={b['dbc']}"]
            if len(files[name]["buses"]) > 1:
                args += ["--bus", f"{name}:{b['channel']}={bus}"]
    if "profile.toml" in files:
        args += ["--profile", "profile.toml"]
    if with_pps and traces:
        args += ["--pps", f"{PPS_FILE}:{traces[0]}"]
    return args


def _manifest(path: Path, clock: WallClock, opts: RawExportOptions, files: dict[str, dict[str, Any]],
              payloads: DrivePayloads) -> dict[str, Any]:
    return {
        "evade_export": FORMAT_VERSION, "to": "raw", "source": str(path),
        "source_metadata": payloads.metadata.get("evade.drive", {}),
        "clock": {"offset_s": clock.offset_s, "leap_s": clock.leap_s,
                  "definition": "CAN trace (and pps.txt) times = UTC of the record's GPS time + offset_s; "
                                "UTC = GPS - leap_s. gnss.ubx and rt3003.ncom carry GPS time only."},
        "can_format": check_kind(opts.can_format), "can_layout": opts.can_layout, "pps": opts.with_pps,
        "files": files, "pack_command": pack_command(files, opts.with_pps),
    }


def export_raw(path: str | Path, out: str | Path, options: RawExportOptions = RawExportOptions()) -> ExportResult:
    """Write the evade drive ``path`` as a logger's raw files into the directory ``out`` (module
    docstring), atomically; ConfigError when ``out`` exists without ``options.force``."""
    from evade.formats.drive import open_drive

    path, out = Path(path), Path(out)
    if options.can_layout not in CAN_LAYOUTS:
        raise DataError(f"CAN layout {options.can_layout!r}: expected one of {', '.join(CAN_LAYOUTS)}")
    check_kind(options.can_format)
    check_target(out, options.force)
    drive = open_drive(path, tables=())
    clock = wall_clock(drive, options.clock_offset_s)
    payloads = read_payloads(path)
    with atomic_path(out, options.force, directory=True) as tmp:
        files: dict[str, dict[str, Any]] = {}
        if payloads.ubx:
            data = b"".join(c for _, c in payloads.ubx)
            (tmp / UBX_FILE).write_bytes(data)
            files[UBX_FILE] = {"what": "UBX byte stream of the GNSS receiver (no arrival times)", "bytes": len(data)}
        dbcs = {n for n in payloads.attachments if n.endswith(".dbc")}
        files.update(_write_can(tmp, out, payloads, clock, options, dbcs))
        if payloads.ncom:
            data = b"".join(c for _, c in payloads.ncom)
            (tmp / NCOM_FILE).write_bytes(data)
            files[NCOM_FILE] = {"what": "OxTS RT3003 NCOM packets (GPS time inside)", "bytes": len(data)}
        if options.with_pps:
            files[PPS_FILE] = _write_pps(tmp / PPS_FILE, payloads.pps_t, clock)
        files.update(_write_attachments(tmp, payloads, drive, clock))
        manifest = _manifest(path, clock, options, files, payloads)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return ExportResult(out=out, manifest=manifest)
