"""The MEMS IMU on the imu CAN bus (Table 2.3): specific force at its mounting point (lever arm)
and angular rates, with white noise, a turn-on bias plus a bias random walk, and the DBC
quantisation."""

from __future__ import annotations

import math
from typing import Any, Mapping, NamedTuple

import numpy as np
import pandas as pd

from evade.sim.sensors.kinematics import specific_force_at_point_b
from evade.sim.sensors.signals import DEG, LSB, quantise


class ImuRows(NamedTuple):
    """The rows of one block: the measurements and the true biases at the sample times."""

    imu: pd.DataFrame     # t, f_x..f_z [m/s^2], w_x..w_z [rad/s] (b-frame at the IMU)
    bias: pd.DataFrame    # t, t_sim, bias_f_x..z, bias_w_x..z (for the truth table)


class Imu:
    """The IMU's error state (biases) and its noise generators; ``d_b`` the IMU from CG (b)."""

    def __init__(self, cfg: Mapping[str, Any], d_b: np.ndarray, rng_bias: np.random.Generator,
                 rng_walk: np.random.Generator, rng_white: np.random.Generator) -> None:
        self.cfg = cfg
        self.d_b = d_b
        self.rng_walk = rng_walk
        self.rng_white = rng_white
        # turn-on biases, drawn once
        self.bias_f = rng_bias.normal(0.0, cfg["accel_bias_mps2"], 3)
        self.bias_w = rng_bias.normal(0.0, cfg["gyro_bias_dps"] * DEG, 3)

    def measure(self, s: dict[str, np.ndarray]) -> ImuRows:
        """The IMU rows at the sample times of the state ``s`` (evade.sim.sensors.sampling.state_at)."""
        c = self.cfg
        n = len(s["t_sim"])
        dt = 1.0 / c["rate_hz"]
        f = specific_force_at_point_b(s["f"], s["w"], s["wdot"], self.d_b)
        # bias random walk (3.8), (3.9 as corrected in ERRATA): b_k = b_(k-1) + sigma_rw sqrt(dt) n_k
        walk = self.rng_walk.normal(0.0, 1.0, (n, 6)) * math.sqrt(dt)
        bf = self.bias_f + np.cumsum(walk[:, :3] * c["accel_bias_walk_mps2_rts"], axis=0)
        bw = self.bias_w + np.cumsum(walk[:, 3:] * c["gyro_bias_walk_dps_rts"] * DEG, axis=0)
        if n:
            self.bias_f, self.bias_w = bf[-1].copy(), bw[-1].copy()
        white = self.rng_white.normal(0.0, 1.0, (n, 6))
        # sensor error model (3.6), (3.7): f~ = f + b_a + n_a, w~ = w + b_w + n_w
        f_meas = quantise(f + bf + white[:, :3] * c["accel_noise_mps2"], LSB["accel_mps2"])
        w_meas = quantise((s["w"] + bw) / DEG + white[:, 3:] * c["gyro_noise_dps"], LSB["rate_dps"]) * DEG
        t = s["t_log"] + c["latency_s"]
        imu = pd.DataFrame({"t": t, "f_x": f_meas[:, 0], "f_y": f_meas[:, 1], "f_z": f_meas[:, 2],
                            "w_x": w_meas[:, 0], "w_y": w_meas[:, 1], "w_z": w_meas[:, 2]})
        bias = pd.DataFrame({"t": t, "t_sim": s["t_sim"],
                             **{f"bias_f_{ax}": bf[:, i] for i, ax in enumerate("xyz")},
                             **{f"bias_w_{ax}": bw[:, i] for i, ax in enumerate("xyz")}})
        return ImuRows(imu, bias)
