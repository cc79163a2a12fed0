"""evade's canonical rows -> ROS 2 standard messages (as dicts for mcap_ros2's writer).

Frames and conventions: REP 103 (body frame x forward, y left, z up: FLU; navigation frame ENU),
REP 145 (an IMU reports specific force, so a level IMU at rest reads +g on z). evade's IMU b-frame
is forward-right-down (FRD), its navigation frame NED, so

    v_FLU = diag(1, -1, -1) v_FRD           v_ENU = (v_E, v_N, -v_D)

Times are ROS time stamps {sec, nanosec} of the wall clock (:mod:`.clock`).
"""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np

# sensor_msgs/NavSatStatus and NavSatFix constants
STATUS_NO_FIX, STATUS_FIX, SERVICE_GPS, COVARIANCE_TYPE_DIAGONAL_KNOWN = -1, 0, 1, 2
# u-blox 8 NAV-PVT payload (92 bytes), in the field order of ublox_msgs/msg/NavPVT
NAV_PVT_STRUCT = struct.Struct("<IHBBBBBBIiBBBBiiiiIIiiiiiIIH6siHH")
NAV_PVT_FIELDS = ("i_tow", "year", "month", "day", "hour", "min", "sec", "valid", "t_acc", "nano", "fix_type",
                  "flags", "flags2", "num_sv", "lon", "lat", "height", "h_msl", "h_acc", "v_acc", "vel_n", "vel_e",
                  "vel_d", "g_speed", "heading", "s_acc", "head_acc", "p_dop", "reserved1", "head_veh", "mag_dec",
                  "mag_acc")
FRD_TO_FLU = np.array([1.0, -1.0, -1.0])


def stamp(ns: int) -> dict[str, int]:
    """builtin_interfaces/Time of int ns since the Unix epoch."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": stamp(ns), "frame_id": frame_id}


def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    """A b-frame vector (forward-right-down) in the REP 103 body frame (forward-left-up)."""
    return np.asarray(v_frd, dtype=np.float64) * FRD_TO_FLU


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """(north, east, down) -> (east, north, up)."""
    v = np.asarray(v_ned, dtype=np.float64)
    return np.array([v[1], v[0], -v[2]])


def _vec(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def imu_message(ns: int, f_frd: np.ndarray, w_frd: np.ndarray, frame_id: str) -> dict[str, Any]:
    """sensor_msgs/Imu: angular rate and specific force in FLU; no orientation (covariance[0] = -1),
    the other covariances unknown (zeros)."""
    return {"header": header(ns, frame_id), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            "orientation_covariance": [-1.0] + [0.0] * 8,
            "angular_velocity": _vec(frd_to_flu(w_frd)), "angular_velocity_covariance": [0.0] * 9,
            "linear_acceleration": _vec(frd_to_flu(f_frd)), "linear_acceleration_covariance": [0.0] * 9}


def nav_sat_fix_message(ns: int, row: Any, frame_id: str) -> dict[str, Any]:
    """sensor_msgs/NavSatFix of a canonical gnss row (lat/lon rad -> deg, ellipsoidal height;
    covariance diagonal from h_acc, v_acc in ENU)."""
    ok = bool(row["valid"]) and int(row["fix_type"]) >= 2
    h2, v2 = float(row["h_acc"]) ** 2, float(row["v_acc"]) ** 2
    return {"header": header(ns, frame_id), "status": {"status": STATUS_FIX if ok else STATUS_NO_FIX,
                                                      "service": SERVICE_GPS},
            "latitude": math.degrees(float(row["lat"])), "longitude": math.degrees(float(row["lon"])),
            "altitude": float(row["height"]),
            "position_covariance": [h2, 0.0, 0.0, 0.0, h2, 0.0, 0.0, 0.0, v2],
            "position_covariance_type": COVARIANCE_TYPE_DIAGONAL_KNOWN}


def twist_message(ns: int, row: Any, frame_id: str) -> dict[str, Any]:
    """geometry_msgs/TwistWithCovarianceStamped: the GNSS velocity in ENU with s_acc^2 on the
    linear diagonal and -1 (not measured) on the angular one, as the u-blox ROS driver sends it."""
    v = ned_to_enu(np.array([row["vel_n"], row["vel_e"], row["vel_d"]], dtype=np.float64))
    s2 = float(row["s_acc"]) ** 2
    cov = [0.0] * 36
    for k in range(3):
        cov[7 * k] = s2
        cov[7 * (k + 3)] = -1.0
    return {"header": header(ns, frame_id),
            "twist": {"twist": {"linear": _vec(v), "angular": _vec(np.zeros(3))}, "covariance": cov}}


def nav_pvt_message(payload: bytes) -> dict[str, Any]:
    """ublox_msgs/NavPVT from a 92-byte NAV-PVT payload (the receiver's integers unchanged)."""
    values = NAV_PVT_STRUCT.unpack(payload[:NAV_PVT_STRUCT.size])
    msg = dict(zip(NAV_PVT_FIELDS, values))
    msg["reserved1"] = list(msg["reserved1"])
    return msg


def can_frame_message(ns: int, frames: Any, i: int, frame_id: str) -> dict[str, Any]:
    """can_msgs/Frame of classic CAN frame ``i`` of ``frames`` (formats.can.Frames; data padded
    to 8 bytes, dlc the payload length or, for a remote frame, the length requested)."""
    return {"header": header(ns, frame_id), "id": int(frames.can_id[i]), "is_rtr": bool(frames.is_remote[i]),
            "is_extended": bool(frames.is_extended[i]), "is_error": bool(frames.is_error[i]),
            "dlc": int(frames.dlc[i]), "data": [int(b) for b in frames.data[i, :8]]}


def ncom_message(ns: int, packet: bytes, frame_id: str) -> dict[str, Any]:
    """oxts_msgs/Ncom: the 72-byte packet as char[72] (signed bytes to mcap-ros2-support)."""
    return {"header": header(ns, frame_id), "raw_packet": [b - 256 if b > 127 else b for b in packet[:72]]}


def ubx_chunk_message(data: bytes) -> dict[str, Any]:
    """std_msgs/UInt8MultiArray holding a slice of the UBX byte stream."""
    return {"layout": {"dim": [], "data_offset": 0}, "data": bytes(data)}
