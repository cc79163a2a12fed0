"""UBX frame layout and the message types decoded: names, payload layouts, scales to SI, bit
fields, units (u-blox 8 / M8 Receiver Description UBX-13003221, u-blox F9 HPG interface
description), and the Fletcher checksum of a frame."""

from __future__ import annotations

import math

import numpy as np

SYNC1, SYNC2 = 0xB5, 0x62
# Largest payload accepted as plausible. The largest periodic M8/F9 outputs (RXM-RAWX with 64
# measurements: 2064 B, NAV-SAT with 100 SVs: 1208 B, MON-SPAN: 548 B) are well below it; longer
# length fields are damaged headers or spurious syncs.
MAX_PAYLOAD = 8192
_HEADER = 6          # sync (2) + class + id + length (2)
_OVERHEAD = 8        # header + checksum (2)
_DEG = math.pi / 180.0

# --------------------------------------------------------------------------------------------
# message names (u-blox 8 / M8 and F9 receiver descriptions); frames of other ids are counted as
# "0xCC-0xII" and as problems["unknown_frames"]
# --------------------------------------------------------------------------------------------
_CLASS_IDS: dict[int, tuple[str, dict[int, str]]] = {
    0x01: ("NAV", {
        0x01: "POSECEF", 0x02: "POSLLH", 0x03: "STATUS", 0x04: "DOP", 0x05: "ATT", 0x06: "SOL",
        0x07: "PVT", 0x09: "ODO", 0x10: "RESETODO", 0x11: "VELECEF", 0x12: "VELNED",
        0x13: "HPPOSECEF", 0x14: "HPPOSLLH", 0x17: "PVAT", 0x20: "TIMEGPS", 0x21: "TIMEUTC",
        0x22: "CLOCK", 0x23: "TIMEGLO", 0x24: "TIMEBDS", 0x25: "TIMEGAL", 0x26: "TIMELS",
        0x27: "TIMEQZSS", 0x28: "NMI", 0x30: "SVINFO", 0x31: "DGPS", 0x32: "SBAS", 0x34: "ORB",
        0x35: "SAT", 0x36: "COV", 0x39: "GEOFENCE", 0x3B: "SVIN", 0x3C: "RELPOSNED", 0x3D: "EELL",
        0x42: "SLAS", 0x43: "SIG", 0x60: "AOPSTATUS", 0x61: "EOE", 0x62: "PL",
        0x63: "TIMENAVIC", 0x64: "TIMETRUSTED"}),
    0x02: ("RXM", {
        0x10: "RAW", 0x11: "SFRB", 0x13: "SFRBX", 0x14: "MEASX", 0x15: "RAWX", 0x20: "SVSI",
        0x32: "RTCM", 0x41: "PMREQ", 0x59: "RLM", 0x61: "IMES"}),
    0x04: ("INF", {0x00: "ERROR", 0x01: "WARNING", 0x02: "NOTICE", 0x03: "TEST", 0x04: "DEBUG"}),
    0x05: ("ACK", {0x00: "NAK", 0x01: "ACK"}),
    0x06: ("CFG", {
        0x00: "PRT", 0x01: "MSG", 0x02: "INF", 0x04: "RST", 0x06: "DAT", 0x08: "RATE",
        0x09: "CFG", 0x11: "RXM", 0x13: "ANT", 0x16: "SBAS", 0x17: "NMEA", 0x1B: "USB",
        0x1E: "ODO", 0x23: "NAVX5", 0x24: "NAV5", 0x31: "TP5", 0x34: "RINV", 0x39: "ITFM",
        0x3B: "PM2", 0x3D: "TMODE2", 0x3E: "GNSS", 0x47: "LOGFILTER", 0x57: "PWR", 0x5C: "HNR",
        0x60: "ESRC", 0x61: "DOSC", 0x69: "GEOFENCE", 0x86: "PMS", 0x8A: "VALSET",
        0x8B: "VALGET", 0x8C: "VALDEL", 0x93: "BATCH"}),
    0x09: ("UPD", {0x14: "SOS"}),
    0x0A: ("MON", {
        0x02: "IO", 0x04: "VER", 0x06: "MSGPP", 0x07: "RXBUF", 0x08: "TXBUF", 0x09: "HW",
        0x0B: "HW2", 0x21: "RXR", 0x27: "PATCH", 0x28: "GNSS", 0x2E: "SMGR", 0x31: "SPAN",
        0x36: "COMMS", 0x37: "HW3", 0x38: "RF", 0x39: "SYS"}),
    0x0D: ("TIM", {
        0x01: "TP", 0x03: "TM2", 0x04: "SVIN", 0x06: "VRFY", 0x11: "DOSC", 0x12: "TOS",
        0x13: "SMEAS", 0x15: "VCOCAL", 0x16: "FCHG", 0x17: "HOC"}),
    0x10: ("ESF", {0x02: "MEAS", 0x03: "RAW", 0x10: "STATUS", 0x14: "ALG", 0x15: "INS"}),
    0x13: ("MGA", {0x00: "GPS", 0x02: "GAL", 0x03: "BDS", 0x05: "QZSS", 0x06: "GLO",
                   0x10: "SF", 0x20: "ANO", 0x40: "INI", 0x60: "ACK", 0x80: "DBD"}),
    0x21: ("LOG", {0x03: "ERASE", 0x04: "STRING", 0x07: "CREATE", 0x08: "INFO",
                   0x09: "RETRIEVE", 0x0B: "RETRIEVEPOS", 0x0D: "RETRIEVESTRING",
                   0x0E: "FINDTIME", 0x0F: "RETRIEVEPOSEXTRA"}),
    0x27: ("SEC", {0x03: "UNIQID", 0x09: "SIG", 0x10: "SIGLOG", 0x0A: "OSNMA"}),
    0x28: ("HNR", {0x00: "PVT", 0x01: "ATT", 0x02: "INS"}),
}


