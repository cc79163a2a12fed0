"""The canonical tables of DRIVE-FORMAT.md: names, units and frames of every column.

This is the contract between the decoders (:mod:`evade.formats`), the simulator and the replay.
Every column is SI (angles in rad) and every time is the logger clock in seconds (``t``,
``t_valid``, ``t_avail``, ``t_log``). :func:`column_meta` gives the unit and frame written into
the Arrow field metadata.
"""

from __future__ import annotations

from typing import NamedTuple


class Col(NamedTuple):
    unit: str
    frame: str
    description: str


_T = Col("s", "logger clock", "logger time (MCAP log_time) of the sample")

TABLES: dict[str, dict[str, Col]] = {
    "gnss": {
        "t_valid": Col("s", "logger clock", "time at which the GNSS solution is valid (iTOW mapped through the time pulse)"),
        "t_avail": Col("s", "logger clock", "time at which the frame was complete at the logger"),
        "itow": Col("s", "GPS time of week", "receiver iTOW"),
        "week": Col("-", "GPS", "GPS week number (-1 when unknown)"),
        "lat": Col("rad", "WGS84", "geodetic latitude of the antenna"),
        "lon": Col("rad", "WGS84", "geodetic longitude of the antenna"),
        "height": Col("m", "WGS84 ellipsoid", "ellipsoidal height of the antenna"),
        "vel_n": Col("m/s", "n (NED)", "north velocity"),
        "vel_e": Col("m/s", "n (NED)", "east velocity"),
        "vel_d": Col("m/s", "n (NED)", "down velocity"),
        "course": Col("rad", "n (NED)", "course over ground (heading of motion), clockwise from north"),
        "h_acc": Col("m", "-", "receiver's horizontal accuracy estimate (1 sigma)"),
        "v_acc": Col("m", "-", "receiver's vertical accuracy estimate (1 sigma)"),
        "s_acc": Col("m/s", "-", "receiver's speed accuracy estimate (1 sigma)"),
        "course_acc": Col("rad", "-", "receiver's course/heading accuracy estimate (1 sigma)"),
        "fix_type": Col("-", "-", "u-blox fix type: 0 none, 1 DR, 2 2D, 3 3D, 4 GNSS+DR, 5 time only"),
        "num_sv": Col("-", "-", "satellites used"),
        "valid": Col("-", "-", "gnssFixOK (bool)"),
    },
    "pps": {
        "t_log": Col("s", "logger clock", "logger time of the time-pulse edge"),
        "tow_pulse": Col("s", "GPS time of week", "GPS time of week of the pulse (from TIM-TP)"),
        "week": Col("-", "GPS", "GPS week of the pulse"),
    },
    "imu": {
        "t": _T,
        "f_x": Col("m/s^2", "b (forward-right-down)", "specific force"),
        "f_y": Col("m/s^2", "b (forward-right-down)", "specific force"),
        "f_z": Col("m/s^2", "b (forward-right-down)", "specific force"),
        "w_x": Col("rad/s", "b (forward-right-down)", "angular rate"),
        "w_y": Col("rad/s", "b (forward-right-down)", "angular rate"),
        "w_z": Col("rad/s", "b (forward-right-down)", "angular rate"),
    },
    "vehicle": {
        "t": _T,
        "wheel_speed_fl": Col("m/s", "wheel, direction of travel", "wheel speed front left"),
        "wheel_speed_fr": Col("m/s", "wheel, direction of travel", "wheel speed front right"),
        "wheel_speed_rl": Col("m/s", "wheel, direction of travel", "wheel speed rear left"),
        "wheel_speed_rr": Col("m/s", "wheel, direction of travel", "wheel speed rear right"),
        "steer_angle": Col("rad", "vehicle (positive left)", "front wheel steering angle"),
        "brake_pressure": Col("Pa", "-", "master brake cylinder pressure"),
    },
    "commands": {
        "t": _T,
        "steer_angle_ref": Col("rad", "vehicle (positive left)", "demanded wheel steering angle"),
        "accel_ref": Col("m/s^2", "vehicle (forward)", "demanded longitudinal acceleration"),
        "maneuver_active": Col("-", "-", "evasion manoeuvre active (bool)"),
    },
    "reference": {
        "t": _T,
        "lat": Col("rad", "WGS84", "latitude of the OxTS measurement point"),
        "lon": Col("rad", "WGS84", "longitude of the OxTS measurement point"),
        "height": Col("m", "WGS84 ellipsoid", "height of the OxTS measurement point"),
        "vel_n": Col("m/s", "n (NED)", "north velocity"),
        "vel_e": Col("m/s", "n (NED)", "east velocity"),
        "vel_d": Col("m/s", "n (NED)", "down velocity"),
        "roll": Col("rad", "n -> b", "roll angle"),
        "pitch": Col("rad", "n -> b", "pitch angle"),
        "heading": Col("rad", "n -> b", "heading (yaw), clockwise from north"),
        "f_x": Col("m/s^2", "OxTS vehicle (forward-right-down)", "acceleration"),
        "f_y": Col("m/s^2", "OxTS vehicle (forward-right-down)", "acceleration"),
        "f_z": Col("m/s^2", "OxTS vehicle (forward-right-down)", "acceleration"),
        "w_x": Col("rad/s", "OxTS vehicle (forward-right-down)", "angular rate"),
        "w_y": Col("rad/s", "OxTS vehicle (forward-right-down)", "angular rate"),
        "w_z": Col("rad/s", "OxTS vehicle (forward-right-down)", "angular rate"),
        "nav_status": Col("-", "-", "NCOM navigation status byte"),
    },
    "correvit": {
        "t": _T,
        "v_long": Col("m/s", "sensor (forward)", "longitudinal velocity at the sensor"),
        "v_lat": Col("m/s", "sensor (left)", "lateral velocity at the sensor"),
    },
}

