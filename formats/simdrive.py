"""Write a simulated drive as the test vehicle's logger would have recorded it (DRIVE-FORMAT.md).

:func:`write_drive` takes the sensor streams of :func:`evade.sim.simulate` and writes

============== ============================================================================
``/gnss/ubx``  the receiver's serial byte stream: NAV-PVT (+ TIM-TP each second) frames, cut
               into chunks of 8-64 bytes like a serial logger reads them; the chunk that
               completes a frame is stamped with the frame's ``t_avail``, earlier chunks at the
               time their last byte arrived (``sensors.gnss.baud``)
``/gnss/pps``  one ``{}`` per time-pulse edge at its logger time
``/can/<bus>`` socketcan, one message per cycle of the bus with the frames of that cycle, the
               signals packed through the bus' DBC as the profile's ``[signals]`` maps them
``/oxts/ncom`` one 72-byte NCOM packet per message
============== ============================================================================

plus the attachments ``vehicle.dbc``, ``imu.dbc``, ``testrig.dbc`` (this package's
``dbc/evade_*.dbc``), ``profile.toml`` (the vehicle's own keys: the scenario's
overrides) and ``truth.parquet`` (the plant's true states), and the metadata ``evade.drive``.
The same streams and seed give the same bytes.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.errors import DataError
from evade.profile import UNIT_TO_SI, Profile, deep_merge, defaults, flat_keys
from evade.schema import CANONICAL_SIGNALS
from evade.formats import can as can_fmt
from evade.formats import mcap as mcap_fmt
from evade.formats import ncom as ncom_fmt
from evade.formats import ubx as ubx_fmt

# bus -> the DBC of the sample vehicle shipped with evade.formats (attached as <bus>.dbc)
DBC_FILES = {"vehicle": "evade_vehicle.dbc", "imu": "evade_imu.dbc", "testrig": "evade_testrig.dbc"}
# read sizes of the serial logger [bytes]
CHUNK_MIN, CHUNK_MAX = 8, 64


def dbc_text(bus: str) -> str:
    """The sample vehicle's DBC of ``bus`` (``vehicle``, ``imu`` or ``testrig``)."""
    return resources.files("evade.formats").joinpath("dbc", DBC_FILES[bus]).read_text(encoding="utf-8")


def _ns(t_s: np.ndarray | float) -> np.ndarray:
    return np.rint(np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)


def _scenario_profile(scenario: Any) -> Profile:
    prof = getattr(scenario, "profile", None)
    return prof if isinstance(prof, Profile) else defaults()


def profile_toml(scenario: Any, controller: tuple[str, Mapping[str, Any]] | None = None) -> str:
    """The vehicle profile the simulated drive carries: only what the scenario's ``[profile]``
    section sets for this vehicle, as a test vehicle's logger would carry its own profile. The
    rest comes from the evade that reads the drive, so an improved default (e.g. a retuned
    threshold) reaches old drives instead of being frozen into every file. ``controller`` = (name,
    overlay): the settings of the closed-loop controller that drove the car, merged on top, so that
    a replay recomputes the commands with the controller that made them."""
    import tomli_w

    name = getattr(scenario, "name", "") or "scenario"
    overlay = (getattr(scenario, "data", None) or {}).get("profile") or {}
    header = (f"# evade vehicle profile of the simulated drive '{name}': the keys this vehicle sets;\n"
              f"# every other key takes evade's built-in default (`evade profile show DRIVE` prints all).\n")
    if controller is not None:
        overlay = deep_merge(overlay, controller[1])
        header += (f"# recorded closed loop by `evade simulate --controller {controller[0]}`: its [mpc] "
                   f"settings ({', '.join(f'{k} = {v!r}' for k, v in flat_keys(controller[1]).items())}) are set here.\n")
    return header + tomli_w.dumps(overlay)


