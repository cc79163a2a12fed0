"""CAN: DBC databases, socketcan records and CAN log files <-> per-message signal tables.

Everything here works on whole columns: frames are kept in a :class:`Frames` container of numpy
columns, and :func:`decode` extracts every DBC signal of one message from all of its frames at once.

    frames.py     :class:`Frames` and the linux/can.h constants (CAN_EFF_FLAG, CAN_RTR_FLAG, ...)
    dbc.py        :func:`load_dbc` (cantools, checked), :func:`dbc_signal_units`
    codec.py      the bit codec: :func:`decode_message_frames`, :func:`encode`, :func:`message_width`
    tables.py     :func:`decode`: Frames -> one table per DBC message, skipped frames counted
    socketcan.py  :func:`parse_socketcan`, :func:`parse_socketcan_buffer`, :func:`to_socketcan`
    logs.py       :func:`read_can_log` (python-can's readers), :func:`sniff_log_kind`
    candump.py    the candump -L line format and its bulk parser
"""

from evade.formats.can.codec import decode_message_frames, encode, message_width
from evade.formats.can.dbc import dbc_signal_units, load_dbc
from evade.formats.can.frames import (CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_MAX_DLEN, CAN_MTU,
                                      CAN_RTR_FLAG, CAN_SFF_MASK, CANFD_BRS, CANFD_ESI, CANFD_FDF,
                                      CANFD_MAX_DLEN, CANFD_MTU, Frames)
from evade.formats.can.logs import read_can_log, sniff_log_kind
from evade.formats.can.socketcan import parse_socketcan, parse_socketcan_buffer, to_socketcan
from evade.formats.can.tables import STAGE, decode

# private helpers the tests of the bit codec and the record walk call (importable here as before)
from evade.formats.can.codec import _byte_span, _network_msb, _raw_limits  # noqa: E402,F401
from evade.formats.can.socketcan import _uniform_records, _walk_records  # noqa: E402,F401

__all__ = [
    "CAN_EFF_FLAG", "CAN_EFF_MASK", "CAN_ERR_FLAG", "CAN_MAX_DLEN", "CAN_MTU", "CAN_RTR_FLAG",
    "CAN_SFF_MASK", "CANFD_BRS", "CANFD_ESI", "CANFD_FDF", "CANFD_MAX_DLEN", "CANFD_MTU", "STAGE",
    "Frames", "dbc_signal_units", "decode", "decode_message_frames", "encode", "load_dbc",
    "message_width", "parse_socketcan", "parse_socketcan_buffer", "read_can_log", "sniff_log_kind",
    "to_socketcan",
]
