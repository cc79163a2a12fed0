"""Attachments and single records read at a known offset (the summary's indexes): the header
of an attachment without its data, its data with the CRC checked, and the name -> bytes view
:class:`Attachments` that reads each attachment on first access."""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable, Iterator

from mcap.opcode import Opcode
from mcap.records import Attachment

from evade.errors import FormatError
from evade.formats.bounded import open_bounded
from evade.formats.mcap.layout import AttachmentInfo
from evade.formats.mcap.records import MAGIC, RECORD_ERRORS, REC_HDR, read_record


def attachment_header(f: Any, offset: int) -> AttachmentInfo | None:
    """Name, media type, size and log_time of the attachment record at `offset`, without its data."""
    try:
        f.seek(offset + 9)
        log_time, _create, name_len = struct.unpack("<QQI", f.read(20))
        name = f.read(name_len).decode("utf-8", errors="replace")
        (media_len,) = struct.unpack("<I", f.read(4))
        media = f.read(media_len).decode("utf-8", errors="replace")
        (size,) = struct.unpack("<Q", f.read(8))
    except struct.error:
        return None
    return AttachmentInfo(name, media, size, log_time, offset)


def record_body_at(f: Any, path: Path, size: int, offset: int, opcode: int) -> bytes | None:
    """The body of the record of type ``opcode`` at ``offset`` (None when the file ends in its
    header); FormatError when the offset or the record there does not match."""
    if not len(MAGIC) <= offset < size:
        raise FormatError(f"{path}: offset {offset}: {Opcode(opcode).name} record outside the file")
    f.seek(offset)
    hdr = f.read(9)
    if len(hdr) < 9:
        return None
    op, length = REC_HDR.unpack(hdr)
    if op != opcode or offset + 9 + length > size:
        raise FormatError(f"{path}: offset {offset}: expected {Opcode(opcode).name} record "
                          f"(summary index does not match the file)")
    return f.read(length)


def record_at(f: Any, path: Path, size: int, offset: int, opcode: int, cls: type) -> Any:
    """The record at ``offset`` parsed as ``cls`` (FormatError naming the offset when damaged)."""
    body = record_body_at(f, path, size, offset, opcode)
    if body is None:
        return None
    try:
        return read_record(body, cls)
    except RECORD_ERRORS:
        raise FormatError(f"{path}: offset {offset}: damaged {Opcode(opcode).name} record") from None


def read_attachment(path: Path, size: int, infos: list[AttachmentInfo], name: str) -> bytes:
    """The data of attachment ``name`` (a repeated name: the last one wins). Raises
    :class:`~evade.errors.FormatError` naming the attachment and its offset when its record is
    damaged or its CRC does not match (the MCAP attachment CRC covers every field before it; 0
    means "not computed"), KeyError when there is none."""
    for info in reversed(infos):
        if info.name == name:
            with open_bounded(path) as f:
                body = record_body_at(f, path, size, info.offset, Opcode.ATTACHMENT)
            if body is None:
                break
            try:
                rec = read_record(body, Attachment)
            except RECORD_ERRORS:
                raise FormatError(f"{path}: attachment {name} at offset {info.offset} damaged "
                                  "(the record does not parse)") from None
            crc_stored = struct.unpack_from("<I", body, len(body) - 4)[0] if len(body) >= 4 else 0
            if crc_stored and zlib.crc32(body[:-4]) != crc_stored:
                raise FormatError(f"{path}: attachment {name} at offset {info.offset} damaged "
                                  f"(crc mismatch)")
            return rec.data
    raise KeyError(f"{path}: no attachment {name!r}")


_CRC_BLOCK = 1 << 20


def attachment_data_range(path: Path, size: int, infos: list[AttachmentInfo], name: str) -> tuple[int, int]:
    """(offset, length) of the data of attachment ``name`` in the file, with the record's CRC
    checked by reading it in blocks of 1 MiB (the data is never held whole: a four-hour drive's
    truth.parquet is 400 MB). The same errors as :func:`read_attachment`."""
    for info in reversed(infos):
        if info.name != name:
            continue
        with open_bounded(path) as f:
            if not len(MAGIC) <= info.offset < size:
                raise FormatError(f"{path}: offset {info.offset}: ATTACHMENT record outside the file")
            f.seek(info.offset)
            hdr = f.read(9)
            if len(hdr) < 9:
                break
            op, length = REC_HDR.unpack(hdr)
            if op != Opcode.ATTACHMENT or info.offset + 9 + length > size:
                raise FormatError(f"{path}: offset {info.offset}: expected ATTACHMENT record "
                                  f"(summary index does not match the file)")
            head = f.read(min(length, 20 + 4 + 4 + 8 + 4096))
            try:
                _lt, _ct, name_len = struct.unpack_from("<QQI", head, 0)
                (media_len,) = struct.unpack_from("<I", head, 20 + name_len)
                data_at = 20 + name_len + 4 + media_len
                (data_len,) = struct.unpack_from("<Q", head, data_at)
            except struct.error:
                raise FormatError(f"{path}: attachment {name} at offset {info.offset} damaged "
                                  "(the record does not parse)") from None
            if data_at + 8 + data_len + 4 != length:
                raise FormatError(f"{path}: attachment {name} at offset {info.offset} damaged "
                                  "(the record does not parse)")
            f.seek(info.offset + 9 + length - 4)
            (crc_stored,) = struct.unpack("<I", f.read(4))
            if crc_stored:
                f.seek(info.offset + 9)
                crc, left = 0, length - 4
                while left > 0:
                    block = f.read(min(left, _CRC_BLOCK))
                    crc = zlib.crc32(block, crc)
                    left -= len(block)
                    if not block:
                        break
                if crc != crc_stored:
                    raise FormatError(f"{path}: attachment {name} at offset {info.offset} damaged (crc mismatch)")
        return info.offset + 9 + data_at + 8, data_len
    raise KeyError(f"{path}: no attachment {name!r}")


class FileWindow(io.RawIOBase):
    """``length`` bytes of a file from ``offset``, as a seekable read-only file (what pyarrow's
    Parquet reader needs to read only the parts it wants, without the whole attachment held)."""

    def __init__(self, path: Path, offset: int, length: int) -> None:
        super().__init__()
        self._f = open(path, "rb")  # noqa: SIM115 - closed by close()
        self._start, self._len, self._pos = offset, length, 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = 0) -> int:
        base = {0: 0, 1: self._pos, 2: self._len}[whence]
        self._pos = max(0, min(self._len, base + pos))
        return self._pos

    def readinto(self, b: Any) -> int:
        n = min(len(b), self._len - self._pos)
        if n <= 0:
            return 0
        self._f.seek(self._start + self._pos)
        got = self._f.readinto(memoryview(b)[:n])
        self._pos += got
        return got

    def close(self) -> None:
        self._f.close()
        super().close()


class Attachments(Mapping):
    """Read-only name -> bytes view of a drive's attachments, read on first access of each."""

    def __init__(self, reader: Any) -> None:
        """``reader``: anything with ``attachment_info`` and ``read_attachment(name)`` (a DriveReader)."""
        self._read: Callable[[str], bytes] = reader.read_attachment
        self._names = list(dict.fromkeys(a.name for a in reader.attachment_info))
        self._cache: dict[str, bytes] = {}

    def __getitem__(self, name: str) -> bytes:
        if name not in self._cache:
            if name not in self._names:
                raise KeyError(name)
            self._cache[name] = self._read(name)
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._names

    def __repr__(self) -> str:
        return f"Attachments({self._names})"
