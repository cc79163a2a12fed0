"""Vehicle state estimator of ch. 4: an EKF on the two-track model with tyre-force adaptation.

State x = [v_x, v_y, psi', theta_Fx, theta_Fy] (4.19)-(4.21) at CG, vehicle frame forward-left-up.
Inputs u = [delta, v^w_fl, v^w_fr, v^w_rl, v^w_rr, a_x, a_y] (4.22); measurements
y = [a_x, a_y, psi', v_CG, theta_Fx, theta_Fy] (4.23)-(4.28), where a_x, a_y, psi', v_CG are the
navigation filter's outputs transferred to CG (4.1)-(4.5; nav columns a_x_cg, a_y_cg,
yaw_rate_cg, v_cg) and the theta rows are virtual measurements that hold an adaptation state
while it is judged locally unobservable (4.27)-(4.28).

Per 100 Hz step: RK4 prediction of the state (4.36) and the covariance with the linearised model
(4.37, Q_k = Q/T_s, G_k = T_s df/du for the input noise; the random walks of theta per
vse.theta_random_walk); local observability of the adaptation states from the
condition numbers of three linearised observability matrices (4.42)-(4.47, Table D.2); update
with the cross-covariance S_k of input and measurement noise on a_x and a_y (4.38)-(4.40,
D.3-D.4). The Jacobians are analytic (forward-mode chain rule through the tyre model).

(4.1) moves the IMU's specific force to CG with the centripetal term only; with the IMU 1.44 m
behind CG the neglected angular-acceleration term reaches several m/s^2 in a sine manoeuvre.
evade.nav.run_nav adds it (zero-phase gyro derivative) and says so per row in the nav column
a_cg_angular_acceleration; where that column is false (e.g. a streaming caller of cg_outputs
without w_dot), or without the column when vse.accel_without_angular_acceleration is true, the
measurement model h_1, h_2 carries the term instead, -(psi'' e_z x r_IMU,CG) with psi'' = f_3,
beyond the printed (4.23)-(4.24) (see docs/vse.md).

Bad input pauses the estimator and it re-initialises when the input is good again (ch. 4.6.1:
off below a speed threshold): low speed, wheel-speed dropouts or implausible wheel speeds,
reverse driving, a steering angle out of range, missing navigation outputs, a diverged state.
Rows where it is paused have ``active`` false, the reason in ``inactive_reason`` and NaN
estimates; every pause is in the run log with its time span and reason. The adaptation states
survive a pause (the road does not change because the car stopped); v_x, v_y, psi' and P restart.

run_vse replays a whole drive; StreamingVSE feeds the same filter piece by piece (a closed loop)
and gives the same rows bit for bit: the compiled loop carries its state in a FilterState.

Public API (docs/dev/interfaces.md, section evade.vse)::

    vse_df = evade.vse.run_vse(tables, nav, profile, log, progress=None)
    sv = evade.vse.StreamingVSE(profile, log=None); sv.feed(nav_rows, vehicle_rows); sv.finish()
    evade.vse.correvit_at_cg(correvit_df, nav, profile); evade.vse.nav_inputs_from_truth(truth, rng)
    evade.vse.estimator_model(x, u, profile)

Modules: layout (the named indices of x, u, y, w and z = [x, u]), model (f, h and their partials,
RK4; ModelParams), ekf (discretisation, noise, update), observability (condition numbers,
(4.42)-(4.47)), adaptation (the gate, virtual measurements, rows of the update), kernel (the
compiled loop, EstimatorConfig, FilterState), guard (the guarded adaptation, vse.adaptation =
"guarded", (G1)-(G7)), yardstick (nav's lateral velocity at CG: the selector vse.adaptation =
"yardstick", the fused and pseudo-measured v_y, (Y1)-(Y9)), smoother (the offline RTS smoother,
vse.smoother), inputs
(alignment, plausibility, pauses), run (run_vse, StreamingVSE), reference (Correvit at CG, ideal
navigation inputs).
"""

from evade.vse.ekf import (NoiseMatrices, cross_covariance, discrete_transition, kalman_update_cross,
                           noise_input_matrix, noise_matrices)
from evade.vse.inputs import (INFO_REASONS, NAV_INPUTS, R_DIVERGED, R_LOW_SPEED, R_NAV, R_NAV_INIT,
                              R_NO_VEHICLE, R_OK, R_REVERSE, R_STEER, R_WHEEL_DROPOUT, R_WHEEL_IMPLAUSIBLE,
                              REASONS, STAGE, VEHICLE_INPUTS, PauseLog, align_to, angular_term_rows,
                              input_reasons, speed_gate, speed_hysteresis)
from evade.vse.kernel import EstimatorConfig, FilterState, StepInputs, estimator_config, run_steps
from evade.vse.layout import AX, AY, DEL, NU, NW, NX, NY, NZ, THX, THY, VW0, VX, VY, YR
from evade.vse.model import (ModelParams, estimator_model, model_eval, new_workspace, pack_parameters, rk4_step,
                             tyre_states)
from evade.vse.observability import (assess_observability, condition_from_gramian, observability_condition,
                                     observability_row_gramians, symmetric_eigenvalue_extremes)
from evade.vse.reference import correvit_at_cg, nav_inputs_from_truth
from evade.vse.run import StreamingVSE, run_vse

__all__ = ["run_vse", "StreamingVSE", "correvit_at_cg", "nav_inputs_from_truth", "estimator_model",
           "pack_parameters", "noise_matrices", "align_to", "input_reasons", "angular_term_rows", "PauseLog",
           "FilterState", "EstimatorConfig", "ModelParams", "NoiseMatrices", "REASONS", "STAGE"]
