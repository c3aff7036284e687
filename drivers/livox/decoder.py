"""Livox Mid-360 point-cloud and IMU data packets: a sans-IO codec and frame assembler.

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
own timestamp.

Design (BRIEF §1, docs/architecture.md):

* Sans-IO: :class:`LivoxDecoder` takes datagrams and host receive times through :meth:`~LivoxDecoder.feed`
  and returns the messages each datagram completed (the :mod:`drivers.codec` shape). No sockets, no clock: ``recv`` is passed in,
  so a recording replays bit-exactly.
* Per packet only the header is parsed in Python (one ``struct`` call, the checks, sequence and clock
  bookkeeping). The samples of a whole frame are converted in one numpy pass when the frame closes,
  which keeps the per-datagram cost a few microseconds (see :func:`bench`).
* Frames are cut by the sensor timestamp on a fixed grid of ``frame_period`` (frame k holds the packets
  whose first-point time lies in [k·P, (k+1)·P)), never by packet count, so a lost packet shortens a
  frame instead of shifting every later frame. A frame is closed once a packet at least
  ``reorder_window`` past its end has arrived, which lets slightly reordered packets still join their
  frame; later ones are dropped and counted (``late``). Per-point times in the published cloud are
  relative to the frame's earliest point (its ``stamp``) and may exceed the period by up to one
  packet's span, because packets are kept whole.
* udp_cnt is a wrapping u16: a forward gap counts lost packets, a backward step within the tracking
  window is reordering (it refunds the loss it caused), a repeated counter is a duplicate and is dropped.
* The sensor clock is mapped onto the host monotonic clock by :class:`ClockMapper` (minimum observed
  latency, with bounded drift). ``time_type`` (0 free-running since power-on, 1 PTP/gPTP, 2 GPS) is
  tracked per stream: a change makes the timestamps jump, so open frames are emitted, the frame grid
  restarts, and the new time base gets a fresh clock mapping instead of producing a jump in the host
  stamps. There is one mapping per time base, because the point and IMU streams come through different
  sockets and interleave the old and the new base around the switch. The grid and the mapping also
  restart when the sensor time runs backwards while udp_cnt goes forward (a reboot or a clock step).
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from runtime.messages import ImuSample, PointCloud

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


# -- mounting -----------------------------------------------------------------------------------------


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix of fixed-axis roll (x), pitch (y), yaw (z), applied in that order (REP-103)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


@dataclass(frozen=True)
class Mount:
    """Pose of the sensor in base_link: translation (m) and fixed-axis roll/pitch/yaw (rad)."""

    xyz: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def rotation(self) -> np.ndarray:
        return rpy_matrix(*self.rpy)

    @property
    def identity_rotation(self) -> bool:
        return self.rpy == (0.0, 0.0, 0.0)

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """Sensor-frame points (N, 3) -> base_link, float32 (in place when the rotation is identity)."""
        if self.identity_rotation:
            if self.xyz != (0.0, 0.0, 0.0):
                xyz += np.asarray(self.xyz, dtype=np.float32)
            return xyz
        r = self.rotation.astype(np.float32)
        out = xyz @ r.T
        out += np.asarray(self.xyz, dtype=np.float32)
        return out

    def rotate(self, v: Sequence[float]) -> Tuple[float, float, float]:
        """Rotate a free vector (angular rate, specific force) into base_link."""
        if self.identity_rotation:
            return (float(v[0]), float(v[1]), float(v[2]))
        w = self.rotation @ np.asarray(v, dtype=np.float64)
        return (float(w[0]), float(w[1]), float(w[2]))


# -- sequence tracking --------------------------------------------------------------------------------


class SeqTracker:
    """udp_cnt bookkeeping of one stream (points or IMU): loss, reordering, duplicates.

    ``window`` counters behind the newest one are remembered as seen / missing in a 64 KiB table, so a
    late packet either fills a gap (refunding the loss it was counted as) or is recognised as a
    duplicate. A step back beyond the window means the counter restarted (reboot): it resyncs.
    """

    OK, FIRST, DUP, LATE, RESYNC = "ok", "first", "dup", "late", "resync"
    _UNKNOWN, _SEEN, _MISSING = 0, 1, 2

    def __init__(self, window: int = 512) -> None:
        if not 1 <= window < 32768:
            raise ValueError("window must be in 1..32767")
        self.window = window
        self.last: Optional[int] = None
        self._state = bytearray(65536)
        self.lost = 0
        self.reordered = 0
        self.duplicates = 0
        self.resyncs = 0

    def _mark(self, start: int, stop: int, value: int) -> None:
        """Set states for counters start..stop-1 (mod 65536, at most 65536 of them)."""
        count = stop - start
        if count <= 0:
            return
        start &= 0xFFFF
        end = start + count
        st = self._state
        if end <= 65536:
            st[start:end] = bytes([value]) * count
        else:
            st[start:] = bytes([value]) * (65536 - start)
            st[: end - 65536] = bytes([value]) * (end - 65536)

    def reset(self, cnt: Optional[int] = None) -> None:
        """Forget the history (after a restart); ``cnt`` becomes the newest counter when given."""
        self._state = bytearray(65536)
        self.last = cnt
        if cnt is not None:
            self._state[cnt] = self._SEEN

    def classify(self, cnt: int) -> str:
        """What ``cnt`` is, without recording it (ok, first, dup, late or resync)."""
        if self.last is None:
            return self.FIRST
        d = (cnt - self.last) & 0xFFFF
        if d == 0:
            return self.DUP
        if d < 32768:
            return self.OK
        behind = 65536 - d
        if behind > self.window:
            return self.RESYNC
        return self.DUP if self._state[cnt] == self._SEEN else self.LATE

    def update(self, cnt: int) -> str:
        """Record ``cnt``; returns its class (see :meth:`classify`)."""
        kind = self.classify(cnt)
        st = self._state
        if kind == self.OK:
            last = self.last
            assert last is not None
            d = (cnt - last) & 0xFFFF
            if d > 1:
                self.lost += d - 1
                # Only the gap's last `window` counters can ever be looked up again before the
                # counter comes round; every position inside the window is rewritten by the advance
                # that passes it, so entries from 65536 packets ago are never consulted.
                gap = min(d - 1, self.window)
                self._mark(last + d - gap, last + d, self._MISSING)
            st[cnt] = self._SEEN
            self.last = cnt
        elif kind == self.FIRST:
            self.reset(cnt)
        elif kind == self.DUP:
            self.duplicates += 1
        elif kind == self.LATE:
            self.reordered += 1
            if st[cnt] == self._MISSING:
                self.lost -= 1
            st[cnt] = self._SEEN
        else:  # RESYNC
            self.resyncs += 1
            self.reset(cnt)
        return kind


# -- clock mapping ------------------------------------------------------------------------------------


class ClockMapper:
    """Maps sensor seconds onto host monotonic seconds: ``host = sensor + offset``.

    Network and stack delays only ever add latency, so the smallest ``recv - sensor_time`` seen is the
    best estimate of the offset (the packet that was delayed least). The estimate follows a lower
    value at once and may rise by at most ``drift`` seconds per second (crystal drift is tens of ppm),
    so a burst of packets queued behind a stalled loop never drags the stamps late. Stamps are thus
    never later than the receive time. :meth:`reset` restarts it (time_type change, clock step).
    """

    def __init__(self, drift: float = 2e-4) -> None:
        self.drift = drift
        self.offset: Optional[float] = None
        self._last_recv = 0.0
        self.resets = 0
        self.samples = 0  # updates since the (re)start: the estimate settles over the first ones

    def update(self, sensor_s: float, recv: float) -> None:
        self.samples += 1
        d = recv - sensor_s
        off = self.offset
        if off is None:
            self.offset = d
        else:
            allowed = off + self.drift * max(0.0, recv - self._last_recv)
            self.offset = d if d < allowed else allowed
        self._last_recv = recv

    def seed(self, offset: float, recv: float) -> None:
        """Start from a known offset (carried over from another time base) instead of the first
        packet's: a packet that arrives late then cannot set it, only a less delayed one lower it."""
        self.offset = offset
        self._last_recv = recv

    def to_host(self, sensor_s: float) -> float:
        off = self.offset
        return sensor_s + (0.0 if off is None else off)

    def reset(self) -> None:
        if self.offset is not None:
            self.resets += 1
        self.offset = None
        self.samples = 0


