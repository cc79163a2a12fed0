"""The simulator's and the packer's drive writer: the DRIVE-FORMAT layout in zstd chunks,
deterministic bytes for the same input (no wall-clock time anywhere), atomic (temporary file,
then rename)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from evade.formats.mcap.layout import drive_channel, media_type_for


class DriveWriter:
    """Writes a drive in the DRIVE-FORMAT layout; the file appears (atomically) on close().

    Deterministic: the same calls give the same bytes (the writer's library string is fixed, and
    attachments carry create_time/log_time 0 unless given).
    """

    # 256 KiB chunks: a file cut anywhere (a logger losing power) keeps all but its last chunk;
    # with 4 MiB chunks a whole simulated drive was one chunk and any cut lost everything.
    def __init__(self, path: str | os.PathLike, chunk_size: int = 256 * 2**10,
                 compression: str = "zstd", library: str | None = None) -> None:
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp{os.getpid()}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be one of {sorted(comp)}, not {compression!r}")
        self._f = open(self._tmp, "wb")
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp[compression])
        if library is None:
            from evade import __version__ as v  # noqa: PLC0415

            library = f"evade/{v}"
        self._w.start(profile="", library=library)
        self._topics: dict[str, int] = {}
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: set[int] = set()
        self._closed = False

    def add_channel(self, topic: str, message_encoding: str | None = None, schema_name: str = "",
                    schema_encoding: str = "", schema_data: bytes = b"",
                    metadata: Mapping[str, str] | None = None) -> int:
        """Register a channel; without an encoding, the topic's DRIVE-FORMAT encoding is used."""
        if topic in self._topics:
            raise ValueError(f"channel {topic!r} already added")
        if message_encoding is None:
            message_encoding, schema_name, schema_encoding, schema_data = drive_channel(topic)
        schema_id = 0
        if schema_name:
            key = (schema_name, schema_encoding, bytes(schema_data))
            schema_id = self._schemas.get(key, 0)
            if not schema_id:
                schema_id = self._schemas[key] = self._w.register_schema(schema_name, schema_encoding,
                                                                         bytes(schema_data))
        cid = self._w.register_channel(topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                                       metadata=dict(metadata or {}))
        self._topics[topic] = cid
        self._channels.add(cid)
        return cid

    def channel(self, topic: str) -> int:
        """Id of a topic, registering it with its DRIVE-FORMAT encoding on first use."""
        cid = self._topics.get(topic)
        return cid if cid is not None else self.add_channel(topic)

    def write(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        if channel_id not in self._channels:
            raise ValueError(f"unknown channel id {channel_id}")
        t = int(log_time_ns)
        if t < 0:
            raise ValueError(f"log_time must be >= 0 ns, got {t}")
        self._w.add_message(channel_id=channel_id, log_time=t, data=bytes(data), publish_time=t)

    def attach(self, name: str, data: bytes, media_type: str | None = None,
               log_time_ns: int = 0, create_time_ns: int = 0) -> None:
        self._w.add_attachment(create_time=int(create_time_ns), log_time=int(log_time_ns), name=name,
                               media_type=media_type or media_type_for(name), data=bytes(data))

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> Path:
        if self._closed:
            return self.path
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self._tmp, self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        if not self._closed:
            self._f.close()
            self._tmp.unlink(missing_ok=True)
            self._closed = True

    def __enter__(self) -> "DriveWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
