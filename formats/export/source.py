"""What an export reads from an evade drive: its raw payloads per channel (the bytes a logger
wrote), its attachments, and the decoded tables with the GPS <-> logger clock."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from evade.formats import can as can_fmt
from evade.formats import mcap as mcap_fmt


@dataclasses.dataclass
class DrivePayloads:
    """The drive's messages by device, in log-time order (a stable sort: the serial stream keeps
    its file order among equal times). Times are the drive's logger clock [s]."""

    ubx: list[tuple[float, bytes]]
    pps_t: np.ndarray
    ncom: list[tuple[float, bytes]]
    can: dict[str, can_fmt.Frames]          # bus -> frames (socketcan payloads parsed)
    attachments: dict[str, bytes]
    metadata: dict[str, dict[str, str]]


def _bus(topic: str) -> str:
    return topic.split("/", 2)[2]


def read_payloads(path: str | Path) -> DrivePayloads:
    """Every ``/gnss/ubx``, ``/gnss/pps``, ``/oxts/ncom`` and ``/can/<bus>`` message of the evade
    drive at ``path`` (DRIVE-FORMAT.md), its attachments and metadata."""
    reader = mcap_fmt.DriveReader(path)
    ubx: list[tuple[float, bytes]] = []
    pps: list[float] = []
    ncom: list[tuple[float, bytes]] = []
    can: dict[str, list[tuple[float, bytes]]] = {}
    for ch, t_ns, data in reader.iter_messages(log_time_order=False):
        t = t_ns * 1e-9
        if ch.topic == "/gnss/ubx":
            ubx.append((t, bytes(data)))
        elif ch.topic == "/gnss/pps":
            pps.append(t)
        elif ch.topic == "/oxts/ncom":
            ncom.append((t, bytes(data)))
        elif ch.message_encoding == "socketcan" and ch.topic.startswith("/can/"):
            can.setdefault(_bus(ch.topic), []).append((t, bytes(data)))
    for chunks in (ubx, ncom, *can.values()):
        chunks.sort(key=lambda c: c[0])
    frames = {bus: can_fmt.parse_socketcan(chunks) for bus, chunks in sorted(can.items())}
    return DrivePayloads(ubx=ubx, pps_t=np.sort(np.asarray(pps, dtype=np.float64)), ncom=ncom, can=frames,
                         attachments={k: bytes(v) for k, v in reader.attachments.items()},
                         metadata=dict(reader.metadata))
