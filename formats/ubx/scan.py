"""Step 1 of :func:`evade.formats.ubx.decode_ubx`: the scan of the byte stream for good frames.

A clean block (nothing but good UBX frames and NMEA sentences back to back) is scanned in Python
with the checksums vectorised (:func:`_scan_clean`); any other block by the numba kernel
:func:`evade.formats._ubx_scan._scan_frames`, imported only then. Both share
:func:`nmea_trailer_end`, the end of an NMEA sentence after its ``*``.
"""

from __future__ import annotations

import numpy as np

from evade.formats.ubx.messages import _HEADER, _OVERHEAD, SYNC1, SYNC2

# --------------------------------------------------------------------------------------------
# the scan: sync, length bound, Fletcher checksum, resync after the bad sync byte
# --------------------------------------------------------------------------------------------
# Interleaved foreign protocols are recognised only to account for their bytes (they are not
# decoded): NMEA 0183 sentences "$...*hh\r\n" (or "\n") of printable ASCII with a valid XOR
# checksum, and
# RTCM 3 frames (0xD3, 6 zero bits, 10-bit length, CRC-24Q). Neither can contain a UBX sync.
NMEA_MAX_BYTES = 1024         # beyond the standard's 82 characters: u-blox PUBX,03 reaches ~430
_CRC24Q_POLY = 0x1864CFB

# indices of the statistics vector returned by _scan_frames
_S_RESUME, _S_BAD_CK, _S_BAD_LEN, _S_TAIL, _S_NMEA_N, _S_NMEA_B, _S_RTCM_N, _S_RTCM_B = range(8)


_PRINTABLE = bytes(range(0x20, 0x7F))


def nmea_trailer_end(buf, star: int, n: int, xor: int) -> int:
    """End (exclusive) of an NMEA sentence whose ``*`` is at ``buf[star]`` and whose body (the
    bytes between ``$`` and ``*``) XORs to ``xor``: two hex digits equal to ``xor``, then LF or
    CR LF; 0 if that does not follow, -1 if the data end before it is decided. ``buf`` is bytes
    here and a uint8 array in :mod:`evade.formats._ubx_scan`, which compiles this function."""
    if star + 4 > n:
        return -1
    for c, v in ((buf[star + 1], xor >> 4), (buf[star + 2], xor & 0xF)):   # upper or lower case
        if c != (v + 48 if v < 10 else v + 55) and (v < 10 or c != v + 87):
            return 0
    if buf[star + 3] == 0x0A:
        return star + 4
    if buf[star + 3] != 0x0D:
        return 0
    if star + 5 > n:
        return -1
    return star + 5 if buf[star + 4] == 0x0A else 0


def _nmea_end_py(data: bytes, i: int, n: int) -> int:
    """:func:`evade.formats._ubx_scan._nmea_end` on bytes: end (exclusive) of a valid NMEA
    sentence at data[i] == '$', 0 if there is none, -1 if the data end before it is decided."""
    limit = min(n, i + NMEA_MAX_BYTES)
    star = data.find(b"*", i + 1, limit)
    body = data[i + 1:star if star >= 0 else limit]
    if body.translate(None, _PRINTABLE):  # a byte outside printable ASCII before the '*'
        return 0
    if star < 0:
        return -1 if limit == n and n - i < NMEA_MAX_BYTES else 0
    return nmea_trailer_end(data, star, n, _xor_bytes(body))


def _xor_bytes(body: bytes) -> int:
    """The XOR of all bytes of ``body`` (the NMEA checksum), by folding the bytes as one integer
    onto their lower half until one byte is left."""
    x = int.from_bytes(body, "little")
    width = len(body)
    while width > 1:
        half = (width + 1) // 2
        x = (x & ((1 << (8 * half)) - 1)) ^ (x >> (8 * half))
        width = half
    return x


def _scan_clean(buf: np.ndarray, final: bool, max_payload: int, starts: np.ndarray, lengths: np.ndarray,
                stats: np.ndarray) -> int | None:
    """:func:`_scan_frames` of a block that is nothing but good UBX frames and NMEA sentences
    back to back (in non-final mode followed by the start of one more): one Python step per frame
    or sentence, the UBX checksums vectorised. None as soon as anything else shows (garbage, a
    bad checksum or length, RTCM): the kernel then scans the block."""
    n = buf.shape[0]
    data = buf.tobytes()
    i = 0
    nf = 0
    nmea_n = nmea_b = 0
    while i < n:
        b0 = data[i]
        if b0 == 0x24:  # '$'
            end = _nmea_end_py(data, i, n)
            if end > 0:
                nmea_n += 1
                nmea_b += end - i
                i = end
                continue
            if end < 0 and not final:
                break  # resume here with the next block
            return None
        if b0 != SYNC1:
            return None
        if i + 1 < n and data[i + 1] != SYNC2:
            return None
        if i + _HEADER > n:
            if final:
                return None
            break
        length = data[i + 4] | (data[i + 5] << 8)
        if length > max_payload:
            return None
        end = i + _OVERHEAD + length
        if end > n:
            if final:
                return None
            break
        starts[nf] = i
        lengths[nf] = length
        nf += 1
        i = end
    if nf:
        # Fletcher over class..payload [s+2, e), e = s+6+length: CK_A = sum b_j,
        # CK_B = sum (e - j) b_j = e CK_A - sum j b_j, all modulo 256 (uint8 arithmetic wraps)
        st, ln = starts[:nf], lengths[:nf]
        stop = int(st[-1] + _OVERHEAD + ln[-1])
        b = buf[:stop]
        run1 = np.concatenate([[0], np.cumsum(b, dtype=np.uint8)]).astype(np.uint8)
        ramp = np.tile(np.arange(256, dtype=np.uint8), stop // 256 + 1)[:stop]   # j mod 256
        jb = ramp * b   # j b_j mod 256
        run2 = np.concatenate([[0], np.cumsum(jb, dtype=np.uint8)]).astype(np.uint8)
        lo, e = st + 2, st + _HEADER + ln
        ck_a = run1[e] - run1[lo]
        ck_b = (e.astype(np.uint8) * ck_a - (run2[e] - run2[lo])).astype(np.uint8)
        if (ck_a != buf[e]).any() or (ck_b != buf[e + 1]).any():
            return None
    stats[_S_RESUME] = i
    stats[_S_TAIL] = -1
    stats[_S_NMEA_N] += nmea_n
    stats[_S_NMEA_B] += nmea_b
    return nf


def _scan(buf: np.ndarray, final: bool, max_payload: int, starts: np.ndarray, lengths: np.ndarray,
          stats: np.ndarray) -> int:
    """Good frames of a block into starts/lengths, statistics into ``stats`` (:func:`_scan_frames`)."""
    nf = _scan_clean(buf, final, max_payload, starts, lengths, stats)
    if nf is not None:
        return nf
    from evade.formats._ubx_scan import _scan_frames

    stats[:] = 0
    stats[_S_TAIL] = -1
    return _scan_frames(buf, final, max_payload, starts, lengths, stats)