# The simulator's truth table (attachment ``truth.parquet``), at the truth rate of the scenario.
# Vehicle-dynamics quantities are at CG in the forward-left-up frame of ch. 4.2.
TRUTH: dict[str, Col] = {
    "t": _T,
    "t_gps": Col("s", "GPS time of week", "GPS time of the sample"),
    "lat": Col("rad", "WGS84", "latitude of CG"),
    "lon": Col("rad", "WGS84", "longitude of CG"),
    "height": Col("m", "WGS84 ellipsoid", "height of CG"),
    "vel_n": Col("m/s", "n (NED)", "CG velocity north"),
    "vel_e": Col("m/s", "n (NED)", "CG velocity east"),
    "vel_d": Col("m/s", "n (NED)", "CG velocity down"),
    "roll": Col("rad", "n -> b", "roll angle (b-frame, FRD)"),
    "pitch": Col("rad", "n -> b", "pitch angle (b-frame, FRD)"),
    "yaw": Col("rad", "n -> b", "yaw angle, clockwise from north (b-frame, FRD)"),
    "v_x": Col("m/s", "vehicle at CG (FLU)", "longitudinal velocity"),
    "v_y": Col("m/s", "vehicle at CG (FLU)", "lateral velocity"),
    "yaw_rate": Col("rad/s", "vehicle at CG (FLU)", "yaw rate, positive to the left"),
    "a_x": Col("m/s^2", "vehicle at CG (FLU)", "longitudinal acceleration (kinematic, no gravity)"),
    "a_y": Col("m/s^2", "vehicle at CG (FLU)", "lateral acceleration (kinematic, no gravity)"),
    "steer_angle": Col("rad", "vehicle (positive left)", "front wheel steering angle"),
    "steer_angle_ref": Col("rad", "vehicle (positive left)", "demanded wheel steering angle"),
    "accel_ref": Col("m/s^2", "vehicle (forward)", "demanded longitudinal acceleration"),
    "brake_pressure": Col("Pa", "-", "master cylinder pressure"),
    "maneuver_active": Col("-", "-", "manoeuvre flag (bool)"),
    "mu": Col("-", "-", "road friction coefficient under the vehicle"),
    **{f"wheel_speed_{w}": Col("m/s", "wheel", f"wheel circumferential speed {w}") for w in ("fl", "fr", "rl", "rr")},
    **{f"alpha_{w}": Col("rad", "tyre", f"tyre slip angle {w}") for w in ("fl", "fr", "rl", "rr")},
    **{f"lambda_{w}": Col("-", "tyre", f"longitudinal slip ratio {w}") for w in ("fl", "fr", "rl", "rr")},
    **{f"fz_{w}": Col("N", "tyre", f"vertical tyre load {w}") for w in ("fl", "fr", "rl", "rr")},
    **{f"bias_f_{a}": Col("m/s^2", "b (FRD)", f"IMU accelerometer bias {a}") for a in "xyz"},
    **{f"bias_w_{a}": Col("rad/s", "b (FRD)", f"IMU gyro bias {a}") for a in "xyz"},
}

# What a recorded channel can feed ([channels.topics] values, besides "can:<bus>"): the imu or
# gnss table, the velocity of a NavSatFix gnss, a UBX byte stream (-> gnss), the reference, nothing
CHANNEL_FEEDS = ("imu", "gnss", "gnss_velocity", "ubx", "reference", "ignore")

CANONICAL_SIGNALS: dict[str, tuple[str, str]] = {
    # canonical signal -> (table, column); the keys of the profile's [signals] section
    "wheel_speed_fl": ("vehicle", "wheel_speed_fl"),
    "wheel_speed_fr": ("vehicle", "wheel_speed_fr"),
    "wheel_speed_rl": ("vehicle", "wheel_speed_rl"),
    "wheel_speed_rr": ("vehicle", "wheel_speed_rr"),
    "steer_angle": ("vehicle", "steer_angle"),
    "brake_pressure": ("vehicle", "brake_pressure"),
    "imu_f_x": ("imu", "f_x"),
    "imu_f_y": ("imu", "f_y"),
    "imu_f_z": ("imu", "f_z"),
    "imu_w_x": ("imu", "w_x"),
    "imu_w_y": ("imu", "w_y"),
    "imu_w_z": ("imu", "w_z"),
    "steer_angle_ref": ("commands", "steer_angle_ref"),
    "accel_ref": ("commands", "accel_ref"),
    "maneuver_active": ("commands", "maneuver_active"),
    "correvit_v_long": ("correvit", "v_long"),
    "correvit_v_lat": ("correvit", "v_lat"),
}


def column_meta(table: str, column: str) -> Col | None:
    """Unit, frame and description of a canonical column (None for columns outside the contract)."""
    cols = TRUTH if table == "truth" else TABLES.get(table, {})
    if column == "utc":
        return Col("ns", "UTC", "real time, from the time pulse")
    return cols.get(column)