def message_name(cls: int, msg_id: int) -> str:
    """``"NAV-PVT"`` for (0x01, 0x07); ``"0xCC-0xII"`` for ids this module has no name for."""
    entry = _CLASS_IDS.get(cls)
    if entry is not None and msg_id in entry[1]:
        return f"{entry[0]}-{entry[1][msg_id]}"
    return f"0x{cls:02X}-0x{msg_id:02X}"


def _is_known(cls: int, msg_id: int) -> bool:
    entry = _CLASS_IDS.get(cls)
    return entry is not None and msg_id in entry[1]


# --------------------------------------------------------------------------------------------
# payload layouts: (name, numpy little-endian type, scale to SI or None for raw integers)
# "pad" fields are reserved bytes, not output.
# --------------------------------------------------------------------------------------------
_F = tuple[str, str, float | None]

_MM = 1e-3           # mm -> m, mm/s -> m/s, ms -> s
_CM = 1e-2           # cm -> m, cm/s -> m/s
_NS = 1e-9
_E7DEG = 1e-7 * _DEG
_E5DEG = 1e-5 * _DEG
_E2DEG = 1e-2 * _DEG

_LAYOUTS: dict[str, tuple[int, int, tuple[_F, ...]]] = {
    # UBX-NAV-PVT (0x01 0x07), 92 bytes; the 84-byte form of protocol 14 (u-blox 7) ends after
    # pDOP + 6 reserved bytes, so headVeh/magDec/magAcc are NaN and flags3 is 0 there.
    "NAV-PVT": (0x01, 0x07, (
        ("iTOW", "<u4", _MM), ("year", "<u2", None), ("month", "u1", None), ("day", "u1", None),
        ("hour", "u1", None), ("min", "u1", None), ("sec", "u1", None), ("valid", "u1", None),
        ("tAcc", "<u4", _NS), ("nano", "<i4", _NS), ("fixType", "u1", None),
        ("flags", "u1", None), ("flags2", "u1", None), ("numSV", "u1", None),
        ("lon", "<i4", _E7DEG), ("lat", "<i4", _E7DEG), ("height", "<i4", _MM),
        ("hMSL", "<i4", _MM), ("hAcc", "<u4", _MM), ("vAcc", "<u4", _MM),
        ("velN", "<i4", _MM), ("velE", "<i4", _MM), ("velD", "<i4", _MM),
        ("gSpeed", "<i4", _MM), ("headMot", "<i4", _E5DEG), ("sAcc", "<u4", _MM),
        ("headAcc", "<u4", _E5DEG), ("pDOP", "<u2", 1e-2), ("flags3", "<u2", None),
        ("pad0", "<u4", None), ("headVeh", "<i4", _E5DEG), ("magDec", "<i2", _E2DEG),
        ("magAcc", "<u2", _E2DEG),
    )),
    # UBX-NAV-POSLLH (0x01 0x02), 28 bytes
    "NAV-POSLLH": (0x01, 0x02, (
        ("iTOW", "<u4", _MM), ("lon", "<i4", _E7DEG), ("lat", "<i4", _E7DEG),
        ("height", "<i4", _MM), ("hMSL", "<i4", _MM), ("hAcc", "<u4", _MM), ("vAcc", "<u4", _MM),
    )),
    # UBX-NAV-VELNED (0x01 0x12), 36 bytes; velocities in cm/s
    "NAV-VELNED": (0x01, 0x12, (
        ("iTOW", "<u4", _MM), ("velN", "<i4", _CM), ("velE", "<i4", _CM), ("velD", "<i4", _CM),
        ("speed", "<u4", _CM), ("gSpeed", "<u4", _CM), ("heading", "<i4", _E5DEG),
        ("sAcc", "<u4", _CM), ("cAcc", "<u4", _E5DEG),
    )),
    # UBX-NAV-SOL (0x01 0x06), 52 bytes; ECEF in cm and cm/s
    "NAV-SOL": (0x01, 0x06, (
        ("iTOW", "<u4", _MM), ("fTOW", "<i4", _NS), ("week", "<i2", None), ("gpsFix", "u1", None),
        ("flags", "u1", None), ("ecefX", "<i4", _CM), ("ecefY", "<i4", _CM),
        ("ecefZ", "<i4", _CM), ("pAcc", "<u4", _CM), ("ecefVX", "<i4", _CM),
        ("ecefVY", "<i4", _CM), ("ecefVZ", "<i4", _CM), ("sAcc", "<u4", _CM),
        ("pDOP", "<u2", 1e-2), ("pad1", "u1", None), ("numSV", "u1", None), ("pad2", "<u4", None),
    )),
    # UBX-NAV-STATUS (0x01 0x03), 16 bytes
    "NAV-STATUS": (0x01, 0x03, (
        ("iTOW", "<u4", _MM), ("gpsFix", "u1", None), ("flags", "u1", None),
        ("fixStat", "u1", None), ("flags2", "u1", None), ("ttff", "<u4", _MM),
        ("msss", "<u4", _MM),
    )),
    # UBX-NAV-TIMEUTC (0x01 0x21), 20 bytes
    "NAV-TIMEUTC": (0x01, 0x21, (
        ("iTOW", "<u4", _MM), ("tAcc", "<u4", _NS), ("nano", "<i4", _NS), ("year", "<u2", None),
        ("month", "u1", None), ("day", "u1", None), ("hour", "u1", None), ("min", "u1", None),
        ("sec", "u1", None), ("valid", "u1", None),
    )),
    # UBX-NAV-TIMEGPS (0x01 0x20), 16 bytes
    "NAV-TIMEGPS": (0x01, 0x20, (
        ("iTOW", "<u4", _MM), ("fTOW", "<i4", _NS), ("week", "<i2", None), ("leapS", "i1", None),
        ("valid", "u1", None), ("tAcc", "<u4", _NS),
    )),
    # UBX-TIM-TP (0x0D 0x01), 16 bytes; towSubMS in 2^-32 ms, qErr in ps
    "TIM-TP": (0x0D, 0x01, (
        ("towMS", "<u4", _MM), ("towSubMS", "<u4", _MM * 2.0 ** -32), ("qErr", "<i4", 1e-12),
        ("week", "<u2", None), ("flags", "u1", None), ("refInfo", "u1", None),
    )),
}

