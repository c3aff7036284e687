"""Exact, vectorised ray traversal of a grid: the cells each segment from one start point crosses.

Why it is built this way:

* **Exact traversal, vectorised.** The cells a segment crosses are the start cell plus one cell per
  grid-line crossing (Amanatides & Woo 1987). Every crossing of a vertical line ``x = k * res`` is
  computed for all rays at once with ``np.repeat``; the row at that crossing follows from the line
  parameter, and symmetrically for horizontal lines. No per-ray Python loop and no sort: the set of
  cells is what matters, not their order along the ray.
* **Shared cells crossed once.** A dense scan crosses the cells next to the sensor many times over;
  :func:`covered_fraction` says how much of each ray other rays are known to cover, and
  :func:`traverse` leaves those crossings out (the set of cells stays exactly the same).

Coordinates are in cells (floats), relative to a window; :func:`trace_rays` is the map-coordinate
form for tests and tools. :mod:`algos.grid` writes the cells into its log-odds tiles. Pure numpy.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

_ARANGE = np.arange(1 << 16, dtype=np.float64)


def _arange(n: int) -> np.ndarray:
    """``np.arange(n)`` as float64, a view of a cached array (grown on demand)."""
    global _ARANGE
    if n > _ARANGE.shape[0]:
        _ARANGE = np.arange(max(n, 2 * _ARANGE.shape[0]), dtype=np.float64)
    return _ARANGE[:n]


def traverse(
    ax: float,
    ay: float,
    bx: np.ndarray,
    by: np.ndarray,
    width: int,
    height: int,
    skip: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Flat indices ``row * width + col`` of every cell crossed by the segments from ``(ax, ay)`` to
    each ``(bx[i], by[i])``, start and end cells included; coordinates are in cells, relative to a
    window of ``width`` × ``height`` cells that contains every segment. Duplicates are left in.

    Each grid-line crossing enters exactly one new cell (Amanatides & Woo 1987). For the ``j``-th
    crossing of a vertical line the column entered is ``ix0 + s * (j + 1)`` and the row is
    ``floor(y at that crossing)``, where ``y = y_first + j * slope``; symmetrically for horizontal
    lines. All crossings of all rays are produced at once with ``np.repeat``. The arithmetic is
    float64, relative to the window and local to each ray (``j`` counts from the ray's first
    crossing), so rounding stays around 1e-13 cells. At an exact grid corner the diagonal cell is
    entered (the minor coordinate is rounded towards the direction of motion).

    ``skip`` (per ray, a fraction of its length in [0, 1]): crossings within that fraction of the ray
    from the start may be left out, because other rays are known to cross the same cells there (see
    :func:`covered_fraction`). The crossings kept are computed exactly as without it, from the common
    start, so they are a subset of the full traversal's cells; at most one crossing more than the
    fraction allows is kept per family (the count is rounded down, less one).
    """
    ix0 = math.floor(ax)
    iy0 = math.floor(ay)
    ix1 = np.floor(bx).astype(np.int64)
    iy1 = np.floor(by).astype(np.int64)
    dx = bx - ax
    dy = by - ay
    # Start cell, and every end cell explicitly (rounding must not be able to drop one).
    out = [np.array([iy0 * width + ix0], dtype=np.int64), iy1 * width + ix1]
    for major in (0, 1):
        if major == 0:  # crossings of vertical lines: the column changes
            a0, a_start, b_start, i1, da, db, hi = ix0, ax, ay, ix1, dx, dy, height - 1
        else:  # crossings of horizontal lines: the row changes
            a0, a_start, b_start, i1, da, db, hi = iy0, ay, ax, iy1, dy, dx, width - 1
        for s, down in ((1, False), (1, True), (-1, False), (-1, True)):
            n = (i1 - a0) * s
            # Rays that cross lines of this family in direction s, grouped by the sign of their
            # minor-axis motion (which decides the side taken at an exact corner).
            sel = (n > 0) & ((db < 0) if down else (db >= 0))
            if not sel.any():
                continue
            n = n[sel]
            da_sel = da[sel]
            slope = db[sel] / da_sel  # minor-axis cells per major-axis cell
            first_line = a0 + (1 if s > 0 else 0)
            if skip is None:
                line0 = first_line - s * (np.cumsum(n) - n)
            else:
                # Crossings j < j0 lie within the covered fraction: |da| * fraction lines at least
                # are crossed there (less one for the fractional first cell); start at j0.
                j0 = np.floor(np.abs(da_sel) * skip[sel]).astype(np.int64)
                j0 -= 1
                np.maximum(j0, 0, out=j0)
                np.minimum(j0, n, out=j0)
                n = n - j0
                keep = n > 0
                if not keep.all():
                    n, j0, slope = n[keep], j0[keep], slope[keep]
                line0 = first_line + s * j0 - s * (np.cumsum(n) - n)
            if int(n.sum()) == 0:
                continue
            out.append(_crossed_cells(line0, n, slope, s, down, a_start, b_start, hi, major == 0, width))
    return np.concatenate(out)


