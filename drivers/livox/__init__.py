"""Livox Mid-360 point-cloud and IMU data packets: a sans-IO codec and frame assembler.

This package's interface is the list below (``from drivers import livox`` / ``from drivers.livox
import X``); the modules are grouped by role:

* :mod:`~drivers.livox.wire`: wire constants, the 36-byte header, CRC, per-packet decode, raw-file
  splitting, byte-exact encoding (emulator, tests);
* :mod:`~drivers.livox.mount`: the sensor's pose in base_link;
* :mod:`~drivers.livox.timing`: udp_cnt sequencing and sensor-to-host clock mapping;
* :mod:`~drivers.livox.decoder`: :class:`LivoxDecoder`, datagrams in, point-cloud frames and IMU
  samples out (the :class:`drivers.codec.FlushingCodec` shape);
* :mod:`~drivers.livox.benchmark`: decode throughput on synthetic line-rate traffic.
"""

from drivers.livox.benchmark import bench
from drivers.livox.decoder import LivoxDecoder, Notice
from drivers.livox.mount import Mount, rpy_matrix
from drivers.livox.timing import ClockMapper, SeqTracker
from drivers.livox.wire import (
    CARTESIAN_SCALE,
    DATA_CARTESIAN_CM,
    DATA_CARTESIAN_MM,
    DATA_IMU,
    DATA_SPHERICAL,
    HEADER,
    HEADER_SIZE,
    IMU_DTYPE,
    IMU_PERIOD_S,
    LINE_RATE_PACKETS,
    LINE_RATE_POINTS,
    POINT_DTYPES,
    POINT_PACKET_PERIOD,
    POINTS_PER_PACKET,
    SAMPLE_SIZE,
    STANDARD_GRAVITY,
    TIME_TYPES,
    Header,
    ImuPacket,
    PacketError,
    PointPacket,
    data_crc32,
    decode_packet,
    encode_header,
    encode_imu,
    encode_packet,
    parse_header,
    point_step_ns,
    samples_to_xyz,
    samples_valid,
    split_raw,
)

__all__ = [
    "CARTESIAN_SCALE",
    "DATA_CARTESIAN_CM",
    "DATA_CARTESIAN_MM",
    "DATA_IMU",
    "DATA_SPHERICAL",
    "HEADER",
    "HEADER_SIZE",
    "IMU_DTYPE",
    "IMU_PERIOD_S",
    "LINE_RATE_PACKETS",
    "LINE_RATE_POINTS",
    "POINT_DTYPES",
    "POINT_PACKET_PERIOD",
    "POINTS_PER_PACKET",
    "SAMPLE_SIZE",
    "STANDARD_GRAVITY",
    "TIME_TYPES",
    "ClockMapper",
    "Header",
    "ImuPacket",
    "LivoxDecoder",
    "Mount",
    "Notice",
    "PacketError",
    "PointPacket",
    "SeqTracker",
    "bench",
    "data_crc32",
    "decode_packet",
    "encode_header",
    "encode_imu",
    "encode_packet",
    "parse_header",
    "point_step_ns",
    "rpy_matrix",
    "samples_to_xyz",
    "samples_valid",
    "split_raw",
]
