"""2D SLAM back end: keyframe nodes on a pose graph, loop detection, verification, optimisation.

The front end (:class:`algos.odometry.LaserOdometry`) gives every scan a pose in its odom frame.
This back end keeps a node every ``node_distance`` m / ``node_angle`` rad of that trajectory, an
odometry edge between consecutive nodes, and looks for loops:

* **Candidates from the graph.** Nodes at least ``loop_min_travel`` m of travel older than the
  newest, whose graph pose lies within a radius of it that grows with the travel since
  (``loop_radius + loop_radius_per_m · travel``, capped): the further we walked, the less we know
  where we are relative to that place. The nearest few, spread along the trajectory, are tried.
* **Verification.** The new node's scan is matched (PL-ICP, :class:`algos.icp.Matcher` with a wide
  correction limit) against the candidate and its chain neighbours, from the graph's guess. When
  ICP fails or explains few points, the correlative matcher (:mod:`algos.correlative`) searches a
  window around the guess and ICP refines its answer. A match is accepted only with a score of at
  least ``loop_min_score``, no degenerate direction, and a small enough covariance; then either its
  correction is small (it agrees with the graph as it is), or a second accepted match from a
  nearby newer node implies the same correction (two independent matches agreeing on a drift is
  what a false match in a repetitive corridor rarely does). Counted: tried / accepted / rejected
  (with the reason).
* **Drift gate** (``loop_max_chi2`` > 0; for an odometry whose drift follows ``drift_*_per_m``, as
  wheel odometry with the laser does). Two matches agreeing is not enough: consecutive nodes see
  the same corridor through overlapping submaps and slide the same way (fr079: two matches 3 m
  along a corridor, after the loop had been closed right a few nodes before), and a look-alike
  wing fools a match and its follow-up alike (the hospital: 26 m). So every match's correction
  is judged, as ``χ²``, against the match's covariance plus the drift expected over the distance
  between its nodes *through the graph* (:meth:`LoopCloser.graph_distance`: loops the estimate
  already satisfies make two places a long walk apart close). Off by default: a laser-only front
  end's errors are jumps at fast turns, not drift per metre, and loops are what corrects them.
* **Wide search** (``loop_global_every`` > 0): at every k-th node whose local search found nothing,
  older nodes out to ``loop_global_max_radius`` (the same radius law), in turns, are searched in a
  window of ``search_global_window_xy`` around the old node itself, then locally and by ICP; never
  accepted alone: the next nodes are matched where it says they are, and an agreeing one accepts both.
* **Place search** (``loop_place_after`` > 0, :mod:`algos.placesearch`), for an estimate off beyond
  any window (the hospital laser only: 3-9 m, then 100 m): every older submap over the whole turn, a
  few per node; a hit beats every distinct place by a margin and needs an agreeing confirming hit;
  no drift gate, only a bound of ``max_drift`` per metre between its nodes through the graph.
* **Optimisation.** :class:`algos.posegraph.PoseGraph` (sparse LM, dynamic covariance scaling on
  loop edges judged against the drift expected over the loop's travel). At most every
  ``optimize_every`` nodes, ``max_iterations`` steps: bounded per call.

Every scan's corrected pose is its node's graph pose composed with the scan's offset from that
node in the odom frame (:meth:`LoopCloser.trajectory`).

Pure numpy/scipy (algos/): no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

from collections import OrderedDict
import math
from dataclasses import dataclass, replace
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from algos import correlative, se2
from algos.placesearch import PlaceParams, PlaceSearch, submap_points
from algos.icp import IcpParams, IcpResult, Matcher
from algos.icp_reference import Reference
from algos.icp_table import build_table, transform_table
from algos.posegraph import LOOP, PoseGraph, PoseGraphParams, gate_information, information_from_covariance


@dataclass(frozen=True)
class LoopParams:
    """No defaults here: they live in ``[slam]`` (runtime/settings/slam.py)."""

    graph: PoseGraphParams
    search: correlative.CorrelativeParams
    loop_place: PlaceParams  # the place search (algos/placesearch.py; ``after`` 0 = off)
    node_distance: float
    node_angle: float
    node_max_points: int
    table_cache: int
    edge_sigma_xy: float
    edge_sigma_xy_rel: float
    edge_sigma_yaw: float
    edge_sigma_yaw_rel: float
    loop_every: int
    loop_min_travel: float
    loop_radius: float
    loop_radius_per_m: float
    loop_max_radius: float
    loop_candidates: int
    loop_submap_nodes: int
    loop_min_score: float
    loop_max_sigma_xy: float
    loop_sigma_xy: float
    loop_sigma_yaw: float
    loop_free_xy: float
    loop_free_yaw: float
    loop_agree_xy: float
    loop_agree_yaw: float
    loop_pending_nodes: int
    #: a match whose correction is beyond the drift expected between its nodes (χ², see graph_distance) is wrong
    loop_max_chi2: float
    drift_xy_per_m: float
    drift_yaw_per_m: float
    #: a failed front-end match counts as this much more travel (drift gate, odometry edge; LoopCloser.add)
    drift_unmatched_m: float
    correlative_min_score: float
    #: wide search (see the module doc): at every k-th node whose local search found nothing (0 = off)
    loop_global_every: int
    loop_global_max_radius: float
    loop_global_candidates: int
    search_global_resolution: float
    search_global_window_xy: float
    optimize_every: int
    #: an incremental solve stops after the step that ends past this (s; 0 = no time bound)
    optimize_max_seconds: float
    final_iterations: int
    #: table building (the odometry's keyframe settings)
    max_segment_length: float
    normal_window: int
    max_flatness: float
    segment_range_factor: float


@dataclass
class Node:
    stamp: float
    odom: np.ndarray
    travel: float
    points: np.ndarray  # ordered (N, 2) float32, body frame, NaN rows for no return
    #: travel plus the doubt (m, see :meth:`LoopCloser.add`) of every scan up to this node: the
    #: distance the drift gate and the odometry edges count (equal to ``travel`` without doubts)
    drift: float = 0.0
    table: Optional[np.ndarray] = None  # body-frame reference table (built on first use)


@dataclass
class _Pending:
    node_i: int
    node_j: int
    z: np.ndarray
    info: np.ndarray
    delta: np.ndarray  # the correction it implies, in the frame of node_j
    made: int
    wide: bool = False  # found by the wide search (its partner is looked for where it says we are)
    place: bool = False  # found by the place search (its partner must be another place hit)


class _ScanLinks:
    """Per scan: the index of the node it hangs from and its offset from that node, in growing
    arrays (amortised O(1) append). A list of tuples of small arrays held ~200 B a scan; this holds
    32 B, as the session's own trajectory does: a 10 Hz LiDAR adds 28 MB a day instead of 170."""

    def __init__(self, capacity: int = 1024) -> None:
        self._node = np.zeros(capacity, dtype=np.int64)
        self._off = np.zeros((capacity, 3))
        self.n = 0

    def append(self, node: int, offset: np.ndarray) -> None:
        if self.n == self._node.shape[0]:
            self._node = np.concatenate([self._node, np.zeros_like(self._node)])
            self._off = np.concatenate([self._off, np.zeros_like(self._off)])
        self._node[self.n] = node
        self._off[self.n] = offset
        self.n += 1

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        """The node indices ``(N,)`` and offsets ``(N, 3)`` so far (views)."""
        return self._node[: self.n], self._off[: self.n]

    def __len__(self) -> int:
        return self.n


