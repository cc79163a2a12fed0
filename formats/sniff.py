"""Which kind of file a raw input is (``evade import``, ``evade pack``): MCAP drive, UBX capture,
CAN log or OxTS NCOM, from the extension where it is unambiguous, else the first bytes."""

from __future__ import annotations

import re
from pathlib import Path

from evade.errors import ConfigError, FormatError

_NMEA_RE = re.compile(rb"^\$[A-Z]{2}[A-Z0-9]{2,5},")
CAN_SUFFIXES = (".log", ".asc", ".blf", ".trc")


def read_head(path: Path, n: int = 4096) -> bytes:
    """The first n bytes of the file (uncompressed when it is gzip)."""
    import gzip

    with open(path, "rb") as f:
        head = f.read(n)
    if head.startswith(b"\x1f\x8b"):
        try:
            with gzip.open(path, "rb") as f:
                return f.read(n)
        except (OSError, EOFError):
            return b""
    return head


def sniff_format(path: Path, hint: str = "give --format") -> str:
    """``"mcap"``, ``"ubx"``, ``"can"`` or ``"ncom"``: the extension where it is unambiguous
    (.mcap, .ubx, .asc/.blf/.trc and their .gz, .ncom), else the first bytes: the MCAP magic,
    candump/ASC/TRC/BLF lines (by their line format, not a word such as ``can0`` anywhere in the
    text), NCOM packets (sync byte and checksums), UBX sync bytes. ``.log`` is both candump's and gpsd's suffix: decided by the content."""
    from evade.formats.can import sniff_log_kind

    suffixes = [s.lower() for s in path.suffixes]
    ext = suffixes[-2] if len(suffixes) > 1 and suffixes[-1] == ".gz" else path.suffix.lower()
    if ext == ".mcap":
        return "mcap"
    if ext == ".ubx":
        return "ubx"
    if ext in (".asc", ".blf", ".trc"):
        return "can"
    if ext == ".ncom":
        return "ncom"
    head = read_head(path)
    if not head:
        raise FormatError(f"{path}: empty file (0 bytes{' uncompressed' if path.suffix.lower() == '.gz' else ''}); "
                          "nothing to read")
    if head.startswith(b"\x89MCAP"):
        return "mcap"
    if sniff_log_kind(head) is not None:
        return "can"
    from evade.formats.ncom import looks_like_ncom

    if looks_like_ncom(head):
        return "ncom"
    if b"\xb5\x62" in head:
        return "ubx"
    # NMEA sentences only (comment lines "# ..." as gpsd's test logs have allowed); the last line
    # of the head may be cut
    lines = [ln.strip() for ln in head.splitlines()[:-1] if ln.strip() and not ln.startswith(b"#")]
    if lines and all(_NMEA_RE.match(ln) for ln in lines):
        raise ConfigError(f"{path}: NMEA only (first line {lines[0][:40].decode('ascii', 'replace')!r}): evade decodes "
                          "UBX (binary u-blox protocol): enable UBX output (NAV-PVT, TIM-TP) on the receiver, or "
                          f"{hint} if this is another format")
    raise ConfigError(f"{path}: cannot tell the format (not MCAP, UBX, OxTS NCOM or a CAN log: candump -L "
                      f".log, Vector .asc/.blf, PCAN .trc); {hint}")


def can_log_kind(path: Path) -> str:
    """The CAN log reader for a file: its suffix if it is one of the CAN logs', else its content."""
    from evade.formats.can import sniff_log_kind

    suffixes = [s.lower() for s in path.suffixes]
    ext = suffixes[-2] if len(suffixes) > 1 and suffixes[-1] == ".gz" else path.suffix.lower()
    head = read_head(path)
    if ext in CAN_SUFFIXES and not (ext == ".log" and sniff_log_kind(head) not in (None, ".log")):
        return ext
    kind = sniff_log_kind(head)
    if kind is None:
        if not head:
            raise FormatError(f"{path}: empty file (0 bytes); nothing to read")
        raise FormatError(f"{path}: not a CAN log this reader knows (expected candump -L lines "
                          "'(time) can0 123#1122', a Vector .asc/.blf or a PCAN .trc file)")
    return kind
