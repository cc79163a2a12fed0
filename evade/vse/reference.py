"""Inputs and references beside the filter: ideal navigation inputs from a simulated drive's
truth, and the Correvit reference moved to CG."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from evade.errors import DataError
from evade.vse.inputs import align_to

def nav_inputs_from_truth(truth: pd.DataFrame, rng: np.random.Generator, sigma_accel_mps2: float = 0.05,
                          sigma_yaw_rate_rad_s: float = 1e-3, sigma_speed_mps: float = 0.01) -> pd.DataFrame:
    """The nav.parquet CG columns the estimator reads (4.1)-(4.5), made from the simulator's truth
    at CG (columns t, a_x, a_y, yaw_rate, v_x, v_y, vel_n, vel_e, yaw) with white noise added to the
    accelerations, the yaw rate and the speed: "ideal" navigation inputs, to validate the estimator
    on its own. The truth's accelerations are those of the CG, so they include the w_dot x r term."""
    n = len(truth)
    return pd.DataFrame({
        "t": truth["t"],
        "a_x_cg": truth["a_x"] + rng.normal(0.0, sigma_accel_mps2, n),
        "a_y_cg": truth["a_y"] + rng.normal(0.0, sigma_accel_mps2, n),
        "yaw_rate_cg": truth["yaw_rate"] + rng.normal(0.0, sigma_yaw_rate_rad_s, n),
        "v_cg": np.hypot(truth["v_x"], truth["v_y"]) + rng.normal(0.0, sigma_speed_mps, n),
        "vel_n_cg": truth["vel_n"], "vel_e_cg": truth["vel_e"], "yaw": truth["yaw"], "mode": "nominal"})


# --------------------------------------------------------------------------------------------
# Correvit reference at CG
# --------------------------------------------------------------------------------------------

def correvit_at_cg(correvit_df: pd.DataFrame, nav: pd.DataFrame, profile) -> pd.DataFrame:
    """The Correvit velocities transferred to CG on nav's time base: columns t, v_x, v_y.

    The sensor (at mounting.r_imu_correvit_b_m, yaw misalignment correvit_yaw_misalignment_rad,
    positive left) measures v_s in its own axes; rotated into the vehicle frame (forward-left)
    and moved to CG as a rigid body, v_CG = v_s + omega x r_s,CG with omega = psi' e_z (nav's
    yaw_rate_cg). Rows outside the Correvit's span or across gaps > vse.input_max_gap_s are NaN.
    """
    for col in ("t", "v_long", "v_lat"):
        if col not in correvit_df.columns:
            raise DataError(f"correvit table lacks column '{col}'; expected t, v_long, v_lat")
    if "yaw_rate_cg" not in nav.columns:
        raise DataError("nav table lacks 'yaw_rate_cg' needed to move the Correvit velocity to CG")
    m = profile["mounting"]
    t = nav["t"].to_numpy(np.float64)
    gap = profile["vse"]["input_max_gap_s"]
    tc = correvit_df["t"].to_numpy(np.float64)
    v_long = align_to(t, tc, correvit_df["v_long"].to_numpy(np.float64), gap)
    v_lat = align_to(t, tc, correvit_df["v_lat"].to_numpy(np.float64), gap)
    mis = float(m["correvit_yaw_misalignment_rad"])
    # sensor axes -> vehicle axes (forward-left): rotate by the misalignment
    v_sx = v_long * math.cos(mis) - v_lat * math.sin(mis)
    v_sy = v_long * math.sin(mis) + v_lat * math.cos(mis)
    # lever arm sensor -> CG, b-frame (FRD) -> vehicle frame (FLU)
    r_b = np.asarray(m["r_imu_cg_b_m"], float) - np.asarray(m["r_imu_correvit_b_m"], float)
    r_x, r_y = r_b[0], -r_b[1]
    yaw_rate = nav["yaw_rate_cg"].to_numpy(np.float64)
    return pd.DataFrame({"t": t, "v_x": v_sx - yaw_rate * r_y, "v_y": v_sy + yaw_rate * r_x})
