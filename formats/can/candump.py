"""candump -L log lines: their format, and the bulk parser of the classic data lines.

The bulk of every candump log is classic data frames; a block of such lines is parsed at once
(one regular expression over the block, hex digits through a lookup table) with exactly the result
of python-can's CanutilsLogReader, which reads every other block line by line
(:mod:`evade.formats.can.logs`).
"""

from __future__ import annotations

import re
import zlib

import numpy as np

from evade.formats.can.frames import CAN_EFF_MASK, CAN_ERR_FLAG, CANFD_MAX_DLEN, Frames, _one_line

# candump -L (log file format): "(timestamp) channel id#data" with data hex pairs, "R[len]"
# (remote) or "#F" + hex pairs (CAN FD, F the flags digit), optionally " R"/" T" (rx/tx)
_CANDUMP_RE = re.compile(rb"^\((\d+(?:\.\d*)?)\)\s+(\S+)\s+[0-9A-Fa-f]{1,8}#(\S*?)(?:\s+[RrTt])?$")
_CANDUMP_DATA_RE = re.compile(rb"^(?:#[0-9A-Fa-f])?(?:[0-9A-Fa-f]*|[Rr]\d*)$")
# plain candump output (``candump can0``, not ``-L``): "  can0  123   [8]  11 22 ..."
_CANDUMP_PLAIN_RE = re.compile(rb"^\S+\s+[0-9A-Fa-f]{1,8}\s+\[\d+\]")

# candump -L classic data lines, the bulk of every log: parsed for a whole block of lines at once
# (the fast path); any block with another line (FD, remote, error frames, damage) goes to
# python-can line by line
_CANDUMP_FAST_RE = re.compile(rb"^\((\d+(?:\.\d*)?)\)[ \t]+(\S+)[ \t]+([0-9A-Fa-f]{1,8})#([0-9A-Fa-f]*)"
                              rb"(?:[ \t]+[RrTt])?[ \t\r]*$", re.M)
_HEX_LUT = np.zeros(256, np.uint8)
for _c in b"0123456789abcdefABCDEF":
    _HEX_LUT[_c] = int(chr(_c), 16)
_CANDUMP_BLOCK = 1 << 22


def _hex_columns(strings: list[bytes], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Hex digit strings (at most ``width`` digits) -> (N, width) nibbles, left aligned and zero
    beyond each string, and the string lengths."""
    arr = np.array(strings, dtype=f"S{width}")
    lens = np.char.str_len(arr) if arr.size else np.zeros(0, np.int64)
    nib = _HEX_LUT[arr.view(np.uint8).reshape(-1, width)] if arr.size else np.zeros((0, width), np.uint8)
    return nib, np.asarray(lens, np.int64)


def _candump_fast(block: bytes, n_lines: int) -> Frames | None:
    """A block of whole candump -L lines (ending with a line end) when every non-empty line is a
    classic data frame with an even number of hex digits and no error flag -> Frames exactly as
    python-can's CanutilsLogReader reads them; None for any other block."""
    m = _CANDUMP_FAST_RE.findall(block)
    if not m or len(m) != n_lines:
        return None
    ts, chans, ids, datas = zip(*m)
    id_nib, id_len = _hex_columns(list(ids), 8)
    data_nib, data_len = _hex_columns(list(datas), 2 * CANFD_MAX_DLEN)
    if (data_len % 2).any() or (np.fromiter(map(len, datas), np.int64, len(datas)) > 2 * CANFD_MAX_DLEN).any():
        return None
    weights = np.uint64(16) ** np.maximum(id_len[:, None] - 1 - np.arange(8)[None, :], 0).astype(np.uint64)
    raw_id = ((id_nib.astype(np.uint64) * weights) * (np.arange(8)[None, :] < id_len[:, None])).sum(axis=1)
    if (raw_id & np.uint64(CAN_ERR_FLAG)).any():   # error frames: python-can's own rules
        return None
    data = (data_nib[:, 0::2] << 4) | data_nib[:, 1::2]
    t = np.array(ts, dtype="S32").astype(np.float64)
    names, inverse = np.unique(np.array(chans), return_inverse=True)   # bytes dtype: a fast sort
    names = np.array([str(int(c)) if c.isdigit() else c.decode("utf-8", "replace") for c in names.tolist()], object)
    n = len(m)
    z = np.zeros(n, bool)
    return Frames(t, (raw_id & np.uint64(CAN_EFF_MASK)).astype(np.int64), id_len > 3, z, z, z, data_len // 2,
                  data, {}, names[inverse.reshape(-1)])


def _candump_blocks(raw, lines: "_Lines"):
    """(block, number of the line before it) for blocks of whole lines of
    a binary file; the last block may end without a line end. A cut .gz ends the blocks and is
    noted in ``lines.broken``."""
    carry = b""
    n0 = 0
    while True:
        pieces, size = [], 0
        while size < _CANDUMP_BLOCK and not lines.broken:
            try:
                piece = raw.read1(1 << 16)   # piece by piece: a cut .gz keeps what precedes the cut
            except (EOFError, OSError, zlib.error) as exc:
                done = n0 + carry.count(b"\n") + sum(p.count(b"\n") for p in pieces)
                lines.broken = f"after line {done}: {_one_line(exc)}"
                break
            if not piece:
                break
            pieces.append(piece)
            size += len(piece)
        chunk = b"".join(pieces)
        if not chunk:
            if carry:
                yield carry, n0
            return
        buf = carry + chunk
        cut = buf.rfind(b"\n") + 1
        if cut == 0:
            carry = buf
            continue
        block, carry = buf[:cut], buf[cut:]
        yield block, n0
        n0 += block.count(b"\n")
