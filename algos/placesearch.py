"""Place search: "is this node anywhere in the older map?", for a loop closer whose estimate is metres off.

Why (issue 16, the hospital log laser only): the local and wide loop searches look around where
the graph says a node is, within a radius that grows with the travel since. There, the estimate
was 3-9 m / 5-9 deg off at the first revisit (423 m of travel back) and 100-114 m / 5-20 deg off at
the last (800-930 m back): the right submap lay outside every window, or the drift gate refused
the correction, and the wide search's look-alike matches (a wing 16-19 m from the true place) were
the ones accepted. In the shape of Cartographer's global localisation (Hess et al. 2016: a
branch-and-bound correlative match against every submap over the whole rotation range), a pass
matches one query node's scan against every older submap, over +-pi and +-``window_xy`` around
each submap's centre, with the batched multi-resolution branch and bound of :mod:`algos.correlative`.

**Bounded per node.** A pass is spread over several calls: each call matches at most ``submaps``
submaps (one match costs ~8-15 ms at 0.3 m cells, 100 points within 20 m, on this VM), and a new
pass starts when the last one has ended, only after ``after`` m of travel without an accepted loop.

**Strong evidence only.** The hospital has look-alike wings: one scan matched against 100 submaps
scores 0.70-0.75 at wrong places as often as at the right one. So a pass's best is a hit only when
it scores at least ``min_score`` and beats the best match at a distinct place (its implied pose of
the query more than ``distinct_xy`` away, by the graph) by ``margin``; on the hospital log the
right places won by 0.05-0.36 and the wrong bests by 0.01-0.06 (docs/benchmarks.md). A hit is
then confirmed by a second pass from a later node over the first pass's ``contenders`` best submaps
(cheap), which must find a hit too; the caller (:class:`algos.loops.LoopCloser`) verifies both (ICP
refine) and accepts them only when they imply the same correction.

Pure numpy (algos/): the caller hands in the nodes' points and the graph's poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, List, Optional, Sequence, Tuple

import numpy as np

from algos import correlative, se2


@dataclass(frozen=True)
class PlaceParams:
    """No defaults here: they live in ``[slam]`` (runtime/settings/slam.py, ``loop_place_*``)."""

    #: passes run only after this much travel without an accepted loop (m; 0 = place search off)
    after: float
    #: submaps matched per call (the bound per node)
    submaps: int
    resolution: float
    window_xy: float
    levels: int
    max_points: int
    #: query points beyond this range are left out (m): fewer rotation steps (the step is one
    #: cell at the farthest point)
    max_range: float
    min_score: float
    margin: float
    distinct_xy: float
    #: the confirming pass searches this many of the first pass's best submaps (and the hit's neighbours) ...
    contenders: int
    #: ... from the node this many nodes after the hit's query (or the newest, if sooner)
    confirm_nodes: int
    #: a hit's ICP refine (the caller's verification) explains at least this fraction of the scan
    icp_min_score: float
    #: two hits agree when their corrections differ by at most this (m, rad)
    agree_xy: float
    agree_yaw: float
    #: a hit's correction is at most this per metre between its nodes through the graph (the
    #: caller's gate): a far looser law than the drift gate's, but a first visit to a look-alike
    #: place (a corridor 17 m along, after 17 m) is beyond any odometry's drift
    max_drift: float


@dataclass
class PlaceHit:
    """A pass's distinctive best: the query node's pose in the submap centre's frame."""

    query: int
    submap: int
    pose: np.ndarray
    score: float
    margin: float
    #: from a confirming pass (the second, independent match)
    confirming: bool


@dataclass
class _Pass:
    query: int
    todo: List[int]
    confirming: bool
    #: per submap matched: (score, submap, pose of the query in its frame)
    found: List[Tuple[float, int, np.ndarray]] = field(default_factory=list)


