"""ROS 2 (cdr) messages of the drive's devices, converted to the drive's own encodings:
``can_msgs/msg/Frame`` -> a Linux ``struct can_frame`` (socketcan), ``oxts_msgs/msg/Ncom`` -> the
raw 72-byte NCOM packet. Decoded with mcap-ros2-support."""

from __future__ import annotations

import struct
from typing import Any, Callable, Mapping

from mcap.exceptions import McapError
from mcap.records import Schema

from evade.formats.can import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_RTR_FLAG, CAN_SFF_MASK
from evade.formats.mcap.layout import ROS2_CAN_FRAME, ROS2_NCOM

# Linux <linux/can.h>: struct can_frame {u32 can_id; u8 len; u8 pad; u8 res0; u8 len8_dlc; u8 data[8]}
_CAN_FRAME = struct.Struct("<IBBBB8s")

# What mcap-ros2-support raises on a message that does not match its schema: struct.error (short
# buffer), ValueError/UnicodeDecodeError (bad string, bad value), RuntimeError (its seek),
# IndexError, McapError (McapROS2DecodeError); AttributeError/TypeError when a field the
# conversion needs is missing or of another type.
CDR_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, ValueError, RuntimeError, IndexError,
                                               AttributeError, TypeError, OverflowError)
# What parsing a schema may raise besides (a ros2msg text it cannot read).
SCHEMA_ERRORS: tuple[type[BaseException], ...] = CDR_ERRORS + (NotImplementedError, KeyError)


def _schema_errors() -> tuple[type[BaseException], ...]:
    """SCHEMA_ERRORS and the ros2msg parser's own (InvalidSpecification, InvalidValue), which
    mcap-ros2-support vendors from rosidl_adapter."""
    try:
        from mcap_ros2._vendor.rosidl_adapter.parser import InvalidSpecification, InvalidValue
    except ImportError:  # another layout of mcap-ros2-support: its ValueErrors are still caught
        return SCHEMA_ERRORS
    return SCHEMA_ERRORS + (InvalidSpecification, InvalidValue)


def ros2_can_to_socketcan(msg: Any) -> bytes:
    """A decoded can_msgs/msg/Frame (id, is_rtr, is_extended, is_error, dlc, data[8]) as a Linux
    struct can_frame; the header stamp is ignored (the MCAP log_time is the time base)."""
    ext = bool(msg.is_extended)
    can_id = int(msg.id) & (CAN_EFF_MASK if ext else CAN_SFF_MASK)
    if ext:
        can_id |= CAN_EFF_FLAG
    if msg.is_rtr:
        can_id |= CAN_RTR_FLAG
    if msg.is_error:
        can_id |= CAN_ERR_FLAG
    data = bytes(bytearray(msg.data))[:8].ljust(8, b"\0")
    return _CAN_FRAME.pack(can_id, min(int(msg.dlc), 8), 0, 0, 0, data)


def ros2_ncom_to_packet(msg: Any) -> bytes:
    """A decoded oxts_msgs/msg/Ncom as its raw 72-byte NCOM packet. OxTS declares the field
    ``char[72]``, which mcap-ros2-support decodes as signed int8 values (a list); ``uint8[72]``
    and ``byte[72]`` come as bytes or unsigned values: each taken modulo 256."""
    raw = msg.raw_packet
    if isinstance(raw, (bytes, bytearray, memoryview)):
        return bytes(raw)
    return bytes(int(v) & 0xFF for v in raw)


_CONVERSIONS: dict[str, Callable[[Any], bytes]] = {ROS2_CAN_FRAME: ros2_can_to_socketcan, ROS2_NCOM: ros2_ncom_to_packet}

_CDR_LE = b"\x00\x01"           # encapsulation kind CDR_LE (XCDR1, little endian)
_CAN_BODY = struct.Struct("<I???B8s")   # id, is_rtr, is_extended, is_error, dlc, data[8]


def _after_header(data: bytes) -> int | None:
    """Offset just past a little-endian CDR message's std_msgs/Header (stamp, frame_id), or None
    when the bytes are not little-endian CDR or the frame_id string does not fit."""
    if len(data) < 16 or data[:2] != _CDR_LE:
        return None
    n = int.from_bytes(data[12:16], "little")
    end = 16 + n
    if n == 0 or end > len(data) or data[end - 1] != 0:
        return None
    return end


