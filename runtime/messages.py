"""The message catalogue: every value that drivers and tasks pass to each other.

This module is the one thing drivers and tasks share (BRIEF §1). Rules that hold for every type here:

* SI units only: metres, seconds, radians, m/s², rad/s. Frames follow REP-103/105: ``base_link`` has
  x forward, y left, z up; ``odom`` is the drift-allowed odometry frame; ``map`` the global one.
* ``stamp`` is the sensor's time for the data, already mapped onto the host's monotonic clock
  (``time.monotonic()`` seconds) by the device's clock mapper; ``recv`` is the host monotonic time at
  which the bytes that completed the message arrived. ``recv - stamp`` is the sensor-to-host latency.
* Hot types are ``frozen=True, gc=False``: they hold no references to other containers that could form
  cycles (numpy arrays and tuples of floats only), so the cyclic GC never has to walk them, and frozen
  instances can be fanned out to many subscribers without defensive copies.
* Array payloads are numpy arrays inside the struct. The recording codec (``runtime.wire``) encodes
  them bit-exactly.
* "No return" in a range array is ``+inf`` (REP-117); ``nan`` is never used for it.
"""

from __future__ import annotations

from typing import Literal, Optional, Tuple

import msgspec
import numpy as np

Vec3 = Tuple[float, float, float]
Quat = Tuple[float, float, float, float]  # (x, y, z, w), ROS order

#: Obstacle levels, most severe first. The decision task maps each to a drive command.
ObstacleLevel = Literal["CRITICAL", "MODERATE", "FRIENDLY", "CLEAR"]
DeviceState = Literal["starting", "connected", "stale", "absent", "failed", "disabled"]
DriveAction = Literal["stop", "forward", "backward"]
MappingState = Literal["idle", "mapping", "saving"]


class Message(msgspec.Struct, frozen=True, gc=False, kw_only=True):
    """Base of every bus message: when the data happened and when its bytes arrived (host seconds)."""

    stamp: float
    recv: float


