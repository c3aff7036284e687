"""ROS messages (the serialised bytes a rosbag stores) -> Scout messages, without a ROS install.

Sans-IO: each ``decode_*`` takes the raw bytes of one message, whether they are ROS 1 serialised
(``ros1=True``: little-endian, no alignment, ``uint32`` lengths) or CDR (ROS 2: a 4-byte encapsulation
header, then every primitive aligned to its size relative to the byte after that header, strings
``uint32`` length including the terminating NUL), and the receive time of the record. Opening the bag
(rosbags' ``AnyReader``, an optional dependency) is :mod:`runtime.bagsource`'s job.

Why a hand-written reader instead of rosbags' generic deserialiser: point clouds. rosbags decodes a
``livox_ros_driver2/CustomMsg`` point by point into Python objects (about 240 ms for 20,000 points on
the target); here only the header is parsed field by field and the points array becomes one numpy
structured view over the same bytes (about 0.2 ms). ``sensor_msgs/PointCloud2`` is a view too: its
``fields``/``point_step`` describe the dtype of ``data``.

Formats: ROS 1 serialisation (wiki.ros.org/roscpp/Overview/MessagesSerializationAndAdaptingTypes),
OMG CDR (XCDR1, as rmw_fastrtps/cyclonedds write it), message layouts from the ``sensor_msgs``,
``nav_msgs``, ``tf2_msgs``, ``livox_ros_driver2`` ``.msg`` files. Stamps are the header's (seconds
since the epoch as a float); ``recv`` is the bag's record time.
"""

from __future__ import annotations

import math
import struct
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from runtime.messages import ImuSample, LaserScan, PointCloud
from drivers.formats.poses3d import quaternions_to_matrices

LASERSCAN = "sensor_msgs/msg/LaserScan"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
CUSTOMMSG = ("livox_ros_driver2/msg/CustomMsg", "livox_ros_driver/msg/CustomMsg")
#: the message types Scout replays, by role
KINDS: Dict[str, str] = {LASERSCAN: "scan", POINTCLOUD2: "cloud", CUSTOMMSG[0]: "cloud", CUSTOMMSG[1]: "cloud",
                         IMU: "imu", ODOMETRY: "odom", TFMESSAGE: "tf"}


class BagFormatError(ValueError):
    """The bytes do not hold the message they were said to hold."""


def normalise_type(msgtype: str) -> str:
    """``sensor_msgs/LaserScan`` (ROS 1 spelling) -> ``sensor_msgs/msg/LaserScan``."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


class Cursor:
    """Reads primitives from ROS 1 or CDR bytes; ``align`` is a no-op for ROS 1."""

    __slots__ = ("buf", "pos", "ros1", "base")

    def __init__(self, buf: bytes, ros1: bool) -> None:
        self.buf = memoryview(buf)
        self.ros1 = ros1
        if ros1:
            self.pos = self.base = 0
        else:
            if len(buf) < 4 or buf[1] not in (0, 1):
                raise BagFormatError("no CDR encapsulation header")
            if buf[1] != 1:
                raise BagFormatError("big-endian CDR is not supported")
            self.pos = self.base = 4

    def align(self, n: int) -> None:
        if not self.ros1:
            self.pos += (-(self.pos - self.base)) % n

    def unpack(self, fmt: str, size: int, align: int) -> Tuple:
        self.align(align)
        end = self.pos + size
        if end > len(self.buf):
            raise BagFormatError("message truncated")
        v = struct.unpack_from("<" + fmt, self.buf, self.pos)
        self.pos = end
        return v

    def u32(self) -> int:
        return self.unpack("I", 4, 4)[0]

    def f64s(self, n: int) -> Tuple[float, ...]:
        return self.unpack(f"{n}d", 8 * n, 8)

    def string(self) -> str:
        n = self.u32()
        if self.pos + n > len(self.buf):
            raise BagFormatError("string runs past the message")
        raw = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return raw.rstrip(b"\0").decode("utf-8", "replace")

    def array(self, dtype: str, count: Optional[int] = None) -> np.ndarray:
        """A primitive array (``count`` None = a sequence with its length first), as a copy."""
        n = self.u32() if count is None else count
        dt = np.dtype(dtype)
        self.align(dt.itemsize)
        end = self.pos + n * dt.itemsize
        if end > len(self.buf):
            raise BagFormatError("array runs past the message")
        a = np.frombuffer(self.buf, dtype=dt, count=n, offset=self.pos).copy()
        self.pos = end
        return a

    def header(self) -> Tuple[float, str]:
        """std_msgs/Header -> (stamp s, frame_id). ROS 1 has a ``seq`` first; ROS 2 does not."""
        if self.ros1:
            self.u32()
            sec, nsec = self.unpack("II", 8, 4)
        else:
            sec, nsec = self.unpack("iI", 8, 4)
        return sec + nsec * 1e-9, self.string()


class Frame(NamedTuple):
    """A decoded message's stamp and frame, with its payload."""

    stamp: float
    frame_id: str


