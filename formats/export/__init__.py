"""An evade drive written as the files a real test vehicle produces (``evade export``): a
logger's raw files (:func:`export_raw`: UBX capture, CAN traces on the logger's wall clock with a
clock offset, NCOM, DBCs, profile) and a ROS 2 bag with standard messages (:func:`export_ros2`)."""

from evade.formats.export.clock import WallClock, wall_clock
from evade.formats.export.raw import CAN_LAYOUTS, ExportResult, RawExportOptions, export_raw
from evade.formats.export.ros2 import TOPICS, Ros2ExportOptions, export_ros2

__all__ = ["CAN_LAYOUTS", "TOPICS", "ExportResult", "RawExportOptions", "Ros2ExportOptions", "WallClock",
           "export_raw", "export_ros2", "wall_clock"]
