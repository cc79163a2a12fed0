"""What a perfect decoder with a perfect time sync makes of the sensor streams: the canonical
tables (evade.schema.TABLES, SI), GNSS rows with their true ``t_valid``."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.sim.sensors.kinematics import wrap_pi
from evade.sim.sensors.signals import BAR, DEG, KPH


def canonical_tables(streams: Mapping[str, Any], lut_in: np.ndarray | None = None,
                     lut_out: np.ndarray | None = None) -> dict[str, pd.DataFrame]:
    """See :meth:`evade.sim.sensors.SensorSuite.canonical`; ``lut_in``/``lut_out`` the bevel ->
    wheel angle table [rad]. Streams that are absent or empty give empty tables with the canonical columns."""
    from evade.schema import TABLES

    def get(name: str, cols) -> pd.DataFrame | None:
        df = streams.get(name)
        if df is None or len(df) == 0 or not set(cols) <= set(df.columns):
            return None
        return df.reset_index(drop=True)

    out: dict[str, pd.DataFrame] = {}
    imu = get("imu", ["t", "f_x"])
    if imu is not None:
        out["imu"] = imu[["t", "f_x", "f_y", "f_z", "w_x", "w_y", "w_z"]]
    v = get("vehicle", ["t", "steer_bevel_deg"])
    if v is not None:
        bevel = v["steer_bevel_deg"].to_numpy(np.float64) * DEG
        delta = np.interp(bevel, lut_in, lut_out) if lut_in is not None and len(lut_in) >= 2 else bevel
        out["vehicle"] = pd.DataFrame({
            "t": v["t"].to_numpy(),
            **{f"wheel_speed_{w}": v[f"wheel_speed_{w}_kph"].to_numpy() * KPH for w in ("fl", "fr", "rl", "rr")},
            "steer_angle": delta, "brake_pressure": v["brake_pressure_bar"].to_numpy() * BAR})
    p = get("gnss_pvt", ["iTOW", "t_valid"])
    if p is not None:
        out["gnss"] = pd.DataFrame({
            "t_valid": p["t_valid"].to_numpy(), "t_avail": p["t_avail"].to_numpy(),
            "itow": p["iTOW"].to_numpy(), "week": p["week"].to_numpy(),
            "lat": p["lat"].to_numpy(), "lon": p["lon"].to_numpy(), "height": p["height"].to_numpy(),
            "vel_n": p["velN"].to_numpy(), "vel_e": p["velE"].to_numpy(), "vel_d": p["velD"].to_numpy(),
            "course": wrap_pi(p["headMot"].to_numpy()), "h_acc": p["hAcc"].to_numpy(), "v_acc": p["vAcc"].to_numpy(),
            "s_acc": p["sAcc"].to_numpy(), "course_acc": p["headAcc"].to_numpy(),
            "fix_type": p["fixType"].to_numpy(), "num_sv": p["numSV"].to_numpy(),
            "valid": (p["flags"].to_numpy().astype(np.int64) & 1) == 1})
    pps = get("pps", ["t_log"])
    if pps is not None:
        out["pps"] = pps[["t_log", "tow_pulse", "week"]]
    cmd = get("commands", ["t"])
    if cmd is not None:
        out["commands"] = cmd[["t", "steer_angle_ref", "accel_ref", "maneuver_active"]]
    ref = get("reference", ["t"])
    if ref is not None:
        out["reference"] = ref[[*TABLES["reference"], "gps_time_s"]]
    cor = get("correvit", ["t"])
    if cor is not None:
        out["correvit"] = cor[["t", "v_long", "v_lat"]]
    for name in ("imu", "vehicle", "gnss", "pps", "commands", "reference", "correvit"):
        if name not in out:
            out[name] = pd.DataFrame({c: pd.Series(dtype=float) for c in TABLES[name]})
    return out