class PlaceSearch:
    """One pass at a time; :meth:`step` at each loop search of a node (see the module doc)."""

    def __init__(self, params: PlaceParams) -> None:
        self.params = params
        self.search = correlative.CorrelativeParams(resolution=params.resolution, window_xy=params.window_xy,
                                                    window_yaw=math.pi, levels=params.levels, max_points=params.max_points)
        self._pass: Optional[_Pass] = None
        self._confirm: List[int] = []  # the contenders for the next (confirming) pass
        self._confirm_query = -1  # ... and its query node
        self.counters = {"place_passes": 0, "place_matches": 0, "place_hits": 0}

    def active(self) -> bool:
        return self._pass is not None

    def reset(self) -> None:
        """Drop the pass in progress and any confirmation due (a loop was accepted meanwhile)."""
        self._pass, self._confirm = None, []

    def step(self, j: int, centres: np.ndarray, submap_points: Callable[[int], np.ndarray],
             query_points: Callable[[int], np.ndarray], poses: np.ndarray) -> Optional[PlaceHit]:
        """At node ``j``: start a pass when none is running (query ``j``, over ``centres``, the older
        submap centres, or over the contenders a hit left), match up to ``submaps`` submaps, and at
        the end of the pass return its hit, if any. ``submap_points(k)``: submap ``k``'s points in
        node ``k``'s frame; ``query_points(j)``: node ``j``'s scan points (body frame); ``poses``:
        the graph's node poses (to tell distinct places apart)."""
        prm = self.params
        if self._pass is None:
            confirming = bool(self._confirm)
            query = min(j, self._confirm_query) if confirming else j
            todo = [int(k) for k in centres]
            todo = [k for k in self._confirm if k in set(todo)] if confirming else todo
            self._confirm = []
            if not todo:
                return None
            self._pass = _Pass(query, todo, confirming)
            self.counters["place_passes"] += 1
        p = self._pass
        q = np.asarray(query_points(p.query), dtype=np.float64)
        q = q[np.isfinite(q[:, 0]) & np.isfinite(q[:, 1])]
        q = q[np.hypot(q[:, 0], q[:, 1]) <= prm.max_range]
        for _ in range(min(prm.submaps, len(p.todo))):
            k = p.todo.pop(0)
            ref = submap_points(k)
            if ref.shape[0] < 20 or q.shape[0] < 20:
                continue
            c = correlative.match(ref, q, np.zeros(3), self.search)
            self.counters["place_matches"] += 1
            p.found.append((c.score, k, c.pose))
        if p.todo:
            return None
        self._pass = None
        return self._judge(p, poses)

    def _judge(self, p: _Pass, poses: np.ndarray) -> Optional[PlaceHit]:
        """The pass's best, if it scores ``min_score`` and beats the best at a distinct place by ``margin``."""
        prm = self.params
        if not p.found:
            return None
        found = sorted(p.found, key=lambda f: -f[0])
        score, k, pose = found[0]
        at = se2.compose(poses[k], pose)
        rival = 0.0
        for s, m, pm in found[1:]:
            there = se2.compose(poses[m], pm)
            if math.hypot(there[0] - at[0], there[1] - at[1]) > prm.distinct_xy:
                rival = s
                break
        if score < prm.min_score or score - rival < prm.margin:
            return None
        self.counters["place_hits"] += 1
        if not p.confirming:
            # the hit's neighbours too: the confirming query is further along, maybe in the next submap
            step = int(np.min(np.diff(sorted({f[1] for f in found})))) if len(found) > 1 else 1
            self._confirm = sorted({f[1] for f in found[: prm.contenders]} | {k - step, k + step})
            self._confirm_query = p.query + prm.confirm_nodes
        return PlaceHit(p.query, k, np.asarray(pose, dtype=np.float64), float(score), float(score - rival), p.confirming)


def submap_points(nodes: Sequence[Any], poses: np.ndarray, k: int, half: int) -> np.ndarray:
    """Submap ``k``: the points of nodes ``k - half .. k + half`` (each with ``.points``, body frame,
    NaN rows allowed, empty when forgotten) in node ``k``'s frame by the graph ``poses``. Points
    only: the place search needs no matcher tables (building them for every submap of a pass would
    also evict the local search's from their cache)."""
    out = []
    for m in range(max(0, k - half), min(len(nodes) - 1, k + half) + 1):
        p = np.asarray(nodes[m].points, dtype=np.float64)
        p = p[np.isfinite(p[:, 0]) & np.isfinite(p[:, 1])] if p.shape[0] else p.reshape(0, 2)
        if p.shape[0]:
            out.append(se2.transform_points(se2.between(poses[k], poses[m]), p))
    return np.concatenate(out) if out else np.zeros((0, 2))


__all__ = ["PlaceHit", "PlaceParams", "PlaceSearch", "submap_points"]
