"""A log-odds occupancy grid that grows in tiles, updated by exact vectorised ray casting.

Why it is built this way:

* **Log-odds with clamping** (Moravec & Elfes 1985; Thrun, Burgard & Fox, *Probabilistic Robotics*,
  ch. 9): a cell stores ``l = log(p / (1 - p))``; a hit adds ``logit(p_hit)``, a pass-through adds
  ``logit(p_miss)``. Clamping to ``[logit(p_min), logit(p_max)]`` keeps a cell able to change its mind
  quickly when the world changes (OctoMap's "clamping thresholds", Hornung et al. 2013, whose default
  probabilities 0.7 / 0.4 / 0.12 / 0.97 are the defaults here).
* **Each cell is updated at most once per scan**, hits taking precedence over misses (as Cartographer's
  range-data inserter does). Hundreds of beams cross the cells next to the sensor; counting each would
  make the free space near the trajectory absurdly certain and let one scan erase a thin wall that
  other beams of the same scan hit.
* **Exact traversal, vectorised.** The cells a segment crosses are the start cell plus one cell per
  grid-line crossing (Amanatides & Woo 1987). Every crossing of a vertical line ``x = k * res`` is
  computed for all rays at once with ``np.repeat``; the row at that crossing follows from the line
  parameter, and symmetrically for horizontal lines. No per-ray Python loop and no sort: the set of
  cells is what matters, not their order along the ray.
* **Tiles, never a preset size.** Cells live in ``tile_size``² float32 tiles in a dict keyed by tile
  index (negative indices allowed), so the map grows in every direction and an update touches only the
  tiles under the scan: its cost depends on the number and length of rays, not on the map's size.
* **Decay is exact and lazy.** Exponential decay of log-odds towards 0 (unknown) is a multiplication,
  so every tile remembers when it was last decayed and is multiplied by ``exp(-dt / decay_time)`` only
  when a scan touches it or the map is exported. No per-scan pass over the whole map.
* **A bounded extent.** Export is dense over the bounding box of every observed cell, so one scan
  placed at a wild pose (a clock glitch or a diverged match putting the sensor hundreds of metres
  away) would make every later save allocate width × height bytes several times over: a pose 400 m
  off diagonally costs about 400 MB per save, 600 m about 1 GB (issue 10). ``max_cells`` caps that
  bounding box: a scan that would grow it beyond the cap is not integrated and is counted
  (``stats.rejected_extent``), so the map's export size, and the memory a save needs, stay bounded.
* **Motion gate.** During a rotation spike the scan's deskew and the pose are least trustworthy and a
  smeared scan paints walls across free space; :class:`RotationGate` skips such scans.

Coordinates: the grid is anchored at the map frame's origin; cell ``(ix, iy)`` covers
``[ix * res, (ix + 1) * res) × [iy * res, (iy + 1) * res)``. Arrays handed out are indexed ``[iy, ix]``
with row 0 at the *lowest* y (the image writer flips rows). This module is pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

TileKey = Tuple[int, int]  # (tile_y, tile_x)

#: Largest active window (cells): 2**25 float32 = 128 MB, already too much for a 1 GB board.
MAX_WINDOW_CELLS = 2**25
#: Default cap on the observed bounding box (cells): 16 M cells = 200 m × 200 m at 0.05 m; a save of a
#: map that size needs about 100 MB while it runs (see ``GridParams.max_cells``).
DEFAULT_MAX_CELLS = 16_000_000


def window_side(max_range: float, resolution: float, tile_size: int) -> int:
    """Side (cells) of the active window a grid with these parameters uses."""
    reach = math.ceil(max_range / resolution) + 2
    return (2 * math.ceil(reach / tile_size) + 4) * tile_size


def logit(p: float) -> float:
    """``log(p / (1 - p))``: probability to log-odds."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"a probability strictly between 0 and 1 is needed, got {p}")
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class GridParams:
    """Parameters of :class:`OccupancyGrid` (SI units). ``check()`` lists inconsistent values."""

    resolution: float = 0.05
    p_hit: float = 0.7
    p_miss: float = 0.4
    p_min: float = 0.12
    p_max: float = 0.97
    #: Returns beyond this are not marked as hits; every ray clears at most this far (m).
    max_range: float = 30.0
    #: How far a beam without a return (+inf, or >= the sensor's range_max) clears (m), at most the
    #: sensor's range_max; 0 = not at all. NaN (never measured) never clears. Short by default,
    #: like Cartographer's ``missing_data_ray_length`` (5 m): "no return" also happens on glass and
    #: black surfaces, and clearing far through them erases real walls.
    no_return_range: float = 5.0
    tile_size: int = 64
    #: Time constant of the exponential decay of every cell towards unknown (s); 0 = no decay.
    decay_time: float = 0.0
    #: Largest bounding box of observed cells (width × height, cells) a scan may grow the map to; a
    #: scan beyond it is rejected and counted. 0 = unbounded; never less than the active window (one
    #: scan's reach must always fit). A save needs about 6 bytes per cell of the box while it runs, so
    #: the default (16 M cells: 200 m × 200 m at 0.05 m) keeps it near 100 MB.
    max_cells: int = DEFAULT_MAX_CELLS

    def check(self) -> List[str]:
        problems = []
        if not self.resolution > 0:
            problems.append("resolution must be > 0")
        if not 0.5 < self.p_hit < 1.0:
            problems.append("p_hit must be in (0.5, 1)")
        if not 0.0 < self.p_miss < 0.5:
            problems.append("p_miss must be in (0, 0.5)")
        if not 0.0 < self.p_min < 0.5 < self.p_max < 1.0:
            problems.append("clamping needs 0 < p_min < 0.5 < p_max < 1")
        if not self.max_range > 0:
            problems.append("max_range must be > 0")
        if not 0 <= self.no_return_range <= self.max_range:
            problems.append("no_return_range must be in [0, max_range]")
        if self.tile_size < 8:
            problems.append("tile_size must be >= 8")
        if self.decay_time < 0:
            problems.append("decay_time must be >= 0")
        if self.max_cells < 0:
            problems.append("max_cells must be >= 0")
        return problems