# -- frames -------------------------------------------------------------------------------------------


@dataclass
class Notice:
    """Something the device should log or show (time_type change, clock restart, counter resync)."""

    kind: str
    detail: str
    recv: float


@dataclass
class _FrameBuf:
    index: int
    bodies: Dict[int, List[Any]] = field(default_factory=dict)  # data_type -> [memoryview, ...]
    meta: Dict[int, List[Tuple[int, int, int]]] = field(default_factory=dict)  # (ts, interval, dot_num)
    packets: int = 0
    min_ts: int = 0
    last_recv: float = 0.0
    time_type: int = 0
    # the host-clock offset as of the frame's newest packet: the frame is stamped with the mapping that
    # was valid while its packets arrived, so a clock step seen afterwards (by either stream) cannot move it
    offset: Optional[float] = None


class LivoxDecoder:
    """The sans-IO codec of one Mid-360 (the :class:`drivers.codec.FlushingCodec` shape): a datagram in
    (:meth:`feed`), the messages it completed out; :meth:`poll` and :meth:`flush` close pending frames.

    Messages are :class:`runtime.messages.PointCloud` (one per frame, in ``frame_id`` after the mount
    transform), :class:`runtime.messages.ImuSample` (rotated into ``frame_id``) and :class:`Notice`.
    :meth:`counters` gives every rejection and stream statistic (names in :attr:`COUNTERS`);
    :attr:`last_packet` the receive time of the newest accepted datagram.
    """

    COUNTERS = (
        "packets",
        "point_packets",
        "imu_packets",
        "points",
        "zero_points",
        "frames",
        "lost",
        "reordered",
        "duplicates",
        "late",
        "overflow",
        "resyncs",
        "time_type_changes",
        "imu_time_type_changes",
        "time_jumps",
        "bad_short",
        "bad_version",
        "bad_length",
        "bad_data_type",
        "bad_dot_num",
        "bad_crc",
        "imu_lost",
        "imu_reordered",
        "imu_duplicates",
        "imu_warmup",
        "imu_nonmonotonic",
        "nonmonotonic",
    )

    def __init__(
        self,
        device: str = "livox",
        *,
        frame_period: float = 0.1,
        reorder_window: float = 0.002,
        mount: Mount = Mount(),
        frame_id: str = "base_link",
        imu_frame_id: str = "base_link",
        check_crc: bool = True,
        max_frame_points: Optional[int] = None,
        clock_drift: float = 2e-4,
        idle_close: float = 0.5,
        clock_warmup: int = 32,
    ) -> None:
        if frame_period <= 0:
            raise ValueError("frame_period must be > 0")
        if reorder_window < 0:
            raise ValueError("reorder_window must be >= 0")
        self.device = device
        self.period_ns = int(round(frame_period * 1e9))
        self.window_ns = int(round(reorder_window * 1e9))
        self.mount = mount
        self.frame_id = frame_id
        self.imu_frame_id = imu_frame_id
        self.check_crc = check_crc
        self.idle_close = idle_close
        self.clock_warmup = clock_warmup
        nominal = int(math.ceil(frame_period * LINE_RATE_POINTS))
        self.max_frame_points = max_frame_points if max_frame_points is not None else 4 * nominal + 4096
        self.clock_drift = clock_drift
        self._clocks: Dict[int, ClockMapper] = {}
        self.clock_starts = 0
        self.points_seq = SeqTracker()
        self.imu_seq = SeqTracker()
        self.c: Dict[str, int] = {k: 0 for k in self.COUNTERS}
        self.time_type: Optional[int] = None  # of the point stream
        self.imu_time_type: Optional[int] = None
        self.last_data_type: Optional[int] = None
        self._frames: Dict[int, _FrameBuf] = {}
        self._closed_index: Optional[int] = None  # highest frame index already emitted
        self._max_ts: Optional[int] = None  # newest point-packet timestamp (ns)
        self._imu_last_ts: Optional[int] = None
        self._imu_last_stamp: Optional[float] = None
        self._last_frame_stamp: Optional[float] = None  # host stamp of the last PointCloud published
        self._last_recv = -math.inf
        self._out: List[Any] = []

    # -- input ------------------------------------------------------------------------------------
    def feed(self, data: Union[bytes, bytearray, memoryview], recv: float) -> List[Any]:
        """Take one datagram received at host time ``recv``; the messages it completed, in order (a
        rejected datagram is counted and completes nothing)."""
        self._feed(data, recv)
        return self._take()

    @property
    def last_packet(self) -> float:
        """Receive time of the newest accepted datagram (-inf before the first)."""
        return self._last_recv

    def _feed(self, data: Union[bytes, bytearray, memoryview], recv: float) -> bool:
        c = self.c
        n = len(data)
        if n < HEADER_SIZE:
            c["bad_short"] += 1
            return False
        version, length, interval, dot_num, cnt, _fc, dtype, ttype, crc, ts = HEADER.unpack_from(data)
        if version != 0:
            c["bad_version"] += 1
            return False
        if length != n:
            c["bad_length"] += 1
            return False
        size = SAMPLE_SIZE.get(dtype)
        if size is None:
            c["bad_data_type"] += 1
            return False
        if dot_num * size != n - HEADER_SIZE:
            c["bad_dot_num"] += 1
            return False
        if crc and self.check_crc and zlib.crc32(memoryview(data)[28:]) != crc:
            c["bad_crc"] += 1
            return False
        c["packets"] += 1
        self._last_recv = recv
        if dtype == DATA_IMU:
            self._imu(data, cnt, ts, ttype, recv)
        else:
            self._points(data, dtype, interval, dot_num, cnt, ts, ttype, recv)
        return True

    # Each time base (time_type) has its own clock mapping. The point and IMU streams arrive on
    # different sockets, so around a switch (PTP acquired) they interleave old and new time bases;
    # with one mapping per base each packet is mapped by its own, and nothing jumps.
    def _clock(self, ttype: int) -> ClockMapper:
        cm = self._clocks.get(ttype)
        if cm is None:
            if len(self._clocks) >= 4:  # bounded: forget the oldest time base
                del self._clocks[next(iter(self._clocks))]
            cm = self._clocks[ttype] = ClockMapper(self.clock_drift)
            self.clock_starts += 1
        return cm

    def _carry_over(
        self, old_ttype: Optional[int], last_ns: Optional[int], last_cnt: Optional[int], ttype: int,
        ts_ns: int, cnt: int, period_s: float, recv: float,
    ) -> None:
        """Seed the new time base's mapping from the old one across consecutive packets.

        Why: when the sensor switches time base (PTP acquired) the new base's mapping would learn its
        offset from the first packets stamped in it; if the host loop was held just then, those all
        arrive late in one burst and the new base's stamps come out bunched at their receive times,
        then step (tests/test_livox_timebase_stall.py). The packets on either side of the switch are
        consecutive in udp_cnt, so the new packet's host time is the old base's mapping of the last
        old packet plus the counter gap times the packet period: never earlier than the truth, as the
        old offset is itself an upper bound, and a less delayed packet lowers it as usual.
        """
        if ttype in self._clocks or old_ttype is None or last_ns is None or last_cnt is None:
            return
        old = self._clocks.get(old_ttype)
        if old is None or old.offset is None:
            return
        gap = (cnt - last_cnt) & 0xFFFF
        if not 0 < gap <= 64:  # not consecutive: nothing to carry over
            return
        host = old.to_host(last_ns * 1e-9) + gap * period_s
        self._clock(ttype).seed(host - ts_ns * 1e-9, recv)

    def _changed(self, stream: str, old: Optional[int], new: int, recv: float) -> None:
        key = "time_type_changes" if stream == "point" else "imu_time_type_changes"
        self.c[key] += 1
        self._out.append(
            Notice(
                "time_type" if stream == "point" else "imu_time_type",
                f"{stream} stream time source changed from {TIME_TYPES.get(old, old)} to "
                f"{TIME_TYPES.get(new, new)}: "
                + ("frames and host-clock mapping restarted" if stream == "point" else "host-clock mapping restarted"),
                recv,
            )
        )

    def _restart_points(self, recv: float) -> None:
        """Emit the pending frames, then forget the point time base (a new frame grid)."""
        self._close_all(recv)
        self._closed_index = None
        self._max_ts = None

    def _imu(self, data: Any, cnt: int, ts: int, ttype: int, recv: float) -> None:
        c = self.c
        seq = self.imu_seq
        kind = seq.classify(cnt)
        in_order = kind in (SeqTracker.OK, SeqTracker.RESYNC, SeqTracker.FIRST)
        if in_order and ttype != self.imu_time_type:
            if self.imu_time_type is not None:
                self._carry_over(self.imu_time_type, self._imu_last_ts, seq.last, ttype, ts, cnt, IMU_PERIOD_S, recv)
                self._changed("IMU", self.imu_time_type, ttype, recv)
            self.imu_time_type = ttype
            self._imu_last_ts = None
            self._imu_last_stamp = None
        last = self._imu_last_ts
        if in_order and kind != SeqTracker.FIRST and last is not None and ts + self.window_ns < last:
            # the counter moved on but the sensor time ran backwards: a clock step or a reboot
            self._time_jump("IMU", f"IMU time stepped back {(last - ts) * 1e-9:.3f} s", ttype, recv)
            seq.reset(cnt)
            kind = SeqTracker.FIRST
        else:
            kind = seq.update(cnt)
        c["imu_lost"], c["imu_reordered"], c["imu_duplicates"] = seq.lost, seq.reordered, seq.duplicates
        if kind == SeqTracker.DUP:
            return
        if kind == SeqTracker.LATE:
            c["late"] += 1  # an IMU sample older than one already published would break stamp order
            return
        if kind == SeqTracker.RESYNC:
            self._resync("IMU", ttype, recv)
        c["imu_packets"] += 1
        self._imu_last_ts = ts
        sensor_s = ts * 1e-9
        clock = self._clock(ttype)
        clock.update(sensor_s, recv)
        # While a new mapping settles, its offset can still fall by the first packets' extra latency
        # (milliseconds): IMU samples are 5 ms apart, so they wait for it, and a sample that would
        # still step back in time is dropped (counted) rather than published out of order.
        if clock.samples < self.clock_warmup:
            c["imu_warmup"] += 1
            return
        stamp = clock.to_host(sensor_s)
        if self._imu_last_stamp is not None and stamp <= self._imu_last_stamp:
            c["imu_nonmonotonic"] += 1
            return
        self._imu_last_stamp = stamp
        g = struct.unpack_from("<6f", data, HEADER_SIZE)
        gyro = self.mount.rotate(g[0:3])
        acc = self.mount.rotate((g[3] * STANDARD_GRAVITY, g[4] * STANDARD_GRAVITY, g[5] * STANDARD_GRAVITY))
        self._out.append(
            ImuSample(
                stamp=stamp,
                recv=recv,
                device=self.device,
                frame_id=self.imu_frame_id,
                accel=acc,
                gyro=gyro,
            )
        )

    def _resync(self, what: str, ttype: int, recv: float) -> None:
        """The counter restarted (a reboot, or a silence longer than half the counter's range): the
        stream starts again, and so does its time base's host-clock mapping. Why the mapping too: a
        sensor that rebooted within seconds of its previous boot has a free-running clock already past
        the old one's last value, so no step back shows, yet its offset to the host moved by the
        time it was off; the minimum-offset mapper would take that in only at the drift rate, and
        every stamp would stay that far in the past. Re-learning costs a few warm-up samples."""
        self.c["resyncs"] += 1
        self._restart_stream(what, ttype, recv)
        self._out.append(
            Notice("resync", f"{what} udp_cnt jumped back beyond the window: stream and host-clock mapping restarted", recv)
        )

    def _restart_stream(self, stream: str, ttype: int, recv: float) -> None:
        """Start the stream afresh and forget its time base's mapping (the other stream re-learns it)."""
        if stream == "point":
            self._restart_points(recv)
        else:
            self._imu_last_ts = None
        if ttype in self._clocks:
            del self._clocks[ttype]

    def _time_jump(self, stream: str, detail: str, ttype: int, recv: float) -> None:
        self.c["time_jumps"] += 1
        self._restart_stream(stream, ttype, recv)  # the time base itself stepped
        self._out.append(Notice("time_jump", detail + ": host-clock mapping restarted", recv))

    def _points(
        self, data: Any, dtype: int, interval: int, dot_num: int, cnt: int, ts: int, ttype: int, recv: float
    ) -> None:
        c = self.c
        seq = self.points_seq
        kind = seq.classify(cnt)
        in_order = kind in (SeqTracker.OK, SeqTracker.RESYNC, SeqTracker.FIRST)
        if in_order and ttype != self.time_type:
            if self.time_type is not None:
                # the newest old-base packet's end (its time_interval is this packet's: one firmware)
                last_end = None if self._max_ts is None else self._max_ts + interval * 100
                self._carry_over(self.time_type, last_end, seq.last, ttype, ts + interval * 100, cnt,
                                 dot_num / LINE_RATE_POINTS, recv)
                self._restart_points(recv)
                self._changed("point", self.time_type, ttype, recv)
            self.time_type = ttype
        elif not in_order and ttype != self.time_type:
            seq.update(cnt)
            c["late"] += 1  # a reordered packet from before the time base changed: its frame is gone
            c["lost"], c["reordered"], c["duplicates"] = seq.lost, seq.reordered, seq.duplicates
            return
        max_ts = self._max_ts
        if in_order and kind != SeqTracker.FIRST and max_ts is not None and ts + self.window_ns < max_ts:
            self._time_jump("point", f"point time stepped back {(max_ts - ts) * 1e-9:.3f} s", ttype, recv)
            seq.reset(cnt)
            kind = SeqTracker.FIRST
            max_ts = None
        else:
            kind = seq.update(cnt)
        c["lost"], c["reordered"], c["duplicates"] = seq.lost, seq.reordered, seq.duplicates
        if kind == SeqTracker.DUP:
            return
        if kind == SeqTracker.RESYNC:
            self._resync("point", ttype, recv)
            max_ts = None
        c["point_packets"] += 1
        self.last_data_type = dtype
        if dot_num == 0:
            return
        # the packet is on the wire after its last point was measured: that is what recv bounds
        end_ts = ts + interval * 100
        clock = self._clock(ttype)
        clock.update(end_ts * 1e-9, recv)
        idx = ts // self.period_ns
        if self._closed_index is not None and idx <= self._closed_index:
            c["late"] += 1
            return
        fb = self._frames.get(idx)
        if fb is None:
            fb = self._frames[idx] = _FrameBuf(idx, min_ts=ts, time_type=ttype)
        elif ts < fb.min_ts:
            fb.min_ts = ts
        fb.offset = clock.offset
        if fb.packets * POINTS_PER_PACKET >= self.max_frame_points:
            c["overflow"] += 1
            return
        bodies = fb.bodies.get(dtype)
        if bodies is None:
            bodies = fb.bodies[dtype] = []
            fb.meta[dtype] = []
        bodies.append(memoryview(data)[HEADER_SIZE:])
        fb.meta[dtype].append((ts, interval, dot_num))
        fb.packets += 1
        fb.last_recv = recv
        if max_ts is None or ts > max_ts:
            self._max_ts = max_ts = ts
            limit = max_ts - self.window_ns
            # close every frame whose end (plus the reorder window) the stream has passed
            ready = [i for i in self._frames if (i + 1) * self.period_ns <= limit]
            if ready:
                for i in sorted(ready):
                    self._emit(self._frames.pop(i), recv)

    # -- time-driven and end-of-input closing -----------------------------------------------------
    def poll(self, now: float, idle: Optional[float] = None) -> List[Any]:
        """Close pending frames when no packet arrived for ``idle`` seconds (default ``idle_close``).

        The live device calls this from a timer, so the last frame before the sensor stops (standby,
        cable pulled) is still published. The threshold is deliberately much longer than a frame:
        after a loop stall the timer can fire before the datagrams queued in the socket buffer are
        read, and closing then would turn the rest of the frame into ``late`` drops. A stall longer
        than ``idle_close`` still does that (and is counted).
        """
        limit = self.idle_close if idle is None else idle
        if self._frames and now - self._last_recv >= limit:
            self._close_all(now)
        return self._take()

    def flush(self, recv: Optional[float] = None) -> List[Any]:
        """End of input: emit every pending frame (received at ``recv``, default each frame's last packet)."""
        self._close_all(recv)
        return self._take()

    def _close_all(self, recv: Optional[float]) -> None:
        for i in sorted(self._frames):
            fb = self._frames.pop(i)
            self._emit(fb, fb.last_recv if recv is None else max(recv, fb.last_recv))

    # -- frame conversion -------------------------------------------------------------------------
    def _emit(self, fb: _FrameBuf, recv: float) -> None:
        if self._closed_index is None or fb.index > self._closed_index:
            self._closed_index = fb.index
        t0 = fb.min_ts
        # After a clock-mapping (re)start the offset can still fall by the first packets' extra
        # latency after a frame was stamped with it (a power cycle: the link delays the first tens of
        # milliseconds). Consumers select by stamp and drop what is older than the last, so a frame
        # that would be stamped at or before the previous one is dropped here (counted), as the IMU
        # stream does, instead of being published out of order.
        stamp = t0 * 1e-9 + fb.offset if fb.offset is not None else self._clock(fb.time_type).to_host(t0 * 1e-9)
        if self._last_frame_stamp is not None and stamp <= self._last_frame_stamp:
            self.c["nonmonotonic"] += 1
            return
        self._last_frame_stamp = stamp
        xyz_parts, refl_parts, tag_parts, time_parts = [], [], [], []
        zero = 0
        for dtype, bodies in fb.bodies.items():
            # times relative to the frame's first point, taken in Python ints: the u64 timestamps may
            # exceed int64, but packets of one frame lie within one period of each other
            meta = np.array([(m[0] - t0, m[1], m[2]) for m in fb.meta[dtype]], dtype=np.int64)
            ts_col = meta[:, 0]
            if ts_col.shape[0] > 1 and np.any(ts_col[1:] < ts_col[:-1]):
                # reordered packets joined this frame: put them back in time order (packets, not points)
                order = np.argsort(ts_col, kind="stable")
                meta = meta[order]
                bodies = [bodies[i] for i in order]
            samples = np.frombuffer(b"".join(bodies), dtype=POINT_DTYPES[dtype])
            counts = meta[:, 2]
            base = meta[:, 0].astype(np.float64)
            step = meta[:, 1] * 100.0 / np.maximum(counts - 1, 1)
            if np.all(counts == counts[0]):
                k = int(counts[0])
                times = (base[:, None] + np.arange(k, dtype=np.float64)[None, :] * step[:, None]).ravel()
            else:
                starts = np.cumsum(counts) - counts
                within = np.arange(samples.shape[0], dtype=np.float64) - np.repeat(starts, counts)
                times = np.repeat(base, counts) + within * np.repeat(step, counts)
            valid = samples_valid(dtype, samples)
            nvalid = int(np.count_nonzero(valid))
            zero += samples.shape[0] - nvalid
            if nvalid != samples.shape[0]:
                samples = samples[valid]
                times = times[valid]
            xyz_parts.append(samples_to_xyz(dtype, samples))
            refl_parts.append(samples["reflectivity"])
            tag_parts.append(samples["tag"])
            time_parts.append(times)
        if len(xyz_parts) == 1:
            xyz, refl, tag, times = xyz_parts[0], refl_parts[0], tag_parts[0], time_parts[0]
            if refl.base is not None:
                refl, tag = refl.copy(), tag.copy()
        else:
            xyz = np.concatenate(xyz_parts)
            refl = np.concatenate(refl_parts)
            tag = np.concatenate(tag_parts)
            times = np.concatenate(time_parts)
            order = np.argsort(times, kind="stable")
            xyz, refl, tag, times = xyz[order], refl[order], tag[order], times[order]
        xyz = self.mount.apply(xyz)
        offsets = (times * 1e-9).astype(np.float32)
        c = self.c
        c["frames"] += 1
        c["points"] += xyz.shape[0]
        c["zero_points"] += zero
        self._out.append(
            PointCloud(
                stamp=stamp,
                recv=recv,
                device=self.device,
                frame_id=self.frame_id,
                xyz=xyz,
                reflectivity=refl,
                tag=tag,
                time_offsets=offsets,
            )
        )

    # -- output -----------------------------------------------------------------------------------
    def _take(self) -> List[Any]:
        out = self._out
        self._out = []
        return out

    @property
    def pending_frames(self) -> int:
        return len(self._frames)

    def counters(self) -> Dict[str, int]:
        """Counters plus the point stream's time_type (-1 before the first packet) and how often a
        host-clock mapping was (re)started beyond the first."""
        out = dict(self.c)
        out["time_type"] = -1 if self.time_type is None else self.time_type
        out["clock_resets"] = max(0, self.clock_starts - 1)
        return out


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


