"""The mapper core shared by the live mapping session and ``scout replay``: RegisteredScan -> grid.

Both consume the same :class:`runtime.messages.RegisteredScan` (the 2D pipeline's deskewed scan with
its pose) the same way: :meth:`MapBuilder.accept` appends the pose to the trajectory and decides
whether the scan goes into the grid (rotation gate, ``min_travel``/``min_turn`` throttle), and
:func:`integrate` puts it there. The live session runs ``accept`` on the loop and ``integrate`` on
its map worker; :class:`OfflineMapper` runs both inline. Sans-IO: no loop, no threads, no clock
(``time.perf_counter`` only measures how long an integration took).
"""

from __future__ import annotations

import collections
import math
import time
from typing import TYPE_CHECKING, Any, Dict, Optional, Tuple

import numpy as np

from algos import se2
from algos.grid import GridParams, OccupancyGrid
from algos.scan_pose import RotationGate
from drivers.formats.foxglove_schemas import SessionExtras
from runtime import mapsave
from runtime.settings.convert import to_params
from runtime.messages import ImuSample, LaserScan, RegisteredScan
from runtime.tasks.mapping.history import ScanHistory

if TYPE_CHECKING:  # pragma: no cover
    from runtime.settings.mapping import MappingSettings

#: A base_link pose in the map frame: (x, y, yaw).
Pose = Tuple[float, float, float]


def grid_params(ms: "MappingSettings") -> GridParams:
    """The grid's parameters from the ``[mapping]`` table."""
    return to_params(ms, GridParams, names={"max_cells": "max_map_cells"})


class Trajectory:
    """Stamped poses ``[stamp, x, y, yaw]`` in a growing array (amortised O(1) append, cheap copy)."""

    def __init__(self, capacity: int = 1024) -> None:
        self._buf = np.zeros((capacity, 4))
        self.n = 0

    def append(self, stamp: float, x: float, y: float, yaw: float) -> None:
        if self.n == self._buf.shape[0]:
            grown = np.zeros((self._buf.shape[0] * 2, 4))
            grown[: self.n] = self._buf[: self.n]
            self._buf = grown
        self._buf[self.n] = (stamp, x, y, yaw)
        self.n += 1

    def array(self) -> np.ndarray:
        """A copy of the poses so far (safe to hand to another thread)."""
        return self._buf[: self.n].copy()

    def last(self) -> Optional[Tuple[float, float, float, float]]:
        if not self.n:
            return None
        s, x, y, yaw = self._buf[self.n - 1]
        return float(s), float(x), float(y), float(yaw)

    def clear(self) -> None:
        self.n = 0

    def __len__(self) -> int:
        return self.n


def moved_enough(last: Optional[Pose], pose: Pose, s: "MappingSettings") -> bool:
    """Whether ``pose`` is far enough (``min_travel``) or turned enough (``min_turn``) from ``last``."""
    if last is None or s.min_travel <= 0:
        return True
    d = math.hypot(pose[0] - last[0], pose[1] - last[1])
    turn = abs((pose[2] - last[2] + math.pi) % (2 * math.pi) - math.pi)
    return d >= s.min_travel or (s.min_turn > 0 and turn >= s.min_turn)


def integrate(grid: OccupancyGrid, scan: LaserScan, pose: Pose) -> Any:
    """Integrate one scan; seconds it took, None for a scan without a usable beam, ``("extent",
    pose)`` when the grid refused it for growing the map beyond its ``max_cells``."""
    t0 = time.perf_counter()
    before = grid.stats.rejected_extent
    ok = grid.integrate(
        pose,
        scan.ranges,
        scan.angles(),
        origin=scan.origin,
        range_min=scan.range_min,
        range_max=scan.range_max,
        stamp=scan.stamp,
    )
    if ok:
        return time.perf_counter() - t0
    return ("extent", pose) if grid.stats.rejected_extent != before else None