@dataclass
class Keyframe:
    """A scan with the pose it was taken at: what the grid is rebuilt from when poses change.

    ``pose`` is the base frame's ``(x, y, yaw)`` in the map frame; ``angles`` and ``origin`` are in the
    base frame (the scan's own frame, REP-103).
    """

    pose: Tuple[float, float, float]
    ranges: np.ndarray
    angles: np.ndarray
    origin: Tuple[float, float] = (0.0, 0.0)
    range_min: float = 0.0
    range_max: float = math.inf
    stamp: float = 0.0


@dataclass
class GridStats:
    """Counters of what the grid has done (for status and session.json)."""

    scans: int = 0
    gated: int = 0
    empty: int = 0
    rays: int = 0
    hits: int = 0
    cells_updated: int = 0
    #: Scans not integrated because they would have grown the map beyond ``max_cells``.
    rejected_extent: int = 0


_ARANGE = np.arange(1 << 16, dtype=np.float64)


def _arange(n: int) -> np.ndarray:
    """``np.arange(n)`` as float64, a view of a cached array (grown on demand)."""
    global _ARANGE
    if n > _ARANGE.shape[0]:
        _ARANGE = np.arange(max(n, 2 * _ARANGE.shape[0]), dtype=np.float64)
    return _ARANGE[:n]


