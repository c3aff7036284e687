"""Richbeam Lakibeam1 2D LiDAR: sans-IO packet codec, revolution assembler, clock mapping, raw splitter.

This package's interface is the list below (``from drivers import lakibeam`` / ``from
drivers.lakibeam import X``); the modules are grouped by role:

* :mod:`~drivers.lakibeam.wire`: the 1206-byte packet: validation, decode, encoding (emulator,
  tests), the raw-stream :class:`PayloadSplitter`;
* :mod:`~drivers.lakibeam.assembler`: :class:`ScanAssembler`, packets in, fixed-grid LaserScans out
  (the :class:`drivers.codec.FlushingCodec` shape), and its :class:`AssemblerParams`;
* :mod:`~drivers.lakibeam.clock`: sensor-to-host clock mapping;
* :mod:`~drivers.lakibeam.mounting`: the sensor's pose in base_link and its azimuth convention.
"""

from drivers.lakibeam.assembler import AssemblerParams, ScanAssembler, describe_rejections
from drivers.lakibeam.clock import ClockMapper
from drivers.lakibeam.mounting import AzimuthConvention, Mounting
from drivers.lakibeam.wire import (
    AZIMUTH_UNITS,
    BLOCK_DT,
    BLOCK_FLAG,
    BLOCK_SIZE,
    BLOCKS,
    FACTORY,
    FREQUENCIES,
    PACKET_SIZE,
    POINTS_PER_BLOCK,
    POINTS_PER_PACKET,
    RESOLUTIONS,
    Buffer,
    Packet,
    PacketError,
    PayloadSplitter,
    decode_packet,
    encode_packet,
    looks_like_packet,
    nominal_packet_rate,
)

__all__ = [
    "AZIMUTH_UNITS",
    "BLOCK_DT",
    "BLOCK_FLAG",
    "BLOCK_SIZE",
    "BLOCKS",
    "FACTORY",
    "FREQUENCIES",
    "PACKET_SIZE",
    "POINTS_PER_BLOCK",
    "POINTS_PER_PACKET",
    "RESOLUTIONS",
    "AssemblerParams",
    "AzimuthConvention",
    "Buffer",
    "ClockMapper",
    "Mounting",
    "Packet",
    "PacketError",
    "PayloadSplitter",
    "ScanAssembler",
    "decode_packet",
    "describe_rejections",
    "encode_packet",
    "looks_like_packet",
    "nominal_packet_rate",
]
