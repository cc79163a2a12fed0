"""``ros2.nav_pvt`` and ``ros2.ubx_stream``: u-blox data in a ROS 2 bag, handed to the ``ubx``
decoder so that the ``gnss`` table has the same columns and SI conversions as a UBX capture
(formats.ubx: gnss_table, with h_acc, v_acc, s_acc, course_acc, fix type, satellites, gnssFixOK).

- ``ublox_msgs/msg/NavPVT`` (the KumarRobotics driver): its fields are the UBX-NAV-PVT payload in
  order and unscaled (i_tow ms, lon/lat 1e-7 deg, mm, mm/s, 1e-5 deg, p_dop 0.01; reserved1 = the
  payload's flags3 + 4 reserved bytes), so each message is packed back into its 92-byte frame;
- ``std_msgs/msg/UInt8MultiArray`` on a UBX topic: its ``data`` is a chunk of the serial stream.

Both are chunks of the ``ubx`` decoder at the message's log_time (= t_avail): a bag has no time
pulse, so t_valid follows from the arrival (time.gnss_delay_fallback_s, or the delay step)."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from evade.formats.decoders.registry import register
from evade.formats.decoders.ros2 import Ros2MessageDecoder
from evade.formats.mcap import ChannelInfo
from evade.formats.mcap import ros2_msgs as rm
from evade.formats.ubx import SYNC1, SYNC2, fletcher_checksum

NAV_PVT_CLASS, NAV_PVT_ID = 0x01, 0x07
# UBX-NAV-PVT payload (u-blox 8 / M8 receiver description), little endian, 92 bytes
_NAV_PVT = struct.Struct("<IHBBBBBBIiBBBBiiiiIIiiiiiIIH6sihH")
_FIELDS = ("i_tow", "year", "month", "day", "hour", "min", "sec", "valid", "t_acc", "nano", "fix_type", "flags",
           "flags2", "num_sv", "lon", "lat", "height", "h_msl", "h_acc", "v_acc", "vel_n", "vel_e", "vel_d",
           "g_speed", "heading", "s_acc", "head_acc", "p_dop", "reserved1", "head_veh", "mag_dec", "mag_acc")


def ubx_frame(cls: int, msg_id: int, payload: bytes) -> bytes:
    """One UBX frame: sync, class, id, length, payload, Fletcher checksum."""
    body = bytes([cls, msg_id, len(payload) & 0xFF, len(payload) >> 8]) + payload
    ck = fletcher_checksum(np.frombuffer(body, np.uint8))[0]
    return bytes([SYNC1, SYNC2]) + body + ck.tobytes()


def nav_pvt_payload(msg: Any) -> bytes:
    """A decoded ublox_msgs/msg/NavPVT as the 92-byte UBX-NAV-PVT payload (struct.error for a
    value outside its field's range)."""
    values = []
    for f in _FIELDS:
        v = getattr(msg, f)
        values.append(bytes(v)[:6].ljust(6, b"\0") if f == "reserved1" else int(v))
    return _NAV_PVT.pack(*values)


class Ros2NavPvtDecoder(Ros2MessageDecoder):
    name = "ros2.nav_pvt"
    feed = "gnss"

    def convert(self, msg: Any) -> bytes:
        return ubx_frame(NAV_PVT_CLASS, NAV_PVT_ID, nav_pvt_payload(msg))

    def take(self, channel: ChannelInfo, t: float, item: bytes) -> None:
        self.ctx.peer("ubx").add(channel, t, item)


class Ros2UbxStreamDecoder(Ros2MessageDecoder):
    name = "ros2.ubx_stream"
    feed = "ubx"

    def convert(self, msg: Any) -> bytes:
        return bytes(msg.data)

    def take(self, channel: ChannelInfo, t: float, item: bytes) -> None:
        self.ctx.peer("ubx").add(channel, t, item)


register(Ros2NavPvtDecoder, schemas=(("cdr", rm.NAV_PVT),))
register(Ros2UbxStreamDecoder, schemas=(("cdr", rm.UINT8_MULTI_ARRAY),))