def _traverse(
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
            tot = int(n.sum())
            if tot == 0:
                continue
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
            if major == 0:
                minor *= width
                minor += entered
            else:
                entered *= width
                minor += entered
            out.append(minor.astype(np.int64))
    return np.concatenate(out)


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
    flat = _traverse(sx - x0, sy - y0, lx, ly, w, h)
    iy, ix = np.divmod(flat, w)
    return ix + x0, iy + y0, np.floor(lx).astype(np.int64) + x0, np.floor(ly).astype(np.int64) + y0


class RotationGate:
    """Skip scans taken during rotation spikes (angular rate above ``max_rate``, rad/s).

    Rates arrive as ``(time, rate)`` samples (gyro norm or odometry yaw rate; times in any one clock);
    :meth:`allow` asks whether the peak over a scan's time span stays under the limit. A fixed ring of
    the latest samples keeps memory constant. ``max_rate <= 0`` disables the gate.
    """

    def __init__(self, max_rate: float, capacity: int = 512) -> None:
        self.max_rate = max_rate
        self._t = np.full(capacity, -np.inf)
        self._w = np.zeros(capacity)
        self._i = 0
        self.skipped = 0

    def add(self, t: float, rate: float) -> None:
        self._t[self._i] = t
        self._w[self._i] = abs(rate)
        self._i = (self._i + 1) % self._t.shape[0]

    def peak(self, t0: float, t1: float) -> float:
        """Largest |rate| among samples with ``t0 <= t <= t1`` (0 when there is none)."""
        sel = (self._t >= t0) & (self._t <= t1)
        return float(self._w[sel].max()) if sel.any() else 0.0

    def allow(self, t0: float, t1: float, extra_rate: float = 0.0) -> bool:
        """True when the scan spanning ``[t0, t1]`` may be integrated; counts refusals."""
        if self.max_rate <= 0:
            return True
        if max(self.peak(t0, t1), abs(extra_rate)) > self.max_rate:
            self.skipped += 1
            return False
        return True


@dataclass
class _Bounds:
    x0: int = 0
    y0: int = 0
    x1: int = -1
    y1: int = -1

    def empty(self) -> bool:
        return self.x1 < self.x0

    def add(self, x0: int, y0: int, x1: int, y1: int) -> None:
        if self.empty():
            self.x0, self.y0, self.x1, self.y1 = x0, y0, x1, y1
        else:
            self.x0 = min(self.x0, x0)
            self.y0 = min(self.y0, y0)
            self.x1 = max(self.x1, x1)
            self.y1 = max(self.y1, y1)


class OccupancyGrid:
    """The map: log-odds tiles, an active window that scans are written into, export as class codes.

    Storage: ``tiles`` holds every tile ever touched (``tile_size``² float32, keyed ``(ty, tx)``).
    Scans are written into a dense *active window* of whole tiles centred on the sensor and large
    enough for any ray (``2 * max_range`` plus a margin), with plain gather/scatter on flat indices.
    When the sensor moves so far that a scan would leave the window, the window's changed tiles are
    written back and the window is re-centred (a cost proportional to the window, once every few
    metres of travel, independent of the map's size). Export first writes the window back.

    Typical use: ``grid.integrate(pose, ranges, angles, origin=scan.origin, stamp=scan.stamp)`` per
    scan, then :meth:`classify` (or :mod:`runtime.mapfiles`) to save it.
    """

    def __init__(self, params: Optional[GridParams] = None) -> None:
        self.params = params or GridParams()
        problems = self.params.check()
        if problems:
            raise ValueError("; ".join(problems))
        p = self.params
        self.l_hit = np.float32(logit(p.p_hit))
        self.l_miss = np.float32(logit(p.p_miss))
        self.l_min = np.float32(logit(p.p_min))
        self.l_max = np.float32(logit(p.p_max))
        #: Cross the cells rays share near the sensor once (:func:`covered_fraction`); the same cells
        #: are updated either way, so this is only turned off to check exactly that.
        self.thin_rays = True
        t = p.tile_size
        side = window_side(p.max_range, p.resolution, t)
        #: Window side in tiles: twice the reach plus two tiles of slack on each side.
        self.window_tiles = side // t
        if side * side > MAX_WINDOW_CELLS:
            raise ValueError(
                f"max_range {p.max_range} m at {p.resolution} m needs a {side} x {side} cell active "
                f"window ({side * side * 4 / 2**20:.0f} MB); lower max_range or coarsen the resolution"
            )
        self.tiles: Dict[TileKey, np.ndarray] = {}
        self._decayed_at: Dict[TileKey, float] = {}
        self._win: Optional[np.ndarray] = None  # (side, side) float32
        self._win_t0: Tuple[int, int] = (0, 0)  # (ty, tx) of the window's first tile
        self._win_dirty = np.zeros((self.window_tiles, self.window_tiles), dtype=bool)
        self._win_decay = np.zeros((self.window_tiles, self.window_tiles), dtype=np.float64)
        self._observed = _Bounds()
        #: The effective cap on the observed bounding box (cells); 0 = none.
        self.max_cells = max(p.max_cells, side * side) if p.max_cells > 0 else 0
        self.stats = GridStats()
        self.recentres = 0
        self.last_stamp: Optional[float] = None

    # -- geometry ---------------------------------------------------------------------------------
    @property
    def resolution(self) -> float:
        return self.params.resolution

    def cell_of(self, x: float, y: float) -> Tuple[int, int]:
        """The ``(ix, iy)`` of the cell containing map point ``(x, y)``."""
        r = self.params.resolution
        return math.floor(x / r), math.floor(y / r)

    def origin_of(self, cell: Tuple[int, int]) -> Tuple[float, float]:
        """Map coordinates (m) of the lower-left corner of cell ``(ix, iy)``."""
        r = self.params.resolution
        return cell[0] * r, cell[1] * r

    def observed_bounds(self) -> Optional[Tuple[int, int, int, int]]:
        """``(ix0, iy0, ix1, iy1)`` (inclusive) of every cell ever updated; None for an empty map."""
        b = self._observed
        return None if b.empty() else (b.x0, b.y0, b.x1, b.y1)

    def _grown_cells(self, x0: int, y0: int, x1: int, y1: int) -> int:
        """Cells in the observed bounding box once the inclusive cell box ``x0..x1, y0..y1`` is added."""
        b = self._observed
        if not b.empty():
            x0, y0, x1, y1 = min(x0, b.x0), min(y0, b.y0), max(x1, b.x1), max(y1, b.y1)
        return (x1 - x0 + 1) * (y1 - y0 + 1)

    def memory_bytes(self) -> int:
        """Bytes held by tiles and the active window (O(1): safe to call from another thread while
        this grid is being updated)."""
        win = self._win.nbytes if self._win is not None else 0
        t = self.params.tile_size
        return win + len(self.tiles) * t * t * 4

    def clear(self) -> None:
        """Forget everything (a new mapping session)."""
        self.tiles.clear()
        self._decayed_at.clear()
        self._win = None
        self._win_dirty[:] = False
        self._observed = _Bounds()
        self.stats = GridStats()
        self.recentres = 0
        self.last_stamp = None

    # -- the active window ------------------------------------------------------------------------
    def _flush(self) -> None:
        """Write the window's changed tiles back into ``tiles``."""
        if self._win is None:
            return
        t = self.params.tile_size
        ty0, tx0 = self._win_t0
        for wy, wx in np.argwhere(self._win_dirty):
            wy, wx = int(wy), int(wx)
            key = (ty0 + wy, tx0 + wx)
            block = self._win[wy * t : wy * t + t, wx * t : wx * t + t]
            tile = self.tiles.get(key)
            if tile is None:
                self.tiles[key] = block.copy()
            else:
                tile[...] = block
            self._decayed_at[key] = float(self._win_decay[wy, wx])
        self._win_dirty[:] = False

    def _recentre(self, cx: int, cy: int) -> None:
        """Write the window back and load a new one centred on cell ``(cx, cy)``."""
        self._flush()
        t = self.params.tile_size
        n = self.window_tiles
        side = n * t
        if self._win is None:
            self._win = np.zeros((side, side), dtype=np.float32)
        ty0 = cy // t - n // 2
        tx0 = cx // t - n // 2
        self._win_t0 = (ty0, tx0)
        win = self._win
        win.fill(0.0)
        now = self.last_stamp if self.last_stamp is not None else 0.0
        self._win_decay.fill(now)
        tiles = self.tiles
        for wy in range(n):
            for wx in range(n):
                key = (ty0 + wy, tx0 + wx)
                tile = tiles.get(key)
                if tile is not None:
                    win[wy * t : wy * t + t, wx * t : wx * t + t] = tile
                    self._win_decay[wy, wx] = self._decayed_at.get(key, now)
        self.recentres += 1

    def _ensure_window(self, x0: int, y0: int, x1: int, y1: int, cx: int, cy: int) -> None:
        t = self.params.tile_size
        side = self.window_tiles * t
        if self._win is not None:
            wx0 = self._win_t0[1] * t
            wy0 = self._win_t0[0] * t
            if wx0 <= x0 and x1 < wx0 + side and wy0 <= y0 and y1 < wy0 + side:
                return
        self._recentre(cx, cy)

    def _decay_window(self, x0: int, y0: int, x1: int, y1: int, stamp: float) -> None:
        """Apply pending decay to the window tiles under a scan (only where it has grown > 1 %)."""
        tau = self.params.decay_time
        t = self.params.tile_size
        ty0, tx0 = self._win_t0
        a0, a1 = y0 // t - ty0, y1 // t - ty0 + 1
        b0, b1 = x0 // t - tx0, x1 // t - tx0 + 1
        since = self._win_decay[a0:a1, b0:b1]
        factor = np.exp(-np.maximum(stamp - since, 0.0) / tau)
        assert self._win is not None
        for dy, dx in np.argwhere(factor < 0.99):
            wy, wx = a0 + int(dy), b0 + int(dx)
            self._win[wy * t : wy * t + t, wx * t : wx * t + t] *= np.float32(factor[dy, dx])
            self._win_decay[wy, wx] = stamp

    # -- reading ----------------------------------------------------------------------------------
    def logodds(self, ix: int, iy: int, now: Optional[float] = None) -> float:
        """Log-odds of one cell (0 = unknown), with decay applied up to ``now`` when enabled."""
        t = self.params.tile_size
        ty, tx = iy // t, ix // t
        if self._win is not None:
            wy, wx = ty - self._win_t0[0], tx - self._win_t0[1]
            if 0 <= wy < self.window_tiles and 0 <= wx < self.window_tiles:
                v = float(self._win[iy - self._win_t0[0] * t, ix - self._win_t0[1] * t])
                return v * self._decay_factor(float(self._win_decay[wy, wx]), now)
        tile = self.tiles.get((ty, tx))
        if tile is None:
            return 0.0
        v = float(tile[iy - ty * t, ix - tx * t])
        return v * self._decay_factor(self._decayed_at.get((ty, tx)), now)

    def probability(self, x: float, y: float, now: Optional[float] = None) -> float:
        """Occupancy probability at map point ``(x, y)`` (0.5 where unknown)."""
        ix, iy = self.cell_of(x, y)
        return 1.0 / (1.0 + math.exp(-self.logodds(ix, iy, now)))

    def _decay_factor(self, since: Optional[float], now: Optional[float]) -> float:
        tau = self.params.decay_time
        if tau <= 0:
            return 1.0
        now = self.last_stamp if now is None else now
        if now is None or since is None or now <= since:
            return 1.0
        return math.exp(-(now - since) / tau)

    # -- writing ----------------------------------------------------------------------------------
    def integrate(
        self,
        pose: Sequence[float],
        ranges: np.ndarray,
        angles: np.ndarray,
        *,
        origin: Sequence[float] = (0.0, 0.0),
        range_min: float = 0.0,
        range_max: float = math.inf,
        stamp: Optional[float] = None,
    ) -> bool:
        """Insert one scan taken with the base frame at ``pose = (x, y, yaw)`` in the map frame.

        ``ranges`` (m) and ``angles`` (rad) are per beam in the base frame; rays start at ``origin``,
        the sensor's position in the base frame. REP-117: NaN (not measured: a blind window, an
        invalid reading) and beams shorter than ``range_min`` are ignored, never clear anything;
        +inf or >= ``range_max`` is a no-return (nothing within ``range_max``), which clears
        ``min(no_return_range, range_max)``. Returns False when the scan had no usable beam.
        ``stamp`` (s) drives the decay clock.
        """
        p = self.params
        ranges = np.asarray(ranges, dtype=np.float64).ravel()
        angles = np.asarray(angles, dtype=np.float64).ravel()
        if ranges.shape != angles.shape:
            raise ValueError(f"ranges {ranges.shape} and angles {angles.shape} differ in length")
        if stamp is not None:
            self.last_stamp = stamp if self.last_stamp is None else max(self.last_stamp, stamp)
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            raise ValueError(f"pose is not finite: {tuple(pose)}")
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = float(origin[0]), float(origin[1])
        sx = x + c * ox - s * oy
        sy = y + s * ox + c * oy

        with np.errstate(invalid="ignore"):
            no_return = np.isposinf(ranges) | (ranges >= range_max)
            valid = np.isfinite(ranges) & (ranges >= max(range_min, 0.0)) & ~no_return
        hit = valid & (ranges <= p.max_range)
        clear_far = valid & ~hit  # a return beyond max_range: free up to max_range
        # A no-return says nothing was within the sensor's range_max: it clears no farther.
        nr_len = min(p.no_return_range, range_max) if 0 < range_max < math.inf else p.no_return_range
        clear_nr = no_return if nr_len > 0 else np.zeros_like(no_return)
        use = hit | clear_far | clear_nr
        if not use.any():
            self.stats.empty += 1
            return False
        inv = 1.0 / p.resolution
        r = np.where(hit, ranges, np.where(clear_nr, nr_len, p.max_range))[use] * inv
        a = angles[use] + yaw
        is_hit = hit[use]
        # Everything in cells from here on.
        csx, csy = sx * inv, sy * inv
        bx = csx + r * np.cos(a)
        by = csy + r * np.sin(a)
        cx, cy = math.floor(csx), math.floor(csy)
        # Cell bounds of the scan, padded by one cell against rounding in the window shift below.
        ox0, ox1 = min(cx, math.floor(float(bx.min()))), max(cx, math.floor(float(bx.max())))
        oy0, oy1 = min(cy, math.floor(float(by.min()))), max(cy, math.floor(float(by.max())))
        if self.max_cells > 0 and self._grown_cells(ox0, oy0, ox1, oy1) > self.max_cells:
            self.stats.rejected_extent += 1
            return False
        x0, x1, y0, y1 = ox0 - 1, ox1 + 1, oy0 - 1, oy1 + 1
        self._ensure_window(x0, y0, x1, y1, cx, cy)
        assert self._win is not None
        t = p.tile_size
        side = self.window_tiles * t
        wy0, wx0 = self._win_t0[0] * t, self._win_t0[1] * t
        if p.decay_time > 0 and stamp is not None:
            self._decay_window(x0, y0, x1, y1, stamp)
        lbx = bx - wx0
        lby = by - wy0
        # Rays in beam order share their cells near the sensor: cross those once (covered_fraction).
        skip = covered_fraction(r, a) if self.thin_rays else None
        flat_free = _traverse(csx - wx0, csy - wy0, lbx, lby, side, side, skip)
        # End cells from the same shifted coordinates as the traversal, so the two always agree.
        flat_hit = np.floor(lby[is_hit]).astype(np.int64) * side + np.floor(lbx[is_hit]).astype(np.int64)
        win = self._win.reshape(-1)
        # Once per cell: gather the hits' values first, update the free cells (duplicates write
        # the same value), then overwrite the hit cells with their own update.
        hv = win[flat_hit]
        fv = win[flat_free]
        fv += self.l_miss
        np.maximum(fv, self.l_min, out=fv)
        win[flat_free] = fv
        hv += self.l_hit
        np.minimum(hv, self.l_max, out=hv)
        win[flat_hit] = hv

        ty0, tx0 = self._win_t0
        self._win_dirty[y0 // t - ty0 : y1 // t - ty0 + 1, x0 // t - tx0 : x1 // t - tx0 + 1] = True
        self._observed.add(ox0, oy0, ox1, oy1)
        self.stats.scans += 1
        self.stats.rays += int(r.shape[0])
        self.stats.hits += int(flat_hit.shape[0])
        self.stats.cells_updated += int(flat_free.shape[0])
        return True

    # -- rebuilding -------------------------------------------------------------------------------
    def rebuild(self, keyframes: Iterable[Keyframe]) -> int:
        """Clear the map and integrate ``keyframes`` in stamp order (after loop closure moved their
        poses). Returns the number of keyframes integrated."""
        self.clear()
        n = 0
        for kf in sorted(keyframes, key=lambda k: k.stamp):
            if self.integrate(
                kf.pose,
                kf.ranges,
                kf.angles,
                origin=kf.origin,
                range_min=kf.range_min,
                range_max=kf.range_max,
                stamp=kf.stamp,
            ):
                n += 1
        return n

    # -- export -----------------------------------------------------------------------------------
    def classify(
        self,
        occupied_thresh: float = 0.65,
        free_thresh: float = 0.196,
        *,
        occupied: int = 100,
        free: int = 0,
        unknown: int = -1,
        dtype: type = np.int8,
        bounds: Optional[Tuple[int, int, int, int]] = None,
        now: Optional[float] = None,
        pause: Optional[Callable[[], None]] = None,
    ) -> Tuple[np.ndarray, Tuple[int, int]]:
        """The map as class codes, ``[iy, ix]`` with row 0 at the lowest y, and the cell index
        ``(ix0, iy0)`` of element ``[0, 0]``.

        A cell is occupied when its probability is above ``occupied_thresh``, free when below
        ``free_thresh``, unknown otherwise (the strict comparisons of Nav2's trinary loader).
        Defaults give ROS OccupancyGrid values (100 / 0 / -1). ``bounds`` (inclusive cell indices)
        defaults to every observed cell; an empty map gives one unknown cell at the origin. Work is
        done tile by tile straight into the output, so peak memory is the output plus one tile.
        ``pause`` is called every 64 tiles: a caller on a worker thread can hand the interpreter to
        other threads there (many small numpy calls otherwise hold it for a whole switch interval).
        """
        if not 0.0 < free_thresh < occupied_thresh < 1.0:
            raise ValueError("need 0 < free_thresh < occupied_thresh < 1")
        self._flush()
        lo_l = np.float32(logit(free_thresh))
        hi_l = np.float32(logit(occupied_thresh))
        if bounds is None:
            bounds = self.observed_bounds() or (0, 0, 0, 0)
        x0, y0, x1, y1 = bounds
        w, h = x1 - x0 + 1, y1 - y0 + 1
        out = np.full((h, w), unknown, dtype=dtype)
        t = self.params.tile_size
        # class index per cell = 2 * occupied + free (never both), looked up in [unknown, free, occ].
        lut = np.array([unknown, free, occupied], dtype=dtype)
        for n, ((ty, tx), tile) in enumerate(self.tiles.items()):
            if pause is not None and n % 64 == 63:
                pause()
            r0 = max(y0, ty * t)
            r1 = min(y1, ty * t + t - 1) + 1
            c0 = max(x0, tx * t)
            c1 = min(x1, tx * t + t - 1) + 1
            if r1 <= r0 or c1 <= c0:
                continue
            src = tile[r0 - ty * t : r1 - ty * t, c0 - tx * t : c1 - tx * t]
            f = self._decay_factor(self._decayed_at.get((ty, tx)), now)
            if f != 1.0:
                src = src * np.float32(f)
            k = (src > hi_l).view(np.uint8) * np.uint8(2)
            k += (src < lo_l).view(np.uint8)
            np.take(lut, k, out=out[r0 - y0 : r1 - y0, c0 - x0 : c1 - x0])
        return out, (x0, y0)


def build_from_keyframes(keyframes: Iterable[Keyframe], params: Optional[GridParams] = None) -> OccupancyGrid:
    """A fresh grid made from keyframes (see :meth:`OccupancyGrid.rebuild`)."""
    g = OccupancyGrid(params)
    g.rebuild(keyframes)
    return g


@dataclass
class TrajectoryPoint:
    """One pose of the mapped trajectory: stamp (s) and ``(x, y, yaw)`` in the map frame."""

    stamp: float
    x: float
    y: float
    yaw: float


def interpolate_pose(
    t: float, t0: float, p0: Sequence[float], t1: float, p1: Sequence[float]
) -> Tuple[float, float, float]:
    """Pose at time ``t`` on the straight line between two stamped poses (yaw along the short arc);
    ``t`` outside ``[t0, t1]`` extrapolates linearly."""
    if t1 == t0:
        return float(p1[0]), float(p1[1]), float(p1[2])
    a = (t - t0) / (t1 - t0)
    dyaw = (float(p1[2]) - float(p0[2]) + math.pi) % (2 * math.pi) - math.pi
    yaw = float(p0[2]) + a * dyaw
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return (
        float(p0[0]) + a * (float(p1[0]) - float(p0[0])),
        float(p0[1]) + a * (float(p1[1]) - float(p0[1])),
        yaw,
    )


__all__ = [
    "GridParams",
    "GridStats",
    "Keyframe",
    "OccupancyGrid",
    "RotationGate",
    "TrajectoryPoint",
    "build_from_keyframes",
    "interpolate_pose",
    "logit",
    "trace_rays",
]