class OdomPose(NamedTuple):
    """nav_msgs/Odometry reduced to what the 2D prior needs (and the 3D pose for the record)."""

    stamp: float
    frame_id: str
    child_frame_id: str
    position: Tuple[float, float, float]
    orientation: Tuple[float, float, float, float]

    @property
    def pose2d(self) -> Tuple[float, float, float]:
        x, y, z, w = self.orientation
        return (self.position[0], self.position[1], math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class Transform(NamedTuple):
    """One geometry_msgs/TransformStamped: ``child`` in ``parent``."""

    stamp: float
    parent: str
    child: str
    translation: Tuple[float, float, float]
    rotation: Tuple[float, float, float, float]


def decode_laserscan_fields(buf: bytes, ros1: bool) -> Tuple[Frame, Tuple[float, ...], np.ndarray, np.ndarray]:
    """sensor_msgs/LaserScan -> (frame, (angle_min, angle_max, angle_increment, time_increment,
    scan_time, range_min, range_max), ranges, intensities)."""
    c = Cursor(buf, ros1)
    fr = Frame(*c.header())
    vals = c.unpack("7f", 28, 4)
    ranges = c.array("<f4")
    inten = c.array("<f4")
    return fr, vals, ranges, inten


def decode_laserscan(buf: bytes, recv: float, ros1: bool, device: str = "rosbag",
                     mount: Tuple[float, float, float] = (0.0, 0.0, 0.0)) -> LaserScan:
    """A LaserScan in base_link: ``mount`` is the laser's (x, y, yaw) on base_link (from /tf_static
    or the config); the angular grid turns by its yaw and the ray origin is its position. Beam times
    from ``time_increment``, relative to the header stamp (ROS: the first beam's time). Ranges
    outside [range_min, range_max] or not finite are no return (+inf), as REP-117 says."""
    fr, (amin, _amax, ainc, tinc, scan_time, rmin, rmax), r, inten = decode_laserscan_fields(buf, ros1)
    n = r.shape[0]
    r = r.astype(np.float32)
    bad = ~np.isfinite(r) | (r < rmin) | (r > rmax)
    if bad.any():
        r[bad] = np.inf
    if inten.shape[0] != n:
        inten = np.zeros(n, dtype=np.float32)
    offs = (np.arange(n, dtype=np.float32) * np.float32(tinc)) if tinc else np.zeros(n, dtype=np.float32)
    return LaserScan(
        stamp=fr.stamp, recv=recv, device=device, frame_id="base_link",
        angle_min=float(amin) + mount[2], angle_increment=float(ainc),
        range_min=float(rmin), range_max=float(rmax), ranges=r, intensities=inten.astype(np.float32),
        time_offsets=offs, scan_time=float(scan_time), origin=(float(mount[0]), float(mount[1])),
    )


def decode_odometry(buf: bytes, ros1: bool) -> OdomPose:
    """nav_msgs/Odometry -> its pose (covariance and twist are not needed by the prior)."""
    c = Cursor(buf, ros1)
    stamp, frame = c.header()
    child = c.string()
    p = c.f64s(3)
    q = c.f64s(4)
    return OdomPose(stamp, frame, child, p, q)  # type: ignore[arg-type]


def decode_imu(buf: bytes, recv: float, ros1: bool, device: str = "rosbag",
               rotation: Optional[np.ndarray] = None, frame_id: Optional[str] = None) -> ImuSample:
    """sensor_msgs/Imu -> ImuSample (gyro rad/s, specific force m/s²). ``rotation`` (3x3, sensor to
    base_link) rotates both vectors when the extrinsic is known; the orientation is not used (Scout
    estimates attitude itself), except as ``device_rpy`` when its covariance[0] is not -1."""
    c = Cursor(buf, ros1)
    stamp, frame = c.header()
    q = c.f64s(4)
    ocov = c.f64s(9)
    gyro = np.asarray(c.f64s(3))
    c.f64s(9)
    acc = np.asarray(c.f64s(3))
    if rotation is not None:
        gyro, acc = rotation @ gyro, rotation @ acc
    rpy = None
    if ocov[0] != -1.0 and any(q):
        x, y, z, w = q
        rpy = (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
               math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
               math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return ImuSample(stamp=stamp, recv=recv, device=device, frame_id=frame_id or frame or "imu_link",
                     accel=(float(acc[0]), float(acc[1]), float(acc[2])),
                     gyro=(float(gyro[0]), float(gyro[1]), float(gyro[2])), device_rpy=rpy)


def decode_tf(buf: bytes, ros1: bool) -> List[Transform]:
    """tf2_msgs/TFMessage -> its transforms."""
    c = Cursor(buf, ros1)
    out: List[Transform] = []
    for _ in range(c.u32()):
        stamp, parent = c.header()
        child = c.string()
        t = c.f64s(3)
        q = c.f64s(4)
        out.append(Transform(stamp, parent.lstrip("/"), child.lstrip("/"), t, q))  # type: ignore[arg-type]
    return out


# -- point clouds ----------------------------------------------------------------------------------

#: sensor_msgs/PointField datatypes -> numpy
_PF_TYPES = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


class CloudView(NamedTuple):
    """A point cloud as numpy views over the message bytes (sensor frame)."""

    stamp: float
    frame_id: str
    xyz: np.ndarray  # (N, 3) float32
    reflectivity: np.ndarray  # (N,) uint8
    tag: np.ndarray  # (N,) uint8
    time_offsets: np.ndarray  # (N,) float32, s after stamp


def pointcloud2_view(buf: bytes, ros1: bool) -> CloudView:
    """sensor_msgs/PointCloud2 -> arrays, through one structured dtype built from ``fields`` and
    ``point_step`` over ``data``. Per-point time: ``time`` (float32 s, Velodyne), ``t`` /
    ``offset_time`` (uint32 ns, Ouster / Livox), ``timestamp`` (float64 absolute, s or ns);
    reflectivity from ``intensity``/``reflectivity`` (clipped to 0..255), tag from ``tag``."""
    c = Cursor(buf, ros1)
    stamp, frame = c.header()
    height, width = c.unpack("II", 8, 4)
    fields: Dict[str, Tuple[int, str]] = {}
    for _ in range(c.u32()):
        name = c.string()
        off, = c.unpack("I", 4, 4)
        dtype, = c.unpack("B", 1, 1)
        count, = c.unpack("I", 4, 4)
        if dtype in _PF_TYPES and count >= 1:
            fields[name] = (off, _PF_TYPES[dtype])
    big, = c.unpack("?", 1, 1)
    point_step, row_step = c.unpack("II", 8, 4)
    ndata = c.u32()
    start = c.pos
    if big:
        raise BagFormatError("big-endian PointCloud2 data is not supported")
    if not all(k in fields for k in "xyz"):
        raise BagFormatError("PointCloud2 without x, y, z fields")
    n = height * width
    if point_step <= 0 or start + ndata > len(c.buf) or (n and (row_step < width * point_step or ndata < (height - 1) * row_step + width * point_step)):
        raise BagFormatError("PointCloud2 data shorter than its fields say")
    names = list(fields)
    dt = np.dtype({"names": names, "formats": [fields[k][1] for k in names],
                   "offsets": [fields[k][0] for k in names], "itemsize": point_step})
    rows = [np.frombuffer(c.buf, dtype=dt, count=width, offset=start + r * row_step) for r in range(height)] if n else []
    pts = rows[0] if height == 1 else (np.concatenate(rows) if rows else np.zeros(0, dtype=dt))
    xyz = np.empty((n, 3), dtype=np.float32)
    for i, k in enumerate("xyz"):
        xyz[:, i] = pts[k]
    refl_key = next((k for k in ("reflectivity", "intensity") if k in fields), None)
    refl = np.clip(pts[refl_key], 0, 255).astype(np.uint8) if refl_key else np.zeros(n, dtype=np.uint8)
    tag = pts["tag"].astype(np.uint8) if "tag" in fields else np.zeros(n, dtype=np.uint8)
    if "time" in fields:
        toff = pts["time"].astype(np.float32)
    elif "t" in fields or "offset_time" in fields:
        toff = (pts["t" if "t" in fields else "offset_time"].astype(np.float64) * 1e-9).astype(np.float32)
    elif "timestamp" in fields and n:
        ts = pts["timestamp"].astype(np.float64)
        ts = ts * 1e-9 if float(np.median(ts)) > 1e12 else ts
        toff = (ts - stamp).astype(np.float32)
    else:
        toff = np.zeros(n, dtype=np.float32)
    return CloudView(stamp, frame, xyz, refl, tag, toff)


#: livox_ros_driver(2)/CustomPoint: uint32 offset_time (ns after timebase), float32 x y z, uint8
#: reflectivity, tag, line: 19 bytes; ROS 1 packs them, CDR pads each to 20 (the next uint32 aligns).
_CUSTOM_POINT = np.dtype([("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                          ("reflectivity", "u1"), ("tag", "u1"), ("line", "u1")])


def custommsg_view(buf: bytes, ros1: bool) -> CloudView:
    """livox_ros_driver2/CustomMsg (and livox_ros_driver's, same layout) -> arrays: the header, then
    ``timebase`` (uint64 ns), ``point_num``, ``lidar_id``, ``rsvd[3]``, and the points array as one
    strided view. Point times are relative to the header stamp (``timebase + offset_time`` is the
    point's sensor time; the driver stamps the header with ``timebase``)."""
    c = Cursor(buf, ros1)
    stamp, frame = c.header()
    timebase, = c.unpack("Q", 8, 8)
    c.unpack("I", 4, 4)  # point_num (the sequence length is authoritative)
    c.unpack("4B", 4, 1)  # lidar_id, rsvd[3]
    n = c.u32()
    c.align(4)
    stride = 19 if ros1 else 20
    need = c.pos + (stride * (n - 1) + 19 if n else 0)
    if need > len(c.buf):
        raise BagFormatError("CustomMsg points run past the message")
    pts = np.ndarray((n,), dtype=_CUSTOM_POINT, buffer=c.buf, offset=c.pos, strides=(stride,))
    xyz = np.empty((n, 3), dtype=np.float32)
    xyz[:, 0], xyz[:, 1], xyz[:, 2] = pts["x"], pts["y"], pts["z"]
    base = timebase * 1e-9 - stamp if timebase else 0.0
    toff = (pts["offset_time"].astype(np.float64) * 1e-9 + base).astype(np.float32)
    return CloudView(stamp, frame, xyz, pts["reflectivity"].copy(), pts["tag"].copy(), toff)


def to_pointcloud(view: CloudView, recv: float, device: str = "rosbag",
                  rotation: Optional[np.ndarray] = None, translation: Sequence[float] = (0.0, 0.0, 0.0),
                  frame_id: str = "base_link") -> PointCloud:
    """A Scout PointCloud in ``frame_id``: the sensor points through the extrinsic (rotation 3x3,
    translation), the all-zero points (Livox: no return) dropped."""
    xyz = view.xyz
    keep = np.any(xyz != 0.0, axis=1) & np.all(np.isfinite(xyz), axis=1)
    if not keep.all():
        xyz = xyz[keep]
    if rotation is not None:
        xyz = (xyz @ np.asarray(rotation, dtype=np.float32).T + np.asarray(translation, dtype=np.float32)).astype(np.float32)
    elif any(translation):
        xyz = xyz + np.asarray(translation, dtype=np.float32)
    sel = (lambda a: a) if keep.all() else (lambda a: a[keep])
    return PointCloud(stamp=view.stamp, recv=recv, device=device, frame_id=frame_id,
                      xyz=np.ascontiguousarray(xyz, dtype=np.float32), reflectivity=sel(view.reflectivity),
                      tag=sel(view.tag), time_offsets=sel(view.time_offsets))


def chain(transforms: Sequence[Transform], target: str, source: str) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(R, t) taking points in ``source`` into ``target`` through the static tree, or None when the
    two frames are not connected by parent links (walks up from ``source`` to ``target``)."""
    parent = {t.child: t for t in transforms}
    R, t = np.eye(3), np.zeros(3)
    frame = source.lstrip("/")
    seen = set()
    while frame != target.lstrip("/"):
        tr = parent.get(frame)
        if tr is None or frame in seen:
            return None
        seen.add(frame)
        Rp = quaternions_to_matrices(np.asarray([tr.rotation], dtype=np.float64))[0]
        R, t = Rp @ R, Rp @ t + np.asarray(tr.translation)
        frame = tr.parent
    return R, t
