"""DBC databases: loaded and checked with cantools (``strict=False``), units of their signals."""

from __future__ import annotations

import os
from pathlib import Path

from evade.errors import FormatError
from evade.formats.can.codec import _byte_span
from evade.formats.can.frames import CANFD_MAX_DLEN, _one_line


def load_dbc(path_or_text: str | os.PathLike | bytes, name: str | None = None):
    """Load a DBC database with cantools (``strict=False``: real DBCs have overlapping signals).

    ``path_or_text`` is a path, or the DBC text itself (``str`` containing a newline, or
    ``bytes``, e.g. an MCAP attachment). ``name`` names the source in errors (defaults to the path,
    or ``"vehicle.dbc"`` for text). Raises :class:`FormatError` with one line naming the file and
    the line/column cantools could not parse.
    """
    import cantools

    text: str | None = None
    if isinstance(path_or_text, bytes):
        text = _decode_dbc_bytes(path_or_text)
        name = name or "vehicle.dbc"
    elif isinstance(path_or_text, str) and ("\n" in path_or_text or "\r" in path_or_text):
        text = path_or_text
        name = name or "vehicle.dbc"
    else:
        path = Path(path_or_text)
        name = name or str(path)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise FormatError(f"{name}: DBC file not found") from None
        except OSError as exc:
            raise FormatError(f"{name}: cannot read DBC file ({exc.strerror or exc})") from None
        text = _decode_dbc_bytes(raw)
    try:
        db = cantools.database.load_string(text, database_format="dbc", strict=False)
    except cantools.database.UnsupportedDatabaseFormatError as exc:   # load_string wraps every parse error
        raise FormatError(f"{name}: not a valid DBC file: {_one_line(exc)}") from None
    if not db.messages:
        raise FormatError(f"{name}: DBC file defines no messages (expected BO_ entries)")
    for message in db.messages:
        for signal in message.signals:
            if signal.is_float and signal.length not in (32, 64):
                raise FormatError(f"{name}: signal {message.name}.{signal.name}: float signals "
                                  f"must be 32 or 64 bits long, got {signal.length}")
            if signal.length > 64 or signal.length < 1:
                raise FormatError(f"{name}: signal {message.name}.{signal.name}: length "
                                  f"{signal.length} bits (expected 1..64)")
            if _byte_span(signal)[1] >= CANFD_MAX_DLEN:
                raise FormatError(f"{name}: signal {message.name}.{signal.name} (start bit "
                                  f"{signal.start}, {signal.length} bits) ends beyond byte 63 of "
                                  "a CAN FD payload")
    return db


def _decode_dbc_bytes(raw: bytes) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("cp1252", errors="replace")  # cantools' default for DBC files


def dbc_signal_units(db) -> dict[str, dict[str, str]]:
    """``{message name: {signal name: unit}}`` (empty string where the DBC gives none), for the
    Arrow field metadata of decoded tables."""
    return {m.name: {s.name: (s.unit or "") for s in m.signals} for m in db.messages}
