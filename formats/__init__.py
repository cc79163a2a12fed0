"""File formats: bytes <-> canonical tables (installed as ``evade.formats``).

- :mod:`.drive` -- :func:`~evade.formats.drive.open_drive`, a recorded drive (MCAP) decoded;
- :mod:`.decoders` -- the registry of channel decoders (one per encoding: ubx, pps, socketcan,
  ncom, ROS 2 cdr), which ``open_drive`` hands each channel to;
- :mod:`.mcap` -- the drive container: streaming reader, writer;
- :mod:`.ubx`, :mod:`.ncom`, :mod:`.can` -- the device formats; :mod:`.parquet`, :mod:`.rundir`
  -- the outputs; :mod:`.simdrive` -- simulated drives.

Nothing is imported here: each module is loaded when it is first used.
"""