# bit fields expanded into columns: message -> (column, raw field, first bit, width)
_BITS: dict[str, tuple[tuple[str, str, int, int], ...]] = {
    "NAV-PVT": (
        ("validDate", "valid", 0, 1), ("validTime", "valid", 1, 1),
        ("fullyResolved", "valid", 2, 1), ("validMag", "valid", 3, 1),
        ("gnssFixOK", "flags", 0, 1), ("diffSoln", "flags", 1, 1), ("psmState", "flags", 2, 3),
        ("headVehValid", "flags", 5, 1), ("carrSoln", "flags", 6, 2),
        ("confirmedAvai", "flags2", 5, 1), ("confirmedDate", "flags2", 6, 1),
        ("confirmedTime", "flags2", 7, 1),
        ("invalidLlh", "flags3", 0, 1), ("lastCorrectionAge", "flags3", 1, 4),
    ),
    "NAV-SOL": (
        ("gpsFixOk", "flags", 0, 1), ("diffSoln", "flags", 1, 1), ("wknSet", "flags", 2, 1),
        ("towSet", "flags", 3, 1),
    ),
    "NAV-STATUS": (
        ("gpsFixOk", "flags", 0, 1), ("diffSoln", "flags", 1, 1), ("wknSet", "flags", 2, 1),
        ("towSet", "flags", 3, 1), ("diffCorr", "fixStat", 0, 1),
        ("carrSolnValid", "fixStat", 1, 1), ("mapMatching", "fixStat", 6, 2),
        ("psmState", "flags2", 0, 2), ("spoofDetState", "flags2", 3, 2),
        ("carrSoln", "flags2", 6, 2),
    ),
    "NAV-TIMEUTC": (
        ("validTOW", "valid", 0, 1), ("validWKN", "valid", 1, 1), ("validUTC", "valid", 2, 1),
        ("utcStandard", "valid", 4, 4),
    ),
    "NAV-TIMEGPS": (
        ("towValid", "valid", 0, 1), ("weekValid", "valid", 1, 1), ("leapSValid", "valid", 2, 1),
    ),
    "TIM-TP": (
        ("timeBase", "flags", 0, 1), ("utc", "flags", 1, 1), ("raim", "flags", 2, 2),
        ("qErrInvalid", "flags", 4, 1), ("timeRefGnss", "refInfo", 0, 4),
        ("utcStandard", "refInfo", 4, 4),
    ),
}

