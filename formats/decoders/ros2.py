"""``cdr`` (ROS 2) messages of the drive's devices: ``can_msgs/msg/Frame`` on any CAN topic and
``oxts_msgs/msg/Ncom``, converted with mcap-ros2-support to the drive's own encodings (a Linux
``struct can_frame``, the raw 72-byte NCOM packet) as :mod:`evade.formats.mcap.ros2` does, and
handed to the ``socketcan`` and ``ncom`` decoders; and :class:`Ros2MessageDecoder`, the base of
the decoders of the standard messages (:mod:`.ros2_imu`, :mod:`.ros2_gnss`, :mod:`.ros2_ublox`).
A message that does not decode is skipped and counted (``bad_cdr``, reported with the
container's problems). Which topic feeds what is the drive's channel map (:mod:`.channels`)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from evade.formats.decoders.base import ChannelDecoder, DecodeContext
from evade.formats.decoders.registry import register
from evade.formats.mcap import ROS2_CAN_FRAME, ROS2_NCOM, ChannelInfo
from evade.formats.mcap.ros2 import CdrChannels, CdrMessages


def count_bad_cdr(ctx: DecodeContext, n: int = 1) -> None:
    ctx.problems["bad_cdr"] = ctx.problems.get("bad_cdr", 0) + n


class _Ros2Decoder(ChannelDecoder):
    target: ClassVar[str] = ""  # the decoder the converted messages go to
    order = 25

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.cdr = CdrChannels()

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        out = self.cdr.convert(channel.id, self.ctx.reader.schema(channel.id), data)
        if out is None:
            count_bad_cdr(self.ctx)
            return
        target = self.ctx.peer(self.target)
        if target.accepts(channel):
            target.add(channel, t, out)
        else:
            self.ctx.skip(channel.topic)


class Ros2CanDecoder(_Ros2Decoder):
    name = "ros2.can_frame"
    target = "socketcan"


class Ros2NcomDecoder(_Ros2Decoder):
    name = "ros2.ncom"
    target = "ncom"


def stamp_s(header: Any) -> float:
    """A std_msgs/Header's stamp [s] (0.0 for the zero stamp of a driver that sets none)."""
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def message_times(stamp: np.ndarray, log_time: np.ndarray, mode: str) -> tuple[np.ndarray, int]:
    """(the time of each message, how many zero stamps fell back to log_time): header.stamp
    (``channels.time = "header"``), log_time where the stamp is zero; or log_time."""
    if mode == "log_time":
        return log_time, 0
    zero = stamp == 0.0
    return np.where(zero, log_time, stamp), int(zero.sum())


class Ros2MessageDecoder(ChannelDecoder):
    """A decoder of one standard ROS 2 message type: ``accepts`` the topics the channel map has
    feed ``feed``, decodes each message (mcap-ros2-support) and hands it to :meth:`take`; a
    message that does not decode, or whose fields :meth:`take` cannot read, is counted as
    ``bad_cdr`` and skipped."""

    feed: ClassVar[str] = ""
    order = 25

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.cdr = CdrMessages(self.convert)
        self.topics: dict[str, int] = {}   # topic -> messages taken

    def accepts(self, channel: ChannelInfo) -> bool:
        return self.ctx.feeds.feed(channel.topic) == self.feed

    def convert(self, msg: Any) -> Any:
        """The decoded message -> what :meth:`take` stores (raise AttributeError, TypeError,
        ValueError, struct.error... for a message whose fields do not fit: counted as bad)."""
        return msg

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        item = self.cdr.decode(channel.id, self.ctx.reader.schema(channel.id), data)
        if item is None:
            count_bad_cdr(self.ctx)
            return
        self.topics[channel.topic] = self.topics.get(channel.topic, 0) + 1
        self.take(channel, t, item)

    def take(self, channel: ChannelInfo, t: float, item: Any) -> None:
        raise NotImplementedError

    def info(self, out_info: dict, table: str, **extra: Any) -> None:
        """The ``ros2`` info section: per table its topic(s), messages and time source."""
        out_info.setdefault("ros2", {})[table] = {"topics": dict(self.topics), **extra}


register(Ros2CanDecoder, schemas=(("cdr", ROS2_CAN_FRAME),))
register(Ros2NcomDecoder, schemas=(("cdr", ROS2_NCOM),))
