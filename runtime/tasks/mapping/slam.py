"""The SLAM back end (``[slam]``) on the 2D pipeline's registered scans: :class:`SlamBackend`.

``scout replay`` hangs :meth:`SlamBackend.add` on ``Pipeline2D.on_registered`` (the same message
the live mapper gets), calls :meth:`SlamBackend.finish` at the end of the log, and writes
:meth:`SlamBackend.trajectory` (optimised) as ``trajectory.tum`` beside the odometry's. The method
is in :mod:`algos.loops`; this module only turns settings into its parameters and messages into
its inputs, and keeps each node's scan so the grid can be rebuilt from the corrected nodes
(:mod:`runtime.tasks.mapping.rebuild`).

Live (``scout run``, ``scout demo``), the mapping session owns one inside a
:class:`runtime.tasks.mapping.live_slam.SlamWorker` (a thread, so loop search, solves and the
rebuild stay off the event loop) and saves :meth:`SlamBackend.snapshot` of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional

import numpy as np

from algos.correlative import CorrelativeParams
from algos.loops import LoopCloser, LoopParams
from algos.posegraph import PoseGraphParams
from algos.grid import OccupancyGrid
from runtime.messages import LaserScan, RegisteredScan
from runtime.pipeline2d import icp_params, scan_to_points
from runtime.settings.convert import to_params
from runtime.settings.mapping import MappingSettings
from runtime.settings.odometry import OdometrySettings
from runtime.settings.slam import SlamSettings
from runtime.tasks.mapping.rebuild import rebuild

#: The odometry's trajectory beside the optimised ``trajectory.tum`` (replay and live sessions).
ODOMETRY_TUM = "odometry.tum"


def loop_params(s: SlamSettings, odometry: OdometrySettings) -> LoopParams:
    """The back end's parameters: ``[slam]``, with the keyframe-table settings of ``[odometry]``
    (a node's scan is turned into a matcher reference the way a keyframe is)."""
    return to_params(
        s, LoopParams,
        graph=to_params(s, PoseGraphParams, prefix="graph_"),
        search=to_params(s, CorrelativeParams, prefix="search_"),
        max_segment_length=odometry.max_segment_length,
        normal_window=odometry.normal_window,
        max_flatness=odometry.max_flatness,
        segment_range_factor=odometry.segment_range_factor,
    )


@dataclass
class SlamSnapshot:
    """What a save of a live session takes from the back end (:meth:`SlamBackend.snapshot`)."""

    #: ``(N, 4)`` ``[stamp, x, y, yaw]``: the session's trajectory, corrected by the graph
    trajectory: np.ndarray
    #: the grid rebuilt from the corrected nodes, or None when no loop moved them (the live grid is right)
    grid: Optional[OccupancyGrid]
    status: Dict[str, Any]


class SlamBackend:
    """Registered scans in, loop closure and the optimised trajectory out (see the module doc)."""

    def __init__(self, slam: SlamSettings, odometry: OdometrySettings) -> None:
        self.settings = slam
        self.odometry = odometry
        self.closer = LoopCloser(loop_params(slam, odometry), icp_params(odometry))
        #: the scan of every node, in node order (for the grid rebuild)
        self.node_scans: List[LaserScan] = []

    def add(self, reg: RegisteredScan) -> None:
        pts = scan_to_points(reg.scan, self.odometry.min_range, self.odometry.max_range)
        if self.closer.add(reg.stamp, reg.pose, pts):
            self.node_scans.append(reg.scan)

    def finish(self) -> None:
        self.closer.finish()

    def trajectory(self) -> np.ndarray:
        """The optimised pose of every scan added, in order (N, 3)."""
        return self.closer.trajectory()

    def node_poses(self) -> np.ndarray:
        return self.closer.node_poses()

    def status(self) -> Dict[str, Any]:
        return self.closer.status()

    def snapshot(self, odometry: np.ndarray, mapping: MappingSettings) -> SlamSnapshot:
        """The final solve (``final_iterations``, as at the end of a replay), ``odometry`` (the
        session's ``(N, 4)`` trajectory) corrected by the graph, and the grid rebuilt from the
        corrected nodes when there is a loop. CPU-heavy: the live worker runs it."""
        self.finish()
        traj = np.asarray(odometry, dtype=np.float64).reshape(-1, 4)
        out = traj.copy()
        out[:, 1:] = self.closer.correct(traj[:, 0], traj[:, 1:])
        grid = None
        if self.closer.graph.loop_count() and self.node_scans:
            grid = rebuild(mapping, self.node_scans, self.node_poses())
        return SlamSnapshot(out, grid, self.status())
