"""The profile's ``[signals]``: decoded CAN messages -> the canonical CAN-borne tables (``imu``,
``vehicle``, ``commands``, ``correvit``), each signal scaled to SI and aligned on the time base of
the table's first mapped message."""

from __future__ import annotations

import difflib
from collections import Counter, defaultdict
from typing import Any, Callable, Mapping

import numpy as np
import pandas as pd

from evade.errors import ProfileError
from evade.profile import UNIT_TO_SI, Profile
from evade.runlog import RunLog
from evade.schema import CANONICAL_SIGNALS

STAGE = "formats.drive"


def signal_to_si(values: np.ndarray, sign: np.ndarray | None, spec: Mapping[str, Any]) -> np.ndarray:
    """DBC physical value -> canonical SI value: factor, offset, sign bit, unit, lookup table."""
    v = values.astype(np.float64)      # a copy: scaled in place, one array per signal
    v *= spec["factor"]
    v += spec["offset"]
    if sign is not None:
        np.negative(v, out=v, where=sign.astype(np.float64) > 0.5)
    v *= UNIT_TO_SI[spec["unit"]]
    if spec["lut_in"]:
        lut_in = np.asarray(spec["lut_in"], dtype=float)
        lut_out = np.asarray(spec["lut_out"], dtype=float)
        v = np.interp(v, lut_in, lut_out, left=np.nan, right=np.nan)
    return v


def _aligned(t_base: np.ndarray, t_src: np.ndarray, values: np.ndarray, period: float) -> np.ndarray:
    """``values`` of another message at each ``t_base`` (the base message's times, cycle ``period``).

    The messages of one bus cycle follow each other on the bus, a fraction of a millisecond apart
    and in either order, so the sample of the same cycle is the nearest one within half a period,
    before or after. Where there is none (a slower message), the latest earlier sample is held for
    up to 1.5 of that message's own period. NaN where neither exists (the signal is missing)."""
    n = len(t_src)
    out = np.full(len(t_base), np.nan)
    if n == 0:
        return out
    src_period = float(np.median(np.diff(t_src))) if n > 2 else period
    j = np.searchsorted(t_src, t_base, side="left")          # first source sample at or after t_base
    has_prev, has_next = j > 0, j < n
    prev, nxt = np.clip(j - 1, 0, n - 1), np.clip(j, 0, n - 1)
    d_prev = np.where(has_prev, t_base - t_src[prev], np.inf)
    d_next = np.where(has_next, t_src[nxt] - t_base, np.inf)
    nearest = np.where(d_next <= d_prev, nxt, prev)
    same_cycle = np.minimum(d_prev, d_next) <= 0.5 * period
    held = d_prev <= max(0.6 * period, 1.5 * src_period)
    idx = np.where(same_cycle, nearest, prev)
    ok = same_cycle | held
    out[ok] = values[idx[ok]].astype(np.float64)
    return out


def canonical_from_signals(profile: Profile, decoded: Mapping[str, Mapping[str, pd.DataFrame]],
                            dbcs: Mapping[str, Any], log: RunLog, consume: bool = False) -> dict[str, pd.DataFrame]:
    """The profile's [signals] -> canonical CAN-borne tables (imu, vehicle, commands, correvit).

    ``consume``: ``decoded`` and its frames are the caller's to give up (a dict of dicts of frames
    no one else holds); each signal column is dropped once the last entry that reads it is
    converted, each message once the last table that reads it is built, so that a long drive does
    not hold every decoded message and every canonical table at once (four hours of
    benchmarks/bench_import.py's drive, seven VW PQ messages: 290 MB of messages beside 265 MB of
    tables)."""
    by_table: dict[str, list[tuple[str, str, dict[str, Any]]]] = defaultdict(list)
    last_reader: dict[tuple[str, str], str] = {}   # (bus, message) -> the last table that reads it
    readers: Counter[tuple[str, str, str]] = Counter()   # (bus, message, signal) -> entries reading it
    for name, spec in profile["signals"].items():
        table, column = CANONICAL_SIGNALS[name]
        by_table[table].append((name, column, spec))
        last_reader[spec["bus"], spec["message"]] = table
        readers.update((spec["bus"], spec["message"], s) for s in _read_signals(spec))

    def converted(spec: Mapping[str, Any], df: pd.DataFrame) -> None:
        """The entry ``spec`` has read its signals from ``df``: drop those no later entry reads."""
        for s in _read_signals(spec):
            key = (spec["bus"], spec["message"], s)
            readers[key] -= 1
            if readers[key] == 0 and s in df:
                del df[s]

    out: dict[str, pd.DataFrame] = {}
    for table, entries in by_table.items():
        frame = _canonical_table(table, entries, decoded, dbcs, log, converted if consume else None)
        if frame is not None:
            out[table] = frame
        if consume:
            for (bus, msg), last in last_reader.items():
                if last == table and bus in decoded:
                    decoded[bus].pop(msg, None)   # type: ignore[attr-defined]
    return out


