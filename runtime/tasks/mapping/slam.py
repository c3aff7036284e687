"""The SLAM back end (``[slam]``) on the 2D pipeline's registered scans: :class:`SlamBackend`.

``scout replay`` hangs :meth:`SlamBackend.add` on ``Pipeline2D.on_registered`` (the same message
the live mapper gets), calls :meth:`SlamBackend.finish` at the end of the log, and writes
:meth:`SlamBackend.trajectory` (optimised) as ``trajectory.tum`` beside the odometry's. The method
is in :mod:`algos.loops`; this module only turns settings into its parameters and messages into
its inputs, and keeps each node's scan so the grid can be rebuilt from the corrected nodes
(:mod:`runtime.tasks.mapping.rebuild`).

Live (``scout run``, ``scout demo``), the mapping session owns one inside a
:class:`runtime.tasks.mapping.live_slam.SlamWorker` (a thread, so loop search, solves and the
rebuild stay off the event loop) and saves :meth:`SlamBackend.snapshot` of it; after a solve that
moved the nodes it also hands the session :meth:`SlamBackend.live_map` (the grid rebuilt from the
corrected nodes and the map->odom correction later scans are inserted with).

**Memory is bounded by the place, not the time** (issue 16): a node keeps its scan (for the rebuild)
and its points (for the loop search, :meth:`algos.loops.LoopCloser.forget_points`) only while no
older node covers its place: one at least ``[slam] loop_min_travel`` of travel older (an earlier
visit) within ``node_cover_xy`` / ``node_cover_yaw`` by the graph, where an accepted loop edge joins
the two stretches (``SlamBackend._verified``: before that the graph's poses are the odometry's). A
new node is checked after its own loop search (which needs its points once), and every node again
after each solve (a closed loop moves a revisit onto the first visit). On top, ``max_node_scans``
caps the nodes that keep anything, the oldest dropped first. A dropped node keeps its graph pose and
edges (the trajectory and :meth:`LoopCloser.correct` are unchanged); the rebuild has nothing of its
own for it and shows its place through the older node's scan (the first visit: a later change of the
place, such as a moved box, shows only until the next rebuild). Stored per kept node: the scan's
ranges (float32, the intensities and beam times dropped: 5.8 KB at 1440 beams) and the loop points
(2.9 KB at 360); matcher tables (N x 10 float64: 29 KB at 360) only for the ``[slam] table_cache``
nodes the loop search used last. The cap is a backstop (3000 nodes, ~27 MB at 1440 beams): the
hospital log has 2,328 nodes, and a cap of 1000 took its first visits' points before the loops that
needed them.
"""

from __future__ import annotations

from dataclasses import dataclass
import time
from typing import Any, Dict, List, Optional

import msgspec
import numpy as np
from scipy.spatial import cKDTree

from algos import se2
from algos.correlative import CorrelativeParams
from algos.loops import LoopCloser, LoopParams
from algos.placesearch import PlaceParams
from algos.posegraph import LOOP, PoseGraphParams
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
        loop_place=to_params(s, PlaceParams, prefix="loop_place_"),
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


@dataclass
class LiveMap:
    """The live grid rebuilt after a solve (:meth:`SlamBackend.live_map`), for the session to swap in."""

    grid: OccupancyGrid
    #: map->odom (REP-105) as ``(x, y, yaw)``: the newest node's graph pose composed with the inverse
    #: of its odometry pose; a later scan's odometry pose composed with it is its place in ``grid``
    correction: np.ndarray
    #: the newest node's stamp: scans after it are not in ``grid`` (the session inserts them)
    stamp: float
    #: ``(N, 3)`` the graph pose of every node the grid was rebuilt at
    poses: np.ndarray
    #: the nodes whose scans it was rebuilt from, and how long it took (s)
    kept: np.ndarray
    seconds: float


_NO_DATA = np.zeros(0, dtype=np.float32)


