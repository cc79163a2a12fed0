"""External navigation tables: a user's own INS solution (or any reference) as Parquet or CSV.

One row per epoch, at one point of the car (its lever arm from the IMU is a profile key:
``mounting.r_imu_external_navigation_b_m`` / ``mounting.r_imu_external_reference_b_m``). Column
names carry the unit where it is not SI-obvious (docs/vse.md lists them):

=================================  =========================================================
time (one of)                      ``t`` (logger seconds), ``gps_time_s`` (seconds since
                                   1980-01-06), ``utc`` (timestamp, or ISO 8601 text in CSV)
position                           ``lat_deg``/``lat_rad``, ``lon_deg``/``lon_rad``,
                                   ``height_m`` (ellipsoidal, up; ``height`` also read)
velocity (NED)                     ``vel_n``, ``vel_e``, ``vel_d`` [m/s] (or ``vel_n_mps``...)
attitude (n -> b, FRD)             ``roll_deg``/``roll_rad``, ``pitch_*``, ``heading_*``
                                   (``yaw_*`` also read)
angular rate (b, FRD)              ``w_x_rad_s``/``w_x_deg_s``, ``w_y_*``, ``w_z_*``
specific force (b, FRD)            ``f_x``/``f_x_mps2``/``f_x_g``, ``f_y_*``, ``f_z_*``
                                   (navigation only; at rest f_z is about -9.81 m/s^2)
=================================  =========================================================

:func:`read_external_table` checks the columns and the plausibility of their units and returns
the canonical ``reference`` columns (SI, radians); :func:`attach_external_tables` reads the tables
the profile names (``replay.navigation_table``, ``replay.reference_table``), puts their times on
the drive's logger clock and adds them to the drive's tables (``external_navigation``,
``external_reference``). Every error names the file, the column and the expected unit (exit 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.errors import ConfigError, DataError
from evade.runlog import RunLog

STAGE = "formats.external"
DEG = math.pi / 180.0
G0 = 9.80665


@dataclass(frozen=True)
class Quantity:
    """One canonical column and the names (with their factor to SI) it may have in a file."""

    name: str
    spellings: tuple[tuple[str, float], ...]
    expected: str                         # the unit(s) the error message names
    limit: float = math.inf               # |value| above it (in SI) means a wrong unit
    limit_hint: str = ""


def _angle(name: str, prefix: str | None = None, limit: float = 2.0 * math.pi + 0.5) -> Quantity:
    p = prefix or name
    return Quantity(name, ((f"{p}_rad", 1.0), (f"{p}_deg", DEG)), f"{p}_rad [rad] or {p}_deg [deg]", limit,
                    "radians above 2 pi: the values look like degrees (name the column _deg)")


QUANTITIES: tuple[Quantity, ...] = (
    Quantity("lat", (("lat_rad", 1.0), ("lat_deg", DEG)), "lat_rad [rad] or lat_deg [deg]", math.pi / 2 + 1e-9,
             "beyond +-90 deg: wrong unit (degrees in a _rad column?)"),
    Quantity("lon", (("lon_rad", 1.0), ("lon_deg", DEG)), "lon_rad [rad] or lon_deg [deg]", math.pi + 1e-9,
             "beyond +-180 deg: wrong unit (degrees in a _rad column?)"),
    Quantity("height", (("height_m", 1.0), ("height", 1.0)), "height_m [m]"),
    *(Quantity(f"vel_{a}", ((f"vel_{a}", 1.0), (f"vel_{a}_mps", 1.0)), f"vel_{a} [m/s]", 150.0,
               "above 150 m/s: not a car's speed in m/s (km/h?)") for a in "ned"),
    _angle("roll"), _angle("pitch"),
    Quantity("heading", (("heading_rad", 1.0), ("heading_deg", DEG), ("yaw_rad", 1.0), ("yaw_deg", DEG)),
             "heading_rad [rad] or heading_deg [deg]", 4.0 * math.pi,
             "radians above 4 pi: the values look like degrees (name the column _deg)"),
    *(Quantity(f"w_{a}", ((f"w_{a}_rad_s", 1.0), (f"w_{a}_deg_s", DEG)), f"w_{a}_rad_s [rad/s] or w_{a}_deg_s [deg/s]",
               10.0, "above 10 rad/s: the values look like deg/s (name the column _deg_s)") for a in "xyz"),
)
FORCES: tuple[Quantity, ...] = tuple(
    Quantity(f"f_{a}", ((f"f_{a}", 1.0), (f"f_{a}_mps2", 1.0), (f"f_{a}_g", G0)), f"f_{a} [m/s^2] or f_{a}_g [g]", 100.0,
             "above 100 m/s^2: not a car's specific force in m/s^2") for a in "xyz")
TIME_COLUMNS = ("t", "gps_time_s", "utc")


def _read_frame(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise ConfigError(f"{path}: no such file (external navigation table: Parquet or CSV)")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(path)
        if suffix in (".csv", ".txt"):
            return pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the table: {str(exc).splitlines()[0]}") from None
    raise ConfigError(f"{path}: unknown table format {suffix!r}; expected .parquet or .csv")


def _column(df: pd.DataFrame, q: Quantity, path: Path) -> np.ndarray:
    found = [(c, f) for c, f in q.spellings if c in df.columns]
    if not found:
        bare = next((c for c in (q.name, "yaw" if q.name == "heading" else "") if c and c in df.columns), None)
        why = f" (column '{bare}' does not say its unit)" if bare else ""
        raise ConfigError(f"{path}: missing column {q.name}{why}; expected {q.expected}")
    col, factor = found[0]
    try:
        v = pd.to_numeric(df[col], errors="raise").to_numpy(float) * factor
    except (ValueError, TypeError):
        raise ConfigError(f"{path}: column {col} is not numeric; expected {q.expected}") from None
    big = np.nanmax(np.abs(v)) if np.isfinite(v).any() else 0.0
    if big > q.limit:
        raise ConfigError(f"{path}: column {col} reaches {big / factor:.6g}: {q.limit_hint}; expected {q.expected}")
    return v


def read_external_table(path: str | Path, navigation: bool = True) -> pd.DataFrame:
    """The table at ``path`` as canonical columns: the time column(s) it has (t, gps_time_s, utc),
    lat, lon [rad], height [m], vel_n/e/d [m/s], roll, pitch, heading [rad], w_x..w_z [rad/s] and
    f_x..f_z [m/s^2] (FRD; required with ``navigation``, else read when the file has them).
    ``attrs["source"]``: the file's name."""
    path = Path(path)
    df = _read_frame(path)
    times = [c for c in TIME_COLUMNS if c in df.columns]
    if not times:
        raise ConfigError(f"{path}: missing time column; expected t [s, logger clock], gps_time_s [s since "
                          "1980-01-06] or utc [timestamp]")
    if len(df) < 3:
        raise ConfigError(f"{path}: {len(df)} rows; an external navigation table needs at least 3")
    out = pd.DataFrame(index=range(len(df)))
    for c in times:
        if c == "utc":
            try:
                out["utc"] = pd.to_datetime(df["utc"].to_numpy(), utc=True)
            except (ValueError, TypeError):
                raise ConfigError(f"{path}: column utc is not a timestamp; expected ISO 8601 text or a "
                                  "timestamp column") from None
        else:
            out[c] = _column(df, Quantity(c, ((c, 1.0),), f"{c} [s]"), path)
    forces = navigation or any(c in df.columns for q in FORCES for c, _ in q.spellings)  # optional for a reference
    for q in QUANTITIES + (FORCES if forces else ()):
        out[q.name] = _column(df, q, path)
    if forces:
        _check_down_axis(out, path)
    out.attrs["source"] = path.name
    return out