# payload lengths accepted per message (bytes); anything else is counted as unexpected_length
_LENGTHS: dict[str, tuple[int, ...]] = {
    "NAV-PVT": (92, 84), "NAV-POSLLH": (28,), "NAV-VELNED": (36,), "NAV-SOL": (52,),
    "NAV-STATUS": (16,), "NAV-TIMEUTC": (20,), "NAV-TIMEGPS": (16,), "TIM-TP": (16,),
}
_PVT_EXTENDED = ("headVeh", "magDec", "magAcc")   # absent from the 84-byte form


# the unit of each scaled field in the message (the column holds it converted to SI)
_MSG_UNITS: dict[str, dict[str, str]] = {
    "NAV-PVT": {"iTOW": "ms", "tAcc": "ns", "nano": "ns", "lon": "1e-7 deg", "lat": "1e-7 deg",
                "height": "mm", "hMSL": "mm", "hAcc": "mm", "vAcc": "mm", "velN": "mm/s",
                "velE": "mm/s", "velD": "mm/s", "gSpeed": "mm/s", "headMot": "1e-5 deg",
                "sAcc": "mm/s", "headAcc": "1e-5 deg", "pDOP": "0.01", "headVeh": "1e-5 deg",
                "magDec": "1e-2 deg", "magAcc": "1e-2 deg"},
    "NAV-POSLLH": {"iTOW": "ms", "lon": "1e-7 deg", "lat": "1e-7 deg", "height": "mm", "hMSL": "mm",
                   "hAcc": "mm", "vAcc": "mm"},
    "NAV-VELNED": {"iTOW": "ms", "velN": "cm/s", "velE": "cm/s", "velD": "cm/s", "speed": "cm/s",
                   "gSpeed": "cm/s", "heading": "1e-5 deg", "sAcc": "cm/s", "cAcc": "1e-5 deg"},
    "NAV-SOL": {"iTOW": "ms", "fTOW": "ns", "ecefX": "cm", "ecefY": "cm", "ecefZ": "cm", "pAcc": "cm",
                "ecefVX": "cm/s", "ecefVY": "cm/s", "ecefVZ": "cm/s", "sAcc": "cm/s", "pDOP": "0.01"},
    "NAV-STATUS": {"iTOW": "ms", "ttff": "ms", "msss": "ms"},
    "NAV-TIMEUTC": {"iTOW": "ms", "tAcc": "ns", "nano": "ns"},
    "NAV-TIMEGPS": {"iTOW": "ms", "fTOW": "ns", "tAcc": "ns"},
    "TIM-TP": {"towMS": "ms", "towSubMS": "2^-32 ms", "qErr": "ps"},
}
_SI_OF = {"ms": "s", "ns": "s", "ps": "s", "2^-32 ms": "s", "mm": "m", "cm": "m", "mm/s": "m/s",
          "cm/s": "m/s", "1e-7 deg": "rad", "1e-5 deg": "rad", "1e-2 deg": "rad", "0.01": "1"}
