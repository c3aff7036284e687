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
* **Exact traversal, vectorised** (:mod:`algos.raytrace`): every cell a ray crosses, for all rays
  at once, and the cells rays share near the sensor crossed once.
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
* **Motion gate and scan poses** live in :mod:`algos.scan_pose` (:class:`RotationGate`,
  :func:`interpolate_pose`): they decide whether and where a scan enters the grid.

Coordinates: the grid is anchored at the map frame's origin; cell ``(ix, iy)`` covers
``[ix * res, (ix + 1) * res) × [iy * res, (iy + 1) * res)``. Arrays handed out are indexed ``[iy, ix]``
with row 0 at the *lowest* y (the image writer flips rows). This module is pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from algos.raytrace import covered_fraction, traverse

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
    """Parameters of :class:`OccupancyGrid` (SI units). ``check()`` lists inconsistent values.

    No defaults here: ``[mapping]`` (runtime/settings/mapping.py) is the one place they live."""

    resolution: float
    p_hit: float
    p_miss: float
    p_min: float
    p_max: float
    #: Returns beyond this are not marked as hits; every ray clears at most this far (m).
    max_range: float
    #: How far a beam without a return (+inf, or >= the sensor's range_max) clears (m), at most the
    #: sensor's range_max; 0 = not at all. NaN (never measured) never clears. Short by default,
    #: like Cartographer's ``missing_data_ray_length`` (5 m): "no return" also happens on glass and
    #: black surfaces, and clearing far through them erases real walls.
    no_return_range: float
    tile_size: int
    #: Time constant of the exponential decay of every cell towards unknown (s); 0 = no decay.
    decay_time: float
    #: Largest bounding box of observed cells (width × height, cells) a scan may grow the map to; a
    #: scan beyond it is rejected and counted. 0 = unbounded; never less than the active window (one
    #: scan's reach must always fit). A save needs about 6 bytes per cell of the box while it runs, so
    #: the default (16 M cells: 200 m × 200 m at 0.05 m) keeps it near 100 MB.
    max_cells: int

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


def _beam_lengths(
    p: GridParams, ranges: np.ndarray, range_min: float, range_max: float
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per beam of a scan: ``(use, length, hit)``: whether it updates the grid, how far its ray
    goes (m), whether its end cell is a hit (see :meth:`OccupancyGrid.integrate` for the rules)."""
    with np.errstate(invalid="ignore"):
        no_return = np.isposinf(ranges) | (ranges >= range_max)
        valid = np.isfinite(ranges) & (ranges >= max(range_min, 0.0)) & ~no_return
    hit = valid & (ranges <= p.max_range)
    clear_far = valid & ~hit  # a return beyond max_range: free up to max_range
    # A no-return says nothing was within the sensor's range_max: it clears no farther. NaN is
    # neither valid nor a no-return: it never touches a cell.
    nr_len = min(p.no_return_range, range_max) if 0 < range_max < math.inf else p.no_return_range
    clear_nr = no_return if nr_len > 0 else np.zeros_like(no_return)
    use = hit | clear_far | clear_nr
    return use, np.where(hit, ranges, np.where(clear_nr, nr_len, p.max_range)), hit


class OccupancyGrid:
    """The map: log-odds tiles, an active window that scans are written into, export as class codes.

    Storage: ``tiles`` holds every tile ever touched (``tile_size``² float32, keyed ``(ty, tx)``).
    Scans are written into a dense *active window* of whole tiles centred on the sensor and large
    enough for any ray (``2 * max_range`` plus a margin), with plain gather/scatter on flat indices.
    When the sensor moves so far that a scan would leave the window, the window's changed tiles are
    written back and the window is re-centred (a cost proportional to the window, once every few
    metres of travel, independent of the map's size). Export first writes the window back.

    Typical use: ``grid.integrate(pose, ranges, angles, origin=scan.origin, stamp=scan.stamp)`` per
    scan, then :meth:`classify` (or :mod:`runtime.mapsave`) to save it.
    """

    def __init__(self, params: GridParams) -> None:
        self.params = params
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

        use, length, hit = _beam_lengths(p, ranges, range_min, range_max)
        if not use.any():
            self.stats.empty += 1
            return False
        inv = 1.0 / p.resolution
        return self._insert(sx * inv, sy * inv, length[use] * inv, angles[use] + yaw, hit[use], stamp)

    def _insert(
        self, csx: float, csy: float, r: np.ndarray, a: np.ndarray, is_hit: np.ndarray, stamp: Optional[float]
    ) -> bool:
        """Write rays from the sensor at cell coordinates ``(csx, csy)``: lengths ``r`` (cells), map
        angles ``a`` (rad), ``is_hit`` per ray (its end cell is a hit). False when the scan would grow
        the map beyond ``max_cells``."""
        p = self.params
        # Everything in cells from here on.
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
        flat_free = traverse(csx - wx0, csy - wy0, lbx, lby, side, side, skip)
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


__all__ = [
    "GridParams",
    "GridStats",
    "Keyframe",
    "OccupancyGrid",
    "build_from_keyframes",
    "logit",
]
