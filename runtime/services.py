"""The typed services tasks offer each other through :class:`runtime.app.App`.

Why Protocols here rather than the classes: ``App`` declares what it offers (``app.mapping``,
``app.imu_relay``) without importing the task modules that implement them, and a task depends only on
the few calls it uses of another task. Each service is ``None`` on an App whose config does not build
the task that provides it; a task sets its field in its ``build(app)``.
"""

from __future__ import annotations

from typing import Any, Dict, Protocol


class ImuRelay(Protocol):
    """The imu task's promise about its republishing (``imu`` -> ``imu.corrected``), which the
    odometry task needs to decide a scan deterministically (see :mod:`runtime.tasks.odometry`)."""

    def settled(self) -> bool:
        """True when every sample the devices published on ``imu`` so far has been republished."""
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