def _compact(scan: LaserScan) -> LaserScan:
    """What the rebuild needs of a scan: its ranges and beam geometry (intensities and beam times
    are two thirds of its bytes)."""
    return msgspec.structs.replace(scan, intensities=_NO_DATA, time_offsets=_NO_DATA)


class SlamBackend:
    """Registered scans in, loop closure and the optimised trajectory out (see the module doc)."""

    def __init__(self, slam: SlamSettings, odometry: OdometrySettings, per_scan: bool = True) -> None:
        """``per_scan``: False for the live worker, whose session keeps every pose itself and asks
        the graph to correct them (:meth:`snapshot`), so :meth:`trajectory` is not available."""
        self.settings = slam
        self.odometry = odometry
        self.closer = LoopCloser(loop_params(slam, odometry), icp_params(odometry), per_scan)
        #: per node, its scan for the grid rebuild; None once dropped (module doc: bounded memory)
        self.node_scans: List[Optional[LaserScan]] = []
        #: the nodes that still keep their scan, oldest first
        self.kept: List[int] = []
        self.dropped: Dict[str, int] = {"covered": 0, "cap": 0}
        self._solves_swept = 0
        # the live grid (live_map): node poses it has, the correction after them, what was handled
        self._live_poses = np.zeros((0, 3))
        self._live_correction = np.zeros(3)
        self._live_stamp = -np.inf
        self._solves_handled = 0
        self._solves_fed = 0  # the solves whose map->odom the odometry was given (odometry_correction)
        self.rebuilds = 0
        self.rebuild_s_max = 0.0

    def add(self, reg: RegisteredScan) -> bool:
        """One registered scan; True when it became a node (then memory is bounded again)."""
        pts = scan_to_points(reg.scan, max(self.odometry.min_range, self.settings.node_min_range), self.odometry.max_range)
        if not self.closer.add(reg.stamp, reg.pose, pts, reg.matched):
            return False
        j = len(self.node_scans)
        self.node_scans.append(_compact(reg.scan))
        self.kept.append(j)
        solves = self.closer.counters["optimizations"]
        if solves != self._solves_swept:
            self._solves_swept = solves
            self._sweep()
        elif self._covered(j):
            self._drop(j, "covered")
        cap = self.settings.max_node_scans
        while cap > 0 and len(self.kept) > cap:
            self._drop(self.kept[0], "cap")
        return True

    # -- bounded node memory (module doc) ----------------------------------------------------------
    def _covered(self, j: int) -> bool:
        """Whether an older kept node (a previous visit) covers node ``j``'s place (:meth:`_covers`)."""
        s = self.settings
        if s.node_cover_xy <= 0 or len(self.kept) < 2:
            return False
        old = np.array(self.kept[:-1])
        X = self.closer.graph.pose_array()
        near = old[np.hypot(X[old, 0] - X[j, 0], X[old, 1] - X[j, 1]) <= s.node_cover_xy]
        return bool(np.any(self._covers(near, np.full(near.size, j), X)))

    def _covers(self, older: np.ndarray, newer: np.ndarray, X: np.ndarray) -> np.ndarray:
        """Per pair of nodes already within ``node_cover_xy`` of each other by the graph poses ``X``:
        whether ``older`` is an earlier visit that covers ``newer``'s place (at least
        ``loop_min_travel`` back, within ``node_cover_yaw``, and joined to it by a loop,
        :meth:`_verified`). The one rule of :meth:`_covered` (a new node) and :meth:`_sweep` (all)."""
        s = self.settings
        nodes = self.closer.nodes
        back = np.array([nodes[k].travel for k in newer]) - np.array([nodes[k].travel for k in older])
        ok = (back >= s.loop_min_travel) & (np.abs(se2.wrap(X[newer, 2] - X[older, 2])) <= s.node_cover_yaw)
        ok[ok] = self._verified(newer[ok], older[ok])
        return ok

    def _verified(self, new: np.ndarray, old: np.ndarray) -> np.ndarray:
        """Per pair, whether an accepted loop edge joins the two stretches of the trajectory (each
        end within ``loop_submap_nodes`` nodes of ``new`` and of ``old``). Why: before a loop has
        been closed there, the graph's poses are the drifting odometry's, and two visits that
        coincide by them can be different places (the hospital log's revisits come after 13-42 m
        of drift): dropping the later node then would leave a hole where the loop, once closed,
        moves it, and take its points from the candidates that would close it."""
        g = self.closer.graph
        loops = np.flatnonzero(np.array(g.ekind, dtype=np.int64) == LOOP)
        if loops.size == 0 or new.size == 0:
            return np.zeros(new.size, dtype=bool)
        a = np.array(g.ei, dtype=np.int64)[loops]
        b = np.array(g.ej, dtype=np.int64)[loops]
        w = max(1, self.settings.loop_submap_nodes)

        def joins(u: np.ndarray, v: np.ndarray) -> np.ndarray:  # (pairs, loops)
            return (np.abs(u[:, None] - a[None, :]) <= w) & (np.abs(v[:, None] - b[None, :]) <= w)

        return np.any(joins(new, old) | joins(old, new), axis=1)

    def _sweep(self) -> None:
        """After a solve: drop every kept node whose place an older kept node covers (in age order,
        so of two visits the first stays)."""
        s = self.settings
        if s.node_cover_xy <= 0 or len(self.kept) < 2:
            return
        kept = np.array(self.kept)
        X = self.closer.graph.pose_array()
        pairs = cKDTree(X[kept, :2]).query_pairs(s.node_cover_xy, output_type="ndarray")
        if pairs.shape[0] == 0:
            return
        a, b = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])  # a older
        ok = self._covers(kept[a], kept[b], X)
        a, b = a[ok], b[ok]
        gone = np.zeros(kept.size, dtype=bool)
        for ia, ib in sorted(zip(a.tolist(), b.tolist()), key=lambda p: p[1]):
            if not gone[ia] and not gone[ib]:
                gone[ib] = True
        for k in kept[gone]:
            self._drop(int(k), "covered")

    def _drop(self, k: int, why: str) -> None:
        self.node_scans[k] = None
        self.closer.forget_points(k)
        self.kept.remove(k)
        self.dropped[why] += 1

    def kept_scans(self) -> List[LaserScan]:
        return [self.node_scans[k] for k in self.kept]  # type: ignore[misc]

    def rebuild_grid(self, mapping: MappingSettings, poses: Optional[np.ndarray] = None) -> OccupancyGrid:
        """The grid from the kept nodes' scans at their graph poses (``poses``: all nodes')."""
        X = self.node_poses() if poses is None else poses
        return rebuild(mapping, self.kept_scans(), X[np.array(self.kept, dtype=np.int64)])

    def memory_bytes(self) -> Dict[str, int]:
        """Bytes held per node: the kept scans' ranges, the loop search's points and tables."""
        pts = sum(n.points.nbytes + (n.table.nbytes if n.table is not None else 0) for n in self.closer.nodes)
        return {"node_scans": sum(self.node_scans[k].ranges.nbytes for k in self.kept),  # type: ignore[union-attr]
                "loop_points": int(pts)}

    # -- the live grid follows the graph -----------------------------------------------------------
    def correction(self) -> np.ndarray:
        """map->odom now: the newest node's graph pose composed with its odometry pose's inverse."""
        if not self.closer.nodes:
            return np.zeros(3)
        return se2.compose(self.closer.graph.poses[-1], se2.inverse(self.closer.nodes[-1].odom))

    def odometry_correction(self) -> Optional[np.ndarray]:
        """map->odom for the odometry (:meth:`algos.odometry.LaserOdometry.set_map_odom`, ``[slam]
        feed_odometry``) when there was a solve since the last call, else None. Only once the graph
        holds a loop: before that its poses are the odometry's chained, map = odom."""
        solves = self.closer.counters["optimizations"]
        if solves == self._solves_fed or not self.closer.graph.loop_count():
            return None
        self._solves_fed = solves
        return self.correction()

    def feed(self, odometry: Any) -> bool:
        """``[slam] feed_odometry`` on the caller's thread (a replay, ``soak-offline``): after a solve
        since the last call, the graph's map->odom to ``odometry``
        (:meth:`algos.odometry.LaserOdometry.set_map_odom`); True when it was given. (Live, the
        session hands :meth:`odometry_correction` to the loop instead.)"""
        c = self.odometry_correction() if self.settings.feed_odometry else None
        if c is None:
            return False
        odometry.set_map_odom(c)
        return True

    def live_map(self, mapping: MappingSettings) -> Optional[LiveMap]:
        """After a solve that moved a node at least ``rebuild_min_shift`` from where the live grid
        has it, at most once per ``rebuild_min_interval`` of data time: the grid rebuilt from the
        kept nodes (cost: at most ``max_node_scans`` scan integrations, on the caller's thread)."""
        s = self.settings
        solves = self.closer.counters["optimizations"]
        if solves == self._solves_handled or not self.closer.graph.loop_count():
            return None
        stamp = self.closer.nodes[-1].stamp
        if stamp - self._live_stamp < s.rebuild_min_interval:
            return None  # later (the solve stays unhandled)
        self._solves_handled = solves
        X = self.node_poses()
        n = self._live_poses.shape[0]
        odo = np.array([nd.odom for nd in self.closer.nodes[n:]]).reshape(-1, 3)
        live = np.vstack([self._live_poses, se2.compose(self._live_correction, odo)])
        if float(np.max(np.hypot(X[:, 0] - live[:, 0], X[:, 1] - live[:, 1]))) < s.rebuild_min_shift:
            return None
        t0 = time.perf_counter()
        grid = self.rebuild_grid(mapping, X)
        dt = time.perf_counter() - t0
        self._live_poses, self._live_correction, self._live_stamp = X, self.correction(), stamp
        self.rebuilds += 1
        self.rebuild_s_max = max(self.rebuild_s_max, dt)
        return LiveMap(grid, self._live_correction.copy(), stamp, X, np.array(self.kept, dtype=np.int64), dt)

    def finish(self) -> None:
        self.closer.finish()

    def trajectory(self) -> np.ndarray:
        """The optimised pose of every scan added, in order (N, 3)."""
        return self.closer.trajectory()

    def node_poses(self) -> np.ndarray:
        return self.closer.node_poses()

    def status(self) -> Dict[str, Any]:
        out = self.closer.status()
        out["memory"] = dict(self.memory_bytes(), kept_nodes=len(self.kept), dropped=dict(self.dropped))
        out["live_rebuilds"] = self.rebuilds
        out["live_rebuild_s_max"] = round(self.rebuild_s_max, 4)
        out["correction"] = [round(float(v), 4) for v in self.correction()]
        return out

    def snapshot(self, odometry: np.ndarray, mapping: MappingSettings) -> SlamSnapshot:
        """The final solve (``final_iterations``, as at the end of a replay), ``odometry`` (the
        session's ``(N, 4)`` trajectory) corrected by the graph, and the grid rebuilt from the
        corrected nodes when there is a loop. CPU-heavy: the live worker runs it."""
        self.finish()
        traj = np.asarray(odometry, dtype=np.float64).reshape(-1, 4)
        out = traj.copy()
        out[:, 1:] = self.closer.correct(traj[:, 0], traj[:, 1:])
        grid = None
        if self.closer.graph.loop_count() and self.kept:
            grid = self.rebuild_grid(mapping)
        return SlamSnapshot(out, grid, self.status())
