"""Reference tables of PL-ICP (see :mod:`algos.icp`): one row per scan point with its neighbours
in scan order and the normals of the segments (or fitted lines) on either side.

Why a table: everything the matcher needs per reference point (position, both neighbours, both
normals) is packed into one row when the reference is built, so each ICP iteration does one search
and one gather. Segments never join points that are not adjacent beams of the same scan or are
further apart than ``max_segment_length`` (depth discontinuities), so the lines are real surfaces.

Pure numpy: no I/O, nothing from runtime/ or drivers/.
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import numpy as np

#: Stand-in coordinate for "no neighbour": far enough that it is never the nearer one.
FAR = 1e9

# Columns of Reference.table: the point, its next and previous neighbour in scan order (the
# stand-in FAR when there is no segment to that side), and the unit normals of the segments
# (i, i+1) and (i-1, i) (zero when absent). Points first so that row[:, :6] reshapes to (N, 3, 2).
COL_P, COL_QN, COL_QP, COL_NN, COL_NP = 0, 2, 4, 6, 8
#: Columns of the table that make Reference.rows (2 and 3 are placeholders, overwritten per match).
ROWS_COLS = np.array([COL_NN, COL_NN + 1, COL_NN, COL_NN + 1, COL_NN + 1, COL_NN, COL_P, COL_P + 1], dtype=np.intp)


def segments_from_ordered(points: np.ndarray, max_segment_length: float, range_factor: float = 0.0) -> np.ndarray:
    """For ordered points ``(N, 2)`` of one scan in the sensor's frame (NaN rows for beams without a
    return), whether point ``i`` and ``i + 1`` are joined by a segment: both finite and closer than
    ``max_segment_length + range_factor * r`` (r the nearer point's range: beams spread with range,
    so far surfaces are sampled sparsely but are still surfaces). Returns a bool array of length N
    (last entry False)."""
    n = points.shape[0]
    ok = np.zeros(n, dtype=bool)
    if n >= 2:
        # by 1-D columns: numpy's per-call cost on (N, 2) operands is several times a column's
        x = points[:, 0]
        y = points[:, 1]
        dx = x[1:] - x[:-1]
        dy = y[1:] - y[:-1]
        ln2 = dx * dx
        ln2 += dy * dy
        if range_factor > 0.0:
            r2 = x * x
            r2 += y * y
            lim = np.sqrt(np.minimum(r2[1:], r2[:-1]))
            lim *= range_factor
            lim += max_segment_length
            lim *= lim
        else:
            lim = max_segment_length * max_segment_length
        with np.errstate(invalid="ignore"):
            np.logical_and(ln2 <= lim, ln2 > 0, out=ok[:-1])
    return ok


def _fit_lines(
    pts: np.ndarray, next_ok: np.ndarray, window: int, max_flatness: float
) -> Tuple[np.ndarray, np.ndarray]:
    """Local lines: for each point the centroid and unit normal of a line fitted to its
    ±``window`` neighbours along its chain of connected segments. The normal is zero where fewer
    than 3 points are available or the fit is not line-like (smaller/larger spread ratio above
    ``max_flatness``: corners, clutter). Window sums come from prefix sums, so the cost does not grow
    with the window."""
    n = pts.shape[0]
    idx = np.arange(n)
    # first and last index of each point's chain (run of connected segments; next_ok[-1] is False)
    st = np.zeros(n, dtype=np.intp)
    st[1:] = np.where(next_ok[:-1], 0, idx[1:])
    lo = np.maximum(idx - window, np.maximum.accumulate(st))
    end = np.minimum.accumulate(np.where(next_ok, n - 1, idx)[::-1])[::-1]
    hi = np.minimum(idx + window, end)
    hi += 1
    # window sums from prefix sums (local scan frame: coordinates stay small, no cancellation issue)
    x = pts[:, 0]
    y = pts[:, 1]
    pre = np.zeros((n + 1, 5))
    c = pre[1:]
    c[:, 0:2] = pts
    np.multiply(x, x, out=c[:, 2])
    np.multiply(x, y, out=c[:, 3])
    np.multiply(y, y, out=c[:, 4])
    c.cumsum(axis=0, out=c)
    sums = pre.take(hi, axis=0)
    sums -= pre.take(lo, axis=0)
    cnt = (hi - lo).astype(np.float64)
    mean = sums / np.maximum(cnt, 1.0)[:, None]  # x, y, xx, xy, yy averaged over each window
    # window covariance column by column (1-D operands: cheaper per call than (n, 3) ones)
    mx = mean[:, 0]
    my = mean[:, 1]
    cxx = mean[:, 2] - mx * mx
    cxy = mean[:, 3] - mx * my
    cyy = mean[:, 4] - my * my
    dxy = cxx - cyy
    ang = np.arctan2(cxy + cxy, dxy)  # twice the direction of the fitted line
    ang *= 0.5
    nrm = np.empty((n, 2))
    np.sin(ang, out=nrm[:, 0])
    np.negative(nrm[:, 0], out=nrm[:, 0])
    np.cos(ang, out=nrm[:, 1])
    half_tr = 0.5 * (cxx + cyy)
    disc = np.hypot(0.5 * dxy, cxy)  # eigenvalues of the window covariance: half_tr ± disc
    lmin = np.maximum(half_tr - disc, 0.0)
    bad = (cnt < 3) | (lmin > (max_flatness * max_flatness) * (half_tr + disc))
    nrm[bad] = 0.0
    return mean[:, 0:2], nrm


def build_table(
    points: np.ndarray,
    max_segment_length: float,
    normal_window: int,
    max_flatness: float,
    segment_range_factor: float,
    stride: int = 1,
) -> np.ndarray:
    """The per-point table of one ordered scan (``(N, 2)``, NaN rows for beams without return).

    Rows of non-finite points are dropped. With ``normal_window = 0`` the two normals are those of
    the segments to the next and previous point (Censi's PL-ICP); with ``normal_window = k > 0``
    the point is replaced by the centroid of its ±k neighbours along the connected chain and both
    normals by the normal of the line fitted to them. That is still a point-to-line metric on the
    scan's own segments, but the line is a smoothed piece of surface: the range noise of two-point
    segments at fine angular steps no longer tilts the lines, and neighbouring reference points
    describe nearly the same line, so ICP's correspondence changes stop jolting the estimate.

    ``stride = k > 1`` (fitted lines only) keeps every k-th row after the fit: lines still come from
    the full-resolution scan, but a map of many overlapping keyframes holds k times fewer points
    (smaller kd-tree, faster queries); neighbours are then the kept rows of the same chain."""
    p = np.asarray(points, dtype=np.float64)
    ok = segments_from_ordered(p, max_segment_length, segment_range_factor)
    fin = np.isfinite(p[:, 0]) & np.isfinite(p[:, 1])  # (all(axis=1) over 2 columns is slower)
    pts = p.compress(fin, axis=0)  # (boolean indexing of rows is several times slower)
    next_ok = ok[fin]
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, 10), dtype=np.float64)
    next_ok[-1] = False
    if normal_window > 0:
        cen, nrm = _fit_lines(pts, next_ok, normal_window, max_flatness)
        if stride > 1 and n > stride:
            chain = np.cumsum(np.concatenate([[True], ~next_ok[:-1]]))
            keep = np.arange(0, n, stride)
            cen = cen[keep]
            nrm = nrm[keep]
            ck = chain[keep]
            n = keep.shape[0]
            next_ok = np.zeros(n, dtype=bool)
            next_ok[:-1] = ck[1:] == ck[:-1]
        pos = cen
    else:
        d = np.zeros_like(pts)
        d[:-1] = pts[1:] - pts[:-1]
        ln = np.hypot(d[:, 0], d[:, 1])
        ln[~next_ok] = 1.0
        nrm = np.stack([-d[:, 1] / ln, d[:, 0] / ln], axis=1)  # normal of segment (i, i+1)
        nrm[~next_ok] = 0.0
        pos = pts
    prev_ok = np.zeros(n, dtype=bool)
    prev_ok[1:] = next_ok[:-1]
    t = np.empty((n, 10), dtype=np.float64)
    t[:, COL_P:COL_P + 2] = pos
    t[:-1, COL_QN:COL_QN + 2] = pos[1:]
    t[1:, COL_QP:COL_QP + 2] = pos[:-1]
    t[~next_ok, COL_QN:COL_QN + 2] = FAR
    t[~prev_ok, COL_QP:COL_QP + 2] = FAR
    t[:, COL_NN:COL_NN + 2] = nrm
    if normal_window > 0:
        t[:, COL_NP:COL_NP + 2] = nrm
    else:
        t[0, COL_NP:COL_NP + 2] = 0.0
        t[1:, COL_NP:COL_NP + 2] = nrm[:-1]
    return t


def transform_table(table: np.ndarray, pose: Sequence[float]) -> np.ndarray:
    """A table moved by ``pose`` (points and neighbours rotated and translated, normals rotated).
    Neighbour stand-ins stay far away, so "no segment" survives the move."""
    x, y, th = (float(v) for v in pose)
    c = math.cos(th)
    s = math.sin(th)
    n = table.shape[0]
    v = table.reshape(n, 5, 2)
    out = np.empty_like(v)
    out[..., 0] = c * v[..., 0] - s * v[..., 1]
    out[..., 1] = s * v[..., 0] + c * v[..., 1]
    out[:, :3, 0] += x
    out[:, :3, 1] += y
    return out.reshape(n, 10)



def scan_points(ranges: np.ndarray, angles: np.ndarray, min_range: float = 0.0, max_range: float = math.inf) -> np.ndarray:
    """Ordered Cartesian points ``(N, 2)`` of a scan; beams without a usable return are NaN rows
    (kept so that scan order, and thus segment adjacency, is preserved)."""
    r = np.asarray(ranges, dtype=np.float64)
    ok = np.isfinite(r) & (r > min_range) & (r < max_range)
    rr = np.where(ok, r, np.nan)
    return np.stack([rr * np.cos(angles), rr * np.sin(angles)], axis=1)
