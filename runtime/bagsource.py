"""ROS bags as ``scout replay`` input: opening (rosbags' ``AnyReader``, extra ``scout[ros]``), topic
choice, extrinsics from ``/tf_static``, and the two ways the messages go in.

* 2D (a ``sensor_msgs/LaserScan`` topic): :meth:`BagInput.scan_items` yields items with ``.scan``
  and ``.odom_pose`` like the CARMEN replay's, so :func:`runtime.commands.replay.replay` runs the
  very same :class:`runtime.pipeline2d.Pipeline2D` on them. The odometry prior of a scan is the bag's
  ``nav_msgs/Odometry`` interpolated at the scan's header stamp (a scan waits for the first odometry
  message at or after it, or the end of the bag).
* 3D (``sensor_msgs/PointCloud2``, Livox ``CustomMsg``, ``sensor_msgs/Imu``): :meth:`BagInput.records`
  gives the raw message bytes in record order and :meth:`BagInput.feeder` decodes them
  (:mod:`drivers.formats.rosbag`) and publishes on the bus topics the Livox device uses (``cloud``,
  ``imu.livox``), through :func:`runtime.replay_live.replay_through_app` like a Scout recording.

Frames: the sensor's pose on ``[rosbag] base_frame`` from the bag's ``/tf_static`` when it has a path
from the message's frame, else the ``[rosbag] *_mount`` config. Stamps are the headers'.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path
from typing import Any, Callable, Deque, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from drivers.formats import rosbag as rb
from runtime.extras import need
from runtime.messages import LaserScan
from runtime.settings.rosbag import RosbagSettings

#: first bytes of each container (ROS 1 bag v2.0, SQLite 3, MCAP)
MAGIC = {b"#ROSBAG V2.0": "ros1", b"SQLite format 3\0": "db3", b"\x89MCAP0\r\n": "mcap"}
DEVICE = "rosbag"


def sniff(path: Path) -> Optional[str]:
    """``ros1`` / ``db3`` / ``mcap`` / ``dir`` (a ROS 2 bag folder), or None; needs no extra."""
    if path.is_dir():
        return "dir" if (path / "metadata.yaml").is_file() else None
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return None
    for magic, kind in MAGIC.items():
        if head.startswith(magic):
            return kind
    return None


class ScanItem(NamedTuple):
    scan: LaserScan
    odom_pose: Optional[Tuple[float, float, float]]


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def interpolate(a: rb.OdomPose, b: rb.OdomPose, t: float) -> Tuple[float, float, float]:
    """The 2D pose at ``t`` between odometry ``a`` and ``b`` (yaw on the shorter arc); exact at the ends."""
    pa, pb = a.pose2d, b.pose2d
    if t <= a.stamp or b.stamp <= a.stamp:
        return pa if t <= a.stamp else pb
    if t >= b.stamp:
        return pb
    s = (t - a.stamp) / (b.stamp - a.stamp)
    dyaw = math.atan2(math.sin(pb[2] - pa[2]), math.cos(pb[2] - pa[2]))
    yaw = pa[2] + s * dyaw
    return (pa[0] + s * (pb[0] - pa[0]), pa[1] + s * (pb[1] - pa[1]), math.atan2(math.sin(yaw), math.cos(yaw)))


class BagInput:
    """One bag (ROS 1 file, ROS 2 folder or a bare ``.db3``/``.mcap``), open for reading."""

    def __init__(self, path: Path, settings: RosbagSettings = RosbagSettings()) -> None:
        hl = need("rosbags.highlevel", "ros", "reading a ROS bag")
        self.path = path
        self.settings = settings
        self.reader = hl.AnyReader([path])
        self.reader.open()
        self.ros1 = not self.reader.is2
        self.by_topic: Dict[str, Tuple[str, str]] = {}  # topic -> (normalised type, kind)
        for c in self.reader.connections:
            t = rb.normalise_type(c.msgtype)
            self.by_topic[c.topic] = (t, rb.KINDS.get(t, ""))
        self.chosen = self._choose(settings.topics)
        self.static = self._tf_static()
        self.counters: Dict[str, int] = {"messages": 0, "points": 0, "scans": 0, "clouds": 0, "imu": 0, "odom": 0,
                                         "decode_errors": 0}
        self._t0 = self.reader.start_time
        self._span = max(self.reader.end_time - self._t0, 1)
        self._last_ns = self._t0

    def close(self) -> None:
        self.reader.close()

    # -- topics and frames -------------------------------------------------------------------------
    def _choose(self, wanted: Sequence[str]) -> Dict[str, str]:
        """kind -> topic: the named topics, else the first topic of each kind (by name order)."""
        out: Dict[str, str] = {}
        if wanted:
            for t in wanted:
                if t not in self.by_topic:
                    raise ValueError(f"no topic {t!r} in the bag (it has {', '.join(sorted(self.by_topic))})")
                kind = self.by_topic[t][1]
                if not kind or kind == "tf":
                    raise ValueError(f"topic {t!r} has type {self.by_topic[t][0]}, which Scout does not replay")
                out.setdefault(kind, t)
            return out
        for t in sorted(self.by_topic):
            kind = self.by_topic[t][1]
            if kind and kind != "tf":
                out.setdefault(kind, t)
        return out

    def _tf_static(self) -> List[rb.Transform]:
        conns = [c for c in self.reader.connections if c.topic == "/tf_static"]
        out: List[rb.Transform] = []
        for _c, _ts, raw in self.reader.messages(connections=conns) if conns else ():
            out.extend(rb.decode_tf(raw, self.ros1))
        return out

    @property
    def mode(self) -> str:
        """``2d`` when a scan topic is chosen, ``3d`` for clouds/IMU only, ``""`` when nothing fits."""
        if "scan" in self.chosen:
            return "2d"
        return "3d" if ("cloud" in self.chosen or "imu" in self.chosen) else ""

    def extrinsic(self, frame: str, fallback: Sequence[float], kind: str) -> Tuple[np.ndarray, np.ndarray, str]:
        """(R, t, source) of ``frame`` on the base frame: /tf_static, else the config's mount."""
        if frame and self.static:
            ch = rb.chain(self.static, self.settings.base_frame, frame)
            if ch is not None:
                return ch[0], ch[1], "tf_static"
        v = list(fallback)
        if kind == "laser":
            v = v or [0.0, 0.0, 0.0]
            return rpy_matrix((0.0, 0.0, v[2])), np.array([v[0], v[1], 0.0]), "config"
        if kind == "cloud":
            v = v or [0.0] * 6
            return rpy_matrix(v[3:6]), np.asarray(v[:3], dtype=np.float64), "config"
        return rpy_matrix(v or (0.0, 0.0, 0.0)), np.zeros(3), "config"

    # -- reading -------------------------------------------------------------------------------------
    def _messages(self, kinds: Sequence[str]) -> Iterator[Tuple[str, str, int, bytes]]:
        """(topic, kind, record time ns, raw bytes) of the chosen topics of ``kinds``, in record order."""
        topics = {self.chosen[k]: k for k in kinds if k in self.chosen}
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        for c, ts, raw in self.reader.messages(connections=conns):
            self._last_ns = ts
            self.counters["messages"] += 1
            yield c.topic, topics[c.topic], ts, raw

    def fraction(self) -> float:
        return min(max((self._last_ns - self._t0) / self._span, 0.0), 1.0)

    def scan_items(self) -> Iterator[ScanItem]:
        """Scans in base_link with the odometry prior at their stamps (see the module docstring)."""
        mounts: Dict[str, Tuple[float, float, float]] = {}
        pending: Deque[LaserScan] = deque()
        prev: Optional[rb.OdomPose] = None
        use_odom = self.settings.odometry_prior and "odom" in self.chosen

        def prior(scan: LaserScan, nxt: Optional[rb.OdomPose]) -> Optional[Tuple[float, float, float]]:
            if prev is None:
                return nxt.pose2d if nxt is not None else None
            return interpolate(prev, nxt, scan.stamp) if nxt is not None else prev.pose2d

        for _topic, kind, ts, raw in self._messages(("scan", "odom") if use_odom else ("scan",)):
            try:
                if kind == "odom":
                    od = rb.decode_odometry(raw, self.ros1)
                    self.counters["odom"] += 1
                    while pending and pending[0].stamp <= od.stamp:
                        s = pending.popleft()
                        yield ScanItem(s, prior(s, od))
                    prev = od
                    continue
                fr = rb.decode_laserscan_fields(raw, self.ros1)[0]
                if fr.frame_id not in mounts:
                    R, t, src = self.extrinsic(fr.frame_id, self.settings.laser_mount, "laser")
                    mounts[fr.frame_id] = (float(t[0]), float(t[1]), math.atan2(R[1, 0], R[0, 0]))
                    self.mount_source = src
                scan = rb.decode_laserscan(raw, ts * 1e-9, self.ros1, DEVICE, mounts[fr.frame_id])
            except rb.BagFormatError:
                self.counters["decode_errors"] += 1
                continue
            self.counters["scans"] += 1
            if not use_odom:
                yield ScanItem(scan, None)
            elif prev is not None and prev.stamp >= scan.stamp:
                yield ScanItem(scan, prev.pose2d)
            else:
                pending.append(scan)
        while pending:
            s = pending.popleft()
            yield ScanItem(s, prev.pose2d if prev is not None else None)
        self.laser_offset = next(iter(mounts.values()), None)

    laser_offset: Optional[Tuple[float, float, float]] = None
    mount_source = ""

    def records(self) -> Iterator[Tuple[str, bytes, float, str]]:
        """Cloud and IMU messages as replay records ``(device, raw bytes, recv s, topic)``."""
        for topic, _kind, ts, raw in self._messages(("cloud", "imu")):
            yield DEVICE, raw, ts * 1e-9, topic

    def feeder(self, publish: Callable[[str, Any], None], cloud_topic: str = "cloud",
               imu_topic: str = "imu.livox") -> Callable[[bytes, float, str], None]:
        """``feed(raw, recv, topic)``: decode one record and ``publish(bus topic, message)``."""
        cache: Dict[Tuple[str, str], Tuple[np.ndarray, np.ndarray]] = {}
        s = self.settings

        def mount(frame: str, kind: str) -> Tuple[np.ndarray, np.ndarray]:
            key = (kind, frame)
            if key not in cache:
                R, t, _src = self.extrinsic(frame, s.cloud_mount if kind == "cloud" else s.imu_mount, kind)
                cache[key] = (R, t)
            return cache[key]

        def feed(raw: bytes, recv: float, topic: str) -> None:
            msgtype, kind = self.by_topic[topic]
            try:
                if kind == "cloud":
                    view = (rb.pointcloud2_view if msgtype == rb.POINTCLOUD2 else rb.custommsg_view)(raw, self.ros1)
                    R, t = mount(view.frame_id, "cloud")
                    ident = np.allclose(R, np.eye(3)) and not t.any()
                    pc = rb.to_pointcloud(view, recv, DEVICE, None if ident else R, t)
                    self.counters["clouds"] += 1
                    self.counters["points"] += int(pc.xyz.shape[0])
                    publish(cloud_topic, pc)
                elif kind == "imu":
                    frame = rb.Cursor(raw, self.ros1).header()[1]
                    R, _t = mount(frame, "imu")
                    ident = np.allclose(R, np.eye(3))
                    publish(imu_topic, rb.decode_imu(raw, recv, self.ros1, DEVICE, None if ident else R, "base_link"))
                    self.counters["imu"] += 1
            except rb.BagFormatError:
                self.counters["decode_errors"] += 1

        return feed

    def info(self) -> Dict[str, Any]:
        return {
            "storage": "ros1" if self.ros1 else "ros2",
            "topics": {k: {"topic": t, "type": self.by_topic[t][0]} for k, t in self.chosen.items()},
            "tf_static": [f"{t.parent}->{t.child}" for t in self.static],
            "laser_mount": list(self.laser_offset) if self.laser_offset else None,
            "mount_source": self.mount_source,
            "counters": dict(self.counters),
        }
