"""``gnss_reference``: a second (RTK) GNSS receiver's UBX byte stream on its own channel
(``/gnss/ubx_reference``, encoding ``ubx``) -> the ``gnss_reference`` table, a reference the
navigation errors can be computed against (``replay.reference = "gnss"``, or ``"auto"`` on a
drive without NCOM).

The stream is decoded as the main receiver's (:func:`evade.formats.ubx.decode_ubx`,
:func:`~evade.formats.ubx.gnss_table`); its validity times go onto the logger clock through the
clock the ``ubx`` decoder fitted to the time pulse (GPS time is the same for both receivers), else
through the constant delay ``time.gnss_delay_fallback_s``. The table has the columns of ``gnss``.
"""

from __future__ import annotations

import numpy as np

from evade.formats import ubx as ubx_fmt
from evade.formats.decoders.base import ChannelDecoder, DecodedTables, DecodeContext
from evade.formats.decoders.registry import register
from evade.formats.mcap import ChannelInfo

TOPIC = "/gnss/ubx_reference"
PROBLEMS_WARNED = ("bad_checksum", "bad_length", "truncated_bytes")


class GnssReferenceDecoder(ChannelDecoder):
    name = "gnss_reference"
    order = 35  # after ubx (10): the clock it fitted maps this receiver's GPS time too

    def __init__(self, ctx: DecodeContext) -> None:
        super().__init__(ctx)
        self.chunks: list[tuple[float, bytes]] = []
        self.topic = TOPIC

    def add(self, channel: ChannelInfo, t: float, data: bytes) -> None:
        self.topic = channel.topic
        self.chunks.append((t, data))

    def finish(self, out: DecodedTables) -> None:
        if not self.chunks:
            return
        chunks = sorted(self.chunks, key=lambda c: c[0])
        self.chunks = []
        res = ubx_fmt.decode_ubx(chunks)
        gnss = ubx_fmt.gnss_table(res)
        log, profile = self.ctx.log, self.ctx.profile
        if len(gnss):
            out.tables["gnss_reference"] = self._validity_times(gnss, out.clock)
        out.info["gnss_reference"] = {"topic": self.topic, "counts": dict(res.counts), "problems": dict(res.problems),
                                      "epochs": int(len(gnss)),
                                      "time": "time pulse of /gnss/ubx" if out.clock is not None else
                                      f"constant delay {profile['time']['gnss_delay_fallback_s']:g} s"}
        for bad in PROBLEMS_WARNED:
            if res.problems.get(bad):
                log.warning("formats.ubx", f"{self.topic}: {res.problems[bad]} {bad.replace('_', ' ')}",
                            key=f"ubx_reference_{bad}")
        if self.ctx.raw:
            for msg, df in res.messages.items():
                out.raw[f"ubx_reference_{msg.replace('-', '_')}"] = df

    def _validity_times(self, gnss, clock):
        """t_valid on the logger clock: GPS time through the drive's clock, else t_avail - delay."""
        out = gnss.copy()
        if clock is not None:
            week = out["week"].to_numpy(np.int64) if "week" in out else np.full(len(out), -1)
            out["t_valid"] = clock.log_from_gps(out["itow"].to_numpy(np.float64), week)
            return out
        d = float(self.ctx.profile["time"]["gnss_delay_fallback_s"])
        out["t_valid"] = out["t_avail"].to_numpy(np.float64) - d
        self.ctx.log.warning("formats.ubx", f"{self.topic}: no time pulse to map GPS time: the reference "
                             f"receiver's t_valid = t_avail - {d:g} s (time.gnss_delay_fallback_s)",
                             key="gnss_reference_delay_fallback")
        return out


register(GnssReferenceDecoder, first_topics=(TOPIC,))