class ImuSample(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """One inertial sample (REP-145 conventions).

    ``accel`` is specific force in m/s² (a device at rest reads about +9.81 on its up axis), ``gyro``
    angular rate in rad/s, both in ``frame_id``. ``device_rpy`` is the device's own fused attitude
    (roll, pitch, yaw in rad) when it reports one: kept for reference and diagnosis, not trusted for
    yaw. ``temperature`` in °C, nan when the device has none.
    """

    device: str
    frame_id: str = "imu_link"
    accel: Vec3 = (0.0, 0.0, 0.0)
    gyro: Vec3 = (0.0, 0.0, 0.0)
    device_rpy: Optional[Vec3] = None
    temperature: float = float("nan")


class LaserScan(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """One 2D scan on a fixed angular grid, in ``frame_id`` (normally base_link after mounting).

    Beam i has angle ``angle_min + i * angle_increment`` and was measured at ``stamp +
    time_offsets[i]``. ``ranges`` (float32, metres) holds +inf for no return; every scan of one
    configuration has the same beam count and grid, so a lost packet shows up as +inf beams, never as
    a shifted grid. ``intensities`` is float32, same length (0 when unknown).
    """

    device: str
    frame_id: str = "base_link"
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    intensities: np.ndarray
    time_offsets: np.ndarray
    scan_time: float = 0.0
    #: Sensor origin in frame_id (x, y) and the yaw of its zero azimuth: the ray origin for mapping.
    origin: Tuple[float, float] = (0.0, 0.0)

    def angles(self) -> np.ndarray:
        """Beam angles in rad (float64), computed from the grid."""
        return self.angle_min + self.angle_increment * np.arange(self.ranges.shape[0], dtype=np.float64)


class PointCloud(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """A 3D point set: ``xyz`` float32 (N, 3) metres in ``frame_id``; per-point ``reflectivity`` and
    ``tag`` (uint8, device semantics) and ``time_offsets`` (float32 s relative to ``stamp``)."""

    device: str
    frame_id: str = "base_link"
    xyz: np.ndarray
    reflectivity: np.ndarray
    tag: np.ndarray
    time_offsets: np.ndarray


class Odometry(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """Pose of ``child_frame_id`` in ``frame_id`` with its covariance, plus body-frame velocity.

    ``covariance`` is 6×6 float64 in ROS order (x, y, z, roll, pitch, yaw); for 2D odometry the
    z/roll/pitch rows carry a large variance. ``degenerate`` names the directions in which the scan
    matcher fell back to its prior (e.g. ``("x",)`` in a corridor along x).
    """

    frame_id: str = "odom"
    child_frame_id: str = "base_link"
    position: Vec3 = (0.0, 0.0, 0.0)
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)
    linear_velocity: Vec3 = (0.0, 0.0, 0.0)
    angular_velocity: Vec3 = (0.0, 0.0, 0.0)
    covariance: np.ndarray = msgspec.field(default_factory=lambda: np.eye(6))
    degenerate: Tuple[str, ...] = ()
    keyframe: bool = False

    @property
    def yaw(self) -> float:
        """Heading about z in rad, from the quaternion."""
        x, y, z, w = self.orientation
        return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class RegisteredScan(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """One scan placed by the 2D odometry: the deskewed scan and the pose it was matched at, together.

    Why one message: the mapper needs both, for the same scan. Published as two messages, they had to
    be joined again by timestamp (a queue, a wait timeout, interpolation) and the join could miss;
    the offline mapper (``scout replay`` of a log) gets this same message from the pipeline's hook,
    so live and offline mapping consume identical input the same way.

    ``scan`` is the deskewed scan in base_link on its fixed angular grid, every beam at ``stamp``
    (time offsets 0; unchanged when nothing was corrected). ``pose`` is base_link's ``(x, y, yaw)`` in
    ``frame_id`` (``odom``) at ``stamp``; ``twist`` the body-frame ``(vx, vy, wz)`` in m/s and rad/s;
    ``covariance`` the 3×3 float64 covariance of ``(x, y, yaw)``. ``degenerate`` names the directions
    in which the matcher fell back to its prior; ``keyframe`` is True when the scan became one;
    ``matched`` is False when the match failed and the pose is the prior's. ``stamp``/``recv`` are the
    scan's. ``gc=False`` holds: the nested scan is itself frozen and holds only arrays and tuples.
    """

    scan: LaserScan
    frame_id: str = "odom"
    pose: Vec3 = (0.0, 0.0, 0.0)
    twist: Vec3 = (0.0, 0.0, 0.0)
    covariance: np.ndarray = msgspec.field(default_factory=lambda: np.eye(3))
    degenerate: Tuple[str, ...] = ()
    keyframe: bool = False
    matched: bool = True


class ObstacleCluster(msgspec.Struct, frozen=True, gc=False, array_like=True):
    """One cluster of returns in base_link: centroid (m), point count, radius (m), angular span (rad),
    and the distance from the rover's footprint edge (m, 0 when inside the footprint)."""

    x: float
    y: float
    count: int
    radius: float
    span: float
    distance: float


class ObstacleState(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """Classification of the surroundings for the drive decision. ``nearest`` is the smallest
    footprint distance among clusters in the sector that matters (m, +inf when none)."""

    level: ObstacleLevel
    nearest: float = float("inf")
    clusters: Tuple[ObstacleCluster, ...] = ()
    source: str = ""


class DriveCommand(Message, frozen=True, gc=False, kw_only=True, tag=True):
    """What the motor link should do now. ``speed`` is the PWM duty 0..255 of the Arduino protocol."""

    action: DriveAction
    speed: int = 0
    reason: str = ""
    servo1: Optional[int] = None
    servo2: Optional[int] = None


class MappingEvent(Message, frozen=True, kw_only=True, tag=True):
    """A mapping-session transition or result (started, stopped, saved, save_failed, discarded)."""

    event: str
    state: MappingState
    session: str = ""
    path: str = ""
    error: str = ""


class DeviceStatus(Message, frozen=True, kw_only=True, tag=True):
    """A device's health as the health task reports it."""

    device: str
    device_type: str
    state: DeviceState
    rate_hz: float = 0.0
    last_seen_age: float = float("inf")
    counters: dict = msgspec.field(default_factory=dict)
    detail: str = ""


class RawInput(msgspec.Struct, frozen=True, gc=False, kw_only=True, tag=True):
    """Bytes exactly as a transport received them, for recording and exact replay.

    ``source`` is the sender address for datagrams (``"ip:port"``), empty for serial streams.
    """

    recv: float
    device: str
    data: bytes
    source: str = ""


#: Every type that can travel on the bus or into a recording; the codec decodes this union.
ALL_MESSAGES = (
    ImuSample,
    LaserScan,
    PointCloud,
    Odometry,
    RegisteredScan,
    ObstacleState,
    DriveCommand,
    MappingEvent,
    DeviceStatus,
    RawInput,
)
