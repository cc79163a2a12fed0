"""A minimal plant for the control tests: the nonlinear single-track model of the controller
integrated in the m-frame (no estimators). The simulator (evade.sim) is the honest plant; this one
isolates planner, disturbance estimator and MPC."""

from __future__ import annotations

import math

import numpy as np

from evade.control.chain import ControlChain, Estimates
from evade.control.lateral import lateral_model_from_profile, lateral_rhs


def run_model_loop(profile, chain: ControlChain, v0: float, t_end: float, yaw_bias: float = 0.0,
                   dt: float = 0.002, path_start=(0.0, 0.0, 0.0)):
    plant = lateral_model_from_profile(profile, 1.0, 1.0)
    st = np.array([v0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    x, y, psi = path_start
    dref = 0.0
    rows, log = [], []
    n_sub = int(round(chain.sample_time_s / dt))
    for k in range(int(t_end / dt)):
        t = k * dt
        if k % n_sub == 0:
            est = Estimates(t, x, y, psi + yaw_bias, st[0], st[1], st[2], st[3])
            if k == 0:
                chain.start(est)
            row = chain.step(est)
            if row is not None:
                row["true_x"], row["true_y"], row["true_psi"] = x, y, psi
                rows.append(row)
                dref = row["steer_angle_ref"]
            elif chain.finished:
                break
            log.append((t, x, y, psi, *st[:4], dref))
        f = lateral_rhs(st, np.array([dref]), 0.0, plant)[0]
        st = st + dt * f
        x += dt * (st[0] * math.cos(psi) - st[1] * math.sin(psi))
        y += dt * (st[0] * math.sin(psi) + st[1] * math.cos(psi))
        psi += dt * st[2]
    return rows, np.array(log)


import pytest


@pytest.fixture
def model_loop():
    return run_model_loop