# -- benchmark ----------------------------------------------------------------------------------------


def bench(packets: int = 20_000, data_type: int = DATA_CARTESIAN_MM, repeats: int = 5) -> Dict[str, float]:
    """Decode throughput of :class:`LivoxDecoder` on synthetic line-rate traffic, one core, no sockets.

    Packets are built once (96 points each, 480 µs apart, 1 in 50 points zero, IMU every ~10th packet
    as on the wire: 200 Hz vs 2083/s); the timed part is feeding all of them and the flush, the median of
    ``repeats`` runs. Returns packets/s, points/s and the multiple of the 200 k points/s line rate.
    """
    import time

    rng = np.random.default_rng(1)
    dt = POINT_DTYPES[data_type]
    step_ns = 480_000
    datagrams = []
    imu_cnt = 0
    for i in range(packets):
        s = np.zeros(POINTS_PER_PACKET, dtype=dt)
        if data_type == DATA_SPHERICAL:
            s["depth"] = rng.integers(100, 40000, POINTS_PER_PACKET)
            s["theta"] = rng.integers(3800, 9700, POINTS_PER_PACKET)
            s["phi"] = rng.integers(0, 36000, POINTS_PER_PACKET)
            s["depth"][::50] = 0
        else:
            lim = 30000 if data_type == DATA_CARTESIAN_MM else 3000
            s["xyz"] = rng.integers(-lim, lim, (POINTS_PER_PACKET, 3))
            s["xyz"][::50] = 0
        s["reflectivity"] = rng.integers(0, 255, POINTS_PER_PACKET)
        ts = 1_000_000_000 + i * step_ns
        datagrams.append(encode_packet(data_type, s, udp_cnt=i, timestamp=ts, time_interval=4750))
        if i % 10 == 0:
            datagrams.append(encode_imu((0.0, 0.0, 0.01), (0.0, 0.0, 1.0), udp_cnt=imu_cnt, timestamp=ts))
            imu_cnt += 1
    times = []
    npoints = 0
    for _ in range(repeats):
        dec = LivoxDecoder("bench")
        t = time.perf_counter()
        recv = 100.0
        out: List[Any] = []
        for d in datagrams:
            recv += 0.00044
            out += dec.feed(d, recv)
        out += dec.flush()
        times.append(time.perf_counter() - t)
        npoints = sum(m.xyz.shape[0] for m in out if isinstance(m, PointCloud))
    med = sorted(times)[len(times) // 2]
    pps = packets / med
    return {
        "packets": packets,
        "data_type": data_type,
        "seconds_median": round(med, 5),
        "point_packets_per_s": round(pps),
        "points_per_s": round(packets * POINTS_PER_PACKET / med),
        "points_published": npoints,
        "line_rate_multiple": round(pps / LINE_RATE_PACKETS, 1),
    }
