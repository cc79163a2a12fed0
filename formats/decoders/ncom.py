"""``ncom``: the OxTS RT3003's 72-byte NCOM packets (``/oxts/ncom``) -> the ``reference`` table,
decoded block by block; every damaged or skipped packet counted by kind."""

from __future__ import annotations

from evade.formats import ncom as ncom_fmt
from evade.formats.decoders.base import ChannelDecoder, DecodedTables, DecodeContext
from evade.formats.decoders.payloads import Payloads, return_free_memory
from evade.formats.decoders.registry import register
from evade.formats.mcap import ChannelInfo

# NCOM problem counters as a user reads them (the batches as the NCOM manual names them)
NCOM_PROBLEMS = {
    "bad_checksum": "packets dropped (checksum 1 of batch A failed, or no packet boundary)",
    "batch_b_discarded": "packets with a damaged batch B (navigation, checksum 2): batch A kept (time, "
                         "accelerations, angular rates), position/velocity/orientation NaN",
    "batch_s_discarded": "packets with a damaged batch S (status channel, checksum 3): status channel ignored, "
                         "batches A and B kept",
    "resyncs": "resyncs (runs of bytes outside packets)",
    "garbage_bytes": "bytes outside packets skipped",
    "truncated_bytes": "bytes of a packet cut by the end of the data",
    "no_gps_minute": "rows without a GPS minute (before the first status channel 0, or after a logger gap): "
                     "gps_time_s NaN",
    "minute_jumps": "GPS minutes of status channel 0 that contradict the minute counted from the previous one",
    "no_data_packets": "packets whose navigation status carries no data skipped",
}


class NcomDecoder(ChannelDecoder):
    name = "ncom"
    order = 30

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.payloads = Payloads()

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        self.payloads.append(t, data)

    def finish(self, out: DecodedTables) -> None:
        if not len(self.payloads):
            return
        dec = ncom_fmt.NcomDecoder()       # decodes block by block
        dec.feed_buffer(*self.payloads.arrays())
        self.payloads = Payloads()
        nres = dec.finish()
        del dec
        return_free_memory()
        if len(nres.table):
            out.tables["reference"] = nres.table
        out.info["ncom"] = {"counts": dict(nres.counts), "problems": dict(nres.problems)}
        for k, v in nres.problems.items():
            if v:
                what = NCOM_PROBLEMS.get(k, k.replace("_", " "))
                self.ctx.log.warning("formats.ncom", f"/oxts/ncom: {v} {what}", key=f"ncom_{k}")


register(NcomDecoder, encodings=("ncom",), topics=("/oxts/ncom",))
