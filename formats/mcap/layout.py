"""The drive layout of DRIVE-FORMAT.md as the container sees it: topics and their encodings, the
time-pulse schema, attachment media types, and what a channel or an attachment is."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

# Encodings of the drive layout passed through as they are; JSON only with an evade schema.
NATIVE_ENCODINGS = ("ubx", "socketcan", "ncom")
ROS2_CAN_FRAME = "can_msgs/msg/Frame"
ROS2_NCOM = "oxts_msgs/msg/Ncom"
# ROS 2 (cdr) schemas the reader converts, and the drive encoding each is yielded as
ROS2_CONVERTED = {ROS2_CAN_FRAME: "socketcan", ROS2_NCOM: "ncom"}

PPS_SCHEMA_NAME = "evade.Pps"
PPS_SCHEMA = json.dumps({
    "title": PPS_SCHEMA_NAME,
    "description": "one message per time-pulse edge of the GNSS receiver; log_time is the edge",
    "type": "object",
    "properties": {},
}, sort_keys=True).encode()

MEDIA_TYPES = {
    ".dbc": "text/x-dbc",
    ".toml": "application/toml",
    ".parquet": "application/vnd.apache.parquet",
    ".json": "application/json",
    ".txt": "text/plain",
}


@dataclasses.dataclass(frozen=True)
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str  # the encoding iter_messages yields (socketcan/ncom for decoded cdr)
    schema_name: str
    schema_encoding: str
    count: int  # messages in the file (-1 when unknown)
    source_encoding: str = ""  # the encoding in the file
    supported: bool = True  # False: listed, skipped by iter_messages
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None


@dataclasses.dataclass(frozen=True)
class AttachmentInfo:
    name: str
    media_type: str
    size: int
    log_time_ns: int
    offset: int  # of the attachment record in the file


def media_type_for(name: str) -> str:
    return MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def drive_channel(topic: str) -> tuple[str, str, str, bytes]:
    """(message_encoding, schema_name, schema_encoding, schema_data) of a DRIVE-FORMAT topic."""
    if topic in ("/gnss/ubx", "/gnss/ubx_reference"):   # the receiver the filter reads; a reference receiver
        return "ubx", "", "", b""
    if topic == "/gnss/pps":
        return "json", PPS_SCHEMA_NAME, "jsonschema", PPS_SCHEMA
    if topic == "/oxts/ncom":
        return "ncom", "", "", b""
    if topic.startswith("/can/") and len(topic) > 5:
        return "socketcan", "", "", b""
    raise ValueError(f"{topic!r} is not a topic of the drive layout (/gnss/ubx, /gnss/ubx_reference, /gnss/pps, "
                     "/can/<bus>, /oxts/ncom)")


def yielded_encoding(message_encoding: str, schema_name: str) -> tuple[str, bool]:
    """(the encoding the reader yields a channel's messages in, whether it yields them at all):
    the drive's own encodings as they are, JSON with an evade schema, and the ROS 2 messages it
    converts (can_msgs/msg/Frame -> socketcan, oxts_msgs/msg/Ncom -> ncom)."""
    if message_encoding in NATIVE_ENCODINGS:
        return message_encoding, True
    if message_encoding == "json" and schema_name.startswith("evade."):
        return message_encoding, True
    if message_encoding == "cdr" and schema_name in ROS2_CONVERTED:
        return ROS2_CONVERTED[schema_name], True
    return message_encoding, False