def si_to_signal(values: np.ndarray, spec: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """Canonical SI values -> (DBC physical value, sign bit or None): the inverse of the decoder's
    factor/offset, sign bit, unit and lookup table (formats.drive)."""
    v = np.asarray(values, dtype=np.float64)
    if spec.get("lut_in"):
        lut_in = np.asarray(spec["lut_in"], dtype=np.float64)
        lut_out = np.asarray(spec["lut_out"], dtype=np.float64)
        v = np.interp(v, lut_out, lut_in)        # the table is monotonic: invert it
    v = v / UNIT_TO_SI[spec["unit"]]
    sign = None
    if spec.get("sign_signal"):
        sign = (v < 0).astype(np.float64)
        v = np.abs(v)
    return (v - spec.get("offset", 0.0)) / spec.get("factor", 1.0), sign


def can_bus_frames(tables: Mapping[str, pd.DataFrame], profile: Profile,
                   dbcs: Mapping[str, Any]) -> dict[str, can_fmt.Frames]:
    """Canonical tables -> the frames of each CAN bus, as the profile's [signals] map them.

    Every message is sent at the sample times of its table; signals the profile does not map
    take the DBC's initial value, except status bits named ``*Valid``, which are set to 1."""
    per_msg: dict[tuple[str, str], dict[str, Any]] = {}
    for name, spec in profile["signals"].items():
        table, column = CANONICAL_SIGNALS[name]
        df = tables.get(table)
        if df is None or column not in df or spec["bus"] not in dbcs:
            continue
        key = (spec["bus"], spec["message"])
        entry = per_msg.setdefault(key, {"t": df["t"].to_numpy(np.float64), "signals": {}, "table": table})
        if entry["table"] != table:
            raise DataError(f"signals.{name}: message {spec['message']} on bus {spec['bus']} carries signals of "
                            f"two tables ({entry['table']}, {table}); the simulator sends one table per message")
        value, sign = si_to_signal(df[column].to_numpy(np.float64), spec)
        entry["signals"][spec["signal"]] = value
        if sign is not None:
            entry["signals"][spec["sign_signal"]] = sign
    frames: dict[str, list[can_fmt.Frames]] = {}
    for (bus, message), entry in sorted(per_msg.items()):
        msg = dbcs[bus].get_message_by_name(message)
        sig = dict(entry["signals"])
        for s in msg.signals:
            if s.name not in sig and s.name.lower().endswith("valid"):
                sig[s.name] = 1.0
        frames.setdefault(bus, []).append(can_fmt.encode(dbcs[bus], msg, entry["t"], sig))
    return {bus: can_fmt.Frames.concat(parts) for bus, parts in frames.items()}


def ubx_chunks(pvt: pd.DataFrame, tim_tp: pd.DataFrame, baud: float,
               rng: np.random.Generator) -> list[tuple[float, bytes]]:
    """The receiver's byte stream as (t_log, chunk) pairs: frames in order of ``t_avail``, each cut
    into reads of CHUNK_MIN..CHUNK_MAX bytes; the last read of a frame is stamped ``t_avail``,
    earlier reads at the arrival of their last byte (10 bits per byte at ``baud``)."""
    frames: list[tuple[float, bytes]] = []
    if len(pvt):
        frames += list(zip(pvt["t_avail"].to_numpy(np.float64), ubx_fmt.encode_nav_pvt(pvt)))
    if len(tim_tp):
        frames += list(zip(tim_tp["t_avail"].to_numpy(np.float64), ubx_fmt.encode_tim_tp(tim_tp)))
    frames.sort(key=lambda f: f[0])
    byte_s = 10.0 / baud
    chunks: list[tuple[float, bytes]] = []
    for t_avail, data in frames:
        cuts = []
        pos = 0
        while True:
            pos += int(rng.integers(CHUNK_MIN, CHUNK_MAX + 1))
            if pos >= len(data):
                break
            cuts.append(pos)
        bounds = [0, *cuts, len(data)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            chunks.append((t_avail - (len(data) - b) * byte_s, data[a:b]))
    return chunks


def _truth_with_bias(truth: pd.DataFrame, streams: Mapping[str, Any]) -> pd.DataFrame:
    """The truth table with the IMU bias columns (interpolated from the IMU sample times when
    the simulation loop did not add them)."""
    bias = streams.get("imu_bias")
    need = [f"bias_{q}_{a}" for q in "fw" for a in "xyz"]
    if all(c in truth for c in need) or bias is None or len(bias) == 0:
        return truth
    truth = truth.copy()
    for c in need:
        truth[c] = np.interp(truth["t"].to_numpy(np.float64), bias["t"].to_numpy(np.float64), bias[c].to_numpy())
    return truth


def _parquet_bytes(df: pd.DataFrame) -> bytes:
    from evade.formats.parquet import table_bytes, to_arrow

    return table_bytes(to_arrow(df, "truth"))


def _drive_date(streams: Mapping[str, Any]) -> str:
    pvt = streams.get("gnss_pvt")
    if pvt is not None and len(pvt):
        r = pvt.iloc[0]
        return f"{int(r['year']):04d}-{int(r['month']):02d}-{int(r['day']):02d}"
    return ""


def write_drive(out: Any, scenario: Any, path: str | os.PathLike, profile_text: str | None = None,
                seed: int | None = None) -> Path:
    """Write the simulated drive ``out`` (``out.streams``, ``out.truth``) of ``scenario`` to the
    MCAP ``path`` (atomically). ``profile_text`` replaces the attached ``profile.toml``."""
    from evade.sim.sensors import canonical_tables, sensor_config

    streams: Mapping[str, Any] = out.streams
    profile = _scenario_profile(scenario)
    if seed is None:
        seed = getattr(out, "seed", None)
    if seed is None:
        seed = (getattr(out, "info", None) or {}).get("seed")
    steer = profile["signals"].get("steer_angle", {})
    tables = canonical_tables(streams, np.asarray(steer.get("lut_in", [])), np.asarray(steer.get("lut_out", [])))
    cfg = sensor_config(getattr(scenario, "sensors", None) or {}, source=getattr(scenario, "source", "scenario"))
    dbcs = {bus: can_fmt.load_dbc(dbc_text(bus), name=DBC_FILES[bus]) for bus in DBC_FILES}
    rng = np.random.default_rng(np.random.SeedSequence([int(seed or 0), 0x5EED]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with mcap_fmt.DriveWriter(path) as w:
        # /gnss/ubx and /gnss/pps
        pvt = streams.get("gnss_pvt", pd.DataFrame())
        tp = streams.get("tim_tp", pd.DataFrame())
        if len(pvt) or len(tp):
            cid = w.channel("/gnss/ubx")
            for t, data in ubx_chunks(pvt, tp, cfg["gnss"]["baud"], rng):
                w.write(cid, int(_ns(t)), data)
        pps = streams.get("pps")
        if pps is not None and len(pps):
            cid = w.channel("/gnss/pps")
            for t in _ns(pps["t_log"].to_numpy()):
                w.write(cid, int(t), b"{}")
        # /can/<bus>
        for bus, frames in can_bus_frames(tables, profile, dbcs).items():
            cid = w.channel(f"/can/{bus}")
            for t, data in can_fmt.to_socketcan(frames):
                w.write(cid, int(_ns(t)), data)
        # /oxts/ncom
        ref = streams.get("reference")
        if ref is not None and len(ref):
            cid = w.channel("/oxts/ncom")
            for t, data in zip(_ns(ref["t"].to_numpy()), ncom_fmt.encode_ncom(ref)):
                w.write(cid, int(t), data)
        # attachments and metadata
        for bus, name in DBC_FILES.items():
            w.attach(f"{bus}.dbc", dbc_text(bus).encode("utf-8"), "text/plain")
        w.attach("profile.toml", (profile_text if profile_text is not None else profile_toml(scenario)).encode("utf-8"),
                 "application/toml")
        truth = getattr(out, "truth", None)
        if truth is not None and len(truth):
            w.attach("truth.parquet", _parquet_bytes(_truth_with_bias(truth, streams)), "application/vnd.apache.parquet")
        w.add_metadata("evade.drive", {
            "vehicle": str(getattr(scenario, "vehicle", "") or "evade sample vehicle (simulated)"),
            "scenario": str(getattr(scenario, "name", "") or ""),
            "date": _drive_date(streams),
            "simulated": "true",
            "seed": "" if seed is None else str(seed),
        })
    return path
