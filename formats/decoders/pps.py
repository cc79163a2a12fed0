"""``json`` (schema ``evade.Pps``, topic ``/gnss/pps``): one message per time-pulse edge; the
message's log time is the edge. The ``ubx`` decoder reads :attr:`PpsDecoder.times`."""

from __future__ import annotations

from evade.formats.decoders.base import ChannelDecoder, DecodeContext
from evade.formats.decoders.registry import register
from evade.formats.mcap import PPS_SCHEMA_NAME, ChannelInfo


class PpsDecoder(ChannelDecoder):
    name = "pps"
    order = 5

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.times: list[float] = []  # logger time of each edge [s]

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        self.times.append(t)  # the payload ({}) carries nothing


register(PpsDecoder, schemas=(("json", PPS_SCHEMA_NAME),), topics=("/gnss/pps",))
