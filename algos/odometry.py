"""2D LiDAR odometry: PL-ICP of each scan against a local map of recent keyframes.

Why scan-to-submap: matching each scan to the previous one alone lets every match's small error
accumulate (CSM frame-to-frame drifts ~1 m on the benchmark logs). Here a scan becomes a *keyframe*
only after the robot moved ``keyframe_distance`` or turned ``keyframe_angle`` since the last one (or
after ``keyframe_scans`` scans), and each scan is matched against the union of the last
``submap_keyframes`` keyframes. While the robot stays within that map, successive estimates are all
tied to the same keyframes, so the error grows per keyframe, not per scan.

Revisits (``revisit_keyframes`` > 0): keyframes that leave the recent window are archived (one per
place and heading). When a new keyframe is about to be added near archived keyframes older than
``revisit_min_age`` scans, the scan is first matched against those alone; a good, non-degenerate match
moves the pose and the whole recent window rigidly onto the old map, and the map then holds both.
This is not loop closure (nothing before the revisit is corrected), but every later pose is tied to
the first visit of the place, so relations between the two visits stop carrying the drift in between.

With a SLAM back end (:meth:`LaserOdometry.set_map_odom`) the archive is kept in its map frame: keyed
by a pose drifting metres per lap, every lap was "new places" (issue 16: 81 -> 742 keyframes).

Per keyframe the expensive part (segments, fitted normals, transform into the odom frame) is done
once, when it is added; a submap change is then a concatenation and one kd-tree build.

Priors for the first guess, in order of preference (each optional, chosen by the caller):
wheel odometry's motion since the previous scan, the IMU's rotation (with the translation of the
constant-velocity model), or the constant-velocity model alone (the last estimated twist held for
the new interval). A match that fails (too few correspondences, too large a correction) keeps the
prior's pose, and the failure is counted.

Pure numpy/scipy (algos/): no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from typing import Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np

from algos import se2
from algos.frontend import (
    CorrelativeSearch, after_gap, corroborated, doubtful, prefer_correlative, recovering, search_window,
)
from algos.icp import IcpResult, Matcher
from algos.icp_reference import Reference
from algos.icp_table import build_table, transform_table
from algos.odometry_params import OdometryParams
from algos.rowmirror import ArchiveRows


@dataclass
class Keyframe:
    """A scan kept in the local map: its pose, stamp and reference table (odom frame)."""

    stamp: float
    pose: np.ndarray
    table: np.ndarray
    index: int


@dataclass
class OdometryEstimate:
    """The result for one scan: pose in odom, body twist, covariance (x, y, yaw), match details."""

    stamp: float
    pose: np.ndarray
    twist: np.ndarray
    covariance: np.ndarray
    keyframe: bool
    matched: bool
    degenerate: Tuple[str, ...]
    iterations: int
    inliers: int
    rms: float
    prior: str
    reason: str = ""


def _moved(kf: Keyframe, c: np.ndarray) -> Keyframe:
    return Keyframe(kf.stamp, se2.compose(c, kf.pose), transform_table(kf.table, c), kf.index)


class LaserOdometry:
    """Stateful odometry; feed scans in time order with :meth:`update`."""

    def __init__(self, params: OdometryParams, initial_pose: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.params = params
        self.matcher = Matcher(self.params.icp, remember_last=True)
        self.pose = np.array([float(v) for v in initial_pose])
        self.twist = np.zeros(3)  # body-frame (vx, vy, w) of the last interval
        self.stamp: Optional[float] = None
        self.keyframes: Deque[Keyframe] = deque()
        self.reference: Optional[Reference] = None
        self._since_keyframe = 0
        self._failed_run = 0
        self._last_match: Optional[Tuple[float, np.ndarray]] = None  # (stamp, pose) of the last accepted match
        self.archive: List[Keyframe] = []
        self._arch_rows = ArchiveRows()  # the archive's poses and indices, as arrays
        self._rev_key: Tuple[int, ...] = ()
        self._rev_ref: Optional[Reference] = None
        self._rev_ok = False
        self._kf_since_revisit = 0
        self._since_rebuild = 0
        self._snapped = False
        self._ref_rev = False
        #: the back end's map->odom (None: no back end, the archive is in odom); see set_map_odom
        self.map_odom: Optional[np.ndarray] = None
        self._map_epoch = 0  # bumped when map_odom changes (the revisit reference follows it)
        self.snap_matcher = Matcher(replace(self.params.icp, degeneracy_threshold=self.params.revisit_degeneracy))
        #: one iteration from a pose: its score is that pose's (the residuals precede the step)
        self.score_matcher = Matcher(replace(self.params.icp, max_iterations=1, degeneracy_threshold=0.0))
        self.searcher = CorrelativeSearch(self.params.frontend)
        self._map_version = 0  # bumped when self.reference changes (the search's grid follows it)
        self._search_pose: Optional[np.ndarray] = None  # the correlative search's best for this scan
        self._odom_anchor: Optional[Tuple[np.ndarray, np.ndarray]] = None  # (odometry pose, estimate)
        self.scans = 0
        self.counters: Dict[str, int] = {"scans": 0, "matched": 0, "failed": 0, "keyframes": 0, "degenerate": 0}
        if self.params.frontend.enabled:
            self.counters.update(frontend_doubts=0, frontend_searches=0, frontend_kept=0)
        self.fail_reasons: Dict[str, int] = {}
        #: (guess name, score, ok) of every match tried for the last scan (diagnostics).
        self.last_hypotheses: List[Tuple[str, float, bool, str]] = []

    def reset(self, pose: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Forget the map and the motion (e.g. after a time jump)."""
        self.__init__(self.params, pose)  # type: ignore[misc]

    # -- the step --------------------------------------------------------------------------------
    def predict(
        self,
        stamp: float,
        odom_pose: Optional[Sequence[float]] = None,
        prior_rotation: Optional[float] = None,
    ) -> List[Tuple[np.ndarray, str]]:
        """First guesses for a scan at ``stamp``, preferred first.

        ``odom_pose`` is the wheel odometry's absolute pose at the scan. Its guess is the estimate at
        the last scan whose odometry *changed*, moved by the odometry's motion since then: logged
        odometry is often sampled slower than the laser, so it repeats a value for a few scans and
        then jumps by several intervals' motion at once (MIT CSAIL); anchoring on the last fresh
        value uses each jump whole. While the value repeats, the odometry's guess is "no motion"
        (a standing robot), and the constant-velocity motion (with ``prior_rotation``, the IMU's
        yaw change since the previous scan, replacing its rotation when given) is the alternative
        for odometry that is merely late. Without odometry, constant velocity is the guess."""
        if self.stamp is None:
            return [(self.pose.copy(), "none")]
        out: List[Tuple[np.ndarray, str]] = []
        dt = stamp - self.stamp
        if odom_pose is not None and self._odom_anchor is not None:
            o = np.asarray(odom_pose, dtype=np.float64)
            o_anchor, e_anchor = self._odom_anchor
            moved = not np.array_equal(o, o_anchor)
            g = se2.compose(e_anchor, se2.between(o_anchor, o)) if moved else self.pose.copy()
            out.append((g, "odometry"))
        fe = self.params.frontend
        still = fe.enabled and fe.gap_still and after_gap(dt, fe)  # see FrontEndParams.gap_still
        cv = se2.exp(self.twist * dt) if dt > 0 and not still else np.zeros(3)
        if prior_rotation is not None:
            cv = np.array([cv[0], cv[1], float(prior_rotation)])
            out.append((se2.compose(self.pose, cv), "imu"))
        else:
            out.append((se2.compose(self.pose, cv), "constant_velocity"))
        return out

    def _bounded(self, twist: np.ndarray) -> np.ndarray:
        """``twist`` (vx, vy, wz) within ``max_speed`` / ``max_turn_rate`` (counted when capped)."""
        prm = self.params
        v = math.hypot(float(twist[0]), float(twist[1]))
        capped = False
        if prm.max_speed > 0.0 and v > prm.max_speed:
            twist = np.array([twist[0] * prm.max_speed / v, twist[1] * prm.max_speed / v, twist[2]])
            capped = True
        if prm.max_turn_rate > 0.0 and abs(float(twist[2])) > prm.max_turn_rate:
            twist = np.array([twist[0], twist[1], math.copysign(prm.max_turn_rate, float(twist[2]))])
            capped = True
        if capped:
            self.counters["twist_capped"] = self.counters.get("twist_capped", 0) + 1
        return twist

    def _twist_anchor(self, matched: bool) -> Tuple[float, np.ndarray]:
        """(stamp, pose) the new twist is measured from: the previous scan's; with the front end's
        recovery on, a match after rejected ones measures from the last accepted match. Why: the
        rejected scans' poses are the prior's, so the last interval would hold the whole correction
        of the coasted run, and the next guess would turn (or move) by it once more."""
        assert self.stamp is not None
        fe = self.params.frontend
        if matched and self._failed_run > 0 and self._last_match is not None and fe.enabled and recovering(fe):
            return self._last_match
        return self.stamp, self.pose

    def _distinct(self, a: np.ndarray, b: np.ndarray) -> bool:
        prm = self.params
        d = se2.between(a, b)
        return math.hypot(d[0], d[1]) > prm.hypothesis_distance or abs(d[2]) > prm.hypothesis_angle

    def _prior_info(self, guess: np.ndarray, name: str) -> Optional[np.ndarray]:
        """Information of a guess in the matcher's units (see :meth:`Matcher.match`)."""
        prm = self.params
        d = se2.between(self.pose, guess)
        if name == "odometry":
            sxy = prm.odom_sigma_xy + prm.odom_sigma_xy_rel * math.hypot(d[0], d[1])
            syaw = prm.odom_sigma_yaw + prm.odom_sigma_yaw_rel * abs(d[2])
        elif name in ("constant_velocity", "imu"):
            sxy = prm.cv_sigma_xy
            syaw = prm.cv_sigma_yaw
        else:
            return None
        if sxy <= 0.0 or syaw <= 0.0:
            return None
        s2 = prm.icp.sigma * prm.icp.sigma
        return np.diag([s2 / (sxy * sxy), s2 / (sxy * sxy), s2 / (syaw * syaw)])

    def _match(self, q: np.ndarray, guesses: List[Tuple[np.ndarray, str]]) -> Tuple[IcpResult, str, int]:
        """Match from the preferred guess; when other guesses disagree with it, or its match explains
        few points, match from those too (and from "no motion" when every score is poor) and keep
        the best-scoring result. Returns (result, prior name, matches run)."""
        prm = self.params
        ref = self.reference
        assert ref is not None
        g0, name0 = guesses[0]
        best = self.matcher.match(ref, q, g0, prior_information=self._prior_info(g0, name0))
        best_name = name0
        runs = 1
        self.last_hypotheses = [(name0, best.score, best.ok, best.reason)]
        if prm.hypothesis_retry_score <= 0.0:
            return best, best_name, runs
        alts = [(g, n) for g, n in guesses[1:] if self._distinct(g0, g)]
        if not alts and best.ok and best.score >= prm.hypothesis_retry_score:
            return best, best_name, runs
        if best.score < prm.hypothesis_retry_score:
            still = (self.pose.copy(), "still")
            if all(self._distinct(g, still[0]) for g, _ in guesses):
                alts.append(still)
        for g, n in alts:
            r = self.matcher.match(ref, q, g, prior_information=self._prior_info(g, n))
            runs += 1
            self.last_hypotheses.append((n, r.score, r.ok, r.reason))
            if r.ok and (not best.ok or r.score > best.score + prm.hypothesis_margin):
                best, best_name = r, n
        return best, best_name, runs

    def _front_end(
        self, q: np.ndarray, res: IcpResult, prior: str, runs: int, guess: np.ndarray, stamp: float,
    ) -> Tuple[IcpResult, str, int]:
        """When the ICP result is doubtful (:func:`algos.frontend.doubtful`), search the window around
        the prior correlatively, refine the best pose by ICP, and keep it when it explains the scan
        better by ``frontend.margin`` (counted: doubts, searches refined, results kept)."""
        fe = self.params.frontend
        dt = stamp - self.stamp if self.stamp is not None else 0.0
        if not doubtful(res, guess, self.pose, dt, fe, self._failed_run):
            return res, prior, runs
        self.counters["frontend_doubts"] += 1
        ref = self.reference
        assert ref is not None
        gap = after_gap(dt, fe)
        window = search_window(dt, self._failed_run, fe)
        if window is not None and not gap:
            self.counters["frontend_recoveries"] = self.counters.get("frontend_recoveries", 0) + 1
        c = self.searcher.search(ref.points, self._map_version, q, self.pose if gap else guess, window)
        if c.score < fe.min_search_score:
            return res, prior, runs
        self._search_pose = np.asarray(c.pose, dtype=np.float64)
        self.counters["frontend_searches"] += 1
        r = self.matcher.match(ref, q, c.pose)
        runs += 1
        self.last_hypotheses.append(("correlative", r.score, r.ok, r.reason))
        if prefer_correlative(res, r, guess, window is not None, fe):
            self.counters["frontend_kept"] += 1
            return r, "correlative", runs
        return res, prior, runs

    def _accept(self, res: IcpResult) -> IcpResult:
        """A match that explains too few of its points is not trusted (the prior is kept), unless the
        front end's correlative search corroborates it (:func:`algos.frontend.corroborated`)."""
        if res.ok and res.score < self.params.min_score:
            if self.params.frontend.enabled and corroborated(res, self._search_pose, self.params.frontend):
                self.counters["frontend_corroborated"] = self.counters.get("frontend_corroborated", 0) + 1
                return res
            res.ok = False
            res.reason = "low_score"
        return res

    def update(
        self,
        stamp: float,
        points: np.ndarray,
        odom_pose: Optional[Sequence[float]] = None,
        prior_rotation: Optional[float] = None,
    ) -> OdometryEstimate:
        """Process one scan: ``points`` (N, 2) ordered by beam, in the body frame, already deskewed,
        NaN rows for beams without a usable return; ``odom_pose`` / ``prior_rotation`` as in
        :meth:`predict`."""
        prm = self.params
        pts_all = np.asarray(points, dtype=np.float64)
        fin = np.isfinite(pts_all[:, 0]) & np.isfinite(pts_all[:, 1])
        guesses = self.predict(stamp, odom_pose, prior_rotation)
        guess, prior = guesses[0]
        self.counters["scans"] += 1
        res: Optional[IcpResult] = None
        q = None
        if self.reference is None:
            pose = guess
            cov = np.diag([1e-6, 1e-6, 1e-6]) if self.stamp is None else np.diag([1e2, 1e2, 1e2])
            matched = self.stamp is None
            reason = "" if matched else "no_map"
        else:
            q = pts_all[fin]
            stride = prm.match_stride
            if prm.max_match_points > 0 and q.shape[0] > prm.max_match_points * stride:
                stride = -(-q.shape[0] // prm.max_match_points)
            if stride > 1:
                q = q[::stride]
            res, prior, runs = self._match(q, guesses)
            self._search_pose = None
            if prm.frontend.enabled:
                res, prior, runs = self._front_end(q, res, prior, runs, guess, stamp)
            res = self._accept(res)
            self.counters["matches_run"] = self.counters.get("matches_run", 0) + runs
            if res.ok:
                pose = res.pose
                cov = res.covariance
                self.counters["matched"] += 1
                if res.degenerate:
                    self.counters["degenerate"] += 1
                matched = True
                reason = ""
            else:
                pose = guess
                cov = np.diag([1e2, 1e2, 1e2])
                self.counters["failed"] += 1
                self.fail_reasons[res.reason] = self.fail_reasons.get(res.reason, 0) + 1
                matched = False
                reason = res.reason
        if self.stamp is not None:
            a_stamp, a_pose = self._twist_anchor(matched)
            dt = stamp - a_stamp
            if dt >= max(prm.min_twist_dt, 1e-6):
                self.twist = self._bounded(se2.log(se2.between(a_pose, pose)) / dt)
            if not matched and prm.frontend.enabled and prm.frontend.coast_turn_decay < 1.0:
                # a coasted turn fades (see FrontEndParams.coast_turn_decay)
                self.twist = np.array([self.twist[0], self.twist[1], self.twist[2] * prm.frontend.coast_turn_decay])
        self.pose = np.asarray(pose, dtype=np.float64)
        self.stamp = stamp
        if matched:
            self._last_match = (stamp, self.pose.copy())
        if odom_pose is not None:
            o = np.asarray(odom_pose, dtype=np.float64)
            if self._odom_anchor is None or not np.array_equal(o, self._odom_anchor[0]):
                self._odom_anchor = (o.copy(), self.pose.copy())
        self._failed_run = 0 if matched else self._failed_run + 1
        is_kf = self._maybe_keyframe(stamp, pts_all, matched, q)
        self.scans += 1
        return OdometryEstimate(
            stamp=stamp,
            pose=self.pose.copy(),
            twist=self.twist.copy(),
            covariance=cov,
            keyframe=is_kf,
            matched=matched,
            degenerate=res.degenerate if res is not None else (),
            iterations=res.iterations if res is not None else 0,
            inliers=res.inliers if res is not None else 0,
            rms=res.rms if res is not None else math.nan,
            prior=prior,
            reason=reason,
        )

    # -- revisits --------------------------------------------------------------------------------
    def archive_bytes(self) -> int:
        """Bytes held by the archived keyframes' tables: the part of memory that follows the
        estimated map (issue 10). Iterates a copy, so a status reader on another thread is safe."""
        return int(sum(k.table.nbytes for k in list(self.archive)))

    def _archive(self, kf: Keyframe) -> None:
        """Keep a keyframe that left the recent window when revisits are on and no archived one
        already covers its place and heading (``revisit_spacing`` / ``revisit_angle``)."""
        prm = self.params
        if prm.revisit_keyframes <= 0:
            return
        if self.map_odom is not None:  # archived at its place in the back end's map frame
            kf = _moved(kf, self.map_odom)
        if len(self._arch_rows):
            p = self._arch_rows.arrays()[0]
            d2 = (p[:, 0] - kf.pose[0]) ** 2 + (p[:, 1] - kf.pose[1]) ** 2
            near = d2 < prm.revisit_spacing * prm.revisit_spacing
            if np.any(near):
                dth = np.abs((p[near, 2] - kf.pose[2] + math.pi) % (2 * math.pi) - math.pi)
                if np.any(dth < prm.revisit_angle):
                    return
        self.archive.append(kf)
        self._arch_rows.append(kf.pose, kf.index)
        while len(self.archive) > prm.revisit_max_archive:
            self.archive.pop(0)
            self._arch_rows.popleft()

    def _revisit(self) -> List[Keyframe]:
        """Archived keyframes near the current pose (nearest first, at most ``revisit_keyframes``)."""
        prm = self.params
        if prm.revisit_keyframes <= 0 or not self.archive:
            return []
        p, arch_idx = self._arch_rows.arrays()
        here = self.pose if self.map_odom is None else se2.compose(self.map_odom, self.pose)
        d2 = (p[:, 0] - here[0]) ** 2 + (p[:, 1] - here[1]) ** 2
        old = arch_idx <= self.scans - prm.revisit_min_age
        idx = np.flatnonzero((d2 < prm.revisit_radius * prm.revisit_radius) & old)
        if idx.size == 0:
            return []
        idx = idx[np.argsort(d2[idx], kind="stable")][: prm.revisit_keyframes]
        self.counters["revisit_keyframes"] = self.counters.get("revisit_keyframes", 0) + int(idx.size)
        return [self.archive[int(i)] for i in idx]

    def _snap(self, revisit: List[Keyframe], q: np.ndarray) -> None:
        """Match the scan against the archived keyframes near it alone; when that match is good,
        move the pose and the recent window rigidly onto the old map.

        Why rigid: the recent keyframes agree with each other and with the scan (they were matched
        in sequence); what separates them from the old map is the drift accumulated since the place
        was last seen, which is one rigid motion at this scale. Moving them with the pose keeps the
        local map consistent and makes it agree with the old one, so the union is then used as the
        map and the estimate stays tied to the first visit (long-range relations stop drifting)."""
        prm = self.params
        key = (self._map_epoch,) + tuple(k.index for k in revisit)
        self._kf_since_revisit += 1
        if self._rev_key and self._kf_since_revisit < prm.revisit_every:
            return  # tried a moment ago: the places are nearly the same
        self._kf_since_revisit = 0
        if key != self._rev_key or self._rev_ref is None:
            self._rev_ref = Reference.from_tables(self._odom_tables(revisit))
            self._rev_key = key
        res = self.snap_matcher.match(self._rev_ref, q, self.pose)
        self.counters["revisit_tries"] = self.counters.get("revisit_tries", 0) + 1
        if not res.ok or res.score < prm.revisit_min_score or res.degenerate:
            self._rev_ok = False
            return
        self._rev_ok = True
        corr = se2.compose(res.pose, se2.inverse(self.pose))  # world-frame correction: new = corr ∘ old
        if math.hypot(corr[0], corr[1]) < 1e-4 and abs(corr[2]) < 1e-5:
            return
        if prm.revisit_gain_check and (
            math.hypot(corr[0], corr[1]) > prm.revisit_free_correction or abs(corr[2]) > prm.revisit_free_angle
        ):
            now = self.score_matcher.match(self._rev_ref, q, self.pose)
            if res.score < now.score + prm.revisit_min_gain:
                self.counters["revisit_refused"] = self.counters.get("revisit_refused", 0) + 1
                return
        self.counters["revisit_snaps"] = self.counters.get("revisit_snaps", 0) + 1
        self._snapped = True
        self.pose = np.asarray(res.pose, dtype=np.float64)
        # one transform of the window's tables end to end (elementwise: the same values as one
        # per table, at a fraction of the calls), then each keyframe's rows as its own array
        moved = transform_table(np.concatenate([k.table for k in self.keyframes]), corr) if self.keyframes else None
        at = 0
        for k in self.keyframes:
            k.pose = se2.compose(corr, k.pose)
            n = k.table.shape[0]
            k.table = moved[at:at + n].copy()  # type: ignore[index]  (not None while there are keyframes)
            at += n
        if self._odom_anchor is not None:
            o, e = self._odom_anchor
            self._odom_anchor = (o, se2.compose(corr, e))

    def set_map_odom(self, correction: Optional[Sequence[float]]) -> None:
        """The back end's map->odom ``(x, y, yaw)`` after a solve (None: its graph is gone). Call between
        scans. The pose stays continuous in odom (the graph's odometry edges); only the revisit memory
        follows the graph: the archive counts as map-frame from the start (a graph's first node is at
        its odom pose, solves keep first visits in place) and goes back to odom on None."""
        if correction is None and self.map_odom is not None:
            self.archive = [_moved(k, se2.inverse(self.map_odom)) for k in self.archive]
            self._arch_rows.set_poses(np.array([k.pose for k in self.archive]))
        self.map_odom = None if correction is None else np.asarray(correction, dtype=np.float64).reshape(3).copy()
        self._map_epoch += 1
        self._rev_ref = None  # and the archive leaves the map until a snap against it is tried, at the next keyframe
        self._rev_ok, self._kf_since_revisit = False, self.params.revisit_every

    def _odom_tables(self, revisit: List[Keyframe]) -> List[np.ndarray]:
        """The archived keyframes' tables in odom, where the scan is matched (:meth:`set_map_odom`)."""
        c = None if self.map_odom is None else se2.inverse(self.map_odom)
        return [k.table if c is None else transform_table(k.table, c) for k in revisit]

    # -- keyframes -------------------------------------------------------------------------------
    def _keyframe_stride(self, pts_all: np.ndarray) -> int:
        prm = self.params
        stride = prm.keyframe_stride
        if prm.max_keyframe_points > 0 and prm.normal_window > 0:
            n = int(np.count_nonzero(np.isfinite(pts_all[:, 0])))
            if n > prm.max_keyframe_points * stride:
                stride = -(-n // prm.max_keyframe_points)
        return stride

    def _maybe_keyframe(self, stamp: float, pts_all: np.ndarray, matched: bool, q: Optional[np.ndarray] = None) -> bool:
        prm = self.params
        self._since_keyframe += 1
        if self.keyframes:
            last = self.keyframes[-1].pose
            d = se2.between(last, self.pose)
            moved = math.hypot(d[0], d[1]) >= prm.keyframe_distance or abs(d[2]) >= prm.keyframe_angle
            if not moved and self._since_keyframe < prm.keyframe_scans:
                return False
            if not matched and self.reference is not None and self._failed_run < prm.failed_keyframe_after:
                # never anchor the map on a pose only the prior vouches for, unless matching has
                # kept failing (the robot left the map: without new keyframes it never recovers)
                return False
        table = build_table(
            pts_all, prm.max_segment_length, prm.normal_window, prm.max_flatness, prm.segment_range_factor,
            self._keyframe_stride(pts_all),
        )
        if table.shape[0] < 2:
            return False
        revisit = self._revisit()
        if revisit and q is not None:
            self._snap(revisit, q)
        elif not revisit:
            self._rev_ok = False
        kf = Keyframe(stamp=stamp, pose=self.pose.copy(), table=transform_table(table, self.pose), index=self.scans)
        self.keyframes.append(kf)
        while len(self.keyframes) > prm.submap_keyframes:
            self._archive(self.keyframes.popleft())
        self._since_rebuild += 1
        if (self.reference is None or self._snapped or self._rev_ok != self._ref_rev
                or self._since_rebuild >= prm.rebuild_every):
            tables = [k.table for k in self.keyframes]
            if self._rev_ok:
                tables += self._odom_tables(revisit)
            self.reference = Reference.from_tables(tables)
            self._map_version += 1
            self._since_rebuild = 0
            self._ref_rev = self._rev_ok
            self.counters["map_rebuilds"] = self.counters.get("map_rebuilds", 0) + 1
        self._snapped = False
        self._since_keyframe = 0
        self.counters["keyframes"] += 1
        return True
