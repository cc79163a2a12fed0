"""The UBX stream scan as a numba kernel (see :mod:`evade.formats.ubx.scan`, step 1 of the
:mod:`evade.formats.ubx` docstring).

Imported only when a block of the stream is not a clean run of UBX frames (NMEA or RTCM mixed
in, garbage, a bad checksum or length): importing numba and loading the compiled kernel cost
about 100 MB of resident memory, which the clean streams of a well configured logger never need.
"""

from __future__ import annotations

import numpy as np

from evade.jit import kernel

from evade.formats.ubx.messages import _HEADER, _OVERHEAD, SYNC1, SYNC2
from evade.formats.ubx.scan import (_CRC24Q_POLY, _S_BAD_CK, _S_BAD_LEN, _S_NMEA_B, _S_NMEA_N, _S_RESUME,
                                    _S_RTCM_B, _S_RTCM_N, _S_TAIL, NMEA_MAX_BYTES, nmea_trailer_end)

# the end of a sentence after its '*': one definition, shared with the Python scan
_nmea_trailer_end = kernel(nmea_trailer_end)


@kernel
def _nmea_end(buf, i, n):  # pragma: no cover - compiled
    """End (exclusive) of a valid NMEA sentence starting at buf[i] == '$'; 0 if none, -1 if the
    buffer ends before it could be decided."""
    limit = min(n, i + NMEA_MAX_BYTES)
    x = 0
    j = i + 1
    while j < limit:
        c = buf[j]
        if c == 0x2A:           # '*'
            break
        if c < 0x20 or c > 0x7E:
            return 0
        x ^= c
        j += 1
    if j >= limit:
        return -1 if limit == n and n - i < NMEA_MAX_BYTES else 0
    return _nmea_trailer_end(buf, j, n, x)


@kernel
def _rtcm3_end(buf, i, n):  # pragma: no cover - compiled
    """End (exclusive) of a valid RTCM 3 frame at buf[i] == 0xD3; 0 if none, -1 if undecided."""
    if i + 3 > n:
        return -1
    if buf[i + 1] & 0xFC:
        return 0
    length = ((np.int64(buf[i + 1]) & 0x03) << 8) | np.int64(buf[i + 2])
    end = i + 3 + length + 3
    if end > n:
        return -1
    crc = 0
    for k in range(i, end - 3):
        crc ^= np.int64(buf[k]) << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= _CRC24Q_POLY
    crc &= 0xFFFFFF
    got = (np.int64(buf[end - 3]) << 16) | (np.int64(buf[end - 2]) << 8) | np.int64(buf[end - 1])
    return end if crc == got else 0


@kernel
def _scan_frames(buf, final, max_payload, starts, lengths, stats):  # pragma: no cover - compiled
    """Walk ``buf`` once; returns the number of good UBX frames written to starts/lengths
    (payload length) and fills ``stats`` (see the _S_* indices).

    In non-final mode the scan stops at the first frame (UBX, NMEA or RTCM) that is not complete
    yet and reports its position as resume (the caller carries ``buf[resume:]`` into the next
    block). In final mode such a UBX frame is skipped like a bad one; the tail is the first of
    them after the last good frame (the truncated tail), and the ones before a later good frame
    count as bad_length.
    """
    n = buf.shape[0]
    i = 0
    nf = 0
    tail = -1
    n_incomplete = 0
    while i < n:
        b0 = buf[i]
        if b0 == 0x24 or b0 == 0xD3:
            end = _nmea_end(buf, i, n) if b0 == 0x24 else _rtcm3_end(buf, i, n)
            if end > 0:
                if b0 == 0x24:
                    stats[_S_NMEA_N] += 1
                    stats[_S_NMEA_B] += end - i
                else:
                    stats[_S_RTCM_N] += 1
                    stats[_S_RTCM_B] += end - i
                i = end
                continue
            if end < 0 and not final:
                stats[_S_RESUME] = i
                return nf
            i += 1
            continue
        if b0 != SYNC1:
            i += 1
            continue
        incomplete = False
        if i + 1 >= n:
            incomplete = True
        elif buf[i + 1] != SYNC2:
            i += 1
            continue
        elif i + _HEADER > n:
            incomplete = True
        else:
            length = np.int64(buf[i + 4]) | (np.int64(buf[i + 5]) << 8)
            if length > max_payload:
                stats[_S_BAD_LEN] += 1
                i += 1
                continue
            end = i + _OVERHEAD + length
            if end > n:
                incomplete = True
            else:
                ck_a = 0
                ck_b = 0
                for k in range(i + 2, i + _HEADER + length):
                    ck_a = (ck_a + buf[k]) & 0xFF
                    ck_b = (ck_b + ck_a) & 0xFF
                if ck_a == buf[end - 2] and ck_b == buf[end - 1]:
                    starts[nf] = i
                    lengths[nf] = length
                    nf += 1
                    stats[_S_BAD_LEN] += n_incomplete
                    n_incomplete = 0
                    tail = -1
                    i = end
                    continue
                stats[_S_BAD_CK] += 1
                i += 1
                continue
        if incomplete:
            if not final:
                stats[_S_RESUME] = i
                return nf
            if tail < 0:
                tail = i
            n_incomplete += 1
            i += 1
    stats[_S_RESUME] = n
    stats[_S_TAIL] = tail
    return nf
