"""CAN frames -> a logger's trace file through python-can's writers: Vector BLF (``can.BLFWriter``)
and ASC (``can.ASCWriter``), PCAN TRC (``can.TRCWriter``), candump -L (``can.CanutilsLogWriter``).

The frames carry the logger's wall clock (Unix seconds, :mod:`evade.formats.export.clock`). What
each format keeps of it: BLF the start (ms) in its header and every frame in ns after it, exact;
TRC the start in days since 1899-12-30 and µs offsets; candump the absolute time in µs; ASC the
start of its trigger block as a local date to the ms and µs offsets. python-can 4.6 writes that
date's milliseconds without their leading zeros (``11:59:44.7`` for 44.007 s), so its own reader
would place the trace up to a second off; the trigger block is therefore started on the whole
second before the first frame (an event line says so), which every reader reads right.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from pathlib import Path
from typing import Any

import numpy as np

from evade.errors import ConfigError
from evade.formats import can as can_fmt

# trace suffix -> python-can writer class name
WRITERS = {".blf": "BLFWriter", ".asc": "ASCWriter", ".trc": "TRCWriter", ".log": "CanutilsLogWriter"}
ASC_START_EVENT = "evade export: trigger block starts on the whole second before the first frame"


@dataclasses.dataclass(frozen=True)
class TraceBus:
    """One bus of a trace: its frames, their wall-clock times [Unix s] and the channel index the
    python-can messages carry (0-based; BLF/ASC/TRC write it + 1, candump as ``can<index>``)."""

    bus: str
    frames: can_fmt.Frames
    t_wall_s: np.ndarray
    channel: int = 0


def channel_label(kind: str, channel: int) -> str:
    """The channel as the trace file names it (what ``evade pack`` is told to map to a bus)."""
    return f"can{channel}" if kind == ".log" else str(channel + 1)


def check_kind(kind: str) -> str:
    k = kind if kind.startswith(".") else f".{kind}"
    k = k.lower()
    if k not in WRITERS:
        raise ConfigError(f"CAN trace format {kind!r}: expected one of {', '.join(s[1:] for s in WRITERS)}")
    return k


def _messages(buses: list[TraceBus]) -> list[Any]:
    """python-can messages of every bus, merged in time order (stable: bus order among equal times)."""
    import can

    t = np.concatenate([b.t_wall_s for b in buses]) if buses else np.empty(0)
    which = np.concatenate([np.full(len(b.t_wall_s), k) for k, b in enumerate(buses)]) if buses else np.empty(0, int)
    row = np.concatenate([np.arange(len(b.t_wall_s)) for b in buses]) if buses else np.empty(0, int)
    out = []
    for i in np.argsort(t, kind="stable"):
        b = buses[int(which[i])]
        f, j = b.frames, int(row[i])
        remote = bool(f.is_remote[j])
        n = int(f.dlc[j])
        out.append(can.Message(
            timestamp=float(t[i]), arbitration_id=int(f.can_id[j]), is_extended_id=bool(f.is_extended[j]),
            is_remote_frame=remote, is_error_frame=bool(f.is_error[j]), is_fd=bool(f.is_fd[j]),
            dlc=n, data=b"" if remote else bytes(f.data[j, :n]), channel=b.channel, is_rx=True,
            check=False))
    return out


def _fix_text_header(path: Path, kind: str, shown_path: Path, start_unix_s: float) -> None:
    """What python-can's text writers put in their header that is not the measurement's: TRC names
    the file it was written to (the temporary one: name the final path), ASC dates the file with
    the time of writing (date it with its trigger block, local time to the ms, as CANoe does)."""
    data = path.read_bytes()          # bytes: TRC lines end in CR LF, kept as they are
    if kind == ".trc":
        data = data.replace(str(Path(path).absolute()).encode(), str(Path(shown_path).absolute()).encode(), 1)
    elif kind == ".asc" and data.startswith(b"date "):
        start = datetime.datetime.fromtimestamp(start_unix_s)
        date = start.strftime(f"%a %b %d %H:%M:%S.{start.microsecond // 1000:03d} %Y")
        data = f"date {date}".encode() + data[data.index(b"\n"):]
    else:
        return
    path.write_bytes(data)


def write_trace(path: Path, kind: str, buses: list[TraceBus], shown_path: Path | None = None) -> int:
    """Write the frames of ``buses`` to the trace ``path`` of format ``kind`` (".blf", ".asc",
    ".trc", ".log"); ``shown_path``: where the file will end up (named in a TRC header). Returns
    the number of frames written."""
    import can

    kind = check_kind(kind)
    msgs = _messages(buses)
    writer = getattr(can, WRITERS[kind])(str(path))
    start = float(math.floor(msgs[0].timestamp)) if msgs else 0.0
    try:
        if kind == ".asc" and msgs:
            writer.log_event(ASC_START_EVENT, timestamp=start)
        for m in msgs:
            writer.on_message_received(m)
    finally:
        writer.stop()
    _fix_text_header(path, kind, shown_path or path, start)
    return len(msgs)
