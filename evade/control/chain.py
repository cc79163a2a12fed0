"""The control part of the pipeline (Fig. 5.2): path planner -> disturbance estimator -> MPC.

:class:`ControlChain` is fed one sample of estimates per planner step (T_s = 0.02 s, ch. 6.1)
and runs the controller every ``T_s,MPC / T_s,planner`` steps (1 for steering-only, 2 for
steering/braking). It is used unchanged by the open-loop replay (``run_open_loop``) and by the
closed loop (``evade.closed_loop``). Each controller step yields one row of control.parquet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evade.control.combined import (SteeringBrakingController, acceleration_reference, braking_deceleration,
                                    coasting_deceleration, combined_axle_forces)
from evade.control.disturbance import DisturbanceEstimator
from evade.control.lateral import SteeringController, lateral_axle_forces
from evade.control.path import path_from_profile, plan
from evade.control.speed_profile import SpeedProfile
from evade.errors import ConfigError
from evade.runlog import RunLog


@dataclass
class Estimates:
    """Inputs of the chain at one planner step (vehicle frame at CG FLU; m-frame pose of CG)."""

    t: float
    x_m: float
    y_m: float
    yaw_m: float
    v_x: float
    v_y: float
    yaw_rate: float
    steer_angle: float      # measured wheel steering angle (CAN)
    theta_fy: float = 1.0   # VSE adaptation state (4.x)
    a_x: float = 0.0        # longitudinal acceleration at CG (for 5.45)
    a_y: float = math.nan   # lateral acceleration at CG (logged only)


class ControlChain:
    def __init__(self, profile, controller: str | None = None, backend: str | None = None,
                 adaptive: bool | None = None, log: RunLog | None = None, lateral_model=None) -> None:
        self.profile = profile
        self.kind = controller or profile["mpc"]["controller"]
        self.log = log or RunLog()
        self.path = path_from_profile(profile)
        self.path_table_end = (float(profile["path"]["table_x_m"][-1]) if profile["path"]["kind"] == "table"
                               else math.inf)
        pcfg = profile["path"]
        self.newton = (pcfg["newton_tol_m"], pcfg["newton_max_iter"])
        self.de = DisturbanceEstimator.from_profile(profile)
        if self.kind == "lateral":
            self.ctrl = SteeringController(profile, backend=backend, adaptive=adaptive, model=lateral_model)
        elif self.kind == "combined":
            self.ctrl = SteeringBrakingController(profile, backend=backend)
        else:
            raise ConfigError(f"mpc.controller = '{self.kind}': expected one of lateral | combined")
        ratio = self.ctrl.sample_time_s / self.de.ts
        self.substeps = int(round(ratio))
        if self.substeps < 1 or abs(ratio - self.substeps) > 1e-9:
            raise ConfigError(f"mpc.{self.kind}.sample_time_s = {self.ctrl.sample_time_s} must be a multiple of "
                              f"disturbance.sample_time_s = {self.de.ts}")
        self.min_speed = profile["mpc"]["min_speed_mps"]
        self.speed: SpeedProfile | None = None
        self.t0: float | None = None
        self.u_prev = np.zeros(1 if self.kind == "lateral" else 2)
        self.active = False
        self.finished = False
        self.n_steps = 0
        self.n_failures = 0
        self.accel_ref = 0.0
        self.last_row: dict | None = None

    @property
    def sample_time_s(self) -> float:
        return self.de.ts

    def start(self, est: Estimates) -> None:
        """Manoeuvre start: planner/estimator reset, u_k-1 = the measured steering angle."""
        self.t0 = est.t
        self.active = True
        self.finished = False
        self.de.initialised = False
        v_cg = math.hypot(est.v_x, est.v_y)
        self.speed = SpeedProfile.from_profile(self.profile, v_cg)
        if self.kind == "lateral":
            self.u_prev = np.array([est.steer_angle])
        else:
            self.u_prev = np.array([est.steer_angle, 0.0])
        self.n_steps = 0
        self.log.info("control", f"manoeuvre start, v_CG = {v_cg:.2f} m/s, controller {self.kind} "
                                 f"({self.ctrl.backend})", t=est.t)

    def stop(self, t: float, why: str) -> None:
        if self.active:
            self.log.info("control", f"manoeuvre end: {why}", t=t)
        self.active = False
        self.finished = True
        self.accel_ref = 0.0

    def step(self, est: Estimates) -> dict | None:
        """One planner step; returns the control row when the controller ran, else None."""
        if not self.active:
            return None
        v_cg = math.hypot(est.v_x, est.v_y)
        # steering-only: ends behind the path (path.end_x_m); steering/braking: by the stop logic
        x_end = self.path.x_end_m if self.kind == "lateral" else self.path_table_end
        if est.x_m >= x_end:
            self.stop(est.t, f"x^m = {est.x_m:.1f} m passed path.end_x_m")
            return None
        if v_cg < self.min_speed:
            self.stop(est.t, f"v_CG = {v_cg:.2f} m/s below mpc.min_speed_mps (ch. 6.3.1)")
            return None
        ts, hp = self.ctrl.sample_time_s, self.ctrl.prediction_horizon
        pl = plan(self.path, est.x_m, est.y_m, est.yaw_m, v_cg, ts, hp, *self.newton)
        # (5.81)-(5.90) disturbance estimator at the planner rate
        xd = self.de.step(np.array([est.v_x, est.v_y, est.yaw_rate, float(pl.kappa[0])]),
                          np.array([pl.dpsi, pl.dy]))
        run = self.n_steps % self.substeps == 0
        self.n_steps += 1
        if not run:
            return None
        t_rel = est.t - self.t0
        row = {"t": est.t, "dy": pl.dy, "dpsi": pl.dpsi, "dy_est": xd[1], "dpsi_est": xd[0], "d_dy": xd[2],
               "kappa": float(pl.kappa[0]), "x_bar": pl.x_bar, "newton_iterations": pl.newton_iterations,
               "v_cg": v_cg, "theta_fy": est.theta_fy, "x_m": est.x_m, "y_m": est.y_m, "yaw_m": est.yaw_m,
               "v_x": est.v_x, "v_y": est.v_y, "yaw_rate": est.yaw_rate}
        if self.kind == "lateral":
            x = np.array([est.v_x, est.v_y, est.yaw_rate, est.steer_angle, xd[0], xd[1], xd[2]])
            cs = self.ctrl.step(x, float(self.u_prev[0]), pl.kappa, est.theta_fy)
            self.accel_ref = 0.0
            row.update(v_ref=math.nan, a_x_br=math.nan, a_x_br_ref=math.nan)
            fyf = lateral_axle_forces(x, self.ctrl.model, est.theta_fy if self.ctrl.adaptive else 1.0)[0]
        else:
            m = self.ctrl.model.base.mass_kg
            x0 = np.array([est.v_x, est.v_y, est.yaw_rate, est.steer_angle, 0.0, xd[0], xd[1], xd[2]])
            fyf = combined_axle_forces(x0, self.ctrl.model)[0]
            a_coast = coasting_deceleration(est.v_x, self.ctrl.model)[0]
            x0[4] = braking_deceleration(est.a_x, fyf, est.steer_angle, m, a_coast)    # (5.45)
            v_ref = self.speed.horizon(t_rel, ts, hp)
            hold = self.speed.standstill_in_horizon(t_rel, ts, hp)
            cs = self.ctrl.step(x0, self.u_prev, pl.kappa, v_ref, hold_deceleration=hold)
            self.accel_ref = acceleration_reference(float(cs.u[1]), fyf, est.steer_angle, m, a_coast)  # (5.51)
            row.update(v_ref=float(self.speed.reference(t_rel)), a_x_br=x0[4], a_x_br_ref=float(cs.u[1]),
                       stop_logic=hold)
        sol = cs.solution
        self.u_prev = cs.u.copy()
        if sol.failed:
            self.n_failures += 1
            self.log.count("control.qp_failures")
            self.log.count(f"control.fallback_{self.ctrl.mpc.fallback.last_mode}")   # evade/control/fallback.py
            self.log.warning("control", f"QP {sol.result.status}: previous plan applied, shifted", t=est.t,
                             key="qp_failure")
        row.update(
            steer_angle_ref=float(cs.u[0]), accel_ref=self.accel_ref, steer_angle=est.steer_angle,
            fy_front=fyf,
            slack_front=float(sol.slack[0]), slack_rear=float(sol.slack[1]),
            alpha_front=float(cs.alpha[0]), alpha_rear=float(cs.alpha[1]),
            alpha_pred_front=float(sol.alpha_pred[0, 0]), alpha_pred_rear=float(sol.alpha_pred[0, 1]),
            alpha_min_front=float(cs.alpha_min[0]), alpha_max_front=float(cs.alpha_max[0]),
            alpha_min_rear=float(cs.alpha_min[1]), alpha_max_rear=float(cs.alpha_max[1]),
            dy_pred_1=float(sol.y_pred[0, 0]),
            v_pred_1=float(sol.y_pred[0, 1]) if sol.y_pred.shape[1] > 1 else math.nan,
            du_steer_0=float(sol.du_plan[0, 0]),
            active_steer_rate=sol.active["rate_0"], active_steer_limit=sol.active["limit_0"],
            active_accel_rate=sol.active.get("rate_1", False), active_accel_limit=sol.active.get("limit_1", False),
            active_alpha_front=sol.active["alpha_front"], active_alpha_rear=sol.active["alpha_rear"],
            slip_violation=max(0.0, float(cs.alpha[0] - cs.alpha_max[0]), float(cs.alpha_min[0] - cs.alpha[0]),
                               float(cs.alpha[1] - cs.alpha_max[1]), float(cs.alpha_min[1] - cs.alpha[1])),
            a_x=est.a_x, a_y=est.a_y, a_hor=math.hypot(est.a_x, est.a_y),
            # status: "solved" or "failed:<backend status>"; solver_status: the backend's own word
            status="failed:" + sol.result.status if sol.failed else "solved", solver_status=sol.result.status,
            failed=sol.failed, iterations=sol.result.iterations,
            solve_ms=sol.result.solve_ms, step_ms=cs.step_ms,
        )
        self.last_row = row
        return row
