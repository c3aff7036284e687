"""Livox Mid-360 point-cloud and IMU data packets on the wire: header, CRC, per-packet decode,
raw splitting and byte-exact encoding.

Wire facts (../shared/protocols.md §2.2-2.3, §5; sources there: Livox-SDK2 ``include/livox_lidar_def.h``
``LivoxLidarEthernetPacket`` and the point structs, livox_ros_driver2 ``src/comm/pub_handler.cpp``):

* Every datagram starts with a 36-byte little-endian header: version u8 (0), length u16 (the whole UDP
  payload), time_interval u16 (0.1 µs, the span of the packet's points), dot_num u16, udp_cnt u16
  (+1 per packet, wraps), frame_cnt u8, data_type u8, time_type u8, 12 reserved bytes, crc32 u32 over
  bytes 28..end (0 = not filled in; the point packets of current firmware leave it 0, IMU packets fill
  it), timestamp u64 ns of the first sample.
* data_type 1: x, y, z int32 mm + reflectivity u8 + tag u8 (14 B); 2: int16 cm (8 B); 3: depth u32 mm,
  theta u16 (zenith, 0.01°), phi u16 (azimuth, 0.01°) + reflectivity + tag (10 B), converted with
  x = r sinθ cosφ, y = r sinθ sinφ, z = r cosθ; 0: IMU, six float32 (gyro rad/s, acc in g).
* A sample with x = y = z = 0 (depth 0 for spherical) is "no return" (or FOV-cropped); it is dropped
  and counted, never turned into a point at the origin.

Per-point time. livox_ros_driver2 spaces the points by time_interval / dot_num; the third-party Mid-360
library by time_interval / (dot_num - 1). The documented fixtures (time_interval 4750 = 475 µs, 96
points, packets 480 µs apart) only fit the second reading: time_interval is the span from the first to
the last point (95 gaps of 5 µs), and the 5 µs to the next packet's first point is the 96th gap. So
point i of a packet is at ``timestamp + i * time_interval * 100 / (dot_num - 1)`` ns (0 for a single
sample). The ~1 % difference between the readings never accumulates, because each packet carries its
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from typing import Dict, Iterator, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np


# -- wire constants ---------------------------------------------------------------------------------

HEADER_SIZE = 36
#: version, length, time_interval, dot_num, udp_cnt, frame_cnt, data_type, time_type, (12 reserved), crc32,
#: timestamp. Offsets 0, 1, 3, 5, 7, 9, 10, 11, 12, 24, 28.
HEADER = struct.Struct("<BHHHHBBB12xIQ")
assert HEADER.size == HEADER_SIZE

DATA_IMU = 0
DATA_CARTESIAN_MM = 1
DATA_CARTESIAN_CM = 2
DATA_SPHERICAL = 3

POINT_DTYPES: Dict[int, np.dtype] = {
    DATA_CARTESIAN_MM: np.dtype([("xyz", "<i4", (3,)), ("reflectivity", "u1"), ("tag", "u1")]),
    DATA_CARTESIAN_CM: np.dtype([("xyz", "<i2", (3,)), ("reflectivity", "u1"), ("tag", "u1")]),
    DATA_SPHERICAL: np.dtype(
        [("depth", "<u4"), ("theta", "<u2"), ("phi", "<u2"), ("reflectivity", "u1"), ("tag", "u1")]
    ),
}
IMU_DTYPE = np.dtype([("gyro", "<f4", (3,)), ("acc", "<f4", (3,))])
#: Bytes per sample for every known data_type.
SAMPLE_SIZE: Dict[int, int] = {DATA_IMU: IMU_DTYPE.itemsize, **{k: v.itemsize for k, v in POINT_DTYPES.items()}}
assert SAMPLE_SIZE == {0: 24, 1: 14, 2: 8, 3: 10}

#: The metre scale of each Cartesian type.
CARTESIAN_SCALE = {DATA_CARTESIAN_MM: 0.001, DATA_CARTESIAN_CM: 0.01}
STANDARD_GRAVITY = 9.80665  # m/s² per g (CGPM 1901); the IMU reports acceleration in g
TIME_TYPES = {0: "none (since power-on)", 1: "PTP/gPTP", 2: "GPS", 5: "NTP"}
POINTS_PER_PACKET = 96  # Mid-360 firmware (protocols.md §2.3)
POINT_PACKET_PERIOD = 480e-6  # s between point packets at 200 k points/s (derived)
LINE_RATE_POINTS = 200_000  # points per second
LINE_RATE_PACKETS = LINE_RATE_POINTS / POINTS_PER_PACKET
IMU_PERIOD_S = 0.005  # IMU packets 200 Hz, 5 ms apart (protocols.md, "Points per packet")

_DEG001 = math.pi / 18000.0  # 0.01 degree in rad


class PacketError(ValueError):
    """A datagram that is not a valid Mid-360 data packet; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class Header(NamedTuple):
    """The decoded 36-byte header (field meanings in the module docstring)."""

    version: int
    length: int
    time_interval: int
    dot_num: int
    udp_cnt: int
    frame_cnt: int
    data_type: int
    time_type: int
    crc32: int
    timestamp: int


