"""``ros2.imu``: ``sensor_msgs/msg/Imu`` -> the ``imu`` table.

ROS gives the samples in the body frame of REP 103 (x forward, y left, z up: FLU); evade's
b-frame is forward-right-down (FRD), a rotation of pi about x:

    f_x = a_x,  f_y = -a_y,  f_z = -a_z,      w_x = w_x,  w_y = -w_y,  w_z = -w_z

``linear_acceleration`` is the specific force (REP 145: what an accelerometer measures, gravity
included, +9.81 m/s^2 up at rest), so it is taken as it is; the orientation is ignored. The
variances (covariance diagonals, unchanged by the axis flips) are kept as ``f_x_var``..``w_z_var``
with ``channels.imu_covariance``: NaN where the driver reports none (element 0 = -1 or all zero).
Time: header.stamp or log_time (``channels.time``), rows sorted by it.

A message in the layout every ROS 2 middleware writes (little-endian CDR, the 37 float64 after the
header) on a channel whose schema has the definition's fields is read with :func:`imu_from_cdr`
(a few microseconds); any other goes through mcap-ros2-support's decoder (about 85 us a message)."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pandas as pd

from evade.formats.decoders.base import DecodedTables
from evade.formats.decoders.registry import register
from evade.formats.decoders.ros2 import Ros2MessageDecoder, message_times, stamp_s
from evade.formats.mcap import ChannelInfo
from evade.formats.mcap import ros2_msgs as rm
from evade.formats.mcap.ros2 import fast_reader

FLU_TO_FRD = np.array([1.0, -1.0, -1.0])   # diag of the rotation by pi about x
_DIAG = (0, 4, 8)                          # the diagonal of a row-major 3x3


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Vectors (n, 3) in REP 103's forward-left-up body frame -> forward-right-down."""
    return np.asarray(v_flu, np.float64) * FLU_TO_FRD


def variances(cov: Any) -> tuple[float, float, float]:
    """The diagonal of a row-major 3x3 sensor_msgs covariance; NaN when not provided (element 0
    = -1) or unknown (all zero)."""
    c = [float(x) for x in cov]
    if len(c) != 9 or c[0] == -1.0 or not any(c):
        return (np.nan, np.nan, np.nan)
    return tuple(c[i] for i in _DIAG)   # type: ignore[return-value]


_CDR_LE = b"\x00\x01"          # encapsulation kind CDR_LE (XCDR1, little endian)
_HEAD = struct.Struct("<iII")   # stamp.sec, stamp.nanosec, frame_id length (with its NUL)
_BODY = struct.Struct("<37d")   # orientation 4, its covariance 9, angular velocity 3 + 9, acceleration 3 + 9


def imu_from_cdr(data: bytes) -> tuple[float, ...] | None:
    """:meth:`Ros2ImuDecoder.convert` of a sensor_msgs/msg/Imu read straight from its
    little-endian CDR bytes; None when the message is not in that exact layout (then the generic
    decoder reads it, or counts it as bad)."""
    if len(data) < 16 or data[:2] != _CDR_LE:
        return None
    sec, nanosec, n = _HEAD.unpack_from(data, 4)
    start = 16 + n
    start += -(start - 4) % 8          # doubles align to 8 from the end of the encapsulation header
    if len(data) != start + _BODY.size or n == 0 or data[15 + n] != 0:
        return None
    v = _BODY.unpack_from(data, start)
    return (sec + nanosec * 1e-9, v[25], v[26], v[27], v[13], v[14], v[15],
            *variances(v[28:37]), *variances(v[16:25]))


class Ros2ImuDecoder(Ros2MessageDecoder):
    name = "ros2.imu"
    feed = "imu"

    def __init__(self, ctx) -> None:
        super().__init__(ctx)
        self.rows: list[tuple[float, ...]] = []
        self.fast: dict[int, bool] = {}   # channel id -> its schema has this module's layout

    def convert(self, msg: Any) -> tuple[float, ...]:
        a, w = msg.linear_acceleration, msg.angular_velocity
        return (stamp_s(msg.header), float(a.x), float(a.y), float(a.z), float(w.x), float(w.y), float(w.z),
                *variances(msg.linear_acceleration_covariance), *variances(msg.angular_velocity_covariance))

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        if channel.id not in self.fast:
            self.fast[channel.id] = fast_reader(self.ctx.reader.schema(channel.id), {rm.IMU: imu_from_cdr}) is not None
        item = imu_from_cdr(data) if self.fast[channel.id] else None
        if item is None:
            super().add(channel, t, data)
        else:
            self.topics[channel.topic] = self.topics.get(channel.topic, 0) + 1
            self.take(channel, t, item)

    def take(self, channel: ChannelInfo, t: float, item: tuple[float, ...]) -> None:
        self.rows.append((t, *item))

    def finish(self, out: DecodedTables) -> None:
        if not self.rows:
            return
        r = np.array(self.rows, np.float64)
        self.rows = []
        mode = self.ctx.profile["channels"]["time"]
        t, n_zero = message_times(r[:, 1], r[:, 0], mode)
        f, w = flu_to_frd(r[:, 2:5]), flu_to_frd(r[:, 5:8])
        cols = {"t": t, "f_x": f[:, 0], "f_y": f[:, 1], "f_z": f[:, 2], "w_x": w[:, 0], "w_y": w[:, 1], "w_z": w[:, 2]}
        if self.ctx.profile["channels"]["imu_covariance"]:
            for j, name in enumerate(("f_x_var", "f_y_var", "f_z_var", "w_x_var", "w_y_var", "w_z_var")):
                cols[name] = r[:, 8 + j]
        df = pd.DataFrame(cols)
        if len(t) > 1 and (np.diff(t) < 0).any():
            df = df.iloc[np.argsort(t, kind="stable")].reset_index(drop=True)
        out.tables["imu"] = df
        topic = next(iter(self.topics), "")
        if n_zero:
            self.ctx.log.warning("formats.ros2", f"{topic}: {n_zero} of {len(t)} Imu messages have a zero "
                                 "header.stamp; their log_time used", key="ros2_stamp_zero")
        self.info(out.info, "imu", time=mode, stamp_zero=n_zero, frame="FLU -> FRD")


register(Ros2ImuDecoder, schemas=(("cdr", rm.IMU),))
