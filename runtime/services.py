"""The typed services tasks offer each other, and devices, through :class:`runtime.app.App`.

Why Protocols here rather than the classes: ``App`` declares what it offers (``app.mapping``,
``app.imu_relay``, ``app.imu_estimate``, ``app.drive``) without importing the task modules that implement them, and a
user depends only on the few calls it uses. A device that needs a task's state (the WT61C calibration
commands ask the imu task whether the device is still, and reset its bias and yaw afterwards) reads
the service instead of importing the task. Each service is ``None`` on an App whose config does not
build the task that provides it; a task sets its field in its ``build(app)``.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Protocol, Sequence


class ImuRelay(Protocol):
    """The imu task's promise about its republishing (``imu`` -> ``imu.corrected``), which the
    odometry task needs to decide a scan deterministically (see :mod:`runtime.tasks.odometry`)."""

    def settled(self) -> bool:
        """True when every sample the devices published on ``imu`` so far has been republished."""
        ...


class OdometryCorrection(Protocol):
    """The 2D odometry task's door for the SLAM back end's map->odom (``[slam] feed_odometry``): the
    odometry keeps its revisit archive in the graph's frame (:mod:`runtime.tasks.odometry`)."""

    def correct(self, map_odom: Optional[Sequence[float]]) -> None:
        """Take the newest map->odom ``(x, y, yaw)`` (None: the graph is gone); call on the loop, the
        odometry applies it before its next scan."""
        ...


class MappingService(Protocol):
    """The mapping session as the rest of the process sees it (replay, demo, tests, benchmarks)."""

    running: bool
    counters: Dict[str, int]
    last_save: Dict[str, Any]
    #: the occupancy grid (algos.grid.OccupancyGrid); read it only inside :meth:`in_worker`
    grid: Any

    async def in_worker(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` on the map worker, serialised with the integration (the live view's map)."""
        ...

    @property
    def state(self) -> str:
        """``idle``, ``mapping`` or ``saving``."""
        ...

    def status(self) -> Dict[str, Any]:
        """The ``map.status`` document."""
        ...

    def idle(self) -> bool:
        """True when no registered scan waits for the map worker and the worker has nothing queued."""
        ...


class ImuEstimate(Protocol):
    """What the imu task offers about its per-device estimators (``runtime.tasks.imu.ImuState``)."""

    @property
    def primary(self) -> str:
        """The device whose estimate the rest of Scout uses by default."""
        ...

    def still(self, device: str = "") -> Optional[bool]:
        """True at rest, False moving, None when nothing recent is known."""
        ...

    def reset_bias(self, device: str = "") -> None:
        """Learn the gyro bias again (the device's own offsets changed)."""
        ...

    def zero_yaw(self, device: str = "") -> None:
        """The device's yaw was zeroed: zero the estimator's yaw too."""
        ...


class DriveDirection(Protocol):
    """The decision task's travel direction, which the obstacle classifier needs to know which sector
    to watch (``forward`` unless the rover is backing up)."""

    def direction(self) -> str:
        """``forward`` or ``backward``."""
        ...
