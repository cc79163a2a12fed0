"""UBX encoders (for the simulator and the tests): NAV-PVT and TIM-TP frames from raw columns."""

from __future__ import annotations

import numpy as np
import pandas as pd

from evade.errors import DataError
from evade.formats.ubx.messages import (_BITS, _DTYPES, _LAYOUTS, _PVT_EXTENDED, SYNC1, SYNC2,
                                        fletcher_checksum)

# NAV-PVT columns an encoder input must have; every other raw column defaults to 0 (and the
# bit-field words, when absent, are assembled from the named bit columns if present).
NAV_PVT_REQUIRED = ("iTOW", "lat", "lon", "height", "velN", "velE", "velD")
TIM_TP_REQUIRED = ("towMS", "week")


def _frame_bytes(cls: int, msg_id: int, payload: np.ndarray) -> list[bytes]:
    """Whole frames (sync, header, payload, checksum) for each row of a 2-D uint8 payload array."""
    n, plen = payload.shape
    head = np.empty((n, 4), np.uint8)
    head[:, 0], head[:, 1] = cls, msg_id
    head[:, 2], head[:, 3] = plen & 0xFF, plen >> 8
    body = np.concatenate([head, payload], axis=1)
    ck = fletcher_checksum(body) if n else np.zeros((0, 2), np.uint8)
    sync = np.tile(np.array([SYNC1, SYNC2], np.uint8), (n, 1))
    frames = np.ascontiguousarray(np.concatenate([sync, body, ck], axis=1))
    return [r.tobytes() for r in frames]


def _encode(name: str, df: pd.DataFrame, required: tuple[str, ...]) -> list[bytes]:
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise DataError(f"encode {name}: missing column(s) {', '.join(missing)} "
                        f"(expected the raw {name} columns of formats.ubx.decode_ubx)")
    n = len(df)
    dt = _DTYPES[name]
    rec = np.zeros(n, dt)
    bits = _BITS.get(name, ())
    for field, typ, scale in _LAYOUTS[name][2]:
        if field.startswith("pad"):
            continue
        if field in df.columns:
            x = df[field].to_numpy(np.float64)
            if name == "NAV-PVT" and field in _PVT_EXTENDED:   # NaN from the 84-byte form
                x = np.nan_to_num(x, nan=0.0)
        elif any(b[1] == field and b[0] in df.columns for b in bits):
            x = np.zeros(n)
            for column, src, shift, width in bits:
                if src == field and column in df.columns:
                    x += (df[column].to_numpy(np.int64) & ((1 << width) - 1)) << shift
        else:
            continue
        raw = np.rint(x / scale) if scale is not None else np.rint(x)
        info = np.iinfo(np.dtype(typ))
        bad = ~np.isfinite(raw) | (raw < info.min) | (raw > info.max)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DataError(f"encode {name}: column {field} row {row} = {x[row]!r} does not fit "
                            f"{np.dtype(typ).name} after scaling by {scale}")
        rec[field] = raw.astype(dt[field])
    payload = rec.view(np.uint8).reshape(n, dt.itemsize)
    cls, msg_id, _ = _LAYOUTS[name]
    return _frame_bytes(cls, msg_id, payload)


def encode_nav_pvt(df: pd.DataFrame) -> list[bytes]:
    """One 92-byte UBX-NAV-PVT frame per row of ``df`` (the raw NAV-PVT columns of decode_ubx, SI).

    Required: iTOW, lat, lon, height, velN, velE, velD; all other fields default to 0. The bit
    words ``valid``, ``flags``, ``flags2``, ``flags3`` are taken as given, or assembled from the
    named bit columns (gnssFixOK, carrSoln, validDate, ...) when the word column is absent.
    decode_ubx(encode_nav_pvt(x)) reproduces x up to the integer scaling of each field.
    """
    return _encode("NAV-PVT", df, NAV_PVT_REQUIRED)


def encode_tim_tp(df: pd.DataFrame) -> list[bytes]:
    """One UBX-TIM-TP frame per row (raw columns: towMS [s], towSubMS [s], qErr [s], week, flags,
    refInfo or the named bits timeBase/utc/raim/qErrInvalid/timeRefGnss/utcStandard)."""
    return _encode("TIM-TP", df, TIM_TP_REQUIRED)
