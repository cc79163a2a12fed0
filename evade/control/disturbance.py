"""Disturbance estimator of ch. 5.6: an EKF on the relative kinematics (5.73)-(5.90).

State (5.77) ``x = [dpsi, dy, d_dy]``, input (5.78) ``u = [v_x, v_y, psi_dot, kappa]``,
measurement (5.83) ``y = [dpsi, dy]`` from the path planner. Noise as Table E.1 with the
thesis' convention Q_k = Q / T_s (5.87, E.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from evade.geo import wrap_pi


def relative_kinematics_rhs(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(5.73)-(5.75) f = [psi_dot - kappa v_CG, v_CG sin(dpsi) + v_y + d_dy, 0]."""
    v_x, v_y, r, kappa = u
    v = math.hypot(v_x, v_y)
    return np.array([r - kappa * v, v * math.sin(x[0]) + v_y + x[2], 0.0])


def relative_kinematics_jacobian(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """df/dx of (5.73)-(5.75)."""
    v = math.hypot(u[0], u[1])
    return np.array([[0.0, 0.0, 0.0], [v * math.cos(x[0]), 0.0, 1.0], [0.0, 0.0, 0.0]])


def rk4_step(x: np.ndarray, u: np.ndarray, ts: float) -> np.ndarray:
    """(5.86) explicit fourth-order Runge-Kutta over one sample, input held."""
    k1 = relative_kinematics_rhs(x, u)
    k2 = relative_kinematics_rhs(x + 0.5 * ts * k1, u)
    k3 = relative_kinematics_rhs(x + 0.5 * ts * k2, u)
    k4 = relative_kinematics_rhs(x + ts * k3, u)
    return x + ts / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


H_MEAS = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])   # (5.79)-(5.80)


@dataclass
class DisturbanceEstimator:
    ts: float
    q: np.ndarray          # continuous Q (E.4)
    r: np.ndarray          # R (E.4)
    p0: np.ndarray         # initial covariance
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))
    p: np.ndarray = field(default_factory=lambda: np.eye(3))
    initialised: bool = False
    last_innovation: np.ndarray = field(default_factory=lambda: np.zeros(2))

    @staticmethod
    def from_profile(profile) -> "DisturbanceEstimator":
        c = profile["disturbance"]
        q = np.diag([c["sigma_q_dpsi_rate"], c["sigma_q_dy_rate"], c["sigma_q_d_rate"]]) ** 2
        r = np.diag([c["sigma_r_dpsi"], c["sigma_r_dy"]]) ** 2
        p0 = np.diag([c["sigma0_dpsi"], c["sigma0_dy"], c["sigma0_d"]]) ** 2
        return DisturbanceEstimator(c["sample_time_s"], q, r, p0)

    def reset(self, dpsi: float, dy: float, d0: float = 0.0) -> None:
        """Start at the planner's first measurement (manoeuvre start)."""
        self.x = np.array([dpsi, dy, d0])
        self.p = self.p0.copy()
        self.initialised = True

    def predict(self, u: np.ndarray) -> None:
        """(5.86)-(5.87): RK4 state prediction, P- = F P+ F' + Q/T_s."""
        # F = expm(A T_s) = I + A T_s exactly, as A^2 = 0 for (5.73)-(5.75)
        f = np.eye(3) + relative_kinematics_jacobian(self.x, u) * self.ts
        self.x = rk4_step(self.x, u, self.ts)
        self.p = f @ self.p @ f.T + self.q / self.ts

    def update(self, y: np.ndarray) -> None:
        """(5.88)-(5.90) with the planner's dpsi and dy; Joseph form for symmetry."""
        h = H_MEAS
        s = h @ self.p @ h.T + self.r
        k = np.linalg.solve(s, h @ self.p).T          # (5.88)
        innov = np.asarray(y, float) - h @ self.x
        innov[0] = wrap_pi(innov[0])
        self.x = self.x + k @ innov                    # (5.89)
        ikh = np.eye(3) - k @ h                        # (5.90)
        self.p = ikh @ self.p @ ikh.T + k @ self.r @ k.T
        self.p = 0.5 * (self.p + self.p.T)
        self.last_innovation = innov

    def step(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        if not self.initialised:
            self.reset(float(y[0]), float(y[1]))
        else:
            self.predict(u)
            self.update(y)
        return self.x.copy()
