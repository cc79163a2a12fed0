"""The DBC bit codec: every signal of one message from (or into) the payloads of all its frames at
once, as numpy columns.

Each frame's payload is read as 64-bit words, and each signal is one shift, mask, sign extension
and scaling over all frames (numpy, in place; a separate path for IEEE floats, unsigned 64-bit
fields and fields spanning more than 8 bytes). No per-frame Python, which is what makes a drive
with millions of CAN frames decodable in seconds. cantools' ``Message``/``Signal`` objects
describe the layout; cantools does not decode frames here (the tests use it as the oracle).

Bit layout (DBC semantics, as cantools and Vector define them)
    Intel (``@1``, little endian): ``start`` is the least significant bit, counted LSB-first
    through the payload (bit ``8*k + j`` is bit ``j`` of byte ``k``).
    Motorola (``@0``, big endian): ``start`` is the most significant bit in the same "sawtooth"
    numbering; the signal then runs towards less significant bits, byte by byte, i.e. it occupies
    consecutive positions in network (MSB-first) numbering ``8*k + 7 - j``.
    Physical value = raw * scale + offset. Signals may be signed (two's complement), IEEE floats
    (32/64 bit) and up to 64 bits long; CAN FD payloads up to 64 bytes.

Multiplexing: a multiplexed signal is selected where the *raw* value of its multiplexer signal is
one of its ``multiplexer_ids`` (and, for nested multiplexing, where the multiplexer itself is
selected); elsewhere its column is NaN. cantools compares the *scaled* multiplexer value instead;
the two agree for every multiplexer with scale 1 and offset 0, which is what DBC tools write.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from evade.errors import DataError
from evade.formats.can.frames import CAN_MAX_DLEN, CANFD_MAX_DLEN, Frames

_U64_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)

# --------------------------------------------------------------------------------------------
# signal layout


def _network_msb(signal) -> int:
    """Position of the signal's first bit in the bit order the signal runs in: the LSB position
    (LSB-first numbering) for Intel, the MSB position in network (MSB-first) numbering for
    Motorola (cantools.database.utils.start_bit)."""
    if signal.byte_order == "big_endian":
        return 8 * (signal.start // 8) + (7 - signal.start % 8)
    return signal.start


def _byte_span(signal) -> tuple[int, int]:
    """First and last payload byte the signal occupies."""
    first = _network_msb(signal)
    last = first + signal.length - 1
    return first // 8, last // 8


def _segments(signal) -> list[tuple[int, int, int, int]]:
    """The signal as (byte, bit shift in byte, number of bits, shift in the raw value) pieces:
    raw |= ((data[byte] >> bit_shift) & (2**nbits - 1)) << value_shift."""
    first = _network_msb(signal)
    last = first + signal.length - 1
    out = []
    for k in range(first // 8, last // 8 + 1):
        lo, hi = max(first, 8 * k), min(last, 8 * k + 7)
        nbits = hi - lo + 1
        if signal.byte_order == "big_endian":  # network numbering: 8k + j is bit 7 - j
            out.append((k, 7 - (hi - 8 * k), nbits, last - hi))
        else:
            out.append((k, lo - 8 * k, nbits, lo - first))
    return out


def _window(signal, width: int) -> tuple[int, int] | None:
    """(first byte, right shift) to read the signal from one 64-bit word of 8 payload bytes
    starting at that byte (little-endian word for Intel, big-endian word for Motorola), or None
    if the signal spans more than 8 bytes (e.g. an unaligned 64-bit signal). ``width`` is the
    number of payload bytes available (>= 8)."""
    b0, b1 = _byte_span(signal)
    w0 = min(b0, width - 8)
    if b1 - w0 >= 8:
        return None
    first = _network_msb(signal) - 8 * w0
    if signal.byte_order == "big_endian":
        return w0, 64 - first - signal.length
    return w0, first


def _mask(length: int) -> np.uint64:
    return _U64_ALL if length >= 64 else np.uint64((1 << length) - 1)


class _Words:
    """64-bit words of 8 payload bytes, per start byte and byte order, built on first use.

    ``le0`` may hand in the little-endian word of bytes 0..7 (built once for all frames by
    :func:`decode`); the big-endian word is its byte swap (value-wise, on any host)."""

    def __init__(self, data: np.ndarray | None, le0: np.ndarray | None = None) -> None:
        self.data = data
        self.cache: dict[tuple[int, bool], np.ndarray] = {}
        if le0 is not None:
            self.cache[(0, False)] = le0

    def get(self, start: int, big_endian: bool) -> np.ndarray:
        key = (start, big_endian)
        word = self.cache.get(key)
        if word is None:
            if big_endian and (start, False) in self.cache:
                word = self.cache[(start, False)].byteswap()
            else:
                raw = np.ascontiguousarray(self.data[:, start:start + 8])
                word = raw.view(">u8" if big_endian else "<u8").reshape(-1).astype(np.uint64)
            self.cache[key] = word
        return word


def _extract_raw(words: _Words, signal, width: int) -> np.ndarray:
    """Raw (unsigned) bit field of one signal from all frames, uint64 (a new array)."""
    win = _window(signal, width)
    if win is not None:
        start, shift = win
        word = words.get(start, signal.byte_order == "big_endian")
        raw = word >> np.uint64(shift) if shift else word.copy()
        if shift + signal.length < 64:
            raw &= _mask(signal.length)
        return raw
    data = words.data
    raw = np.zeros(data.shape[0], np.uint64)
    for byte, bit_shift, nbits, value_shift in _segments(signal):
        piece = (data[:, byte] >> np.uint8(bit_shift)) & np.uint8((1 << nbits) - 1)
        raw |= piece.astype(np.uint64) << np.uint64(value_shift)
    return raw


def _raw_to_signed(raw: np.ndarray, length: int) -> np.ndarray:
    """Two's complement of a ``length``-bit field: (raw ^ s) - s with s = 2**(length-1).
    Works in place on ``raw`` (returned as an int64 view)."""
    value = raw.view(np.int64)
    if length < 64:
        s = np.int64(1 << (length - 1))
        value ^= s
        value -= s
    return value


def _is_integer_conversion(signal) -> bool:
    """True if raw*scale+offset is an integer for every raw value and fits int64 (cantools'
    LinearIntegerConversion; these signals keep an integer dtype)."""
    if signal.is_float:
        return False
    scale, offset = float(signal.scale), float(signal.offset)
    if not (scale.is_integer() and offset.is_integer()):
        return False
    if scale == 1 and offset == 0:
        return True
    return signal.length + math.log2(max(abs(scale), 1)) < 62 and abs(offset) < 2 ** 62


def _physical(raw: np.ndarray, signal) -> np.ndarray:
    """raw bit field -> physical value: IEEE float, or (signed) integer * scale + offset.
    Consumes ``raw`` (may reuse its memory)."""
    if signal.is_float:
        if signal.length == 32:
            with np.errstate(invalid="ignore"):  # signalling NaN payloads stay NaN
                value = raw.astype(np.uint32).view(np.float32).astype(np.float64)
        else:
            value = raw.view(np.float64)
        return value * signal.scale + signal.offset if (signal.scale != 1 or signal.offset != 0) else value
    if signal.is_signed:
        value = _raw_to_signed(raw, signal.length)
    elif signal.length < 64:
        value = raw.view(np.int64)  # fits: no copy
    else:
        value = raw
    if _is_integer_conversion(signal):
        if signal.scale != 1:
            value *= np.int64(signal.scale)
        if signal.offset != 0:
            value += np.int64(signal.offset)
        return value
    out = np.multiply(value, float(signal.scale), dtype=np.float64)
    if signal.offset != 0:
        out += float(signal.offset)
    return out


def _selection_masks(message, raws: Mapping[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """Rows in which each multiplexed signal is selected (nested multiplexers included)."""
    by_name = {s.name: s for s in message.signals}
    masks: dict[str, np.ndarray] = {}

    def selected(name: str, depth: int = 0) -> np.ndarray | None:
        signal = by_name[name]
        if signal.multiplexer_signal is None or depth > len(by_name):
            return None
        if name in masks:
            return masks[name]
        mux = signal.multiplexer_signal
        sel = np.isin(raws[mux], np.asarray(signal.multiplexer_ids or [], dtype=np.uint64))
        parent = selected(mux, depth + 1)
        if parent is not None:
            sel &= parent
        masks[name] = sel
        return sel

    for s in message.signals:
        if s.multiplexer_signal is not None and s.multiplexer_signal in by_name:
            selected(s.name)
    return masks


def message_width(message) -> int:
    """Payload bytes needed to read every signal of a message: its DBC length, or more where the
    DBC places signals beyond it (real DBCs do, e.g. vw_pq's Lenkhilfe_1), at least 8."""
    last = max((_byte_span(s)[1] for s in message.signals), default=0)
    return min(CANFD_MAX_DLEN, max(8, int(message.length), last + 1))


def _scaled_field(words, shift, mask, sign, scale, offset, out) -> None:
    """One integer field of every frame: raw = (word >> shift) & mask, two's complement
    (raw ^ sign) - sign (sign = 2**(length-1), or 0 for unsigned and 64-bit fields), then
    raw * scale + offset (the order of rounding of cantools). ``out`` int64 or float64 (scale and
    offset of its type); one temporary word column, the rest in place."""
    raw = np.right_shift(words, shift)
    raw &= mask
    raw ^= sign
    v = raw.view(np.int64)
    v -= np.int64(sign)
    np.multiply(v, scale, out=out)
    out += offset


def _fused(signal, width: int) -> bool:
    """Signals the fused kernel handles: integer fields inside one 64-bit word whose value fits
    int64 (everything but IEEE floats, > 8-byte spans and unsigned 64-bit fields)."""
    return (not signal.is_float and _window(signal, width) is not None
            and (signal.is_signed or signal.length < 64))


def _decode_fused(signal, words: _Words, width: int) -> np.ndarray:
    start, shift = _window(signal, width)
    word = words.get(start, signal.byte_order == "big_endian")
    sign = 1 << (signal.length - 1) if (signal.is_signed and signal.length < 64) else 0
    if _is_integer_conversion(signal):
        out = np.empty(word.shape[0], np.int64)
        _scaled_field(word, np.uint64(shift), _mask(signal.length), np.uint64(sign),
                      np.int64(signal.scale), np.int64(signal.offset), out)
    else:
        out = np.empty(word.shape[0], np.float64)
        _scaled_field(word, np.uint64(shift), _mask(signal.length), np.uint64(sign),
                      float(signal.scale), float(signal.offset), out)
    return out


def decode_message_frames(message, data: np.ndarray | None, dlc: np.ndarray | None = None,
                          le0: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """All signals of one DBC message from the payloads of all its frames at once.

    ``data`` is (N, >=8) uint8, ``dlc`` the frames' payload lengths (default: all of ``data``);
    ``le0`` optionally the frames' bytes 0..7 as little-endian uint64 words, which is all an
    8-byte message needs (``data`` may then be None). Returns ``{signal name: column}``: int64
    for unscaled/integer-scaled signals (value-table codes stay integers; uint64 for unsigned
    64-bit fields), float64 otherwise; multiplexed signals are float64 with NaN where their
    multiplexer value does not select them, and so are signals the DBC places beyond the message
    length, NaN in frames too short to hold them."""
    width = message_width(message)
    if data is not None:
        if data.shape[1] < width:
            data = np.pad(data, ((0, 0), (0, width - data.shape[1])))
        n = data.shape[0]
    elif le0 is not None and width == 8:
        n = le0.shape[0]
    else:
        raise ValueError("decode_message_frames needs data (or le0 for messages up to 8 bytes)")
    words = _Words(data, le0)
    values = {s.name: _decode_fused(s, words, width) for s in message.signals if _fused(s, width)}
    multiplexers = {s.multiplexer_signal for s in message.signals if s.multiplexer_signal}
    raws = {s.name: _extract_raw(words, s, width) for s in message.signals
            if s.name not in values or s.name in multiplexers}
    masks = _selection_masks(message, raws, n)
    out: dict[str, np.ndarray] = {}
    for s in message.signals:
        value = values[s.name] if s.name in values else _physical(raws[s.name], s)
        sel = masks.get(s.name)
        last_byte = _byte_span(s)[1]
        if last_byte >= message.length:  # beyond the DBC length: only where the frame holds it
            inside = (np.asarray(dlc) > last_byte) if dlc is not None else np.full(n, width > last_byte)
            sel = inside if sel is None else (sel & inside)
        if sel is not None:
            value = np.where(sel, value, np.nan)
        out[s.name] = value
    return out

# --------------------------------------------------------------------------------------------
# encode


def _resolve_message(db, message):
    if hasattr(message, "signals") and hasattr(message, "frame_id"):
        return message
    try:
        if isinstance(message, (int, np.integer)):
            return db.get_message_by_frame_id(int(message))
        return db.get_message_by_name(str(message))
    except KeyError:
        names = ", ".join(sorted(m.name for m in db.messages)[:10])
        raise DataError(f"message {message!r} is not in the DBC (it has e.g. {names})") from None


def _raw_limits(signal) -> tuple[int, int]:
    if signal.is_signed:
        return -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    return 0, (1 << signal.length) - 1


def _physical_to_raw(signal, value: np.ndarray) -> np.ndarray:
    """Physical values -> raw bit fields (uint64): clipped to the DBC [min|max] (when the DBC
    gives a range), (value - offset) / scale rounded half-to-even like cantools, clipped to what
    the bits can hold. NaN becomes the signal's initial raw value (0 if the DBC gives none)."""
    value = np.asarray(value, dtype=np.float64)
    lo, hi = signal.minimum, signal.maximum
    if lo is not None and hi is not None and hi > lo:
        value = np.clip(value, lo, hi)
    initial = signal.raw_initial if isinstance(signal.raw_initial, (int, float)) else 0
    if signal.is_float:
        value = np.where(np.isnan(value), float(initial), (value - signal.offset) / signal.scale)
        if signal.length == 32:
            return value.astype(np.float32).view(np.uint32).astype(np.uint64)
        return value.view(np.uint64)
    rmin, rmax = _raw_limits(signal)
    nan = np.isnan(value)
    if _is_integer_conversion(signal) and float(signal.scale) == 1.0:
        raw = np.round(value - float(signal.offset))
    else:
        raw = np.round((value - float(signal.offset)) / float(signal.scale))
    raw = np.where(nan, float(initial), raw)
    if signal.length <= 52:
        raw = np.clip(raw, rmin, rmax).astype(np.int64)
        return raw.astype(np.uint64) & _mask(signal.length)
    # long fields: clip in float, convert carefully (floats cannot hold every 64-bit value)
    raw = np.clip(raw, float(rmin), float(np.nextafter(float(rmax) + 1.0, 0.0)))
    if signal.is_signed:
        return raw.astype(np.int64).view(np.uint64) & _mask(signal.length)
    return raw.astype(np.uint64) & _mask(signal.length)


def _place_raw(data: np.ndarray, signal, raw: np.ndarray, rows: np.ndarray | None) -> None:
    """OR one signal's raw fields into the payload bytes (inverse of _extract_raw)."""
    for byte, bit_shift, nbits, value_shift in _segments(signal):
        piece = ((raw >> np.uint64(value_shift)) & np.uint64((1 << nbits) - 1)).astype(np.uint8)
        piece = piece << np.uint8(bit_shift)
        if rows is None:
            data[:, byte] |= piece
        else:
            data[rows, byte] |= piece[rows]


def encode(db, message, t, signals: Mapping[str, Any]) -> Frames:
    """Pack physical signal columns into frames of one DBC message (the inverse of
    :func:`decode`; used by the simulator to write its CAN buses).

    ``message`` is a name, frame id or cantools Message; ``t`` the frame times [s];
    ``signals`` maps signal names to arrays (or scalars) in the DBC's physical units. Values are
    clipped to the DBC range, rounded and clipped to the bit field; signals not given, and NaN
    values, take the DBC initial value (else 0). A multiplexed signal is written only in frames
    whose multiplexer value selects it. Raises :class:`DataError` for unknown signals or columns
    of the wrong length."""
    msg = _resolve_message(db, message)
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    n = t.shape[0]
    by_name = {s.name: s for s in msg.signals}
    unknown = sorted(set(signals) - set(by_name))
    if unknown:
        raise DataError(f"encode {msg.name}: signals not in the DBC message: {', '.join(unknown)}")
    raws: dict[str, np.ndarray] = {}
    for s in msg.signals:
        value = signals.get(s.name, np.nan)
        value = np.asarray(value, dtype=np.float64)
        if value.ndim == 0:
            value = np.full(n, float(value))
        if value.shape != (n,):
            raise DataError(f"encode {msg.name}.{s.name}: {value.shape[0] if value.ndim else 1} "
                            f"values for {n} frame times")
        raws[s.name] = _physical_to_raw(s, value)
    masks = _selection_masks(msg, raws, n)
    length = int(msg.length)
    data = np.zeros((n, CANFD_MAX_DLEN), np.uint8)
    for s in msg.signals:
        _place_raw(data, s, raws[s.name], masks.get(s.name))
    is_fd = np.full(n, bool(getattr(msg, "is_fd", False)) or length > CAN_MAX_DLEN)
    return Frames(t, np.full(n, msg.frame_id), np.full(n, bool(msg.is_extended_frame)), is_fd,
                  np.zeros(n, bool), np.zeros(n, bool), np.full(n, length), data)
