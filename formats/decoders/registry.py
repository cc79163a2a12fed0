"""The registry of channel decoders: which decoder reads a channel, by name.

A decoder is registered under one or more names: a message encoding (``"ubx"``), an encoding and
schema name (``("cdr", "can_msgs/msg/Frame")``), or a topic of the drive layout
(``topic="/gnss/pps"``, for the channels the container reader yields). :meth:`Registry.lookup`
tries (encoding, schema), then the encoding, then the topic; a channel no decoder takes is listed
and skipped by :func:`evade.formats.drive.open_drive`, never an error. A topic registered as
``first_topics`` is looked up before all of them: a second channel of an encoding that means
something else there (``/gnss/ubx_reference``: UBX of the reference receiver, not the GNSS the
filter reads)."""

from __future__ import annotations

import contextlib
from typing import Iterator

from evade.formats.decoders.base import ChannelDecoder
from evade.formats.mcap import ChannelInfo


class Registry:
    def __init__(self) -> None:
        self._classes: dict[str, type[ChannelDecoder]] = {}
        self._by_key: dict[tuple[str, str], str] = {}   # (encoding, schema name or "") -> decoder name
        self._by_topic: dict[str, str] = {}
        self._by_topic_first: dict[str, str] = {}

    def register(self, cls: type[ChannelDecoder], encodings: tuple[str, ...] = (),
                 schemas: tuple[tuple[str, str], ...] = (), topics: tuple[str, ...] = (),
                 first_topics: tuple[str, ...] = ()) -> type[ChannelDecoder]:
        """Register ``cls`` (its ``name`` must be new) for channels of these encodings, (encoding,
        schema name) pairs and drive-layout topics (``first_topics``: before any encoding).
        Returns ``cls`` (usable as a decorator)."""
        if cls.name in self._classes:
            raise ValueError(f"a channel decoder named {cls.name!r} is already registered")
        self._classes[cls.name] = cls
        for enc in encodings:
            self._by_key[enc, ""] = cls.name
        for enc, schema in schemas:
            self._by_key[enc, schema] = cls.name
        for topic in topics:
            self._by_topic[topic] = cls.name
        for topic in first_topics:
            self._by_topic_first[topic] = cls.name
        return cls

    def unregister(self, name: str) -> None:
        self._classes.pop(name)
        for table in (self._by_key, self._by_topic, self._by_topic_first):
            for k in [k for k, v in table.items() if v == name]:
                del table[k]

    @contextlib.contextmanager
    def registered(self, cls: type[ChannelDecoder], **names: tuple) -> Iterator[type[ChannelDecoder]]:
        """``register`` for the duration of a ``with`` block (tests, a plug-in for one run)."""
        self.register(cls, **names)
        try:
            yield cls
        finally:
            self.unregister(cls.name)

    def classes(self) -> list[type[ChannelDecoder]]:
        """Every registered decoder class, in the order their tables are made (``order``, then name)."""
        return sorted(self._classes.values(), key=lambda c: (c.order, c.name))

    def lookup(self, channel: ChannelInfo) -> str | None:
        """The name of the decoder that reads ``channel``, or None."""
        if channel.supported and channel.topic in self._by_topic_first:
            return self._by_topic_first[channel.topic]
        enc = channel.source_encoding or channel.message_encoding
        name = self._by_key.get((enc, channel.schema_name)) or self._by_key.get((enc, ""))
        if name is None and channel.supported:
            name = self._by_topic.get(channel.topic)
        return name


REGISTRY = Registry()


def register(cls: type[ChannelDecoder] | None = None, **names: tuple):
    """Register a decoder class in the default registry: ``register(Cls, encodings=("x",))`` or
    as a decorator ``@register(encodings=("x",))``."""
    if cls is None:
        return lambda c: REGISTRY.register(c, **names)
    return REGISTRY.register(cls, **names)
