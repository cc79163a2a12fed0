"""Which navigation the later stages read, and which reference the errors are computed against
(profile ``replay.navigation``, ``replay.reference``; docs/vse.md, docs/metrics.md).

Navigation: ``filter`` (evade's navigation filter, the nav stage), ``reference`` (the drive's OxTS
table moved to the IMU and CG, :func:`evade.nav.external.navigation_from_ins`) or ``external`` (the
table ``external_navigation`` a reader put beside the drive's tables, from
``replay.navigation_table``, at ``mounting.r_imu_external_navigation_b_m``).

Reference: ``auto`` (the OxTS when the drive has one, else a second GNSS receiver's
``gnss_reference`` table, else the simulator's truth; the estimator against the Correvit, else
the truth, as before), or one named sensor. Each reference judges only what it measures
(:data:`JUDGES`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import pandas as pd

from evade.errors import DataError

# what each kind of reference can judge: metric quantities of the nav and vse sections
JUDGES: dict[str, dict[str, tuple[str, ...]]] = {
    "oxts": {"nav": ("pos_x", "pos_y", "vel_n", "vel_e", "yaw"), "vse": ("vx", "vy", "yaw_rate")},
    "gnss": {"nav": ("pos_x", "pos_y", "vel_n", "vel_e"), "vse": ()},
    "correvit": {"nav": (), "vse": ("vx", "vy")},
    "external": {"nav": ("pos_x", "pos_y", "vel_n", "vel_e", "yaw"), "vse": ("vx", "vy", "yaw_rate")},
    "truth": {"nav": ("pos_x", "pos_y", "vel_n", "vel_e", "yaw"), "vse": ("vx", "vy", "yaw_rate")},
}
SENSORS = {"oxts": "OxTS RT3003 (NCOM, table reference)",
           "gnss": "second GNSS receiver (/gnss/ubx_reference, table gnss_reference)",
           "correvit": "Correvit (table correvit)", "truth": "simulator truth (truth.parquet)"}
# the drive table each reference kind is read from
TABLE_OF = {"oxts": "reference", "gnss": "gnss_reference", "correvit": "correvit", "external": "external_reference"}
# the table name of an external navigation table beside the drive's canonical tables
EXTERNAL_NAVIGATION = "external_navigation"


@dataclass(frozen=True)
class NavigationSource:
    """What the estimator and the controller read (metrics.json ``navigation_source``)."""

    kind: str                          # filter | reference | external
    table: str                         # "nav filter", "OxTS" or the external file
    lever_arm_b_m: tuple[float, ...] | None = None   # IMU -> the point the table describes
    rows: int = 0
    span_s: tuple[float, float] | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "table": self.table,
                "lever_arm_b_m": list(self.lever_arm_b_m) if self.lever_arm_b_m is not None else None,
                "rows": self.rows, "span_s": list(self.span_s) if self.span_s else None}


@dataclass(frozen=True)
class ReferenceChoice:
    """The reference of the nav section and of the vse section (metrics.json ``reference_source``)."""

    chosen: str                        # the profile's replay.reference
    nav: str | None                    # kind judging the navigation filter (None: none)
    vse: str | None                    # kind judging the estimator
    sensors: Mapping[str, str] = field(default_factory=dict)   # kind -> which sensor / file

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"chosen": self.chosen}
        for sec, kind in (("nav", self.nav), ("vse", self.vse)):
            out[sec] = None if kind is None else {"kind": kind, "sensor": self.sensors.get(kind, kind),
                                                   "judges": list(JUDGES[kind][sec])}
        return out

    @property
    def is_default(self) -> bool:
        """Today's behaviour (what evade did before the choice existed): auto on OxTS or truth."""
        return self.chosen == "auto" and self.nav != "gnss"


def _usable(tables: Mapping[str, pd.DataFrame], name: str) -> bool:
    df = tables.get(name)
    return df is not None and len(df) > 0


def choose_reference(tables: Mapping[str, pd.DataFrame], truth: pd.DataFrame | None, profile: Any) -> ReferenceChoice:
    """The references of the nav and vse sections from ``replay.reference``; DataError when the
    named one is not in the drive."""
    chosen = profile["replay"]["reference"]
    sensors = dict(SENSORS)
    ext = tables.get(TABLE_OF["external"])
    if ext is not None:
        sensors["external"] = str(ext.attrs.get("source", "external table"))
    if chosen == "auto":
        nav = next((k for k in ("oxts", "gnss") if _usable(tables, TABLE_OF[k])), None)
        if nav is None and truth is not None:
            nav = "truth"
        vse = "correvit" if _usable(tables, "correvit") else ("truth" if truth is not None else None)
        return ReferenceChoice(chosen, nav, vse, sensors)
    if not _usable(tables, TABLE_OF[chosen]):
        hint = {"oxts": "no OxTS NCOM channel", "gnss": "no second GNSS receiver channel (/gnss/ubx_reference)",
                "correvit": "no Correvit signals ([signals] correvit_*)",
                "external": "no external reference table (set replay.reference_table or --reference FILE)"}[chosen]
        raise DataError(f"replay.reference = {chosen!r}: the drive has no {TABLE_OF[chosen]} table ({hint})")
    judges = JUDGES[chosen]
    return ReferenceChoice(chosen, chosen if judges["nav"] else None, chosen if judges["vse"] else None, sensors)


def navigation_lever_arm(kind: str, profile: Any) -> tuple[float, ...]:
    m = profile["mounting"]
    return tuple(m["r_imu_oxts_b_m"] if kind == "reference" else m["r_imu_external_navigation_b_m"])


def chain_navigation(tables: Mapping[str, pd.DataFrame], profile: Any, log) -> tuple[pd.DataFrame, NavigationSource] | None:
    """The navigation table the estimator and the controller read instead of the filter's, with
    its description; None for ``replay.navigation = "filter"``."""
    from evade.nav.external import navigation_from_ins

    kind = profile["replay"]["navigation"]
    if kind == "filter":
        return None
    name = "reference" if kind == "reference" else EXTERNAL_NAVIGATION
    df = tables.get(name)
    if df is None or len(df) == 0:
        hint = ("the drive has no OxTS reference table (no NCOM channel)" if kind == "reference" else
                "no external navigation table was read (set replay.navigation_table or `evade replay --navigation FILE`)")
        raise DataError(f"replay.navigation = {kind!r}: {hint}")
    label = "OxTS" if kind == "reference" else str(df.attrs.get("source", "external table"))
    arm = navigation_lever_arm(kind, profile)
    nav = navigation_from_ins(df, arm, tables.get("commands"), profile, log, what=label)
    t = nav["t"].to_numpy(float)
    log.info("navigation", f"the estimator and the controller read the navigation of {label} "
             f"(replay.navigation = {kind}), not the navigation filter", key="navigation_source")
    return nav, NavigationSource(kind, label, tuple(float(v) for v in arm), len(nav), (float(t[0]), float(t[-1])))
