"""A robust front end for laser-only odometry: a correlative search when the ICP fit is doubtful.

Why (issue 16, item 3): without wheel odometry every first guess comes from the constant-velocity
model. At the start of a fast turn that model is wrong by as much as the turn itself (the robot was
driving straight a moment ago), and ICP, a local method, converges to whatever minimum is nearest:
a wall one slot over, a corridor rotated by a few degrees. A few such matches per log are most of
the laser-only error on the CARMEN benchmark (aces 2.66 m, fr079 2.89 m mean relation error).

What: after ICP, a *doubt test* (the match failed, explains few of its points, is degenerate, moved
the guess far, or the guess or the result turn faster than a threshold, or the scan follows a gap
in the log: aces has one of 3 s, across which the robot turned by some 80 deg). When it fires, the
multi-resolution correlative matcher (:mod:`algos.correlative`) searches a window around the prior
(± ``window_xy``, ± ``window_yaw``) against the local keyframe map's points, exhaustively in
effect, and ICP refines its best pose. Whichever of the two ICP results explains the scan better
(the ICP score: fraction of points within ``score_distance`` of a line) is kept; the correlative one
must win by ``margin``, so a tie keeps the plain match.

The score grid of the local map is built once per map (the map changes at keyframes, the doubt
test fires far more rarely), so a search costs the rotations of the scan and the bounded lookups.

Pure numpy (algos/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from algos import correlative, se2
from algos.icp import IcpResult


@dataclass(frozen=True)
class FrontEndParams:
    """No defaults here: they live in the ``[odometry]`` settings (``frontend_*``)."""

    #: off = the odometry is exactly the plain ICP one
    enabled: bool
    #: doubt when the match explains fewer of its points than this (0..1) ...
    doubt_score: float
    #: ... or moved its first guess farther than this (m) / turned it more than this (rad) ...
    doubt_correction_xy: float
    doubt_correction_yaw: float
    #: ... or the guess or the result turns faster than this (rad/s; 0 = not a reason) ...
    doubt_turn_rate: float
    #: ... or is degenerate (when this is True)
    doubt_degenerate: bool
    #: the correlative ICP result replaces the plain one only when its score is this much higher ...
    margin: float
    #: ... plus this per metre it lies farther from the prior than the plain result does (see
    #: :func:`prefer_correlative`: in a corridor every position along it scores alike)
    margin_per_m: float
    #: the correlative search's best must score at least this (grid score, 0..1) to be refined
    min_search_score: float
    #: only scan points nearer than this (m) enter the search (0 = all): far points make the yaw
    #: step tiny (one cell at the farthest point) and so the search slow, and add little
    search_range: float
    #: the search window and grid (see :class:`algos.correlative.CorrelativeParams`)
    search: correlative.CorrelativeParams
    #: after a gap between scans longer than this (s; 0 = no special case) every match is doubtful
    #: and the search is centred on the previous pose ("no motion": the constant-velocity model
    #: extrapolated over seconds is anywhere) with the wider ``gap_window_xy`` / ``gap_window_yaw``
    gap: float
    gap_window_xy: float
    gap_window_yaw: float


def doubtful(res: IcpResult, guess: np.ndarray, pose: np.ndarray, dt: float, prm: FrontEndParams) -> bool:
    """Is the ICP result ``res`` (from ``guess``; ``pose`` is the previous scan's) doubtful?"""
    if after_gap(dt, prm):
        return True
    if not res.ok or res.score < prm.doubt_score:
        return True
    if prm.doubt_degenerate and res.degenerate:
        return True
    d = se2.between(guess, res.pose)
    if math.hypot(d[0], d[1]) > prm.doubt_correction_xy or abs(d[2]) > prm.doubt_correction_yaw:
        return True
    if prm.doubt_turn_rate > 0.0 and dt > 0.0:
        turn = max(abs(float(se2.between(pose, guess)[2])), abs(float(se2.between(pose, res.pose)[2])))
        if turn / dt > prm.doubt_turn_rate:
            return True
    return False


def prefer_correlative(
    plain: IcpResult, corr: IcpResult, prior: np.ndarray, gap: bool, prm: FrontEndParams,
) -> bool:
    """Does the ICP result refined from the correlative search (``corr``) replace the plain one?

    It must explain the scan better by ``margin``, and by ``margin_per_m`` more for every metre it
    lies farther from the ``prior`` than the plain result. Why the distance term: in a corridor
    (aces has several, two walls and nothing ahead within range) every position along it explains
    the scan alike, so the search's best is anywhere in its window and wins or loses by noise. A
    win by 0.02 that moved the pose 0.28 m back along the corridor was kept, the constant-velocity
    model then carried that jump on as a velocity, and the estimate ended 3 m short. A genuine
    miss of the prior (a fast turn) gains far more than such a margin. After a gap the prior is
    no position at all (the search is centred on the last pose), so only ``margin`` applies."""
    if not corr.ok:
        return False
    if not plain.ok:
        return True
    need = prm.margin
    if not gap and prm.margin_per_m > 0.0:
        dc = se2.between(prior, corr.pose)
        dp = se2.between(prior, plain.pose)
        need += prm.margin_per_m * max(0.0, math.hypot(dc[0], dc[1]) - math.hypot(dp[0], dp[1]))
    return corr.score > plain.score + need


def after_gap(dt: float, prm: FrontEndParams) -> bool:
    """Does a scan interval of ``dt`` s count as a gap (the wide search from the previous pose)?"""
    return prm.gap > 0.0 and dt > prm.gap


class CorrelativeSearch:
    """The search against one local map, its score grid cached until the map changes."""

    def __init__(self, params: FrontEndParams) -> None:
        self.params = params
        self._key: Optional[int] = None
        self._grid: Optional[correlative.ScoreGrid] = None

    def search(
        self, map_points: np.ndarray, key: int, q: np.ndarray, guess: np.ndarray, gap: bool = False,
    ) -> correlative.CorrelativeResult:
        """Best pose of ``q`` (scan frame) on ``map_points`` (odom frame) around ``guess`` (the gap
        window when ``gap``); ``key`` identifies the map (a new key rebuilds the grid)."""
        prm = self.params
        s = prm.search
        if self._grid is None or key != self._key:
            margin = max(s.window_xy, prm.gap_window_xy) + 1.0
            self._grid = correlative.ScoreGrid(map_points, s.resolution, margin, s.levels)
            self._key = key
        if gap:
            s = replace(s, window_xy=prm.gap_window_xy, window_yaw=prm.gap_window_yaw)
        pts = q
        if prm.search_range > 0.0:
            near = np.hypot(q[:, 0], q[:, 1]) < prm.search_range
            if np.count_nonzero(near) >= 10:
                pts = q[near]
        return correlative.match(map_points, pts, guess, s, grid=self._grid)


__all__ = ["CorrelativeSearch", "FrontEndParams", "after_gap", "doubtful", "prefer_correlative"]
