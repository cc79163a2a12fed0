"""The OxTS RT3003 reference (Table 2.3) at its measurement point: the canonical ``reference``
table plus ``gps_time_s``, with the errors of the RT3003's own GNSS/INS filter (one consistent
trajectory: second-order Gauss-Markov position/velocity and attitude errors) and white raw IMU
noise."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import pandas as pd

from evade.sim.sensors.gps_time import WEEK_S
from evade.sim.sensors.kinematics import offset_llh, specific_force_at_point_b, velocity_at_point_n, wrap_pi
from evade.sim.sensors.noise import second_order_gauss_markov
from evade.sim.sensors.signals import DEG


class OxtsRt3003:
    """The RT3003's error states and noise generators; ``d_b`` its measurement point from CG (b)."""

    def __init__(self, cfg: Mapping[str, Any], d_b: np.ndarray, rng_pos: np.random.Generator,
                 rng_att: np.random.Generator, rng_white: np.random.Generator) -> None:
        o = self.cfg = cfg
        self.d_b = d_b
        self.rng_pos, self.rng_att, self.rng_white = rng_pos, rng_att, rng_white
        # position and velocity errors (n, e, d) x (p, v) and attitude errors (roll, pitch,
        # heading), drawn from their stationary distributions at the start
        self.pos_sigma = np.array([o["pos_sigma_h_m"], o["pos_sigma_h_m"], o["pos_sigma_v_m"]])
        self.pv_err = rng_pos.normal(0.0, 1.0, (3, 2)) * np.column_stack(
            [self.pos_sigma, np.full(3, o["vel_noise_mps"])])
        self.att_sigma = np.array([o["roll_pitch_noise_deg"], o["roll_pitch_noise_deg"], o["heading_noise_deg"]]) * DEG
        self.att_err = rng_att.normal(0.0, 1.0, (3, 2)) * np.column_stack(
            [self.att_sigma, np.full(3, o["att_rate_sigma_dps"] * DEG)])

    def measure(self, s: dict[str, np.ndarray], week0: int) -> pd.DataFrame:
        """The ``reference`` rows at the sample times of the state ``s`` (on the GPS grid);
        ``week0`` the GPS week of the continuous GPS axis ``s["gps"]``."""
        c = self.cfg
        n = len(s["t_sim"])
        dt = 1.0 / c["rate_hz"]
        # The RT3003's outputs come from its own GNSS/INS Kalman filter, so their errors are
        # low-frequency, not white at 100 Hz, and consistent with each other: the velocity error
        # is the rate of the position error (otherwise the reference's velocity would not
        # integrate to its own position change) and the attitude errors drift at the rate of the
        # filter's residual gyro bias (otherwise the heading would not follow the integrated
        # rates). Each pair is a second-order Gauss-Markov process per axis with the 1 sigma of
        # Table 2.3 for both, which fixes its time scale (sigma / rate sigma). No white part is
        # added: the integrated IMU noise between two 100 Hz outputs (0.02 m/s^2 x 0.01 s =
        # 2e-4 m/s, 0.2 deg/s x 0.01 s = 2e-3 deg) is negligible against the 1 sigma values.
        pv = second_order_gauss_markov(self.rng_pos.normal(0.0, 1.0, (n, 3, 2)), self.pv_err, dt,
                                       self.pos_sigma, c["vel_noise_mps"])
        att_rate = second_order_gauss_markov(self.rng_att.normal(0.0, 1.0, (n, 3, 2)), self.att_err,
                                             dt, self.att_sigma, c["att_rate_sigma_dps"] * DEG)
        att = att_rate[:, :, 0]
        if n:
            self.pv_err, self.att_err = pv[-1].copy(), att_rate[-1].copy()
        d_n = np.einsum("nij,j->ni", s["R"], self.d_b)
        lat, lon, h = offset_llh(s["lat"], s["lon"], s["height"], d_n + pv[:, :, 0])
        v = velocity_at_point_n(s["v_n"], s["R"], s["w"], self.d_b) + pv[:, :, 1]
        # specific force and angular rate are the RT3003's raw IMU outputs: white noise (Table 2.3)
        f = specific_force_at_point_b(s["f"], s["w"], s["wdot"], self.d_b)
        wn = self.rng_white.normal(0.0, 1.0, (n, 6))
        f = f + wn[:, 0:3] * c["accel_noise_mps2"]
        w = s["w"] + wn[:, 3:6] * c["gyro_noise_dps"] * DEG
        gps0 = week0 * WEEK_S
        return pd.DataFrame({
            "t": s["t_log"] + c["latency_s"], "lat": lat, "lon": lon, "height": h,
            "vel_n": v[:, 0], "vel_e": v[:, 1], "vel_d": v[:, 2],
            "roll": s["roll"] + att[:, 0], "pitch": s["pitch"] + att[:, 1],
            "heading": wrap_pi(s["yaw"] + att[:, 2]),
            "f_x": f[:, 0], "f_y": f[:, 1], "f_z": f[:, 2], "w_x": w[:, 0], "w_y": w[:, 1], "w_z": w[:, 2],
            "nav_status": np.full(n, int(c["nav_status"]), dtype=np.int64),
            "gps_time_s": gps0 + s["gps"],
            # the RT3003's own accuracy estimates (NCOM status channels 0, 3, 4, 5)
            "num_sats": np.full(n, 12, dtype=np.int64),
            "acc_n": np.full(n, c["pos_sigma_h_m"]), "acc_e": np.full(n, c["pos_sigma_h_m"]),
            "acc_d": np.full(n, c["pos_sigma_v_m"]),
            **{f"acc_vel_{a}": np.full(n, c["vel_noise_mps"]) for a in "ned"},
            "acc_heading": np.full(n, c["heading_noise_deg"] * DEG),
            "acc_pitch": np.full(n, c["roll_pitch_noise_deg"] * DEG),
            "acc_roll": np.full(n, c["roll_pitch_noise_deg"] * DEG),
        })