class MapBuilder:
    """Grid, trajectory and the per-scan decision (see the module doc); ``counters`` counts the
    refusals (``gated``, ``throttled``) into the dict given (the session's). ``scans`` keeps an even,
    bounded sample of the accepted scans for session.mcap's ``/scan`` (:class:`ScanHistory`)."""

    def __init__(self, settings: "MappingSettings", counters: Optional[Dict[str, int]] = None) -> None:
        self.settings = settings
        self.grid = OccupancyGrid(grid_params(settings))
        self.trajectory = Trajectory()
        self.gate = RotationGate(settings.gate_rotation_rate)
        self.counters: Dict[str, int] = counters if counters is not None else collections.defaultdict(int)
        #: The pose of the last scan handed to integration (for the throttle).
        self.last_integrated: Optional[Pose] = None
        self.scans = ScanHistory()
        #: map->odom (REP-105) ``(x, y, yaw)`` once the SLAM back end has corrected the grid (the
        #: grid rebuilt from its nodes): a scan goes into the grid at :meth:`placed` of its pose
        self.map_odom: Optional[np.ndarray] = None

    def placed(self, pose: Pose) -> Pose:
        """Where a scan at odometry ``pose`` goes into the grid: ``pose`` itself, or composed with
        ``map_odom`` after the grid was rebuilt from the graph's corrected nodes."""
        if self.map_odom is None:
            return pose
        x, y, yaw = se2.compose(self.map_odom, pose)
        return float(x), float(y), float(yaw)

    def accept(self, reg: RegisteredScan) -> Optional[Pose]:
        """Record ``reg``'s pose in the trajectory; the pose to integrate its scan at, or None when
        the rotation gate or the throttle refuses it (counted)."""
        pose: Pose = (float(reg.pose[0]), float(reg.pose[1]), float(reg.pose[2]))
        wz = float(reg.twist[2])
        if self.settings.gate_rotation_rate > 0:
            self.gate.add(reg.stamp, wz)
        last = self.trajectory.last()
        if last is None or reg.stamp > last[0]:
            self.trajectory.append(reg.stamp, *pose)
        scan = reg.scan
        if not self.gate.allow(scan.stamp, scan.stamp + max(scan.scan_time, 0.0), wz):
            self.counters["gated"] += 1
            return None
        if not moved_enough(self.last_integrated, pose, self.settings):
            self.counters["throttled"] += 1
            return None
        self.last_integrated = pose
        self.scans.add(scan)
        return pose

    def on_imu(self, msg: ImuSample) -> None:
        """A bias-corrected IMU sample for the rotation gate (its gyro norm)."""
        g = msg.gyro
        self.gate.add(msg.stamp, math.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]))

    def reset(self) -> None:
        """Forget the map and the trajectory (a new session); call where the grid is owned."""
        self.grid.clear()
        self.trajectory.clear()
        self.last_integrated = None
        self.scans.clear()
        self.map_odom = None

    def extras(self) -> SessionExtras:
        """What session.mcap gets besides the map and the path: the kept scans."""
        return SessionExtras(scans=list(self.scans.items))


class OfflineMapper(MapBuilder):
    """The map of an offline pipeline (``scout replay``, benchmarks): ``pipeline.on_registered.append(
    mapper.add)``, then :meth:`save` writes the session files into a folder."""

    def add(self, reg: RegisteredScan, integrate_grid: bool = True) -> bool:
        """Map one registered scan; False when it was refused or had no usable beam.

        ``integrate_grid`` False: the scan joins the trajectory and the kept scans but not the grid,
        for a caller that will replace the grid anyway (a replay whose graph has a loop rebuilds it
        from the corrected nodes at the end: the scans integrated after the first loop were ~8 % of
        a ``carmen-slam`` mit-csail replay's CPU, thrown away)."""
        pose = self.accept(reg)
        if pose is None:
            return False
        if not integrate_grid:
            return True
        done = integrate(self.grid, reg.scan, self.placed(pose))
        return done is not None and not isinstance(done, tuple)

    def save(self, folder: Any, meta: Optional[Dict[str, Any]] = None) -> mapsave.SaveResult:
        s = self.settings
        return mapsave.save_session(
            folder,
            self.grid,
            self.trajectory.array(),
            meta,
            occupied_thresh=s.occupied_thresh,
            free_thresh=s.free_thresh,
            png=s.save_png,
            png_level=s.png_compression,
            mcap_max_bytes=s.mcap_max_bytes if s.mcap else 0,
            mcap_extras=self.extras(),
        )
