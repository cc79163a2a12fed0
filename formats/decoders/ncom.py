"""``ncom``: the OxTS RT3003's 72-byte NCOM packets (``/oxts/ncom``) -> the ``reference`` table,
decoded block by block; every damaged or skipped packet counted by kind."""

from __future__ import annotations

from evade import timesync
from evade.formats import ncom as ncom_fmt
from evade.formats.decoders.base import ChannelDecoder, DecodedTables, DecodeContext
from evade.formats.decoders.payloads import PayloadSegments
from evade.formats.decoders.registry import register
from evade.formats.heap import return_free_memory
from evade.formats.mcap import ChannelInfo
from evade.formats.mcap.batches import MessageBatch

# The packets are held in segments of this many bytes, each let go once it is decoded.
NCOM_SEGMENT_BYTES = 8 * 2**20


class NcomDecoder(ChannelDecoder):
    name = "ncom"
    order = 30

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.payloads = PayloadSegments(NCOM_SEGMENT_BYTES)

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        self.payloads.append(t, data)

    def add_batch(self, channel: ChannelInfo, batch: MessageBatch) -> None:
        self.payloads.extend(batch)

    def finish(self, out: DecodedTables) -> None:
        if not len(self.payloads):
            return
        dec = ncom_fmt.NcomDecoder()       # decodes block by block
        for arrays in self.payloads.drain():   # each segment freed once it is decoded
            dec.feed_buffer(*arrays)
            del arrays
        nres = dec.finish()
        del dec
        return_free_memory()
        if len(nres.table):
            out.tables["reference"] = nres.table
        base = timesync.gps_time_base(self.ctx.reader.metadata, self.ctx.profile)
        if base is not None and out.clock is None:   # a packed drive without UBX: utc from GPS time
            out.clock = base
            out.info["time_sync"] = base.quality()
        out.info["ncom"] = {"counts": dict(nres.counts), "problems": dict(nres.problems)}
        for k, v in nres.problems.items():
            if v:
                self.ctx.log.warning("formats.ncom", f"/oxts/ncom: {v} {ncom_fmt.problem_text(k)}", key=f"ncom_{k}")


register(NcomDecoder, encodings=("ncom",), topics=("/oxts/ncom",))
