"""Point-to-line ICP (PL-ICP, in the sense of Censi 2008) for 2D laser scans, fully vectorised.

The problem: find the pose ``T = (x, y, yaw)`` that brings the points of a new scan (in its own frame)
onto a reference (one scan or several keyframes, in a common frame).

How it is solved, and why:

* **Correspondences point → segment.** For each transformed point ``q`` the nearest reference point
  ``j`` is found exactly: for a reference that is one scan seen from its own origin
  (:meth:`Reference.from_scan`, scan-to-scan) by a window over the reference sorted by bearing, with
  a proof per point that nothing outside the window is nearer (:class:`algos.icp_reference.BearingIndex`, the idea of
  CSM's jump tables; the unproven few are compared with every point); for any other reference (a
  submap of keyframes) with a scipy ``cKDTree`` built on first use. Of ``j``'s two neighbours *in
  scan order* the nearer one (Censi's "second closest consecutive point") gives the segment, and
  the error is the distance from ``q`` to that segment's line. Segments never join points that
  are not adjacent beams of the same scan or are further apart than ``max_segment_length`` (depth
  discontinuities), so the lines are real surfaces. Everything per reference point (position, both
  neighbours, both segment normals) is packed into one table when the reference is built, so each
  iteration does one search and one gather.
* **Minimiser.** One Gauss-Newton step of the point-to-line metric per iteration
  (``sum (n_i · (R p_i + t - m_i))^2``, linearised in yaw), solved in closed form (3×3, Cramer's
  rule on Python floats, which is cheaper than a LAPACK call at this size; the normal equations,
  gradient and SSE come from one product ``A_inᵀ A_in`` of the inliers' rows ``[n, ∂/∂yaw, r]``). The metric is quadratic in
  the translation and nearly so in yaw, so a step is close to the exact minimiser for the current
  correspondences, and ICP converges in a handful of iterations.
* **Outliers.** A correspondence gate (``max_correspondence_dist``, applied in the tree query), then
  trimming: keep at most the ``outliers_max_perc`` best fraction, and reject errors above
  ``outliers_adaptive_mult`` × the ``outliers_adaptive_order`` quantile (CSM's adaptive rule).
* **Stopping.** When the step is below ``epsilon_xy`` and ``epsilon_theta`` or after
  ``max_iterations``; a result further than ``max_correction_xy`` / ``max_correction_theta`` from the
  first guess, or with too few correspondences, is reported as failed so the caller keeps its prior.
* **Covariance and degeneracy.** The Gauss-Newton information ``H = JᵀJ / σ²`` (σ² from the inlier
  residuals, floored at ``sigma``²) gives the covariance ``H⁻¹``. When an eigen-direction of ``H``
  (rotation scaled to metres by the points' spread) is weak relative to the number of
  correspondences — a long corridor leaves the along-corridor translation unconstrained — the update
  in that direction is removed ("solution remapping", Zhang et al. 2016), so the estimate stays at the
  first guess (the prior) along it instead of sliding, and the direction is reported.

Modules: :mod:`algos.icp_table` builds the reference tables (segments, fitted lines),
:mod:`algos.icp_reference` holds :class:`Reference` and its nearest-point searches,
:mod:`algos.icp_solve` the 3×3 linear algebra; this module is the matcher.

Pure numpy/scipy: no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import List, Optional, Sequence, Tuple

import numpy as np

from algos.icp_reference import Reference
from algos.icp_solve import eig3_min, safe_inverse, solve3
from algos.icp_table import COL_NN, COL_NP

#: Plain matches a ``Matcher(remember_last=True)`` keeps (the scan's tries from its guesses).
_REMEMBER = 4

#: Walking step for a nearest point found among (self, next, previous).
_WALK = np.array([0, 1, -1], dtype=np.intp)


@dataclass(frozen=True)
class IcpParams:
    """Every knob of the matcher (CSM's names). No defaults here: they live, with units and ranges,
    in the ``[odometry.icp]`` settings (runtime/settings/odometry.py), which build these objects."""

    max_iterations: int
    max_correspondence_dist: float
    epsilon_xy: float
    epsilon_theta: float
    outliers_max_perc: float
    outliers_adaptive_order: float
    outliers_adaptive_mult: float
    max_correction_xy: float
    max_correction_theta: float
    min_correspondences: int
    min_correspondence_ratio: float
    degeneracy_threshold: float
    sigma: float
    #: Correspondences come from a kd-tree query in at least this many iterations, and afterwards
    #: whenever the last step moved the points more than ``walk_below``; otherwise each point's
    #: nearest reference point is tracked by walking one step along the reference's scan order.
    full_search_iterations: int
    walk_below: float
    #: From this iteration on the trimming threshold is kept fixed, so the inlier set settles and
    #: the epsilon test can be met instead of points toggling at the threshold.
    trim_freeze_iteration: int
    #: A point whose line distance is below this counts towards ``IcpResult.score`` (the fraction
    #: of points explained by the reference), which compares matches from different first guesses.
    score_distance: float
    #: Weight an error e by 1 / (1 + (e / robust_scale)^2) (Cauchy); 0 disables (pure trimming).
    robust_scale: float
    #: The trimming threshold is never below this (m). Why: when most points lie on surfaces along
    #: the direction the first guess is wrong in (the side walls of a corridor or room while the
    #: error is along them), their residuals are only noise, the adaptive threshold (a multiple of a
    #: quantile) falls to a few mm, and it trims exactly the few points across that direction
    #: (the end wall) whose residual is the error: the match then "converges" at the wrong pose.
    trim_floor: float

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be >= 1")
        if not 0.0 < self.outliers_max_perc <= 1.0:
            raise ValueError("outliers_max_perc must be in (0, 1]")
        if not 0.0 < self.outliers_adaptive_order <= 1.0:
            raise ValueError("outliers_adaptive_order must be in (0, 1]")
        if self.max_correspondence_dist <= 0:
            raise ValueError("max_correspondence_dist must be > 0")


@dataclass
class IcpResult:
    """Outcome of one match. ``pose`` is the estimate (the first guess when ``ok`` is False)."""

    pose: np.ndarray
    ok: bool
    iterations: int
    correspondences: int
    inliers: int
    rms: float
    covariance: np.ndarray
    information: np.ndarray
    degenerate: Tuple[str, ...] = ()
    reason: str = ""
    converged: bool = False
    #: Points given to the matcher.
    points: int = 0
    #: Fraction of the points within ``score_distance`` of a reference line at the last iteration.
    score: float = 0.0


class _Pass:
    """Buffers and per-match constants of one :meth:`Matcher.match`, and its per-iteration steps.

    Why a class: the iteration has three ways of turning correspondences into residual rows (one
    per kind of reference table) that share the same buffers; allocating them once per match and
    naming each step keeps the hot loop free of allocations and readable."""

    __slots__ = (
        "ref", "table", "bidx", "mref", "has_line", "walking", "lean", "gate", "gate2", "npts", "spread",
        "pts_z", "rot_z", "q_z", "rot", "q", "amat", "weights", "sqrt_w", "robust", "single", "srows", "gbuf",
    )

    def __init__(self, prm: IcpParams, ref: Reference, pts: np.ndarray, weights: Optional[np.ndarray]) -> None:
        npts = int(pts.shape[0])
        self.ref = ref
        self.table = ref.table
        self.bidx = ref.ordered
        self.mref = ref.n
        self.has_line = ref.has_line
        self.walking = prm.full_search_iterations < prm.max_iterations
        # without walking, fitted-line references need neither the neighbours nor a segment choice
        self.lean = ref.lean if not self.walking else None
        self.gate = prm.max_correspondence_dist
        self.gate2 = self.gate * self.gate
        self.npts = npts
        self.spread = max(math.sqrt(float(np.einsum("nc,nc->", pts, pts)) / npts), 1e-3)  # rms range
        # points as complex numbers: the rotation is one complex product, the move one addition
        self.pts_z = pts.view(np.complex128)[:, 0]
        self.rot_z = np.empty(npts, dtype=np.complex128)
        self.q_z = np.empty(npts, dtype=np.complex128)
        self.rot = self.rot_z.view(np.float64).reshape(npts, 2)  # rows are R p
        self.q = self.q_z.view(np.float64).reshape(npts, 2)
        # columns n_x, n_y, d(n·q)/dyaw, residual: one product A_inᵀ A_in gives H, g and the SSE
        self.amat = np.empty((npts, 4))
        self.weights = weights
        self.robust = prm.robust_scale
        self.sqrt_w: Optional[np.ndarray] = None
        if weights is not None and self.robust <= 0.0:
            self.sqrt_w = np.sqrt(np.maximum(weights, 0.0))
        # fitted-line tables: the normal is the row's whatever neighbour is nearer, so the neighbours
        # are needed only to walk (and then only in the iterations that do)
        self.single = ref.single_normal
        self.srows = ref.rows if self.single and self.lean is None else None
        # gathered rows of a fitted-line table (see Reference.rows); columns 0:4 are A's rows
        self.gbuf = np.empty((npts, 8)) if self.srows is not None else None

    def place(self, x: float, y: float, th: float) -> None:
        """Move the scan's points to the pose (x, y, th): fills ``q`` (and ``rot`` = R p)."""
        np.multiply(self.pts_z, complex(math.cos(th), math.sin(th)), out=self.rot_z)
        np.add(self.rot_z, complex(x, y), out=self.q_z)

    def search(self) -> Tuple[np.ndarray, np.ndarray]:
        """Each placed point's nearest reference point within the gate: (index, found)."""
        if self.bidx is not None:
            j, found, _ = self.bidx.nearest(self.q, self.gate, self.ref)
            return j, found
        _, jj = self.ref.tree.query(self.q, k=1, distance_upper_bound=self.gate)
        found = jj < self.mref
        return np.where(found, jj, 0), found

    def residuals(
        self, j: np.ndarray, found: np.ndarray, searched: bool
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, Optional[np.ndarray]]:
        """Per point: the normal of its line, the signed distance ``n · (q - p)`` to it, whether the
        correspondence counts, and (segment tables only) the squared distances to (self, next,
        prev), which a walk reuses."""
        if self.lean is not None:
            nrm, r, ok = self._lean_lines(j, found)
            return nrm, r, ok, None
        if self.single:
            nrm, r, ok = self._fitted_lines(j, found, searched)
            return nrm, r, ok, None
        return self._segments(j, found, searched)

    def _lean_lines(self, j: np.ndarray, found: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fitted-line table, no walking: only (p, n) rows are gathered."""
        row = self.lean.take(j, axis=0)  # type: ignore[union-attr]
        nrm = row[:, 2:4]
        r = np.einsum("nc,nc->n", self.q - row[:, 0:2], nrm)  # n · (q - p): distance to the line
        return nrm, r, found & self.has_line[j]

    def _fitted_lines(
        self, j: np.ndarray, found: np.ndarray, searched: bool
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fitted-line table while walking: rows gathered straight into A's buffer (Reference.rows).
        (The neighbours are looked at only if this iteration walks, see :meth:`walk`.)"""
        gbuf: np.ndarray = self.gbuf  # type: ignore[assignment]  (set whenever srows is)
        srows: np.ndarray = self.srows  # type: ignore[assignment]
        q = self.q
        rot = self.rot
        # column by column: numpy's per-call cost on (N, 2) operands (inner loops of
        # length 2) is several times that of a 1-D column, even a strided one
        srows.take(j, axis=0, out=gbuf)
        nrm = gbuf[:, 0:2]
        dpx = q[:, 0] - gbuf[:, 6]
        dpy = q[:, 1] - gbuf[:, 7]
        r = gbuf[:, 3]  # n · (q - p)
        np.multiply(gbuf[:, 0], dpx, out=r)
        r += gbuf[:, 1] * dpy
        dyaw = gbuf[:, 2]  # n_y r_x - n_x r_y: the yaw derivative of n · q
        np.multiply(gbuf[:, 4], rot[:, 0], out=dyaw)
        dyaw += gbuf[:, 5] * rot[:, 1]
        ok = found & self.has_line[j]
        if not searched:
            dpx *= dpx
            dpy *= dpy
            dpx += dpy
            ok &= dpx <= self.gate2
        return nrm, r, ok

    def _segments(
        self, j: np.ndarray, found: np.ndarray, searched: bool
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Two-point segment table (Censi): of the point's two segments the one towards the nearer
        neighbour."""
        q = self.q
        row = self.table.take(j, axis=0)
        diff = row[:, :6].reshape(self.npts, 3, 2) - q[:, None, :]  # p - q, next - q, prev - q
        d2 = np.einsum("nkc,nkc->nk", diff, diff)
        use_prev = d2[:, 2] < d2[:, 1]
        nrm = np.where(use_prev[:, None], row[:, COL_NP:COL_NP + 2], row[:, COL_NN:COL_NN + 2])
        r = -np.einsum("nc,nc->n", nrm, diff[:, 0])  # n · (q - p): signed distance to the line
        ok = found & ((nrm[:, 0] != 0.0) | (nrm[:, 1] != 0.0))  # has a segment on some side
        if not searched:
            ok &= d2[:, 0] <= self.gate2
        return nrm, r, ok, d2

    def normal_equations(self, inl: np.ndarray, nrm: np.ndarray, r: np.ndarray, nin: int) -> Tuple[np.ndarray, float]:
        """``A_inᵀ A_in`` of the inliers' rows ``[n, d(n·q)/dyaw, r]`` (weighted) and the total weight."""
        if self.gbuf is not None:
            ai = self.gbuf[:, 0:4].compress(inl, axis=0)  # the gather filled A's rows already
        else:
            amat = self.amat
            rot = self.rot
            amat[:, 0:2] = nrm
            np.subtract(nrm[:, 1] * rot[:, 0], nrm[:, 0] * rot[:, 1], out=amat[:, 2])
            amat[:, 3] = r
            ai = amat.compress(inl, axis=0)  # (cheaper than boolean indexing)
        weights = self.weights
        robust = self.robust
        if weights is not None or robust > 0.0:
            # weight w on a row of A is sqrt(w) on both factors of AᵀA
            if robust > 0.0:
                w = 1.0 / (1.0 + (r[inl] / robust) ** 2)
                if weights is not None:
                    w *= weights[inl]
                sw = np.sqrt(w)
            else:
                sw = self.sqrt_w[inl]  # type: ignore[index]
            ai = ai * sw[:, None]
            wsum = float(np.dot(sw, sw))
        else:
            wsum = float(nin)
        return ai.T @ ai, wsum

    def walk(self, j: np.ndarray, d2: Optional[np.ndarray]) -> np.ndarray:
        """Each point's nearest reference point by one step along scan order (self, next, prev)."""
        if d2 is None:
            # (self, next, prev) as complex numbers (Reference.walk_z), so the distances are one
            # gather, one subtraction, two squares
            dz = self.ref.walk_z.take(j, axis=0)
            dz -= self.q_z[:, None]
            d2 = np.square(dz.real)
            d2 += np.square(dz.imag)
        return j + _WALK[d2.argmin(axis=1)]


def _copy_result(r: IcpResult) -> IcpResult:
    """An independent copy (callers change ``ok`` / ``reason`` of the result they get)."""
    return replace(r, pose=r.pose.copy(), covariance=r.covariance.copy(), information=r.information.copy())


def _trim_threshold(eo: np.ndarray, prm: IcpParams) -> float:
    """The trimming threshold of the errors ``eo`` of the correspondences (reordered in place):
    the ``outliers_max_perc`` quantile, or ``outliers_adaptive_mult`` × the
    ``outliers_adaptive_order`` quantile when smaller, never below ``trim_floor``."""
    nh = int(eo.shape[0])
    k_keep = max(int(prm.outliers_max_perc * nh) - 1, 0)
    k_ad = min(max(int(prm.outliers_adaptive_order * nh) - 1, 0), nh - 1)
    kk = (k_ad, k_keep) if k_ad <= k_keep else (k_keep, k_ad)
    eo.partition(kk)  # (in place: eo is a copy)
    return max(min(float(eo[k_keep]), prm.outliers_adaptive_mult * float(eo[k_ad])), prm.trim_floor)


class Matcher:
    """PL-ICP with fixed parameters; :meth:`match` is the hot path."""

    def __init__(self, params: IcpParams, remember_last: bool = False) -> None:
        self.params = params
        #: ``remember_last``: a match repeated with the same reference, points and first guess (no
        #: weights, no prior) as one of the last ``_REMEMBER`` returns a copy of its result instead
        #: of running again. Why: the
        #: laser-only front end refines its correlative search's best pose by ICP, and in about 4 %
        #: of the searches that pose is the guess itself, already matched (issue 16). Off by default
        #: (a benchmark timing repeated matches must not be answered from memory).
        self.remember_last = remember_last
        self._last: List[Tuple[Reference, np.ndarray, Tuple[float, float, float], IcpResult]] = []

    def match(
        self,
        ref: Reference,
        points: np.ndarray,
        guess: Sequence[float],
        weights: Optional[np.ndarray] = None,
        prior_information: Optional[np.ndarray] = None,
    ) -> IcpResult:
        """Align ``points`` (N, 2, finite, in the scan's frame) to ``ref`` starting from ``guess``
        (the scan's pose in the reference frame). ``weights`` (N,) scale each point's influence.

        ``prior_information`` (3×3, for (x, y, yaw) in the reference frame, in units of the point
        residuals: information × ``sigma``²) makes ``guess`` a prior: its term ``(T - guess)ᵀ Λ
        (T - guess)`` is added to the point-to-line cost, so directions the scan does not
        constrain stay near the prior while well-constrained ones follow the scan.

        Correspondence search: a kd-tree query in the first ``full_search_iterations`` iterations;
        afterwards each point's nearest reference point is tracked by walking along the reference's
        scan order (self, next or previous point, all three already in the gathered table row), which
        costs nothing extra because the motion left to correct is by then a fraction of a beam step.

        Each iteration: place the points, find correspondences (:meth:`_Pass.search` or a walk),
        residuals (:meth:`_Pass.residuals`), trim (:func:`_trim_threshold`), one Gauss-Newton step
        (:meth:`_step`); then :meth:`_result`.
        """
        prm = self.params
        pts = np.ascontiguousarray(points, dtype=np.float64)
        npts = int(pts.shape[0])
        x0, y0, th0 = (float(v) for v in guess)
        key = (x0, y0, th0)
        plain = self.remember_last and weights is None and prior_information is None
        if plain:
            for m_ref, m_pts, m_key, m_res in self._last:
                if m_ref is ref and m_key == key and np.array_equal(m_pts, pts):
                    return _copy_result(m_res)
            res = self._match(ref, pts, key, None, None)
            self._last = [(ref, pts.copy(), key, _copy_result(res))] + self._last[: _REMEMBER - 1]
            return res
        return self._match(ref, pts, key, weights, prior_information)

    def _match(
        self,
        ref: Reference,
        pts: np.ndarray,
        guess: Tuple[float, float, float],
        weights: Optional[np.ndarray],
        prior_information: Optional[np.ndarray],
    ) -> IcpResult:
        """:meth:`match` (``pts`` contiguous float64)."""
        prm = self.params
        npts = int(pts.shape[0])
        x0, y0, th0 = guess
        need = max(prm.min_correspondences, int(math.ceil(prm.min_correspondence_ratio * npts)), 3)
        if npts < need:
            return self._fail(guess, "too_few_points", 0, 0, npts)
        if weights is not None:
            weights = np.asarray(weights, dtype=np.float64)
            if weights.shape != (npts,):
                raise ValueError("weights must have one entry per point")
        x, y, th = x0, y0, th0
        ps = _Pass(prm, ref, pts, weights)
        moved = math.inf
        j = np.zeros(npts, dtype=np.intp)
        found = np.zeros(npts, dtype=bool)
        thr = math.inf
        converged = False
        it = 0
        h: List[List[float]] = [[0.0] * 3 for _ in range(3)]
        nin = 0
        ncorr = 0
        sse = 0.0
        degenerate: Tuple[str, ...] = ()
        for it in range(1, prm.max_iterations + 1):
            ps.place(x, y, th)
            searched = not ps.walking or it <= prm.full_search_iterations or moved > prm.walk_below
            if searched:
                j, found = ps.search()
            nrm, r, ok, d2 = ps.residuals(j, found, searched)
            if weights is not None:
                ok &= weights > 0.0
            e = np.abs(r)
            if it <= prm.trim_freeze_iteration:
                eo = e[ok]
                ncorr = int(eo.shape[0])
                if ncorr < need:
                    return self._fail(guess, "too_few_correspondences", it, ncorr, npts)
                thr = _trim_threshold(eo, prm)
            inl = ok & (e <= thr)
            nin = int(np.count_nonzero(inl))
            if nin < need:
                return self._fail(guess, "too_few_inliers", it, ncorr, npts)
            mm, wsum = ps.normal_equations(inl, nrm, r, nin)
            sse = float(mm[3, 3])
            prior_offset = (x - x0, y - y0, th - th0)
            h, degenerate, step = self._step(mm, wsum, ps.spread, th, prior_information, prior_offset)
            if step is None:
                return self._fail(guess, "singular", it, ncorr, npts)
            dx, dy, dth = step
            x += dx
            y += dy
            th += dth
            if abs(dth) < prm.epsilon_theta and math.hypot(dx, dy) < prm.epsilon_xy:
                converged = True
                break
            if ps.walking:
                moved = math.hypot(dx, dy) + ps.spread * abs(dth)
                # walk only when the next iteration will not search anyway (and there is one)
                if moved <= prm.walk_below and prm.full_search_iterations <= it < prm.max_iterations:
                    j = ps.walk(j, d2)
        score = float(np.count_nonzero(ok & (e < prm.score_distance))) / npts
        return self._result(guess, (x, y, th), h, sse, it, ncorr, nin, npts, degenerate, converged, score)

    def _step(
        self,
        mm: np.ndarray,
        wsum: float,
        spread: float,
        th: float,
        prior_information: Optional[np.ndarray],
        prior_offset: Tuple[float, float, float],
    ) -> Tuple[List[List[float]], Tuple[str, ...], Optional[Tuple[float, float, float]]]:
        """One Gauss-Newton step from ``mm`` = ``A_inᵀ A_in`` (plus the prior's term): the
        information ``h`` (as lists), the weak directions, and the step (None: singular)."""
        H = mm[:3, :3]
        gv = mm[:3, 3]
        if prior_information is not None:
            H = H + prior_information
            gv = gv + prior_information @ np.array(prior_offset)
        h = H.tolist()
        g = gv.tolist()
        degenerate, basis = self._degeneracy(h, H, wsum, spread, th)
        if basis is None:
            return h, degenerate, solve3(h, [-g[0], -g[1], -g[2]])
        return h, degenerate, self._solve_subspace(H, gv, basis)

    def _result(
        self,
        guess: Sequence[float],
        pose: Tuple[float, float, float],
        h: List[List[float]],
        sse: float,
        it: int,
        ncorr: int,
        nin: int,
        npts: int,
        degenerate: Tuple[str, ...],
        converged: bool,
        score: float,
    ) -> IcpResult:
        """The result of a finished iteration (or a failure when the correction is too large)."""
        prm = self.params
        x0, y0, th0 = (float(v) for v in guess)
        x, y, th = pose
        th = (th + math.pi) % (2.0 * math.pi) - math.pi
        corr_xy = math.hypot(x - x0, y - y0)
        corr_th = abs((th - th0 + math.pi) % (2.0 * math.pi) - math.pi)
        if corr_xy > prm.max_correction_xy or corr_th > prm.max_correction_theta:
            return self._fail(guess, "max_correction", it, ncorr, npts)
        dof = max(nin - 3, 1)
        sigma2 = max(sse / dof, prm.sigma * prm.sigma)
        info = np.array(h) / sigma2
        cov = safe_inverse(info)
        return IcpResult(
            pose=np.array([x, y, th]),
            ok=True,
            iterations=it,
            correspondences=ncorr,
            inliers=nin,
            rms=math.sqrt(sse / max(nin, 1)),
            covariance=cov,
            information=info,
            degenerate=degenerate,
            converged=converged,
            points=npts,
            score=score,
        )

    # -- helpers ---------------------------------------------------------------------------------
    def _degeneracy(
        self, h: List[List[float]], H: np.ndarray, wsum: float, spread: float, th: float
    ) -> Tuple[Tuple[str, ...], Optional[np.ndarray]]:
        """Weak eigen-directions of ``H`` (yaw scaled to metres by ``spread``), per unit weight.

        The smallest eigenvalue comes from the closed form for symmetric 3×3 matrices (cheap, every
        iteration); only when it is below ``degeneracy_threshold`` are the eigenvectors computed.
        Returns the weak directions' names in the scan's body frame and a 3×k basis of the
        directions the update may use (None when none is weak)."""
        thr = self.params.degeneracy_threshold
        if thr <= 0.0 or wsum <= 0.0:
            return (), None
        k = 1.0 / wsum
        u = k / spread
        a00 = h[0][0] * k
        a11 = h[1][1] * k
        a22 = h[2][2] * u / spread
        a01 = h[0][1] * k
        a02 = h[0][2] * u
        a12 = h[1][2] * u
        if eig3_min(a00, a11, a22, a01, a02, a12) >= thr:
            return (), None
        S = np.array([1.0, 1.0, 1.0 / spread])
        Hs = H * S[:, None] * S[None, :] * k
        lam, V = np.linalg.eigh(Hs)
        weak = lam < thr
        if not weak.any():
            return (), None
        names: List[str] = []
        c = math.cos(th)
        s = math.sin(th)
        for i in np.flatnonzero(weak):
            v = V[:, i]
            bx = c * v[0] + s * v[1]
            by = -s * v[0] + c * v[1]
            comp = (abs(bx), abs(by), abs(v[2]))
            name = ("x", "y", "yaw")[int(np.argmax(comp))]
            if name not in names:
                names.append(name)
        good = V[:, ~weak] * S[:, None]  # back to unscaled parameters: d = S V a
        return tuple(names), good

    @staticmethod
    def _solve_subspace(H: np.ndarray, g: np.ndarray, basis: np.ndarray) -> Tuple[float, float, float]:
        if basis.shape[1] == 0:
            return 0.0, 0.0, 0.0
        Hr = basis.T @ H @ basis
        gr = basis.T @ g
        try:
            a = np.linalg.solve(Hr, -gr)
        except np.linalg.LinAlgError:
            return 0.0, 0.0, 0.0
        d = basis @ a
        return float(d[0]), float(d[1]), float(d[2])

    def _fail(self, guess: Sequence[float], reason: str, it: int, ncorr: int, npts: int) -> IcpResult:
        return IcpResult(
            pose=np.array([float(v) for v in guess]),
            ok=False,
            iterations=it,
            correspondences=ncorr,
            inliers=0,
            rms=math.nan,
            covariance=np.diag([1e6, 1e6, 1e6]),
            information=np.zeros((3, 3)),
            reason=reason,
            points=npts,
        )