def _check_down_axis(df: pd.DataFrame, path: Path) -> None:
    """The specific force in FRD: about -g on z (a table in FLU or in acceleration without
    gravity gives +g or 0)."""
    fz = float(np.nanmedian(df["f_z"].to_numpy(float)))
    if not -1.5 * G0 < fz < -0.5 * G0:
        raise ConfigError(f"{path}: f_z has the median {fz:.2f} m/s^2; expected the specific force in "
                          "forward-right-down axes, about -9.81 m/s^2 (z down, gravity included)")


def _resolve(value: str, origin: str, drive_path: Path) -> Path:
    """A table path of the profile: relative to the profile file that set it (the drive's folder
    for the attached profile.toml, the working directory for --set)."""
    p = Path(value).expanduser()
    if p.is_absolute():
        return p
    if origin == "profile.toml attachment":
        return drive_path.parent / p
    if origin and not origin.startswith("--set") and origin != "defaults" and Path(origin).is_file():
        return Path(origin).parent / p
    return p


def _drive_span(tables: Mapping[str, pd.DataFrame]) -> tuple[float, float] | None:
    for name in ("vehicle", "imu", "reference", "gnss"):
        df = tables.get(name)
        tcol = "t_valid" if name == "gnss" else "t"
        if df is not None and len(df) and tcol in df:
            t = df[tcol].to_numpy(float)
            t = t[np.isfinite(t)]
            if len(t):
                return float(t.min()), float(t.max())
    return None


