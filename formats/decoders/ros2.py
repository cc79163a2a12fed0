"""``cdr`` (ROS 2) messages of the drive's devices: ``can_msgs/msg/Frame`` on any CAN topic and
``oxts_msgs/msg/Ncom``, converted with mcap-ros2-support to the drive's own encodings (a Linux
``struct can_frame``, the raw 72-byte NCOM packet) as :mod:`evade.formats.mcap.ros2` does, and
handed to the ``socketcan`` and ``ncom`` decoders. A message that does not decode is skipped and
counted (``bad_cdr``, reported with the container's problems)."""

from __future__ import annotations

from typing import ClassVar

from evade.formats.decoders.base import ChannelDecoder, DecodeContext
from evade.formats.decoders.registry import register
from evade.formats.mcap import ROS2_CAN_FRAME, ROS2_NCOM, ChannelInfo
from evade.formats.mcap.ros2 import CdrChannels


class _Ros2Decoder(ChannelDecoder):
    target: ClassVar[str] = ""  # the decoder the converted messages go to
    order = 25

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.cdr = CdrChannels()

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        out = self.cdr.convert(channel.id, self.ctx.reader.schema(channel.id), data)
        if out is None:
            self.ctx.problems["bad_cdr"] = self.ctx.problems.get("bad_cdr", 0) + 1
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


register(Ros2CanDecoder, schemas=(("cdr", ROS2_CAN_FRAME),))
register(Ros2NcomDecoder, schemas=(("cdr", ROS2_NCOM),))