def data_crc32(data: Union[bytes, memoryview]) -> int:
    """CRC-32 (ISO-HDLC, the zlib one) over bytes 28..end, the coverage of the header's crc32 field."""
    return zlib.crc32(memoryview(data)[28:]) & 0xFFFFFFFF


def parse_header(data: Union[bytes, bytearray, memoryview], check_crc: bool = True) -> Header:
    """Validate a datagram as a data packet (protocols.md §5) and return its header.

    Raises :class:`PacketError` with reason ``short``, ``version``, ``length``, ``data_type``,
    ``dot_num`` or ``crc``. The CRC is checked only when the field is non-zero.
    """
    n = len(data)
    if n < HEADER_SIZE:
        raise PacketError("short", f"{n} bytes")
    h = Header(*HEADER.unpack_from(data))
    if h.version != 0:
        raise PacketError("version", str(h.version))
    if h.length != n:
        raise PacketError("length", f"field {h.length}, datagram {n}")
    size = SAMPLE_SIZE.get(h.data_type)
    if size is None:
        raise PacketError("data_type", str(h.data_type))
    if h.dot_num * size != n - HEADER_SIZE:
        raise PacketError("dot_num", f"{h.dot_num} x {size} != {n - HEADER_SIZE}")
    if check_crc and h.crc32 and data_crc32(data) != h.crc32:
        raise PacketError("crc", f"field {h.crc32:#010x}")
    return h


# -- per-sample conversion (shared by the per-packet and the per-frame paths) ------------------------


def samples_to_xyz(data_type: int, samples: np.ndarray) -> np.ndarray:
    """Structured samples of one point type -> (N, 3) float32 metres in the sensor frame."""
    if data_type == DATA_SPHERICAL:
        r = samples["depth"].astype(np.float64) * 0.001
        theta = samples["theta"].astype(np.float64) * _DEG001
        phi = samples["phi"].astype(np.float64) * _DEG001
        rs = r * np.sin(theta)
        out = np.empty((samples.shape[0], 3), dtype=np.float32)
        out[:, 0] = rs * np.cos(phi)
        out[:, 1] = rs * np.sin(phi)
        out[:, 2] = r * np.cos(theta)
        return out
    out = samples["xyz"].astype(np.float32)
    out *= np.float32(CARTESIAN_SCALE[data_type])
    return out


def samples_valid(data_type: int, samples: np.ndarray) -> np.ndarray:
    """Boolean mask of samples with a return (not all-zero xyz; depth != 0 for spherical)."""
    if data_type == DATA_SPHERICAL:
        return samples["depth"] != 0
    xyz = samples["xyz"]
    return (xyz[:, 0] != 0) | (xyz[:, 1] != 0) | (xyz[:, 2] != 0)


def point_step_ns(time_interval: int, dot_num: int) -> float:
    """Time between consecutive points of a packet in ns (time_interval spans dot_num - 1 gaps)."""
    return time_interval * 100.0 / (dot_num - 1) if dot_num > 1 else 0.0


# -- one packet at a time (``scout decode``, tests) ---------------------------------------------------


@dataclass
class PointPacket:
    """A decoded point packet. Arrays hold only the points with a return; ``zero`` counts the others.

    ``offsets_ns`` is each kept point's time after ``header.timestamp`` (float64 ns).
    """

    header: Header
    xyz: np.ndarray
    reflectivity: np.ndarray
    tag: np.ndarray
    offsets_ns: np.ndarray
    zero: int


@dataclass
class ImuPacket:
    """A decoded IMU packet: ``gyro`` rad/s and ``accel`` m/s² (converted from g), sensor frame."""

    header: Header
    gyro: Tuple[float, float, float]
    accel: Tuple[float, float, float]