class LoopCloser:
    """Feed every scan with :meth:`add`; read :meth:`trajectory` / ``counters`` (module doc)."""

    def __init__(self, params: LoopParams, icp: IcpParams, per_scan: bool = True) -> None:
        """``per_scan``: keep, for every scan added, the node it hangs from and its offset
        (:meth:`trajectory`), 32 B a scan. A caller that keeps the poses itself and asks
        :meth:`correct` (the live worker) passes False, so nothing here grows with the scans."""
        self.params = params
        self.graph = PoseGraph(params.graph)
        w = params.search.window_xy
        self.matcher = Matcher(replace(icp, max_correction_xy=max(icp.max_correction_xy, w),
                                       max_correction_theta=max(icp.max_correction_theta, params.search.window_yaw)))
        self.nodes: List[Node] = []
        #: per scan (``per_scan``): the node it hangs from, and its offset from that node (odom frame)
        self.scans = _ScanLinks() if per_scan else None
        self.pending: List[_Pending] = []
        self.counters: Dict[str, int] = {"nodes": 0, "loops_tried": 0, "loops_accepted": 0, "loops_rejected": 0,
                                         "correlative": 0, "optimizations": 0, "optimizations_timed_out": 0}
        self.rejected: Dict[str, int] = {}
        self.solve_seconds: List[float] = []
        self._since_opt = 0
        self._dirty = False
        self._wide_cursor = -1
        self.place = PlaceSearch(params.loop_place)
        self._loop_travel = 0.0  # travel at the newest node of the last accepted loop
        self._doubt = 0.0  # doubt (m) of the scans since the last node (add)
        #: the nodes holding a matcher table, least recently used first (``_table``)
        self._tables: "OrderedDict[int, Node]" = OrderedDict()

    # -- input -------------------------------------------------------------------------------------
    def add(self, stamp: float, odom_pose: Sequence[float], points: np.ndarray, matched: bool = True) -> bool:
        """One scan: its front-end pose (odom) and its ordered points (body frame, NaN rows for no
        return); ``matched`` False when the front end's match failed. Returns True when it became a node.

        A failed match adds ``drift_unmatched_m`` to the distance the odometry edge into the next
        node counts (its sigma, and the drift the gate expects across it). Why: a laser-only front
        end does not drift per metre so much as jump where it could not match (the hospital log:
        a turn into a corridor coasted on the constant-velocity model, 20 deg missed at once); the
        per-metre gate rejected the loops that would correct such a jump (3 of 606 accepted), and
        the solve spread what it accepted over the whole chain instead of putting it at the jump."""
        prm = self.params
        o = np.asarray(odom_pose, dtype=np.float64)
        if not matched:
            self._doubt += prm.drift_unmatched_m
        if self.nodes:
            last = self.nodes[-1]
            d = se2.between(last.odom, o)
            if math.hypot(d[0], d[1]) < prm.node_distance and abs(d[2]) < prm.node_angle:
                if self.scans is not None:
                    self.scans.append(len(self.nodes) - 1, d)
                return False
        self._add_node(stamp, o, points)
        if self.scans is not None:
            self.scans.append(len(self.nodes) - 1, np.zeros(3))
        return True

    def _add_node(self, stamp: float, o: np.ndarray, points: np.ndarray) -> None:
        prm = self.params
        pts = np.asarray(points, dtype=np.float32)
        if prm.node_max_points > 0 and pts.shape[0] > prm.node_max_points:
            pts = pts[:: -(-pts.shape[0] // prm.node_max_points)]
        doubt, self._doubt = self._doubt, 0.0
        if not self.nodes:
            self.nodes.append(Node(stamp, o.copy(), 0.0, pts))
            self.graph.add_node(o)
            self.counters["nodes"] = 1
            return
        prev = self.nodes[-1]
        z = se2.between(prev.odom, o)
        dist = math.hypot(z[0], z[1])
        self.nodes.append(Node(stamp, o.copy(), prev.travel + dist, pts, drift=prev.drift + dist + doubt))
        j = self.graph.add_node(se2.compose(self.graph.poses[-1], z))
        sxy = prm.edge_sigma_xy + prm.edge_sigma_xy_rel * dist + prm.drift_xy_per_m * doubt
        syaw = prm.edge_sigma_yaw + prm.edge_sigma_yaw_rel * abs(z[2]) + prm.drift_yaw_per_m * doubt
        self.graph.add_edge(j - 1, j, z, np.diag([1 / sxy ** 2, 1 / sxy ** 2, 1 / syaw ** 2]))
        self.counters["nodes"] = len(self.nodes)
        self._since_opt += 1
        if prm.loop_every > 0 and j % prm.loop_every == 0:
            self._detect(j)
        if self._dirty and self._since_opt >= prm.optimize_every:
            self.optimize(prm.graph.max_iterations, prm.optimize_max_seconds)

    def forget_points(self, k: int) -> None:
        """Node ``k`` keeps only its pose (the caller bounds memory: its place is covered by an
        older node, or a cap): no candidate and no submap part from now on."""
        self.nodes[k].points = np.zeros((0, 2), dtype=np.float32)  # not a view: the buffer goes
        self.nodes[k].table = None
        self._tables.pop(id(self.nodes[k]), None)

    # -- loops -------------------------------------------------------------------------------------
    def _older(self, j: int) -> Tuple[np.ndarray, np.ndarray]:
        """The nodes at least ``loop_min_travel`` older than node ``j`` (indices), and the travel
        from each of them to ``j``."""
        travel = self.nodes[j].travel - np.array([n.travel for n in self.nodes[:j]])
        kept = np.array([n.points.shape[0] > 0 for n in self.nodes[:j]], dtype=bool)  # not forgotten
        old = np.flatnonzero((travel >= self.params.loop_min_travel) & kept)
        return old, travel[old]

    def _older_nodes(self, j: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_older` nodes, their distance from node ``j`` by the graph and their search radius
        (``loop_radius`` grown with the travel since; the local and the wide search cap it differently)."""
        prm = self.params
        old, since = self._older(j)
        if old.size == 0:
            return old, np.zeros(0), np.zeros(0)
        X = self.graph.pose_array()
        d = np.hypot(X[old, 0] - X[j, 0], X[old, 1] - X[j, 1])
        return old, d, prm.loop_radius + prm.loop_radius_per_m * since

    def candidates(self, j: int) -> List[int]:
        """Older nodes near node ``j`` by the graph (see the module doc), nearest first."""
        prm = self.params
        old, d, grow = self._older_nodes(j)
        if old.size == 0:
            return []
        r = np.minimum(grow, prm.loop_max_radius)
        near = old[d < r]
        near = near[np.argsort(d[d < r], kind="stable")]
        out: List[int] = []
        for k in near:
            if all(abs(int(k) - c) > 2 * prm.loop_submap_nodes for c in out):
                out.append(int(k))
            if len(out) >= prm.loop_candidates:
                break
        return out

    def _table(self, n: Node) -> np.ndarray:
        """Node ``n``'s matcher table, built on first use and kept for the ``table_cache`` nodes used
        last. Why a cache: a table is ten times its node's points (29 KB at 360), and the loop search
        touches the nodes around a few candidates at a time; a table evicted is rebuilt from the
        points, the same bytes, so the bound changes the cost only, never a result."""
        prm = self.params
        key = id(n)
        if n.table is None:
            n.table = build_table(n.points.astype(np.float64), prm.max_segment_length, prm.normal_window,
                                  prm.max_flatness, prm.segment_range_factor)
            self._tables[key] = n
            while prm.table_cache > 0 and len(self._tables) > prm.table_cache:
                _, old = self._tables.popitem(last=False)
                old.table = None
        elif key in self._tables:
            self._tables.move_to_end(key)
        return n.table

    def _reference(self, k: int) -> Tuple[Reference, np.ndarray]:
        """The candidate's submap (it and its chain neighbours) in the candidate's frame."""
        lo, hi = max(0, k - self.params.loop_submap_nodes), min(len(self.nodes) - 1, k + self.params.loop_submap_nodes)
        X = self.graph.poses
        tables = []
        for m in range(lo, hi + 1):
            if not self.nodes[m].points.shape[0]:
                continue  # forgotten (forget_points)
            t = self._table(self.nodes[m])
            if t.shape[0]:
                tables.append(transform_table(t, se2.between(X[k], X[m])))
        ref = Reference.from_tables(tables)
        return ref, np.concatenate([t[:, :2] for t in tables]) if tables else np.zeros((0, 2))

    def verify(self, k: int, j: int, guess: Optional[np.ndarray] = None,
               wide: Optional[correlative.CorrelativeParams] = None, min_score: float = -1.0) -> Tuple[Optional[IcpResult], str]:
        """Match node ``j``'s scan onto node ``k``'s submap from ``guess`` (default the graph's);
        (result, "") when it passes score (``min_score``, default ``loop_min_score``), degeneracy and
        covariance checks, else (result or None, reason). ``wide``: search that window first (the wide search)."""
        prm = self.params
        min_score = prm.loop_min_score if min_score < 0 else min_score
        q = self.nodes[j].points.astype(np.float64)
        q = q[np.isfinite(q[:, 0]) & np.isfinite(q[:, 1])]
        if q.shape[0] < 20:
            return None, "few_points"
        ref, ref_pts = self._reference(k)
        if ref_pts.shape[0] < 20:
            return None, "few_map_points"
        if guess is None:
            guess = se2.between(self.graph.poses[k], self.graph.poses[j])
        if wide is not None:
            self.counters["wide_searches"] = self.counters.get("wide_searches", 0) + 1
            cw = correlative.match(ref_pts, q, guess, wide)
            if cw.score < prm.correlative_min_score:
                return None, "wide_score"
            guess = cw.pose
        res = self.matcher.match(ref, q, guess)
        if wide is not None or not res.ok or res.score < min_score:
            self.counters["correlative"] += 1
            c = correlative.match(ref_pts, q, guess, prm.search)
            if c.score < prm.correlative_min_score:
                return res, "correlative_score"
            res = self.matcher.match(ref, q, c.pose)
        if not res.ok:
            return res, res.reason or "icp_failed"
        if res.score < min_score:
            return res, "score"
        if res.degenerate:
            return res, "degenerate"
        ev = np.linalg.eigvalsh(0.5 * (res.covariance[:2, :2] + res.covariance[:2, :2].T))
        if not np.all(np.isfinite(ev)) or math.sqrt(max(float(ev[-1]), 0.0)) > prm.loop_max_sigma_xy:
            return res, "covariance"
        return res, ""

    def _detect(self, j: int) -> None:
        prm = self.params
        self.pending = [p for p in self.pending if j - p.made <= prm.loop_pending_nodes]
        found = False
        for k in self.candidates(j):
            found = self._try(k, j) or found
        if prm.loop_place.after > 0 and (self.place.active() or self.nodes[j].travel - self._loop_travel >= prm.loop_place.after):
            self._place(j)
        if prm.loop_global_every <= 0 or found:
            return
        for p in [p for p in self.pending if p.wide and p.node_j != j]:
            follow = self._follow(p, j)
            if follow is not None and self._try(follow[0], j, guess=follow[1]):
                return
        if j % prm.loop_global_every == 0:
            wide = replace(prm.search, resolution=max(prm.search.resolution, prm.search_global_resolution),
                           window_xy=max(prm.search.window_xy, prm.search_global_window_xy))
            for k, guess in self.wide_candidates(j):
                if self._try(k, j, guess=guess, wide=wide):
                    return

    def _place(self, j: int) -> None:
        """A step of the place search at node ``j`` (module doc); a hit is verified, then waits for its confirmation."""
        w, X = self.params.loop_submap_nodes, self.graph.pose_array()
        old, _ = self._older(j)
        hit = self.place.step(j, old[old % (2 * w + 1) == w], lambda k: submap_points(self.nodes, X, k, w),
                              lambda q: self.nodes[q].points, X)
        if hit is not None:
            self._try(hit.submap, hit.query, guess=hit.pose, place=True, made=j)

    def _try(self, k: int, j: int, guess: Optional[np.ndarray] = None,
             wide: Optional[correlative.CorrelativeParams] = None, place: bool = False, made: int = -1) -> bool:
        """Verify one candidate and decide (accept, wait for a partner, reject); True unless rejected.
        ``place``: a place search hit (no drift gate, accepted only with another agreeing place hit)."""
        prm = self.params
        self.counters["loops_tried"] += 1
        res, why = self.verify(k, j, guess, wide, prm.loop_place.icp_min_score if place else -1.0)
        if why or res is None:
            return self._reject(why or "no_result")
        z = res.pose
        info = information_from_covariance(res.covariance, (prm.loop_sigma_xy, prm.loop_sigma_xy, prm.loop_sigma_yaw))
        delta = se2.between(self.graph.poses[j], se2.compose(self.graph.poses[k], z))
        if place and math.hypot(delta[0], delta[1]) > prm.loop_place.max_drift * self.graph_distance(k, j):
            return self._reject("place_drift")  # beyond any odometry's drift (a first visit to a look-alike)
        if prm.loop_max_chi2 > 0 and not place:
            near = gate_information(info, self.graph_distance(k, j), prm.drift_xy_per_m, prm.drift_yaw_per_m)
            if float(delta @ near @ delta) > prm.loop_max_chi2:
                return self._reject("drift")
        cand = _Pending(k, j, z, info, delta, made if made >= 0 else j, wide=wide is not None, place=place)
        small = math.hypot(delta[0], delta[1]) <= prm.loop_free_xy and abs(delta[2]) <= prm.loop_free_yaw
        partner = next((p for p in self.pending if p.node_j != j and p.place == place and self._agree(p, cand)), None)
        if (small and wide is None and not place) or partner is not None:
            self._accept(cand)
            if partner is not None:
                self._accept(partner)
                self.pending.remove(partner)
            if place:  # solve at once: the local searches judge the next nodes by the corrected graph
                self.place.reset()
                self._since_opt = max(self._since_opt, prm.optimize_every)
        else:
            self.pending.append(cand)
            self.counters["loops_pending"] = self.counters.get("loops_pending", 0) + 1
        return True

    def wide_candidates(self, j: int) -> List[Tuple[int, np.ndarray]]:
        """Older nodes beyond the local radius but within the wide one, each with the guess that
        node ``j`` stands at it (the graph's relative yaw: drift moves a place by metres, its
        heading by much less), taken in turns along the trajectory (a cursor that moves on with
        each search: by the graph, the nearest is no likelier than any other to be the place)."""
        prm = self.params
        old, d, grow = self._older_nodes(j)
        if old.size == 0:
            return []
        X = self.graph.pose_array()
        near = old[(d >= np.minimum(grow, prm.loop_max_radius)) & (d < np.minimum(grow, prm.loop_global_max_radius))]
        near = near[near % max(1, 2 * prm.loop_submap_nodes + 1) == 0]  # one per submap width
        if near.size == 0:
            return []
        first = int(np.searchsorted(near, self._wide_cursor, side="right")) % near.size
        picked = [int(near[(first + m) % near.size]) for m in range(min(prm.loop_global_candidates, near.size))]
        self._wide_cursor = picked[-1]
        return [(k, np.array([0.0, 0.0, float(se2.wrap(X[j, 2] - X[k, 2]))])) for k in picked]

    def _follow(self, p: _Pending, j: int) -> Optional[Tuple[int, np.ndarray]]:
        """Where pending wide match ``p`` says node ``j`` is: the older node nearest that place and
        the guess of ``j`` from it (None when no older node is within the local radius)."""
        prm = self.params
        X = self.graph.pose_array()
        there = se2.compose(se2.compose(X[p.node_i], p.z), se2.between(X[p.node_j], X[j]))
        old, _ = self._older(j)
        if old.size == 0:
            return None
        d = np.hypot(X[old, 0] - there[0], X[old, 1] - there[1])
        m = int(np.argmin(d))
        if d[m] > prm.loop_radius:
            return None
        k = int(old[m])
        return k, se2.between(X[k], there)

    def graph_distance(self, i: int, j: int) -> float:
        """The travel whose drift the graph's estimate of nodes ``i`` and ``j`` can still carry: the
        shortest path between them, an odometry edge counting its length (plus its scans' doubt, :meth:`add`) and a loop edge that the
        estimate satisfies (``χ²`` by its own information within ``loop_max_chi2``) counting ``loop_sigma_xy /
        drift_xy_per_m`` (the travel whose drift equals a loop's own uncertainty).

        Why not the travel along the chain: once loops tie the graph, two places a long walk apart
        may be known relative to each other to centimetres, and a match that moves one by metres is
        a wrong match (a slide along a corridor), not drift. A loop accepted since the last solve
        (not yet satisfied) does not shorten anything: the estimate does not reflect it yet."""
        prm = self.params
        g = self.graph
        n = len(g.poses)
        ei, ej = np.array(g.ei, dtype=np.int64), np.array(g.ej, dtype=np.int64)
        travel = np.array([nd.drift for nd in self.nodes])
        w = np.abs(travel[ej] - travel[ei]) + 1e-6
        loop = np.array(g.ekind) == LOOP
        if np.any(loop):
            li = np.flatnonzero(loop)
            e = PoseGraph.residuals(g.pose_array(), ei[li], ej[li], np.array(g.ez)[li].reshape(-1, 3))
            c2 = np.einsum("ei,eij,ej->e", e, np.array(g.eo)[li].reshape(-1, 3, 3), e)
            w[li] = np.where(c2 <= prm.loop_max_chi2, prm.loop_sigma_xy / prm.drift_xy_per_m, np.inf)
        keep = np.isfinite(w)
        m = coo_matrix((w[keep], (ei[keep], ej[keep])), shape=(n, n)).tocsr()
        d = float(dijkstra(m, directed=False, indices=i, limit=abs(travel[j] - travel[i]) + 1.0)[j])
        return d if math.isfinite(d) else abs(float(travel[j] - travel[i]))

    def _agree(self, a: _Pending, b: _Pending) -> bool:
        """Two matches imply the same correction (at ``b``'s node, moved along the chain; place hits: their own tolerance)."""
        prm = self.params
        axy, ayaw = (prm.loop_place.agree_xy, prm.loop_place.agree_yaw) if a.place and b.place else (prm.loop_agree_xy, prm.loop_agree_yaw)
        X = self.graph.poses
        # a's correction expressed at b's node: where a says node_j(a) is, carried by the chain to b
        moved = se2.compose(se2.compose(X[a.node_i], a.z), se2.between(X[a.node_j], X[b.node_j]))
        da = se2.between(X[b.node_j], moved)
        d = da - b.delta
        return math.hypot(d[0], d[1]) <= axy and abs(se2.wrap(d[2])) <= ayaw

    def _accept(self, c: _Pending) -> None:
        prm = self.params
        dist = self.nodes[c.node_j].drift - self.nodes[c.node_i].drift
        gate = gate_information(c.info, dist, prm.drift_xy_per_m, prm.drift_yaw_per_m)
        self.graph.add_edge(c.node_i, c.node_j, c.z, c.info, kind=LOOP, gate_information=gate)
        self.counters["loops_accepted"] += 1
        self._dirty = True
        self._loop_travel = max(self._loop_travel, self.nodes[c.node_j].travel)

    def _reject(self, why: str) -> bool:
        """Count a rejection (and why); False, for the caller to return."""
        self.counters["loops_rejected"] += 1
        self.rejected[why] = self.rejected.get(why, 0) + 1
        return False

    # -- output ------------------------------------------------------------------------------------
    def optimize(self, iterations: int = 0, max_seconds: float = 0.0) -> None:
        """Re-optimise the graph (bounded by ``iterations``, default the params', and by
        ``max_seconds`` when > 0)."""
        st = self.graph.optimize(iterations, max_seconds)
        self.solve_seconds.append(st.seconds)
        self.counters["optimizations"] += 1
        self.counters["optimizations_timed_out"] += int(st.timed_out)
        self._since_opt = 0
        self._dirty = False

    def finish(self) -> None:
        """The final solve at the end of a log (``final_iterations``)."""
        if self.graph.loop_count():
            self.optimize(self.params.final_iterations)

    def trajectory(self) -> np.ndarray:
        """Corrected pose of every scan added, in order ``(N, 3)`` (see :meth:`_carried`)."""
        if self.scans is None:
            raise RuntimeError("this LoopCloser keeps no per-scan links (per_scan=False): use correct()")
        if not len(self.scans):
            return np.zeros((0, 3))
        idx, off = self.scans.arrays()
        return self._carried(idx, off, np.array([nd.odom for nd in self.nodes]))

    def correct(self, stamps: np.ndarray, odom_poses: np.ndarray) -> np.ndarray:
        """Corrected poses ``(N, 3)`` of any odom-frame poses stamped ``stamps``: each hangs from the
        newest node not after it (the first node before the first), as :meth:`trajectory` does for
        the scans given to :meth:`add`. For a caller that keeps every pose itself while this closer
        may have seen only some of the scans (a live worker that skips scans when it falls behind)."""
        P = np.asarray(odom_poses, dtype=np.float64).reshape(-1, 3)
        if not self.nodes or P.shape[0] == 0:
            return P.copy()
        ns = np.array([n.stamp for n in self.nodes])
        k = np.clip(np.searchsorted(ns, np.asarray(stamps, dtype=np.float64), side="right") - 1, 0, len(self.nodes) - 1)
        O = np.array([n.odom for n in self.nodes])
        return self._carried(k, se2.between(O[k], P), O)

    def _carried(self, k: np.ndarray, off: np.ndarray, O: np.ndarray) -> np.ndarray:
        """Poses ``off`` (odom-frame offsets from node ``k``) carried into the graph's frame by a
        correction that goes from node ``k``'s to node ``k + 1``'s as the pose progresses from one
        node to the next (progress in the node spacing's own units, ``node_distance`` /
        ``node_angle``). Why not node ``k``'s correction alone: then the correction jumps at every
        node, and a relation that spans a node boundary sees the jump (with the interpolation every
        log's relation error went down a little, mit-csail 0.0301 -> 0.0300 m, aces 0.0443 -> 0.0440).
        Node scans, and scans after the newest node, keep node ``k``'s correction exactly (``O``: the
        nodes' odometry poses, which the caller has built)."""
        prm = self.params
        G = self.graph.pose_array()
        nearest = se2.compose(G[k], off)
        n = len(self.nodes)
        if n < 2:
            return nearest
        k1 = np.minimum(k + 1, n - 1)
        seg = se2.between(O[k], O[k1])
        done = np.maximum(np.hypot(off[:, 0], off[:, 1]) / prm.node_distance, np.abs(off[:, 2]) / prm.node_angle)
        full = np.maximum(np.hypot(seg[:, 0], seg[:, 1]) / prm.node_distance, np.abs(seg[:, 2]) / prm.node_angle)
        w = np.where((k1 > k) & (full > 0.0), np.clip(done / np.where(full > 0.0, full, 1.0), 0.0, 1.0), 0.0)
        C = se2.compose(G, se2.inverse(O))  # map->odom at each node
        Ck = C[k]
        Cw = se2.compose(Ck, se2.between(Ck, C[k1]) * w[:, None])
        blended = se2.compose(Cw, se2.compose(O[k], off))
        return np.where((w > 0.0)[:, None], blended, nearest)

    def node_poses(self) -> np.ndarray:
        return self.graph.pose_array()

    def status(self) -> Dict[str, object]:
        s = self.solve_seconds
        return {
            "counters": {**self.counters, **(self.place.counters if self.params.loop_place.after > 0 else {})},
            "rejected": dict(self.rejected),
            "loop_edges": self.graph.loop_count(),
            "solve_s_max": round(max(s), 4) if s else 0.0,
            "solve_s_total": round(sum(s), 4) if s else 0.0,
            "downweighted": self.graph.last.downweighted,
        }


__all__ = ["LoopCloser", "LoopParams", "Node"]