def _crossed_cells(
    line0: np.ndarray,
    n: np.ndarray,
    slope: np.ndarray,
    s: int,
    down: bool,
    a_start: float,
    b_start: float,
    hi: int,
    vertical: bool,
    width: int,
) -> np.ndarray:
    """Flat indices of the cells entered at the ``n[i]`` consecutive line crossings of each ray ``i``
    of one group of :func:`traverse` (one line family, direction ``s``, minor-axis sign ``down``).
    Crossing ``k`` of the group (counted over all its rays) lies on line ``line0[ray] + s * k``;
    ``slope[i]`` is the ray's minor-axis cells per major-axis cell, ``a_start, b_start`` the common
    start (major, minor), ``hi`` the largest minor index; ``vertical``: the lines are ``x = const``
    (the column changes). Split out of :func:`traverse` only to keep each function readable."""
    tot = int(n.sum())
    # Line crossed by crossing k (global index over the group): first_line + s * j with
    # j = k - starts[ray] (+ j0); integers, so exact in float64.
    line = np.repeat(line0.astype(np.float64), n)
    if s > 0:
        line += _arange(tot)
    else:
        line -= _arange(tot)
    # Minor coordinate at the crossing, from the ray's own start (no cancellation).
    minor = line - a_start
    minor *= np.repeat(slope, n)
    minor += b_start
    if down:
        # Moving towards lower cells, a crossing exactly on a minor grid line (a corner)
        # enters the cell below/left of that line: ceil(v) - 1, which is floor(v) elsewhere.
        np.ceil(minor, out=minor)
        minor -= 1.0
    else:
        np.floor(minor, out=minor)
    # Rounding (~1e-13 cells) can only move a crossing that is within that distance of a
    # corner to the neighbouring cell, which the segment touches; the window has a cell of
    # padding, and this clip guarantees an index inside it whatever the input.
    np.maximum(minor, 0.0, out=minor)  # (np.clip's Python wrapper costs more than both)
    np.minimum(minor, hi, out=minor)
    entered = line  # the cell entered: the line itself going up, the one below going down
    if s < 0:
        entered -= 1.0
    if vertical:
        minor *= width
        minor += entered
    else:
        entered *= width
        minor += entered
    return minor.astype(np.int64)


#: Rays the covered-fraction argument trusts to reach this close (cells) to their end or to the
#: distance where their neighbours drift a cell apart; two cells keep it clear of every edge case.
COVER_MARGIN = 2.0


def covered_fraction(lengths: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Per ray from one start, the fraction of its length whose cells other rays cross too.

    Why: a dense scan (1440 beams at 0.25°) crosses the cells near the sensor several times over
    (four times on average on the handheld bench), and each crossing costs as much as a new cell. Rays
    ``j - l`` and ``j + l`` bracket ray ``j``; while the wedge between them is narrower than one cell
    (up to ``1 / angle`` cells from the start, the angle between them in radians), a cell that ray
    ``j`` crosses cannot fit between them, so one of them crosses it too, provided both reach that far.
    Applied level by level (odd rays bracketed by multiples of 2, those by multiples of 4, ...), the
    rays kept whole (every 2**k-th) and the tails of the others together cross exactly the cells the
    full rays cross, with ``COVER_MARGIN`` cells to spare at every bound. Rays that are not bracketed
    in angle (unsorted, a seam, a gap of more than ~30°) are kept whole. ``lengths`` in cells.
    """
    r = np.asarray(lengths, dtype=np.float64)
    th = np.asarray(angles, dtype=np.float64)
    n = r.shape[0]
    if n < 3:
        return np.zeros(n)
    # Ray j's level is its lowest set bit l (j = l mod 2l): bracketed by j - l and j + l. Levels do
    # not depend on each other's results, so all are computed in one pass.
    j = np.arange(1, n - 1)
    step = j & -j
    hi = j + step
    keep = hi < n
    j, step, hi = j[keep], step[keep], hi[keep]
    lo = j - step
    tl, tj, th_hi = th[lo], th[j], th[hi]
    width = np.abs(th_hi - tl)
    ok = (tj - tl) * (th_hi - tj) > 0.0
    ok &= width < 0.5
    reach = np.divide(1.0, width, out=np.zeros_like(width), where=ok)
    c = np.minimum(np.minimum(reach, r[j]), np.minimum(r[lo], r[hi]))
    c -= COVER_MARGIN
    np.maximum(c, 0.0, out=c)
    cover = np.zeros(n)
    cover[j] = c
    return np.divide(cover, r, out=np.zeros_like(cover), where=r > 0)


def trace_rays(
    start: Tuple[float, float], ends: np.ndarray, resolution: float
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cells crossed by segments from one start point to each end point (map coordinates, m).

    Returns ``(ix, iy, end_ix, end_iy)``: ``ix, iy`` list every cell some segment passes through,
    the start and end cells included (duplicates across rays left in), and ``end_ix, end_iy`` the
    cell of each end point, one per ray. A segment through a grid corner enters the diagonal cell.
    This is the traversal :meth:`OccupancyGrid.integrate` uses, exposed for tests and tools.
    """
    ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
    inv = 1.0 / resolution
    sx, sy = float(start[0]) * inv, float(start[1]) * inv
    ex, ey = ends[:, 0] * inv, ends[:, 1] * inv
    # The window is padded by a cell so that rounding in the shift below cannot leave it; end
    # cells are taken from the same shifted coordinates as the traversal, so they always agree.
    x0 = math.floor(min(sx, float(ex.min()) if ex.size else sx)) - 1
    y0 = math.floor(min(sy, float(ey.min()) if ey.size else sy)) - 1
    x1 = math.floor(max(sx, float(ex.max()) if ex.size else sx)) + 1
    y1 = math.floor(max(sy, float(ey.max()) if ey.size else sy)) + 1
    w, h = x1 - x0 + 1, y1 - y0 + 1
    lx, ly = ex - x0, ey - y0
    flat = traverse(sx - x0, sy - y0, lx, ly, w, h)
    iy, ix = np.divmod(flat, w)
    return ix + x0, iy + y0, np.floor(lx).astype(np.int64) + x0, np.floor(ly).astype(np.int64) + y0



__all__ = ["COVER_MARGIN", "covered_fraction", "trace_rays", "traverse"]