def _read_signals(spec: Mapping[str, Any]) -> tuple[str, ...]:
    """The DBC signals a [signals] entry reads: the signal and its sign bit, if any."""
    return (spec["signal"], spec["sign_signal"]) if spec["sign_signal"] else (spec["signal"],)


def _canonical_table(table: str, entries: list[tuple[str, str, dict[str, Any]]],
                     decoded: Mapping[str, Mapping[str, pd.DataFrame]], dbcs: Mapping[str, Any],
                     log: RunLog, converted: Callable[[Mapping[str, Any], pd.DataFrame], None] | None = None
                     ) -> pd.DataFrame | None:
    """One canonical table from its profile entries (None when none of its messages is there);
    ``converted(spec, df)`` after each entry's signal is in SI (canonical_from_signals' consume)."""
    present = []
    for name, column, spec in entries:
        bus, msg, sig = spec["bus"], spec["message"], spec["signal"]
        if bus not in dbcs:
            continue  # the bus is absent from this drive (checked by the caller)
        db = dbcs[bus]
        try:
            message = db.get_message_by_name(msg)
        except KeyError:
            raise ProfileError(f"signals.{name}: message '{msg}' is not in the DBC of bus '{bus}'"
                               f" ({close_match(msg, [m.name for m in db.messages])})") from None
        names = [s.name for s in message.signals]
        for s in _read_signals(spec):
            if s not in names:
                raise ProfileError(f"signals.{name}: signal '{s}' is not in message '{msg}' of bus "
                                   f"'{bus}' ({close_match(s, names)})")
        dbc_unit = message.get_signal_by_name(sig).unit or ""
        known = _DBC_UNITS.get(dbc_unit.strip().lower())
        if known is not None and UNIT_TO_SI[known] != UNIT_TO_SI[spec["unit"]]:
            log.warning(STAGE, f"signals.{name}.unit = '{spec['unit']}' but the DBC of bus '{bus}' gives "
                        f"'{dbc_unit}' for {msg}.{sig}; converted as '{spec['unit']}' (fix the one that is wrong)",
                        key="signal_unit_mismatch")
        df = decoded.get(bus, {}).get(msg)
        if df is None or df.empty:
            log.warning(STAGE, f"signals.{name}: no '{msg}' frames on /can/{bus}; column {table}.{column} missing",
                        key="signal_missing")
            continue
        present.append((name, column, spec, df))
    if not present:
        return None
    # time base: the message of the first mapped signal (e.g. IMU_Accel for imu)
    base_df = present[0][3]
    t_base = base_df["t"].to_numpy(np.float64)
    period = float(np.median(np.diff(t_base))) if len(t_base) > 2 else 0.01
    cols: dict[str, np.ndarray] = {"t": np.array(t_base)}   # its own copy: the message may be kept (raw)
    for name, column, spec, df in present:
        raw = df[spec["signal"]].to_numpy()
        sign = df[spec["sign_signal"]].to_numpy() if spec["sign_signal"] else None
        si = signal_to_si(raw, sign, spec)
        del raw, sign
        if converted is not None:
            converted(spec, df)
        if df is base_df:
            cols[column] = si
        else:
            cols[column] = _aligned(t_base, df["t"].to_numpy(np.float64), si, period)
    if table == "commands" and "maneuver_active" in cols:
        cols["maneuver_active"] = cols["maneuver_active"] > 0.5   # NaN (no sample): not active
    bad = np.zeros(len(t_base), bool)   # a row with a value missing (every value column is float64)
    for c, v in cols.items():
        if c not in ("t", "maneuver_active"):
            bad |= np.isnan(v)
    frame = pd.DataFrame(cols, copy=False)   # one block per column: no copy into a 2-D block
    if table == "imu" and bad.any():
        log.warning(STAGE, f"imu: {int(bad.sum())} samples dropped (a signal missing in their cycle)",
                    key="imu_incomplete")
        frame = frame.loc[~bad].reset_index(drop=True)
    elif bad.any():
        log.count(f"{table}.incomplete_rows", int(bad.sum()))
    return frame


# DBC unit strings (lower case) -> the profile's unit names, to catch a profile unit that
# contradicts the DBC (km/h read as m/s is a factor 3.6); unknown or empty DBC units are not checked
_DBC_UNITS = {"m/s": "m/s", "km/h": "km/h", "kph": "km/h", "kmh": "km/h", "rad": "rad", "deg": "deg",
              "\u00b0": "deg", "degree": "deg", "degrees": "deg", "rad/s": "rad/s", "deg/s": "deg/s",
              "\u00b0/s": "deg/s", "m/s^2": "m/s^2", "m/s2": "m/s^2", "m/s\u00b2": "m/s^2", "m/s/s": "m/s^2",
              "g": "g", "pa": "Pa", "bar": "bar"}


def close_match(name: str, options: list[str]) -> str:
    """'did you mean ...?' for a name that is not among ``options``."""
    m = difflib.get_close_matches(name, options, n=1, cutoff=0.5)
    return f"did you mean '{m[0]}'?" if m else f"{len(options)} candidates"