_FRAME_OF = {"lat": "WGS84", "lon": "WGS84", "height": "WGS84 ellipsoid", "hMSL": "mean sea level",
             "velN": "n (NED)", "velE": "n (NED)", "velD": "n (NED)", "ecefX": "ECEF", "ecefY": "ECEF",
             "ecefZ": "ECEF", "ecefVX": "ECEF", "ecefVY": "ECEF", "ecefVZ": "ECEF"}


def column_meta(name: str) -> dict[str, dict[str, str]]:
    """Unit, frame and description of every column of the raw table of message ``name``
    (``"NAV-PVT"``) for the Arrow field metadata. The columns keep the u-blox field names but hold
    SI values; the description says the message's unit and the scaling (``TIM-TP towMS``: ms in
    the message, seconds here)."""
    units = _MSG_UNITS.get(name, {})
    out: dict[str, dict[str, str]] = {}
    for field, _, scale in _LAYOUTS[name][2]:
        if field.startswith("pad"):
            continue
        raw = units.get(field)
        if raw is not None:
            si = _SI_OF[raw]
            desc = f"u-blox {name} {field}, in {si} (the message has {raw}; scaled by {scale:.10g})"
            out[field] = {"unit": si, "frame": _FRAME_OF.get(field, ""), "description": desc}
        else:
            out[field] = {"unit": "", "frame": "", "description": f"u-blox {name} {field} (raw integer)"}
    for column, field, shift, width in _BITS.get(name, ()):
        bits = f"bit {shift}" if width == 1 else f"bits {shift}..{shift + width - 1}"
        out[column] = {"unit": "", "frame": "", "description": f"u-blox {name} {field} {bits}"}
    out["t_avail"] = {"unit": "s", "frame": "logger clock",
                      "description": "logger time of the chunk that completed the frame (NaN without a logger clock)"}
    out["offset"] = {"unit": "byte", "frame": "",
                     "description": "offset of the frame's first sync byte in the UBX stream"}
    return out


def _dtype(fields: tuple[_F, ...]) -> np.dtype:
    return np.dtype([(name, typ) for name, typ, _ in fields])


_DTYPES = {name: _dtype(fields) for name, (_, _, fields) in _LAYOUTS.items()}
_CODE_TO_NAME = {(c << 8) | i: name for name, (c, i, _) in _LAYOUTS.items()}
for _name, _dt in _DTYPES.items():
    assert _dt.itemsize == max(_LENGTHS[_name]), (_name, _dt.itemsize)


def _columns(name: str) -> list[str]:
    cols = [f for f, _, _ in _LAYOUTS[name][2] if not f.startswith("pad")]
    cols += [b[0] for b in _BITS.get(name, ())]
    return cols + ["t_avail", "offset"]



def fletcher_checksum(body: np.ndarray) -> np.ndarray:
    """8-bit Fletcher checksum (CK_A, CK_B) of each row of ``body`` (class..payload), vectorised.

    CK_A = sum(b_j) and CK_B = sum_k sum_{j<=k} b_j = sum_j (N - j) b_j, both mod 256.
    """
    body = np.atleast_2d(np.asarray(body, np.uint8)).astype(np.int64)
    n = body.shape[1]
    ck_a = body.sum(axis=1) & 0xFF
    ck_b = (body * (n - np.arange(n))).sum(axis=1) & 0xFF
    return np.stack([ck_a, ck_b], axis=1).astype(np.uint8)
