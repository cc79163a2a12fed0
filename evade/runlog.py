"""The run log: what a stage skipped, switched, assumed or could not do, on the drive's clock.

Stages never print. They append events here; the CLI shows them on stderr and writes them into the
run directory (``run.log`` and ``metrics.json``), so a user sees *when* and *why* a filter paused,
which frames were damaged, or that a constant GNSS delay was assumed.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from typing import Any

from evade.faults import FaultEvent, totals


@dataclasses.dataclass(frozen=True)
class Event:
    stage: str          # e.g. "formats.ubx", "nav", "vse", "control"
    level: str          # "info" | "warning" | "error"
    message: str        # one line, human-readable
    t: float | None = None  # drive time [s, logger clock] the event refers to, if any
    key: str | None = None  # stable machine key for counting, e.g. "gnss_outage"

    def format(self) -> str:
        when = f" t={self.t:.3f}s" if self.t is not None else ""
        return f"[{self.level}] {self.stage}{when}: {self.message}"


class RunLog:
    """Collects events and counters. Cheap enough to call from per-epoch code (not per sample)."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self.counters: Counter[str] = Counter()
        self.faults: list[FaultEvent] = []   # evade.faults: every fault met, with its time span

    def info(self, stage: str, message: str, t: float | None = None, key: str | None = None) -> None:
        self.events.append(Event(stage, "info", message, t, key))

    def warning(self, stage: str, message: str, t: float | None = None, key: str | None = None) -> None:
        self.events.append(Event(stage, "warning", message, t, key))

    def error(self, stage: str, message: str, t: float | None = None, key: str | None = None) -> None:
        self.events.append(Event(stage, "error", message, t, key))

    def fault(self, fault: FaultEvent, level: str | None = None, key: str | None = None,
              t: float | None = None) -> None:
        """Record a fault with its span; with ``level`` also the one event line a stage logs for
        it (key ``key``, default the fault's kind; at ``t``, default its start)."""
        self.faults.append(fault)
        if level is not None:
            self.events.append(Event(fault.stage, level, fault.message, fault.t_start_s if t is None else t,
                                     key or fault.kind))

    def add_faults(self, faults: list[FaultEvent]) -> None:
        self.faults.extend(faults)

    def count(self, key: str, n: int = 1) -> None:
        """Count an occurrence (e.g. ``nav.gnss_rejected``) without an event line per occurrence."""
        self.counters[key] += n

    def extend(self, other: "RunLog") -> None:
        self.events.extend(other.events)
        self.counters.update(other.counters)
        self.faults.extend(other.faults)

    def warnings(self) -> list[Event]:
        return [e for e in self.events if e.level in ("warning", "error")]

    def to_dict(self) -> dict[str, Any]:
        return {
            "events": [dataclasses.asdict(e) for e in self.events],
            "counters": dict(sorted(self.counters.items())),
            "faults": [f.to_dict() for f in self.sorted_faults()],
            "fault_totals": totals(self.faults),
        }

    def sorted_faults(self) -> list[FaultEvent]:
        return sorted(self.faults, key=lambda f: (f.t_start_s, f.kind, f.channel))

    def format(self) -> str:
        lines = [e.format() for e in self.events]
        lines += [f.format() for f in self.sorted_faults()]
        lines += [f"[count] {k} = {v}" for k, v in sorted(self.counters.items())]
        return "\n".join(lines)