def decode_packet(data: Union[bytes, bytearray, memoryview], check_crc: bool = True) -> Union[PointPacket, ImuPacket]:
    """Validate and fully decode one datagram (raises :class:`PacketError`)."""
    h = parse_header(data, check_crc)
    if h.data_type == DATA_IMU:
        g = struct.unpack_from("<6f", data, HEADER_SIZE)
        return ImuPacket(
            h,
            (float(g[0]), float(g[1]), float(g[2])),
            (g[3] * STANDARD_GRAVITY, g[4] * STANDARD_GRAVITY, g[5] * STANDARD_GRAVITY),
        )
    samples = np.frombuffer(data, dtype=POINT_DTYPES[h.data_type], count=h.dot_num, offset=HEADER_SIZE)
    valid = samples_valid(h.data_type, samples)
    step = point_step_ns(h.time_interval, h.dot_num)
    offsets = np.arange(h.dot_num, dtype=np.float64) * step
    kept = samples[valid]
    return PointPacket(
        header=h,
        xyz=samples_to_xyz(h.data_type, kept),
        reflectivity=kept["reflectivity"].copy(),
        tag=kept["tag"].copy(),
        offsets_ns=offsets[valid],
        zero=int(h.dot_num - np.count_nonzero(valid)),
    )


def split_raw(buf: Union[bytes, bytearray, memoryview]) -> Iterator[Tuple[int, Optional[bytes], int]]:
    """Split a file of concatenated data-packet payloads (``scout decode livox`` raw input).

    Yields ``(offset, payload, skipped)``: a payload that passes :func:`parse_header` at ``offset``,
    after ``skipped`` bytes that could not start one; a final ``(offset, None, skipped)`` reports trailing
    garbage. There is no sync byte, so after a bad header the search moves on one byte; each position is
    tested in constant time (the CRC, at most one datagram long, only on a valid-looking header), so the
    worst case stays linear in the file size.
    """
    mv = memoryview(buf)
    n = len(mv)
    pos = 0
    skipped = 0
    while pos + HEADER_SIZE <= n:
        length = mv[pos + 1] | (mv[pos + 2] << 8)
        if mv[pos] == 0 and HEADER_SIZE <= length <= n - pos:
            try:
                parse_header(mv[pos : pos + length])
            except PacketError:
                pass
            else:
                yield pos, bytes(mv[pos : pos + length]), skipped
                skipped = 0
                pos += length
                continue
        pos += 1
        skipped += 1
    skipped += n - pos
    if skipped:
        yield pos, None, skipped


# -- encoding (the emulator and tests build byte-exact packets with these) ---------------------------


def encode_header(
    *,
    length: int,
    data_type: int,
    dot_num: int,
    udp_cnt: int,
    timestamp: int,
    time_interval: int = 0,
    frame_cnt: int = 0,
    time_type: int = 0,
    crc32: int = 0,
    version: int = 0,
) -> bytes:
    return HEADER.pack(
        version, length, time_interval, dot_num, udp_cnt & 0xFFFF, frame_cnt & 0xFF, data_type, time_type, crc32, timestamp
    )


def encode_packet(
    data_type: int,
    samples: Union[np.ndarray, bytes],
    *,
    udp_cnt: int,
    timestamp: int,
    time_interval: int = 0,
    time_type: int = 0,
    frame_cnt: int = 0,
    with_crc: bool = False,
) -> bytes:
    """A complete datagram: header + ``samples`` (structured array of the type's dtype, or raw bytes).

    ``with_crc`` fills the crc32 field (CRC-32 of bytes 28..end); the Mid-360 does so for IMU packets.
    """
    body = samples.tobytes() if isinstance(samples, np.ndarray) else bytes(samples)
    size = SAMPLE_SIZE[data_type]
    if len(body) % size:
        raise ValueError(f"body of {len(body)} bytes is not a whole number of {size}-byte samples")
    dot_num = len(body) // size
    ts = struct.pack("<Q", timestamp)
    crc = zlib.crc32(ts + body) & 0xFFFFFFFF if with_crc else 0
    head = encode_header(
        length=HEADER_SIZE + len(body),
        data_type=data_type,
        dot_num=dot_num,
        udp_cnt=udp_cnt,
        timestamp=timestamp,
        time_interval=time_interval,
        frame_cnt=frame_cnt,
        time_type=time_type,
        crc32=crc,
    )
    return head + body


def encode_imu(
    gyro: Sequence[float], acc_g: Sequence[float], *, udp_cnt: int, timestamp: int, time_type: int = 0, with_crc: bool = True
) -> bytes:
    """An IMU datagram: gyro in rad/s, acceleration in g (as the sensor sends it)."""
    body = struct.pack("<6f", *gyro, *acc_g)
    return encode_packet(DATA_IMU, body, udp_cnt=udp_cnt, timestamp=timestamp, time_type=time_type, with_crc=with_crc)
