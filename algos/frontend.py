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
from typing import Optional, Tuple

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
    #: a refined correlative result farther from the prior than ``doubt_correction_xy`` (or turned
    #: more than ``doubt_correction_yaw``) must explain at least this much of the scan (0 = no such
    #: test; see :func:`prefer_correlative`)
    jump_score: float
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
    #: after such a gap the constant-velocity guess itself is "no motion" too (the pose a rejected
    #: match keeps; the live odometry task zeroes the twist after ``max_scan_gap`` for the same
    #: reason, which ``scout replay`` does not). Why (fr-clinic, laser only, record 5946): after a 13 s
    #: pause of the log the match was rejected and the pose jumped 6 m along the held velocity
    gap_still: bool
    #: recovery (0 = off): after a scan whose match was rejected (its pose is the prior's, coasted
    #: on the constant-velocity model), the next match is always doubted and searched in this wider
    #: window around its guess (the yaw window per rejected scan of the run; see :func:`search_window`)
    recover_window_xy: float
    recover_window_yaw: float
    #: while matches are rejected, the constant-velocity turn rate is multiplied by this per scan (1 =
    #: held). Why (fr-clinic, laser only): the scans of a turn are the ones that fail, and a turn rate
    #: held through 30 failed scans after the robot had stopped turning spun the estimate by 360 deg;
    #: a turn lasts seconds, and the recovery search finds what the fading rate leaves out
    coast_turn_decay: float
    #: corroboration (0 = off): a match explaining fewer than ``min_score`` of its points but at least
    #: ``corroborated_score`` is accepted all the same when the correlative search's best pose (a
    #: search over the whole window, independent of the ICP's start) lies within ``corroborate_xy`` /
    #: ``corroborate_yaw`` of it. See :func:`corroborated`
    corroborated_score: float
    corroborate_xy: float
    corroborate_yaw: float
    #: (with recovery on, the twist of the constant-velocity model after such a run is the mean
    #: motion since the last accepted match: see ``LaserOdometry.update``)


def doubtful(
    res: IcpResult, guess: np.ndarray, pose: np.ndarray, dt: float, prm: FrontEndParams, failed_run: int = 0,
) -> bool:
    """Is the ICP result ``res`` (from ``guess``; ``pose`` is the previous scan's, ``failed_run`` the
    rejected matches just before it) doubtful?"""
    if search_window(dt, failed_run, prm) is not None:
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
    plain: IcpResult, corr: IcpResult, prior: np.ndarray, wide: bool, prm: FrontEndParams,
) -> bool:
    """Does the ICP result refined from the correlative search (``corr``) replace the plain one?

    It must explain the scan better by ``margin``, and by ``margin_per_m`` more for every metre it
    lies farther from the ``prior`` than the plain result. Why the distance term: in a corridor
    (aces has several, two walls and nothing ahead within range) every position along it explains
    the scan alike, so the search's best is anywhere in its window and wins or loses by noise. A
    win by 0.02 that moved the pose 0.28 m back along the corridor was kept, the constant-velocity
    model then carried that jump on as a velocity, and the estimate ended 3 m short. A genuine
    miss of the prior (a fast turn) gains far more than such a margin. In a wider window (``wide``:
    after a gap, where the search is centred on the last pose, or in a recovery, see
    :func:`search_window`) the prior is no position at all, so only ``margin`` applies.

    With ``jump_score``: a result that moved the prior by more than the doubt thresholds must
    also explain at least that much of the scan. Why (fr-clinic, laser only): where a turn into a
    corridor leaves little overlap, the search's best in its window explains a third of the scan
    at a pose 0.5 m and 8 deg off the truth (the robot went straight on), and keeping it both puts a
    keyframe there and makes the next guesses carry the jump on as a velocity; coasting on the
    prior for that scan was right. Not in a wider window either."""
    if not corr.ok:
        return False
    if prm.jump_score > 0.0 and not wide and corr.score < prm.jump_score:
        dj = se2.between(prior, corr.pose)
        if math.hypot(dj[0], dj[1]) > prm.doubt_correction_xy or abs(dj[2]) > prm.doubt_correction_yaw:
            return False
    if not plain.ok:
        return True
    need = prm.margin
    if not wide and prm.margin_per_m > 0.0:
        dc = se2.between(prior, corr.pose)
        dp = se2.between(prior, plain.pose)
        need += prm.margin_per_m * max(0.0, math.hypot(dc[0], dc[1]) - math.hypot(dp[0], dp[1]))
    return corr.score > plain.score + need


