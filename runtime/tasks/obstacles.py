"""The obstacles task: LaserScans (and, optionally, the 3D cloud flattened) -> ObstacleState.

Subscribes ``scan`` and classifies each scan with :func:`algos.obstacles.classify_scan` in the sector
of the current travel direction (asked from the decision task), through a per-source hysteresis.
Several scan sources (a Lakibeam and a flattened Mid-360) are fused: the published level is the most
severe among sources heard from within ``source_timeout``; a source that goes quiet drops out (and if
all do, no ObstacleState is published at all, which the decision task treats as stale perception).

``ObstacleState.stamp``/``recv`` are the scan's own, so staleness downstream is measured from when the
data arrived, not from when it was processed.

With ``[obstacles] cloud_to_scan = true`` a second task flattens every PointCloud on ``cloud`` with
:func:`algos.cloud_to_scan.cloud_to_scan` (pointcloud_to_laserscan semantics) and publishes the result
on ``scan`` (device name ``<cloud device>``, frame base_link), where this classifier and the 2D mapper
both take it.

Both tasks are in the safety chain: if one is marked failed, the decision task stops the rover.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Tuple

from algos.cloud_to_scan import CloudToScanParams, cloud_to_scan
from algos.obstacles import Classification, Hysteresis, ObstacleParams, classify_scan, worst
from runtime.messages import LaserScan, ObstacleCluster, ObstacleState, PointCloud
from runtime.settings.convert import to_params
from runtime.supervisor import ORDER_ALGO, TaskSpec, TaskState

if TYPE_CHECKING:  # pragma: no cover
    from runtime.app import App
    from runtime.settings.obstacles import ObstacleSettings

log = logging.getLogger("scout.obstacles")


def params_from(c: "ObstacleSettings") -> ObstacleParams:
    """The classifier parameters of an ``[obstacles]`` section."""
    return to_params(c, ObstacleParams)


@dataclass
class _Source:
    hysteresis: Hysteresis
    last: Optional[Classification] = None
    level: str = "CLEAR"
    recv: float = -math.inf
    stamp: float = -math.inf
    scans: int = 0
    direction: str = "forward"


class ObstacleMonitor:
    """Per-source classification + hysteresis + fusion. Pure except for the times passed in."""

    def __init__(self, c: "ObstacleSettings") -> None:
        self.cfg = c
        self.params = params_from(c)
        self.sources: Dict[str, _Source] = {}
        self.wanted = set(c.sources)
        self.counters: Dict[str, int] = {"scans": 0, "ignored_sources": 0, "published": 0}
        self.last_state: Optional[ObstacleState] = None

    def origin_of(self, scan: LaserScan) -> Tuple[float, float, float]:
        if scan.frame_id == "base_link":
            return (float(scan.origin[0]), float(scan.origin[1]), 0.0)
        c = self.cfg
        return (c.sensor_x, c.sensor_y, c.sensor_yaw)

    def process(self, scan: LaserScan, direction: str, now: float) -> Optional[ObstacleState]:
        """Classify one scan and return the fused state (None if the source is not wanted)."""
        if self.wanted and scan.device not in self.wanted:
            self.counters["ignored_sources"] += 1
            return None
        src = self.sources.get(scan.device)
        if src is None:
            src = self.sources[scan.device] = _Source(to_params(self.cfg, Hysteresis))
        if direction != src.direction:
            # Another sector: the calm history of the old one says nothing about it.
            src.hysteresis.reset("CLEAR")
            src.direction = direction
        cl = classify_scan(
            scan.ranges,
            scan.angle_min,
            scan.angle_increment,
            scan.range_min,
            scan.range_max,
            self.params,
            origin=self.origin_of(scan),
            direction=direction,
        )
        src.last = cl
        src.level = src.hysteresis.update(cl.level)
        src.recv = scan.recv
        src.stamp = scan.stamp
        src.scans += 1
        self.counters["scans"] += 1
        return self.fuse(scan, now)

    def fuse(self, scan: LaserScan, now: float) -> ObstacleState:
        fresh = [
            (name, s)
            for name, s in self.sources.items()
            if name == scan.device or now - s.recv <= self.cfg.source_timeout
        ]
        level = worst([s.level for _, s in fresh])
        nearest = min((s.last.nearest for _, s in fresh if s.last is not None), default=math.inf)
        clusters: List[ObstacleCluster] = []
        for _, s in fresh:
            if s.last is None:
                continue
            for c in s.last.clusters:
                clusters.append(ObstacleCluster(c.x, c.y, c.count, c.radius, c.span, c.distance))
        clusters.sort(key=lambda c: c.distance)
        clusters = clusters[: self.cfg.max_clusters]
        st = ObstacleState(
            stamp=scan.stamp,
            recv=scan.recv,
            level=level,  # type: ignore[arg-type]
            nearest=float(nearest),
            clusters=tuple(clusters),
            source="+".join(sorted(n for n, _ in fresh)) + f":{self.sources[scan.device].direction}",
        )
        self.last_state = st
        self.counters["published"] += 1
        return st

    def snapshot(self, now: float) -> Dict[str, Any]:
        """Status at ``now`` (the App's clock: the monitor is pure, times are passed in)."""
        st = self.last_state
        return {
            "level": None if st is None else st.level,
            "nearest_m": None if st is None or not math.isfinite(st.nearest) else round(st.nearest, 3),
            "clusters": 0 if st is None else len(st.clusters),
            "age_s": None if st is None else round(now - st.recv, 3),
            "sources": {
                n: {
                    "level": s.level,
                    "raw_level": None if s.last is None else s.last.level,
                    "direction": s.direction,
                    "age_s": round(now - s.recv, 3),
                    "scans": s.scans,
                    "valid_beams": None if s.last is None else s.last.valid,
                    "rejected_beams": None if s.last is None else s.last.rejected,
                    "self_hits": None if s.last is None else s.last.self_hits,
                    "noise_clusters": None if s.last is None else s.last.noise_clusters,
                }
                for n, s in self.sources.items()
            },
            "counters": dict(self.counters),
        }


async def _run_obstacles(app: "App", mon: ObstacleMonitor, state: TaskState) -> None:
    sub = app.bus.subscribe("scan", "obstacles", depth=app.cfg.bus.sensor_depth, policy="latest")
    try:
        while True:
            first = await sub.get()
            batch = [first] + sub.drain()
            newest: Dict[str, LaserScan] = {}
            for s in batch:
                newest[s.device] = s  # a backlog: only the newest scan of each source matters
            for scan in newest.values():
                t0 = time.perf_counter()
                out = mon.process(scan, (app.drive.direction() if app.drive is not None else "forward"), app.clock())
                if out is not None:
                    app.bus.publish("obstacles", out)
                state.step(time.perf_counter() - t0)
    finally:
        sub.close()


def cloud_params(c: "ObstacleSettings") -> CloudToScanParams:
    """The cloud-to-scan parameters of an ``[obstacles]`` section (its ``cloud_*`` fields)."""
    return to_params(c, CloudToScanParams, prefix="cloud_", origin=(c.cloud_origin_x, c.cloud_origin_y))


def flatten(cloud: PointCloud, p: CloudToScanParams, scan_time: float = 0.0) -> LaserScan:
    """One PointCloud (base_link) -> one LaserScan on the configured grid."""
    flat = cloud_to_scan(cloud.xyz, p, cloud.time_offsets, cloud.reflectivity)
    return LaserScan(
        stamp=cloud.stamp,
        recv=cloud.recv,
        device=cloud.device,
        frame_id="base_link",
        angle_min=p.angle_min,
        angle_increment=p.angle_increment,
        range_min=p.range_min,
        range_max=p.range_max,
        ranges=flat.ranges,
        intensities=flat.intensities,
        time_offsets=flat.time_offsets,
        scan_time=scan_time,
        origin=p.origin,
    )


async def _run_cloud_to_scan(app: "App", state: TaskState) -> None:
    p = cloud_params(app.cfg.obstacles)
    sub = app.bus.subscribe("cloud", "cloud-to-scan", depth=app.cfg.bus.sensor_depth, policy="latest")
    last_stamp: Dict[str, float] = {}
    try:
        async for cloud in sub:
            t0 = time.perf_counter()
            prev = last_stamp.get(cloud.device)
            period = cloud.stamp - prev if prev is not None and cloud.stamp > prev else 0.0
            last_stamp[cloud.device] = cloud.stamp
            app.bus.publish("scan", flatten(cloud, p, period))
            state.step(time.perf_counter() - t0)
    finally:
        sub.close()


def build(app: "App") -> List[TaskSpec]:
    c = app.cfg.obstacles
    if not c.enabled or not app.cfg.motor_devices():
        return []
    mon = ObstacleMonitor(c)
    app.status_providers["obstacles"] = lambda: mon.snapshot(app.clock())
    app.summary_providers["obstacles"] = lambda: (
        f"obstacles {mon.last_state.level}" if mon.last_state is not None else "obstacles: no scan"
    )
    specs = [TaskSpec("obstacles", lambda st: _run_obstacles(app, mon, st), order=ORDER_ALGO, chain=True)]
    if c.cloud_to_scan:
        specs.append(
            TaskSpec("cloud-to-scan", lambda st: _run_cloud_to_scan(app, st), order=ORDER_ALGO, chain=True)
        )
    return specs
