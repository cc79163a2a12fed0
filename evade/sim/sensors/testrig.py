"""The test-rig CAN bus (ch. 2.2.1.4): the commands and the manoeuvre flag (Testrig_Cmd) and the
Correvit's velocity over ground at the rear bumper, in its own (misaligned) sensor frame."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.sim.sensors.signals import DEG, LSB, quantise


def testrig_commands(a: dict[str, np.ndarray], ts: np.ndarray, t_log: np.ndarray) -> pd.DataFrame:
    """The ``commands`` rows at ``ts`` (simulation time), stamped ``t_log``: the value last set at or
    before the sample (zero-order hold), in the DBC resolution."""
    x = a["t_sim"]
    idx = np.clip(np.searchsorted(x, ts, side="right") - 1, 0, len(x) - 1)
    return pd.DataFrame({"t": t_log,
                         "steer_angle_ref": quantise(a["steer_angle_ref"][idx] / DEG, LSB["steer_ref_deg"]) * DEG,
                         "accel_ref": quantise(a["accel_ref"][idx], LSB["accel_ref_mps2"]),
                         "maneuver_active": a["maneuver_active"][idx] > 0.5})


class Correvit:
    """The optical velocity sensor at ``d_b`` from CG (b-frame), turned by ``yaw_misalignment_rad``
    (positive left) in the road plane; white noise and DBC resolution."""

    def __init__(self, cfg: Mapping[str, Any], d_b: np.ndarray, yaw_misalignment_rad: float,
                 rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.d_b = d_b
        self.yaw = yaw_misalignment_rad
        self.rng = rng

    def measure(self, s: dict[str, np.ndarray], t_log: np.ndarray) -> pd.DataFrame:
        """The ``correvit`` rows (t, v_long, v_lat) of the state ``s``, stamped ``t_log``."""
        # velocity over ground at the sensor, b-frame: R_n^b v_CG^n + w x d
        v_b = np.einsum("nji,nj->ni", s["R"], s["v_n"]) + np.cross(s["w"], np.broadcast_to(self.d_b, s["w"].shape))
        v_long, v_lat = v_b[:, 0], -v_b[:, 1]            # sensor frame forward-left
        cy, sy = math.cos(self.yaw), math.sin(self.yaw)
        v_long_s = cy * v_long + sy * v_lat            # sensor rotated by the misalignment (positive left)
        v_lat_s = -sy * v_long + cy * v_lat
        white = self.rng.normal(0.0, 1.0, (len(t_log), 2)) * self.cfg["noise_mps"]
        return pd.DataFrame({"t": t_log, "v_long": quantise(v_long_s + white[:, 0], LSB["v_long_mps"]),
                             "v_lat": quantise(v_lat_s + white[:, 1], LSB["v_lat_mps"])})
