"""Units and the resolution of the CAN signals: the scale factors of formats/dbc/evade_*.dbc
(a test checks that they agree). The streams carry values already quantised to them."""

from __future__ import annotations

import math

import numpy as np

LSB = {
    "accel_mps2": 0.001,        # evade_imu.dbc IMU_Accel.AccelX/Y/Z
    "rate_dps": 0.01,           # evade_imu.dbc IMU_Rate.RateX/Y/Z
    "wheel_speed_kph": 0.01,    # evade_vehicle.dbc Bremse_3.Radgeschw__*_4_1 (VW PQ)
    "bevel_deg": 0.15,          # evade_vehicle.dbc Lenkhilfe_3.LH3_BLW (VW PQ)
    "brake_bar": 0.1,           # evade_vehicle.dbc Bremse_5.BR5_Bremsdruck (VW PQ)
    "steer_ref_deg": 0.002,     # evade_testrig.dbc Testrig_Cmd.SteerAngleRef
    "accel_ref_mps2": 0.001,    # evade_testrig.dbc Testrig_Cmd.AccelRef
    "v_long_mps": 0.002,        # evade_testrig.dbc Correvit.VLong
    "v_lat_mps": 0.001,         # evade_testrig.dbc Correvit.VLat
}
RAW_MAX = {"wheel_speed_kph": 2**15 - 1, "bevel_deg": 2**12 - 1, "brake_bar": 2**12 - 1}

DEG = math.pi / 180.0
KPH = 1.0 / 3.6
BAR = 1.0e5


def quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    """Round to the signal resolution ``lsb`` (what a DBC signal with that scale can carry)."""
    return np.round(np.asarray(x, dtype=np.float64) / lsb) * lsb

