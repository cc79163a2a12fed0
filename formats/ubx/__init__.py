"""u-blox UBX binary protocol: a vectorised stream decoder and the NAV-PVT / TIM-TP encoders.

The receiver's serial stream arrives as chunks of the MCAP channel ``/gnss/ubx``; chunks split and
merge frames arbitrarily and NMEA, RTCM and line noise may be mixed in. A UBX frame is

    0xB5 0x62 | class | id | length (u2, little endian) | payload (length bytes) | CK_A CK_B

with the 8-bit Fletcher checksum over class..payload (u-blox 8 / M8 Receiver Description,
"UBX Checksum"). Decoding is done in three vectorised steps, never one Python object per frame:

1. :func:`_scan_frames` (numba, in :mod:`evade.formats._ubx_scan`; a clean run of frames takes
   :func:`_scan_clean` instead) walks the bytes once: at every ``B5 62`` it checks the length
   bound and the checksum; a good frame is recorded and skipped over, a bad one is counted and
   the scan resumes at the byte after its sync (so a valid frame hidden behind a damaged header or
   a spurious ``B5 62`` is still found); interleaved NMEA sentences and RTCM 3 frames with valid
   checksums are recognised and skipped (counted, not decoded);
2. the payloads of one message type are gathered into a 2-D ``uint8`` array with one fancy index;
3. that array is viewed with a numpy structured dtype (little endian, packed) and scaled to SI.

Field layouts, scales and bit positions are those of the u-blox 8 / M8 Receiver Description
(UBX-13003221) and the u-blox F9 HPG interface description; ``pyubx2`` is the test oracle only.

Column names are the u-blox field names (``iTOW``, ``lat``, ``headMot``, ...) in SI units: times
in s, angles in rad, lengths in m, speeds in m/s. Bit fields are kept raw (``flags``, ``valid``,
...) and also expanded into named columns (``gnssFixOK``, ``validDate``, ...). Every table has
``t_avail`` (logger time of the chunk that completed the frame) and ``offset`` (byte offset of
the frame's first sync byte in the concatenated stream).

    messages.py  frame layout, the decoded message types (layouts, scales, bit fields, units),
                 :func:`message_name`, :func:`column_meta`, :func:`fletcher_checksum`
    scan.py      step 1 in Python for clean blocks (the numba kernel: formats/_ubx_scan.py)
    decode.py    :func:`decode_ubx` -> :class:`UbxResult`, :func:`not_decoded`, :func:`problem_offsets`
    gnss.py      :func:`gnss_table`: the canonical ``gnss`` table
    encode.py    :func:`encode_nav_pvt`, :func:`encode_tim_tp` (for the simulator)
"""

from evade.formats.ubx.decode import UbxResult, decode_ubx, decoded_types, not_decoded, problem_offsets
from evade.formats.ubx.encode import NAV_PVT_REQUIRED, TIM_TP_REQUIRED, encode_nav_pvt, encode_tim_tp
from evade.formats.ubx.gnss import gnss_table
from evade.formats.ubx.messages import MAX_PAYLOAD, SYNC1, SYNC2, column_meta, fletcher_checksum, message_name
from evade.formats.ubx.scan import NMEA_MAX_BYTES

# private names the tests of the scan, the week and the metadata use (importable here as before)
from evade.formats.ubx.gnss import _week_from_utc  # noqa: E402,F401
from evade.formats.ubx.messages import _LAYOUTS, _MSG_UNITS  # noqa: E402,F401
from evade.formats.ubx.scan import _S_NMEA_N, _S_TAIL, _nmea_end_py, _scan_clean  # noqa: E402,F401

__all__ = [
    "MAX_PAYLOAD", "NAV_PVT_REQUIRED", "NMEA_MAX_BYTES", "SYNC1", "SYNC2", "TIM_TP_REQUIRED", "UbxResult",
    "column_meta", "decode_ubx", "decoded_types", "encode_nav_pvt", "encode_tim_tp", "fletcher_checksum",
    "gnss_table", "message_name", "not_decoded", "problem_offsets",
]