def can_frame_from_cdr(data: bytes) -> bytes | None:
    """:func:`ros2_can_to_socketcan` of a can_msgs/msg/Frame read straight from its
    little-endian CDR bytes (a few microseconds instead of mcap-ros2-support's ~80); None when
    the bytes are not in that exact layout (the generic decoder then reads them)."""
    end = _after_header(data)
    if end is None:
        return None
    start = end + (-(end - 4) % 4)      # uint32 id aligned to 4 from the end of the encapsulation header
    if len(data) != start + _CAN_BODY.size:
        return None
    can_id, rtr, ext, err, dlc, payload = _CAN_BODY.unpack_from(data, start)
    can_id &= CAN_EFF_MASK if ext else CAN_SFF_MASK
    can_id |= (CAN_EFF_FLAG if ext else 0) | (CAN_RTR_FLAG if rtr else 0) | (CAN_ERR_FLAG if err else 0)
    return _CAN_FRAME.pack(can_id, min(dlc, 8), 0, 0, 0, payload)


def ncom_from_cdr(data: bytes) -> bytes | None:
    """:func:`ros2_ncom_to_packet` of an oxts_msgs/msg/Ncom read straight from its little-endian
    CDR bytes (the 72 bytes after the header); None when not in that exact layout."""
    end = _after_header(data)
    if end is None or len(data) != end + 72:
        return None
    return bytes(data[end:])


_FAST: dict[str, Callable[[bytes], bytes | None]] = {ROS2_CAN_FRAME: can_frame_from_cdr, ROS2_NCOM: ncom_from_cdr}


def fast_reader(schema: Schema | None, readers: Mapping[str, Callable[[bytes], Any]]) -> Callable[[bytes], Any] | None:
    """The fixed-offset reader of ``readers`` for a channel of ``schema``: only when the schema's
    text lays the type out as formats.mcap.ros2_msgs does (else None: the generic decoder)."""
    from evade.formats.mcap.ros2_msgs import layout_matches

    if schema is None or schema.name not in readers:
        return None
    try:
        text = bytes(schema.data).decode("utf-8")
    except UnicodeDecodeError:
        return None
    return readers[schema.name] if layout_matches(schema.name, text) else None


def cdr_decoder(schema: Schema | None) -> Callable[[bytes], Any] | None:
    """cdr bytes -> the decoded message object (attributes named as the .msg fields) for a
    channel of ``schema``; None when the schema is absent or not a ros2msg text that parses."""
    if schema is None:
        return None
    from mcap_ros2.decoder import DecoderFactory

    try:
        return DecoderFactory().decoder_for("cdr", schema)
    except _schema_errors():  # the schema text does not parse: every message counted as bad
        return None


def cdr_converter(schema: Schema | None) -> Callable[[bytes], bytes] | None:
    """cdr bytes -> the drive encoding's bytes for a channel of ``schema`` (None when the schema
    is absent, not ros2msg, not one of the converted messages, or does not parse)."""
    if schema is None or schema.name not in _CONVERSIONS:
        return None
    decode = cdr_decoder(schema)
    if decode is None:
        return None
    convert = _CONVERSIONS[schema.name]
    return lambda data: convert(decode(data))


class CdrMessages:
    """The decoders of one file's cdr channels (made on first use) and what they are turned
    into: ``convert`` (default: the decoded message itself)."""

    def __init__(self, convert: Callable[[Any], Any] | None = None) -> None:
        self._dec: dict[int, Callable[[bytes], Any] | None] = {}
        self._convert = convert

    def decode(self, channel_id: int, schema: Schema | None, data: bytes) -> Any:
        """The (converted) message, or None when it does not decode (or its schema does not
        parse, or the conversion finds a field missing or of another type)."""
        if channel_id not in self._dec:
            self._dec[channel_id] = cdr_decoder(schema)
        dec = self._dec[channel_id]
        if dec is None:
            return None
        try:
            msg = dec(data)
            return self._convert(msg) if self._convert is not None else msg
        except CDR_ERRORS:
            return None


class CdrChannels:
    """The converters of one file's cdr channels, made on first use."""

    def __init__(self) -> None:
        self._conv: dict[int, Callable[[bytes], bytes] | None] = {}
        self._fast: dict[int, Callable[[bytes], bytes | None] | None] = {}

    def convert(self, channel_id: int, schema: Schema | None, data: bytes) -> bytes | None:
        """The message in the drive's encoding, or None when it does not decode (or its schema
        does not parse)."""
        if channel_id not in self._conv:
            self._conv[channel_id] = conv = cdr_converter(schema)
            self._fast[channel_id] = (fast_reader(schema, _FAST) if conv is not None else None)
        conv = self._conv[channel_id]
        if conv is None:
            return None
        fast = self._fast[channel_id]
        out = fast(data) if fast is not None else None
        if out is not None:
            return out
        try:
            return conv(data)
        except CDR_ERRORS:
            return None
