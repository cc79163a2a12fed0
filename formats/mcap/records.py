"""MCAP records at the byte level: record and chunk headers, decompression, the records of one
chunk, and the errors a damaged record raises while it is parsed."""

from __future__ import annotations

import functools
import io
import struct
import zlib
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema

from evade.errors import FormatError

MAGIC = b"\x89MCAP0\r\n"
REC_HDR = struct.Struct("<BQ")  # opcode, record length
MSG_HDR = struct.Struct("<HIQQ")  # channel id, sequence, log_time, publish_time
CHUNK_FIXED = struct.Struct("<QQQI")  # message start/end time, uncompressed size, uncompressed crc

# A chunk claiming more than this many times its compressed size is damaged (zstd's maximum
# ratio is far below it for real data); refusing it avoids allocating a bogus size.
MAX_CHUNK_RATIO = 4096

# What parsing a damaged record body raises: the mcap library's own errors (EndOfFile...),
# struct.error for a short body, ValueError for a bad UTF-8 string, an unknown opcode or a CRC
# (mcap's CRCValidationError), KeyError/IndexError for fields that point nowhere.
RECORD_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, ValueError, KeyError, IndexError)


def _codec_errors() -> tuple[type[BaseException], ...]:
    """The decompressors' errors (zstandard.ZstdError; lz4 raises RuntimeError), loaded lazily."""
    out: list[type[BaseException]] = [RuntimeError]
    try:
        import zstandard

        out.append(zstandard.ZstdError)
    except ImportError:  # zstd chunks then fail as an unsupported compression (FormatError)
        pass
    return tuple(out)


# What reading one damaged chunk may raise: its records, its decompression, its CRC.
# MemoryError: a damaged header that claims a size the machine cannot allocate.
@functools.lru_cache(maxsize=1)
def chunk_errors() -> tuple[type[BaseException], ...]:
    return (FormatError, OSError, MemoryError, *RECORD_ERRORS, *_codec_errors())


def decompress(compression: str, data: bytes, uncompressed_size: int, partial: bool = False) -> bytes:
    if uncompressed_size > MAX_CHUNK_RATIO * max(len(data), 64):
        raise FormatError(f"chunk claims {uncompressed_size} bytes uncompressed from {len(data)}")
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        if partial:
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
    if compression == "lz4":
        import lz4.frame

        if partial:
            return lz4.frame.LZ4FrameDecompressor().decompress(data)
        return lz4.frame.decompress(data)
    raise FormatError(f"unsupported chunk compression {compression!r}")


def read_record(body: bytes | memoryview, cls: type) -> Any:
    """One record body parsed by the mcap library's record class (raises RECORD_ERRORS)."""
    return cls.read(ReadDataStream(io.BytesIO(bytes(body))))


class ChunkRecords:
    """Records of one decompressed chunk: messages as (channel_id, log_time, data), plus channels
    and schemas; parsing stops at the last complete record (for chunks cut by truncation).
    ``start``/``stop``: only the records of that byte range (``complete_bytes`` is then where
    the last complete record of the range ends)."""

    __slots__ = ("messages", "channels", "schemas", "complete_bytes")

    def __init__(self, buf: bytes, start: int = 0, stop: int | None = None) -> None:
        self.messages: list[tuple[int, int, bytes]] = []
        self.channels: list[Channel] = []
        self.schemas: list[Schema] = []
        mv = memoryview(buf)
        n = len(buf) if stop is None else stop
        off = start
        unpack_hdr = REC_HDR.unpack_from
        unpack_msg = MSG_HDR.unpack_from
        append = self.messages.append
        while off + 9 <= n:
            op, length = unpack_hdr(buf, off)
            end = off + 9 + length
            if end > n:
                break
            if op == Opcode.MESSAGE:
                if length < 22:
                    break
                cid, _seq, log_time, _pub = unpack_msg(buf, off + 9)
                append((cid, log_time, buf[off + 31:end]))
            elif op == Opcode.CHANNEL:
                self.channels.append(read_record(mv[off + 9:end], Channel))
            elif op == Opcode.SCHEMA:
                self.schemas.append(read_record(mv[off + 9:end], Schema))
            off = end
        self.complete_bytes = off


def parse_chunk_body(body: bytes, partial: bool) -> tuple[dict[str, Any], ChunkRecords]:
    """Chunk record body -> header fields and its records (as many as are complete)."""
    head, raw = decompress_chunk_body(body, partial)
    return head, ChunkRecords(raw)


def decompress_chunk_body(body: bytes, partial: bool) -> tuple[dict[str, Any], bytes]:
    """Chunk record body -> header fields and the decompressed records (CRC and size checked
    unless ``partial``)."""
    start, end, usize, crc = CHUNK_FIXED.unpack_from(body, 0)
    (clen,) = struct.unpack_from("<I", body, 28)
    compression = bytes(body[32:32 + clen]).decode("utf-8", errors="replace")
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    data = body[40 + clen:40 + clen + dlen]
    head = {"message_start_time": start, "message_end_time": end, "uncompressed_size": usize,
            "compression": compression, "compressed_size": dlen}
    raw = decompress(compression, data, usize, partial=partial)
    if not partial and (len(raw) != usize or (crc and zlib.crc32(raw) != crc)):
        raise FormatError("chunk CRC/size mismatch")
    return head, raw


def chunk_time_range(body: bytes) -> tuple[int | None, int | None]:
    """message_start_time, message_end_time of a chunk body (None, None when too short)."""
    return CHUNK_FIXED.unpack_from(body, 0)[:2] if len(body) >= CHUNK_FIXED.size else (None, None)


def opcode_name(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f"opcode 0x{op:02X}"