def corroborated(res: IcpResult, search_pose: Optional[np.ndarray], prm: FrontEndParams) -> bool:
    """Is the low-scoring match ``res`` corroborated by the correlative search's best pose?

    Why (fr-clinic, laser only: 180 beams a degree apart, 0.7 s between scans, a hospital's people
    and doors): a match explains few of its points wherever the scan looks into what the local map
    has not seen (a turn into a corridor), and the ``min_score`` test rejects it although its pose is
    right: against the ``carmen-slam.toml`` trajectory (0.14 m), of the rejected matches before the
    fifth of a run, those the ICP refined from the search's best to within 0.1 m / 2 deg of that
    pose were right (within 0.05 m / 1 deg) 130 times in 224 and off by more than 0.15 m / 2 deg 16
    times, while the coasting it replaced missed the turn of every one (15-30 deg per run; after five
    failures a keyframe is laid at the coasted pose and the map itself turns). Two estimates that
    start from different places (a discrete search over the window, a local descent) and land on
    the same pose are the evidence a score alone cannot give; a wrong basin found by both stays
    possible, which is why the score still has a floor."""
    if prm.corroborated_score <= 0.0 or search_pose is None or not res.ok or res.score < prm.corroborated_score:
        return False
    d = se2.between(search_pose, res.pose)
    return math.hypot(d[0], d[1]) <= prm.corroborate_xy and abs(d[2]) <= prm.corroborate_yaw


def after_gap(dt: float, prm: FrontEndParams) -> bool:
    """Does a scan interval of ``dt`` s count as a gap (the wide search from the previous pose)?"""
    return prm.gap > 0.0 and dt > prm.gap


def recovering(prm: FrontEndParams) -> bool:
    """Is the recovery after rejected matches on (both ``recover_window_*`` set)?"""
    return prm.recover_window_xy > 0.0 and prm.recover_window_yaw > 0.0


def search_window(dt: float, failed_run: int, prm: FrontEndParams) -> Optional[Tuple[float, float]]:
    """The (xy, yaw) half-widths of a wider search than the normal one, or None.

    After a gap: ``gap_window_*``. After ``failed_run`` > 0 rejected matches, with recovery on:
    ``recover_window_*``. Why (the hospital log, fr-clinic, laser only): scans 0.6 s apart and a
    turn into a corridor leave a few scans with too little overlap for any match; the pose coasts
    on the constant-velocity model through them, and the turn it missed (15-20 deg) is beyond the
    normal window by the time the scans overlap the map again. Searching that wider window once
    the match is possible brings the pose back before a keyframe is laid at the wrong one. The yaw
    window grows by ``recover_window_yaw`` per rejected scan (up to a half turn): the scans fail
    *because* the robot turns (15-20 deg per scan there), so the turn missed grows with the run."""
    if after_gap(dt, prm):
        return prm.gap_window_xy, prm.gap_window_yaw
    if failed_run > 0 and recovering(prm):
        return prm.recover_window_xy, min(math.pi, prm.recover_window_yaw * failed_run)
    return None


class CorrelativeSearch:
    """The search against one local map, its score grid cached until the map changes."""

    def __init__(self, params: FrontEndParams) -> None:
        self.params = params
        self._key: Optional[int] = None
        self._grid: Optional[correlative.ScoreGrid] = None

    def search(
        self, map_points: np.ndarray, key: int, q: np.ndarray, guess: np.ndarray,
        window: Optional[Tuple[float, float]] = None,
    ) -> correlative.CorrelativeResult:
        """Best pose of ``q`` (scan frame) on ``map_points`` (odom frame) around ``guess`` (in the
        (xy, yaw) ``window`` when given, see :func:`search_window`); ``key`` identifies the map (a
        new key rebuilds the grid)."""
        prm = self.params
        s = prm.search
        if self._grid is None or key != self._key:
            margin = max(s.window_xy, prm.gap_window_xy, prm.recover_window_xy) + 1.0
            self._grid = correlative.ScoreGrid(map_points, s.resolution, margin, s.levels)
            self._key = key
        if window is not None:
            s = replace(s, window_xy=window[0], window_yaw=window[1])
        pts = q
        if prm.search_range > 0.0:
            near = np.hypot(q[:, 0], q[:, 1]) < prm.search_range
            if np.count_nonzero(near) >= 10:
                pts = q[near]
        return correlative.match(map_points, pts, guess, s, grid=self._grid)


__all__ = ["CorrelativeSearch", "FrontEndParams", "after_gap", "corroborated", "doubtful", "prefer_correlative", "recovering", "search_window"]
