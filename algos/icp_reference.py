"""PL-ICP references (see :mod:`algos.icp`): a table of reference points plus its nearest-point
search.

Two searches, chosen by what the reference is: for one scan seen from its own origin
(:meth:`Reference.from_scan`, scan-to-scan) a window over the points sorted by bearing, with a proof
per point that nothing outside the window is nearer (:class:`BearingIndex`, the idea of CSM's jump
tables); for any other reference (a submap of keyframes) a scipy ``cKDTree`` built on first use.

Pure numpy/scipy: no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from algos.icp_table import COL_NN, COL_NP, FAR, ROWS_COLS, build_table

#: Up to this many point pairs, the points a bearing window leaves unsettled are compared with every
#: reference point (a few points against a scan) instead of a wider window and the kd-tree.
_BRUTE_MAX = 16384


class BearingIndex:
    """Nearest-point search for a reference that is one scan seen from its own origin.

    Why: for 200-1000 points a kd-tree query costs far more in call overhead than the search itself,
    while a scan is already ordered by bearing. The reference points are sorted by bearing once; a
    query point ``q`` (bearing φ, range ρ) looks at the ``2 * half`` points nearest in bearing (the
    points are kept as complex numbers, so that is one row gather from a strided view, one
    subtraction and one argmin for all points at once). The result is exact, not a heuristic: a point
    whose bearing differs from φ by Δ is at least ``ρ sin(min(Δ, 90°))`` from ``q``, so when that
    bound for the nearest bearing outside the window is not below the best distance found inside it
    (or the gate), nothing outside can be nearer (the idea of CSM's jump tables). Points for which
    the bound does not prove it (close to the sensor, far from every surface, at depth
    discontinuities, across a 360° scan's seam) are few; they are compared with every reference
    point, or, when many, get a wider window and then the kd-tree (built on first use)."""

    __slots__ = ("half", "wide", "pad", "bear", "sb", "px", "py", "pz", "perm", "gap2", "m", "wins", "_aug")

    def __init__(self, pts: np.ndarray, half: int = 8, wide: int = 24) -> None:
        if not (1 <= half <= 64 and 1 <= wide <= 64):
            raise ValueError("window half-widths are 1..64 beams")
        b = np.arctan2(pts[:, 1], pts[:, 0])
        order = b.argsort(kind="stable")
        m = int(pts.shape[0])
        h = max(half, wide) + 1
        size = m + 2 * h
        # padded so that every window and its outside neighbours exist: pad bearings -inf / +inf
        # (their bound is infinite), pad points far away (never the nearest)
        bear = np.empty(size)
        bear[:h] = -np.inf
        bear[m + h:] = np.inf
        sb = b[order]
        bear[h: m + h] = sb
        # the points as complex numbers (a window is then one gather and one subtraction); x and
        # y are views of it
        pz = np.empty(size, dtype=np.complex128)
        pz[:h] = complex(FAR, FAR)
        pz[m + h:] = complex(FAR, FAR)
        pts_c = np.ascontiguousarray(pts, dtype=np.float64)
        pts_c.view(np.complex128)[:, 0].take(order, out=pz[h: m + h])
        px = pz.real
        py = pz.imag
        perm = np.zeros(size, dtype=np.intp)
        perm[h: m + h] = order
        self.half = half
        self.wide = wide
        self.pad = h
        self.bear = bear
        self.px = px
        self.py = py
        self.pz = pz
        self.perm = perm
        self._aug: Optional[np.ndarray] = None  # [-2 x; -2 y; x² + y²] in bearing order, on first use
        self.wins: dict = {}  # half-width -> strided view of pz, row i = pz[i: i + 2 * half]
        self.m = m
        # Per slot p (bear[p - 1] < phi <= bear[p]) and half-width k, the window is [p - k, p + k); a
        # point outside it differs in bearing from phi by at least the smaller of bear[p - 1] -
        # bear[p - k - 1] and bear[p + k] - bear[p] (to one side of the window: beyond the scan's
        # ends, no point; that side is infinite), and the other way round the circle by at least the
        # wrap terms below. gap2 holds sin(min(that, 90°))², so the bound is one gather and a product.
        self.sb = sb
        self.gap2 = {}  # half-width -> table, built when first used (the wide one rarely is)

    def _gaps(self, k: int) -> np.ndarray:
        """The ``gap2`` table of half-width ``k`` (see ``__init__``)."""
        g = self.gap2.get(k)
        if g is not None:
            return g
        sb = self.sb
        m = self.m
        h = self.pad
        left = np.full(m + 1, np.inf)  # slot p = h + i: bear[p - 1] - bear[p - k - 1]
        right = np.full(m + 1, np.inf)  # bear[p + k] - bear[p]
        if m > k:
            step = sb[k:] - sb[:-k]
            left[k + 1:] = step
            right[: m - k] = step
        dg = np.minimum(left, right)
        b0 = float(sb[0])
        b1 = float(sb[-1])
        # the way round the circle is >= 90° for every phi unless the scan reaches past ±90°
        if b1 > 0.5 * math.pi or b0 < -0.5 * math.pi:
            bc = np.clip(self.bear, -math.pi, math.pi)
            dg = np.minimum(dg, np.minimum(2.0 * math.pi - (b1 - bc[h - 1: m + h]), 2.0 * math.pi - (bc[h: m + h + 1] - b0)))
        g = np.zeros(m + 2 * h)
        g[h: m + h + 1] = np.sin(np.minimum(dg, 0.5 * math.pi)) ** 2
        self.gap2[k] = g
        return g

    def nearest(self, q: np.ndarray, gate: float, ref: "Reference") -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points ``q`` (N, 2) in the reference frame: the index of the nearest reference point
        (some valid index where none is within ``gate``), whether one is within ``gate``, and the squared
        distance to it: the same answer as a kd-tree query, ``ref.tree``'s. A narrow window settles
        nearly all points; the few others are compared with every reference point, or, when they
        are many, get a wide window, and what that cannot settle the kd-tree."""
        qx = q[:, 0]
        qy = q[:, 1]
        rho2 = qx * qx
        rho2 += qy * qy
        # (array methods rather than np.* functions: no dispatch wrapper, ~1 µs a call at this size)
        pos = self.bear.searchsorted(np.arctan2(qy, qx))  # bear[pos - 1] < phi <= bear[pos] (padded)
        gate2 = gate * gate
        j, best, unsure = self._window(q, rho2, pos, self.half, gate2)
        if unsure.any():
            sel = unsure.nonzero()[0]
            if sel.shape[0] * self.m <= _BRUTE_MAX:
                # a handful of points (the usual case): compared with every point. The nearest is
                # the argmin over p of |p|² - 2 p·q (|q - p|² less the row constant |q|²), one
                # matrix product [q, 1] @ [-2p; |p|²] for all pairs (elementwise differences cost
                # several passes over ns × m values); its distance is then recomputed directly
                h = self.pad
                aug = self._aug
                if aug is None:
                    pr = self.pz[h: h + self.m]
                    aug = np.empty((3, self.m))
                    np.multiply(pr.real, -2.0, out=aug[0])
                    np.multiply(pr.imag, -2.0, out=aug[1])
                    np.multiply(pr.real, pr.real, out=aug[2])
                    aug[2] += pr.imag * pr.imag
                    self._aug = aug
                ns = sel.shape[0]
                q1 = np.empty((ns, 3))
                q1[:, 0:2] = q[sel]
                q1[:, 2] = 1.0
                k = (q1 @ aug).argmin(axis=1)
                j[sel] = self.perm[h + k]
                dz = self.pz[h + k]
                dz -= q1[:, 0:2].copy().view(np.complex128)[:, 0]
                d2 = np.square(dz.real)
                d2 += np.square(dz.imag)
                best[sel] = d2
                return j, best < gate2, best
            j2, b2, u2 = self._window(q[sel], rho2[sel], pos[sel], self.wide, gate2)
            j[sel] = j2
            best[sel] = b2
            if u2.any():
                s2 = sel[u2]
                dist, jj = ref.tree.query(q[s2], k=1, distance_upper_bound=gate)
                f = jj < self.m
                j[s2] = np.where(f, jj, 0)
                best[s2] = np.where(f, dist * dist, np.inf)
        # j of a point without a neighbour in the gate is some valid index; callers mask it by found
        return j, best < gate2, best

    def _window(
        self, q: np.ndarray, rho2: np.ndarray, pos: np.ndarray, h: int, gate2: float
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest among the ``2 h`` points nearest in bearing (padded window [pos - h, pos + h)),
        and whether the bearing bound leaves that answer unproven."""
        lo = pos - h
        win = self.wins.get(h)
        if win is None:
            # a read-only strided view whose row i is the window starting at slot i: the gather
            # of all windows is then one row take (half the cost of building an (N, 2h) index)
            # (np.ndarray on pz's buffer: as_strided's Python wrapper costs several times more)
            pz = self.pz
            win = np.ndarray((pz.shape[0] - 2 * h + 1, 2 * h), dtype=np.complex128, buffer=pz, strides=(16, 16))
            win.flags.writeable = False
            self.wins[h] = win
        # complex points: one gather and one subtraction (gathering (N, k, 2) floats, or x and y
        # separately, costs more numpy calls or slower ones); q as complex is a view when contiguous
        if q.flags.c_contiguous:
            qz = q.view(np.complex128)  # (N, 1)
        else:
            qz = np.empty((q.shape[0], 1), dtype=np.complex128)
            qz.real = q[:, 0:1]
            qz.imag = q[:, 1:2]
        dz = win[lo]  # rows pz[lo : lo + 2h] (lo >= 1 and lo + 2h <= size by the padding)
        dz -= qz
        d2 = np.square(dz.real)
        d2 += np.square(dz.imag)
        k = d2.argmin(axis=1)
        # the minimum through the argmin: a min-reduction over short rows is several times slower
        best = d2.ravel()[np.arange(0, d2.size, h + h) + k]
        # bound from the window's precomputed bearing gap (valid for any phi in the slot)
        bound2 = self._gaps(h)[pos] * rho2
        unsure = bound2 < np.minimum(best, gate2)
        return self.perm[lo + k], best, unsure


class Reference:
    """A matching target: points plus, per point, both neighbours and both segment normals.

    Build it once per reference scan or per submap change, then match any number of scans against
    it. Keyframes keep their (already transformed) tables, so a submap rebuild is a concatenation
    and one kd-tree build (:meth:`from_tables`).
    """

    __slots__ = ("points", "table", "_tree", "n", "single_normal", "_lean", "_rows", "has_line", "ordered", "_walk_z")

    def __init__(self, table: np.ndarray, ordered: bool = False) -> None:
        t = np.ascontiguousarray(table, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != 10:
            raise ValueError("a reference table has 10 columns (see build_table)")
        n = t.shape[0]
        if n < 2:
            raise ValueError("a reference needs at least 2 points")
        pts = np.ascontiguousarray(t[:, :2])
        if not np.isfinite(pts).all():
            raise ValueError("reference points must be finite")
        self.points = pts
        self.table = t
        self.n = n
        # built on first use: a scan reference (``ordered``) rarely needs it at all
        self._tree: Optional[cKDTree] = None
        # fitted-line tables carry one normal per point: the matcher then needs only (p, n)
        self.single_normal = bool((t[:, COL_NN:COL_NN + 2] == t[:, COL_NP:COL_NP + 2]).all())
        self._lean: Optional[np.ndarray] = None
        self._rows: Optional[np.ndarray] = None
        self._walk_z: Optional[np.ndarray] = None
        nn = t[:, COL_NN] != 0.0
        nn |= t[:, COL_NN + 1] != 0.0
        if not self.single_normal:  # (with one normal per point the other pair is the same)
            nn |= t[:, COL_NP] != 0.0
            nn |= t[:, COL_NP + 1] != 0.0
        self.has_line = nn
        self.ordered: Optional[BearingIndex] = BearingIndex(pts) if ordered else None

    @property
    def lean(self) -> Optional[np.ndarray]:
        """Fitted-line tables only: (point, normal) rows, for matching without walking."""
        if self._lean is None and self.single_normal:
            self._lean = np.ascontiguousarray(self.table[:, [0, 1, COL_NN, COL_NN + 1]])
        return self._lean

    @property
    def rows(self) -> Optional[np.ndarray]:
        """Fitted-line tables only: per point ``[n_x, n_y, *, *, n_y, -n_x, p_x, p_y]``.

        Why this layout: the matcher gathers these rows straight into its buffer, whose first four
        columns are then the rows ``[n, d(n·q)/dyaw, r]`` of its normal equations once columns 2
        and 3 are filled (by two dot products with ``(n_y, -n_x)`` and ``q - p``): no copies of
        the normals and no separate products for the yaw derivative in each iteration."""
        if self._rows is None and self.single_normal:
            r = self.table[:, ROWS_COLS]  # columns 2 and 3: scratch, the matcher overwrites them
            np.negative(r[:, 5], out=r[:, 5])
            # row-major: the fancy index above comes out column-major, and the matcher's gather of
            # rows cost 8x as much from it (issue 16). (The copy after the negation on purpose:
            # numpy 2.4's in-place negative of a column of a row-major 8-column array is wrong.)
            self._rows = np.ascontiguousarray(r)
        return self._rows

    @property
    def walk_z(self) -> np.ndarray:
        """Per point (self, next, previous) as complex numbers, ``(n, 3)``, contiguous: the rows a
        walk along scan order gathers (from a strided view of the table the gather was 8x slower)."""
        if self._walk_z is None:
            self._walk_z = np.ascontiguousarray(self.table[:, :6]).view(np.complex128)
        return self._walk_z

    @property
    def tree(self) -> cKDTree:
        """The kd-tree over the points (general references, and the rare fallback of ordered ones)."""
        if self._tree is None:
            # leafsize 4: 16 queries ~8 % and builds ~33 % faster on the handheld walk's submaps, but
            # it breaks ties between equidistant points differently, and that alone moved the full
            # aces replay from 0.0487 to 0.0596 m and fr-clinic from 1.10 to 1.61 m (issue 15)
            self._tree = cKDTree(self.points, leafsize=4, balanced_tree=False, compact_nodes=False)
        return self._tree

    @classmethod
    def from_scan(
        cls,
        points: np.ndarray,
        max_segment_length: float,
        normal_window: int,
        max_flatness: float,
        segment_range_factor: float,
    ) -> "Reference":
        """From one scan's ordered points (NaN rows for no return; no segment bridges them)."""
        return cls(build_table(points, max_segment_length, normal_window, max_flatness, segment_range_factor), ordered=True)

    @classmethod
    def from_tables(cls, tables: Sequence[np.ndarray]) -> "Reference":
        """From several tables already in the common frame; segments stay within each."""
        return cls(np.concatenate(list(tables)) if len(tables) > 1 else tables[0])
