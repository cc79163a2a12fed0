"""The registry of channel decoders: one small decoder per encoding, registered by name.

Built in (each its own module): ``ubx`` (:mod:`.ubx`), ``pps`` (json ``evade.Pps``, :mod:`.pps`),
``socketcan`` (:mod:`.socketcan`, with the profile's signal mapping in :mod:`.signals`), ``ncom``
(:mod:`.ncom`), ``ros2.can_frame`` and ``ros2.ncom`` (cdr, :mod:`.ros2`), the ROS 2 standard
messages ``ros2.imu`` (:mod:`.ros2_imu`), ``ros2.navsatfix`` + ``ros2.gnss_velocity``
(:mod:`.ros2_gnss`), ``ros2.nav_pvt`` and ``ros2.ubx_stream`` (:mod:`.ros2_ublox`). Which topic
feeds which table: :mod:`.channels` (the profile's ``[channels.topics]``).

A new encoding is one module that subclasses :class:`ChannelDecoder` and calls :func:`register`
with the encodings, (encoding, schema) pairs or topics it reads; once imported,
:func:`evade.formats.drive.open_drive` hands it its channels' messages and takes its tables.
"""

from evade.formats.decoders.base import ChannelDecoder, DecodeContext, DecodedTables
from evade.formats.decoders.registry import REGISTRY, Registry, register

# the built-in decoders register themselves in REGISTRY
from evade.formats.decoders import ncom, pps, ros2, socketcan, ubx  # noqa: E402,F401  isort: skip
from evade.formats.decoders import ros2_gnss, ros2_imu, ros2_ublox  # noqa: E402,F401  isort: skip

__all__ = ["ChannelDecoder", "DecodeContext", "DecodedTables", "Registry", "REGISTRY", "register"]
