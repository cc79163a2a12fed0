"""``evade pack``: a logger's raw files -> one drive MCAP in evade's layout (docs/drive-format.md,
"Packed drives").

The drive is written on a GPS time base (log time = GPS time - ``gps_time_at_log_zero_s``, a
whole GPS minute): UBX chunks at their epoch's validity time (NAV-PVT iTOW/week), NCOM packets at
their GPS time, CAN frames on their trace's clock moved onto GPS time (Unix UTC -> GPS with the
leap seconds, then the residual offset by cross-correlation, by hand or from time pulses).

    sources.py   the raw files: UBX capture, NCOM log, CAN traces (bus per channel)
    clocks.py    coarse UTC -> GPS, the shared quantities, the offset per trace
    assemble.py  :func:`pack_drive` (:class:`PackRequest` -> :class:`PackResult`)
"""

from evade.formats.pack.assemble import PackRequest, PackResult, pack_drive
from evade.formats.pack.sources import BusAssignment, parse_bus_option

__all__ = ["BusAssignment", "PackRequest", "PackResult", "pack_drive", "parse_bus_option"]
