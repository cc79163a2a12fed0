"""The drive container (DRIVE-FORMAT.md): a streaming MCAP reader and the simulator's writer.

- :mod:`.reader` -- :class:`DriveReader`, built from :mod:`.index` (the summary section),
  :mod:`.chunks` (reading through the chunk indexes), :mod:`.salvage` (a file without a usable
  summary, cut or damaged chunks), :mod:`.attachments` and :mod:`.ros2` (cdr -> drive encodings);
- :mod:`.writer` -- :class:`DriveWriter`;
- :mod:`.layout` -- the topics, encodings and records of the drive layout;
- :mod:`.overview` -- :func:`summary`, what ``evade info`` shows without decoding.
"""

from evade.formats.can import CAN_EFF_FLAG, CAN_EFF_MASK, CAN_ERR_FLAG, CAN_RTR_FLAG, CAN_SFF_MASK
from evade.formats.mcap.attachments import Attachments
from evade.formats.mcap.layout import (MEDIA_TYPES, NATIVE_ENCODINGS, PPS_SCHEMA, PPS_SCHEMA_NAME, ROS2_CAN_FRAME,
                                       ROS2_NCOM, AttachmentInfo, ChannelInfo, drive_channel, media_type_for)
from evade.formats.mcap.overview import summary
from evade.formats.mcap.reader import DriveReader
from evade.formats.mcap.records import MAGIC, MAX_CHUNK_RATIO
from evade.formats.mcap.ros2 import ros2_can_to_socketcan
from evade.formats.mcap.writer import DriveWriter

__all__ = [
    "MAGIC", "MAX_CHUNK_RATIO", "NATIVE_ENCODINGS", "ROS2_CAN_FRAME", "ROS2_NCOM", "PPS_SCHEMA_NAME", "PPS_SCHEMA",
    "MEDIA_TYPES", "CAN_EFF_FLAG", "CAN_RTR_FLAG", "CAN_ERR_FLAG", "CAN_EFF_MASK", "CAN_SFF_MASK",
    "ChannelInfo", "AttachmentInfo", "media_type_for", "drive_channel", "ros2_can_to_socketcan",
    "DriveReader", "Attachments", "summary", "DriveWriter",
]