def load_external(path: Path, tables: Mapping[str, pd.DataFrame], navigation: bool, log: RunLog) -> pd.DataFrame:
    """:func:`read_external_table` with ``t`` on the drive's logger clock, checked to overlap the drive."""
    from evade.nav.external import logger_time

    df = read_external_table(path, navigation=navigation)
    try:
        df["t"] = logger_time(df, tables, str(path))
    except DataError as exc:
        raise ConfigError(str(exc)) from None
    span = _drive_span(tables)
    t = df["t"].to_numpy(float)
    if span is not None:
        inside = (t >= span[0]) & (t <= span[1])
        if not inside.any():
            raise ConfigError(f"{path}: its times {t.min():.3f}..{t.max():.3f} s (logger clock) lie outside the drive "
                              f"({span[0]:.3f}..{span[1]:.3f} s); expected t in the drive's logger seconds, or "
                              "gps_time_s / utc")
        if inside.mean() < 0.5:
            log.warning(STAGE, f"{path}: only {inside.sum()} of {len(t)} rows lie within the drive "
                        f"({span[0]:.3f}..{span[1]:.3f} s)", key="external_outside_drive")
    out = df.sort_values("t", kind="stable").reset_index(drop=True)
    out.attrs["source"] = path.name
    return out


def attach_external_tables(tables: dict[str, pd.DataFrame], profile: Any, drive_path: str | Path, log: RunLog) -> None:
    """Add ``external_navigation`` / ``external_reference`` to ``tables`` when the profile's
    ``replay.navigation`` / ``replay.reference`` is ``"external"``."""
    rp = profile["replay"]
    for role, choice_key, file_key, name in (("navigation", "navigation", "navigation_table", "external_navigation"),
                                             ("reference", "reference", "reference_table", "external_reference")):
        if rp[choice_key] != "external":
            continue
        value = rp[file_key]
        if not value:
            raise ConfigError(f"replay.{choice_key} = 'external' needs replay.{file_key} (a Parquet or CSV table, "
                              f"docs/vse.md) or `evade replay --{role} FILE`")
        path = _resolve(value, profile.origins.get(f"replay.{file_key}", ""), Path(drive_path))
        tables[name] = load_external(path, tables, navigation=role == "navigation", log=log)
        log.info(STAGE, f"{name}: {len(tables[name])} rows from {path}", key=name)
