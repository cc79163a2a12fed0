"""The series vehicle signals on the vehicle CAN bus (VW PQ messages Bremse_3, Lenkhilfe_3,
Bremse_5): wheel speeds [km/h], the EPS bevel angle [deg] through the profile's steering lookup
table (ch. 2.2.2.1, Fig. 2.9) and the brake pressure [bar], with noise, DBC resolution and range."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.sim.sensors.signals import BAR, DEG, KPH, LSB, RAW_MAX, quantise


def interp_linear_ends(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Piecewise-linear table lookup, continued linearly beyond the first and last segment."""
    x = np.asarray(x, dtype=np.float64)
    out = np.interp(x, xp, fp)
    lo, hi = x < xp[0], x > xp[-1]
    out[lo] = fp[0] + (x[lo] - xp[0]) * (fp[1] - fp[0]) / (xp[1] - xp[0])
    out[hi] = fp[-1] + (x[hi] - xp[-1]) * (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    return out


class SteeringTable:
    """The profile's lookup table EPS bevel angle -> front wheel angle [rad] and its inverse;
    without a table (fewer than two points) the two angles are the same."""

    def __init__(self, lut_in: np.ndarray, lut_out: np.ndarray) -> None:
        self.lut_in = lut_in      # bevel [rad]
        self.lut_out = lut_out    # wheel [rad]

    def bevel_from_wheel_angle(self, delta: np.ndarray) -> np.ndarray:
        """EPS bevel angle [rad] for a front wheel angle [rad]: the inverse of the profile's
        lookup table bevel -> wheel (ch. 2.2.2.1, Fig. 2.9); linear beyond its ends."""
        if self.lut_in.size < 2:
            return np.asarray(delta, dtype=np.float64)
        return interp_linear_ends(delta, self.lut_out, self.lut_in)

    def wheel_angle_from_bevel(self, bevel: np.ndarray) -> np.ndarray:
        """Front wheel angle [rad] from the EPS bevel angle [rad] through the lookup table."""
        if self.lut_in.size < 2:
            return np.asarray(bevel, dtype=np.float64)
        return interp_linear_ends(bevel, self.lut_in, self.lut_out)


class VehicleCan:
    """Wheel speeds, bevel angle and brake pressure sampled at ``ts`` (simulation time)."""

    def __init__(self, cfg: Mapping[str, Any], steering: SteeringTable, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.steering = steering
        self.rng = rng

    def measure(self, a: dict[str, np.ndarray], ts: np.ndarray) -> pd.DataFrame:
        """The ``vehicle`` rows (DBC units) at ``ts`` from the block arrays ``a``."""
        c = self.cfg
        n = len(ts)
        x = a["t_sim"]
        white = self.rng.normal(0.0, 1.0, (n, 6))
        out: dict[str, np.ndarray] = {"t": np.interp(ts, x, a["t_log"]) + c["latency_s"]}
        for i, w in enumerate(("fl", "fr", "rl", "rr")):
            v_true = np.interp(ts, x, a[f"wheel_speed_{w}"])
            v = np.abs(v_true + white[:, i] * c["wheel_speed_noise_mps"])   # an unsigned magnitude
            v[np.abs(v_true) < c["wheel_speed_min_kph"] * KPH] = 0.0           # no pulses: standstill
            out[f"wheel_speed_{w}_kph"] = np.clip(quantise(v / KPH, LSB["wheel_speed_kph"]), 0.0,
                                                  RAW_MAX["wheel_speed_kph"] * LSB["wheel_speed_kph"])
        delta = np.interp(ts, x, a["steer_angle"])
        bevel_deg = self.steering.bevel_from_wheel_angle(delta) / DEG + white[:, 4] * c["steer_bevel_noise_deg"]
        lim = RAW_MAX["bevel_deg"] * LSB["bevel_deg"]
        out["steer_bevel_deg"] = np.clip(quantise(bevel_deg, LSB["bevel_deg"]), -lim, lim)
        p_bar = np.interp(ts, x, a["brake_pressure"]) / BAR + white[:, 5] * c["brake_pressure_noise_bar"]
        out["brake_pressure_bar"] = np.clip(quantise(p_bar, LSB["brake_bar"]), 0.0, RAW_MAX["brake_bar"] * LSB["brake_bar"])
        return pd.DataFrame(out)
