"""Sensor models of the simulated test vehicle (ch. 2.2, Tables 2.2, 2.3 and B.2).

:class:`SensorSuite` (suite.py: the table of streams, rates and buses) turns blocks of plant rows
into the rows each device sends. One module a device or concern:

config        the ``[sensors]`` section: SENSOR_DEFAULTS (defaults + schema), sensor_config
imu           MEMS IMU (lever arm, noise, turn-on bias, bias random walk)
gnss          u-blox receiver: NAV-PVT rows, output delay, serial line, arrival queue
time_pulse    TIM-TP messages and the time-pulse edges at the logger
gps_time      GPS weeks, leap seconds, NAV-PVT's UTC fields
vehicle_can   wheel speeds, EPS bevel angle (steering lookup table), brake pressure
oxts          OxTS RT3003 reference
testrig       test-rig commands and the Correvit
noise         first- and second-order Gauss-Markov processes
kinematics    points on the rigid body, small geodetic offsets
signals       units and the DBC resolution of the CAN signals
sampling      plant blocks, sample grids, the state interpolated onto them
canonical     the canonical tables a perfect decoder would give
circle        a closed-form circle drive for tests
"""

from evade.sim.sensors.canonical import canonical_tables
from evade.sim.sensors.circle import kinematic_circle_block
from evade.sim.sensors.config import SENSOR_DEFAULTS, SENSOR_SCHEMA, sensor_config, sensor_key_docs
from evade.sim.sensors.gnss import NAV_PVT_FRAME_BYTES, course_noise_sigma_rad
from evade.sim.sensors.gps_time import GPS_EPOCH, GPS_UTC_LEAPS, WEEK_S, gps_to_utc_fields, gps_utc_leap_s
from evade.sim.sensors.kinematics import (WGS84_A, WGS84_E2, dcm_b_to_n, offset_llh, specific_force_at_point_b,
                                          velocity_at_point_n, wgs84_radii, wrap_pi)
from evade.sim.sensors.noise import gauss_markov, second_order_gauss_markov, second_order_gauss_markov_transition
from evade.sim.sensors.signals import BAR, DEG, KPH, LSB, RAW_MAX, quantise
from evade.sim.sensors.suite import SensorSuite
from evade.sim.sensors.time_pulse import TIM_TP_FRAME_BYTES
from evade.sim.sensors.vehicle_can import interp_linear_ends

__all__ = [
    "BAR", "DEG", "GPS_EPOCH", "GPS_UTC_LEAPS", "KPH", "LSB", "NAV_PVT_FRAME_BYTES", "RAW_MAX", "SENSOR_DEFAULTS",
    "SENSOR_SCHEMA", "TIM_TP_FRAME_BYTES", "WEEK_S", "WGS84_A", "WGS84_E2", "SensorSuite", "canonical_tables",
    "course_noise_sigma_rad", "dcm_b_to_n", "gauss_markov", "gps_to_utc_fields", "gps_utc_leap_s",
    "interp_linear_ends", "kinematic_circle_block", "offset_llh", "quantise", "second_order_gauss_markov",
    "second_order_gauss_markov_transition", "sensor_config", "sensor_key_docs", "specific_force_at_point_b",
    "velocity_at_point_n", "wgs84_radii", "wrap_pi",
]
