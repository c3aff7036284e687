"""Obstacle classification around a rectangular rover footprint, from one 2D scan's arrays.

Pure numpy (no I/O, no runtime imports). The pipeline, in the order :func:`classify_scan` runs it:

1. **Reject** beams that are NaN, ±inf (no return, REP-117), below the sensor's ``range_min`` /
   above its ``range_max``, or outside the configured ``min_range``/``max_range``.
2. **Smooth** with a small running median over neighbouring beams (``smooth_window``, odd; 3 by
   default). Rejected beams enter the median as +inf, so one isolated short reading (a dust particle,
   a mixed-pixel spike) is removed, while any real object wider than a couple of beams survives.
3. **Project** to base_link: ``x = ox + r cos(a + yaw)``, ``y = oy + r sin(a + yaw)`` with the
   sensor's position/yaw in base_link (a LaserScan in base_link carries ``origin``; a scan in the
   sensor frame needs the configured offset).
4. **Footprint distance**: the Euclidean distance from the point to the rover's rectangle
   (``length`` × ``width`` centred at ``(center_x, 0)``), not to the sensor. Points inside the
   rectangle are the rover itself (mast, cables) and are dropped and counted.
5. **Cluster** consecutive valid returns (in beam order) while the gap between neighbours is at most
   ``d = alpha * (1 + r / r_max)`` — an adaptive threshold that grows with range because neighbouring
   beams on one surface drift apart linearly with range — and at most ``max_missing_beams`` empty
   beams lie between them. A full 360° scan's first and last clusters are merged when they touch
   across the wrap. Clusters with fewer than ``min_points`` returns are noise.
6. **Describe** each cluster: centroid, count, radius (largest distance of a member from the
   centroid), angular span (as seen from the sensor) and footprint distance (of its nearest member).
7. **Classify** with the radii beyond the footprint (defaults 0.7 / 1.5 / 2.0 m → CRITICAL /
   MODERATE / FRIENDLY, else CLEAR), counting only members inside the sector that matters for the
   direction of travel: seen from the footprint centre, within ``sector_half_angle`` of +x when
   driving forward, of −x when backing up (``"any"``: everything). The default half angle of 90°
   takes the whole front half-plane, so the front corners count and things behind the rover do not.
8. **Hysteresis** (:class:`Hysteresis`): a more severe level is taken at once; a less severe one
   only after ``clear_scans`` consecutive scans at least that calm, so the state does not chatter.

The adaptive threshold is the classic range-dependent breakpoint rule for 2D scan segmentation
(cf. the adaptive breakpoint detector of Borges & Aldon, 2004); the form ``alpha (1 + r/r_max)`` is the
one the issue asks for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Literal, Tuple

import numpy as np

Level = Literal["CRITICAL", "MODERATE", "FRIENDLY", "CLEAR"]
Direction = Literal["forward", "backward", "any"]
#: Most severe first; ``SEVERITY[level]`` is larger for more dangerous levels.
LEVELS: Tuple[str, ...] = ("CRITICAL", "MODERATE", "FRIENDLY", "CLEAR")
SEVERITY: Dict[str, int] = {"CLEAR": 0, "FRIENDLY": 1, "MODERATE": 2, "CRITICAL": 3}


@dataclass(frozen=True)
class Footprint:
    """The rover's rectangle in base_link (m). ``center_x`` is where its centre sits on the x axis
    (base_link is often the rear axle, so the centre is ahead of it). From the ``[obstacles]``
    settings ``footprint_*``."""

    length: float
    width: float
    center_x: float

    def distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance of each point from the rectangle's edge; 0 inside."""
        dx = np.maximum(np.abs(x - self.center_x) - 0.5 * self.length, 0.0)
        dy = np.maximum(np.abs(y) - 0.5 * self.width, 0.0)
        return np.hypot(dx, dy)


@dataclass(frozen=True)
class ObstacleParams:
    """Every knob of the classifier (SI units). No defaults here: they live, with units and ranges, in
    the ``[obstacles]`` settings (runtime/settings/obstacles.py), which build these objects."""

    footprint: Footprint
    critical_radius: float
    moderate_radius: float
    friendly_radius: float
    min_range: float
    max_range: float
    smooth_window: int
    cluster_alpha: float
    cluster_r_max: float
    min_points: int
    max_missing_beams: int
    sector_half_angle: float

    def __post_init__(self) -> None:
        if not 0 < self.critical_radius <= self.moderate_radius <= self.friendly_radius:
            raise ValueError("radii must satisfy 0 < critical <= moderate <= friendly")
        if self.smooth_window < 1 or self.smooth_window % 2 == 0:
            raise ValueError("smooth_window must be odd and >= 1")
        if self.min_points < 1:
            raise ValueError("min_points must be >= 1")
        if self.max_missing_beams < 0:
            raise ValueError("max_missing_beams must be >= 0")
        if self.cluster_alpha <= 0 or self.cluster_r_max <= 0:
            raise ValueError("cluster_alpha and cluster_r_max must be > 0")


@dataclass(frozen=True)
class Cluster:
    """One cluster in base_link (see :class:`runtime.messages.ObstacleCluster` for the wire form).
    ``distance`` is the footprint distance of its nearest member in the travel sector (+inf if none
    of its members is in the sector); ``in_sector`` says whether it counted."""

    x: float
    y: float
    count: int
    radius: float
    span: float
    distance: float
    in_sector: bool


@dataclass(frozen=True)
class Classification:
    """Result of one scan before hysteresis: its raw level, nearest footprint distance in the sector,
    the clusters (noise clusters excluded) and counters of what was dropped."""

    level: str
    nearest: float
    clusters: Tuple[Cluster, ...]
    valid: int
    rejected: int
    self_hits: int
    noise_clusters: int


def level_for(distance: float, p: ObstacleParams) -> str:
    """The level of one footprint distance (m)."""
    if distance <= p.critical_radius:
        return "CRITICAL"
    if distance <= p.moderate_radius:
        return "MODERATE"
    if distance <= p.friendly_radius:
        return "FRIENDLY"
    return "CLEAR"


def valid_mask(
    ranges: np.ndarray, range_min: float, range_max: float, p: ObstacleParams
) -> np.ndarray:
    """Beams with a usable return (finite, within the sensor's and the configured limits)."""
    r = np.asarray(ranges, dtype=np.float64)
    lo = max(float(range_min), p.min_range)
    hi = min(float(range_max), p.max_range) if math.isfinite(range_max) else p.max_range
    with np.errstate(invalid="ignore"):
        return np.isfinite(r) & (r >= lo) & (r <= hi)


def smooth(ranges: np.ndarray, valid: np.ndarray, window: int) -> np.ndarray:
    """Running median over ``window`` neighbouring beams; invalid beams count as +inf. Returns +inf
    where the median is not a usable range. Edges are padded with +inf."""
    r = np.where(valid, np.asarray(ranges, dtype=np.float64), np.inf)
    if window <= 1 or r.size == 0:
        return r
    h = window // 2
    padded = np.concatenate([np.full(h, np.inf), r, np.full(h, np.inf)])
    view = np.lib.stride_tricks.sliding_window_view(padded, window)
    # Median of a fixed small window via partition: the middle order statistic (window is odd).
    return np.partition(view, h, axis=1)[:, h]


def sector_mask(x: np.ndarray, y: np.ndarray, p: ObstacleParams, direction: str) -> np.ndarray:
    """Points that matter for the direction of travel, seen from the footprint centre."""
    if direction == "any" or p.sector_half_angle >= math.pi:
        return np.ones(x.shape, dtype=bool)
    dx = x - p.footprint.center_x
    if direction == "backward":
        dx = -dx
    ang = np.abs(np.arctan2(y, dx))
    return ang <= p.sector_half_angle


def cluster_labels(
    x: np.ndarray,
    y: np.ndarray,
    r: np.ndarray,
    p: ObstacleParams,
    full_circle: bool,
    beam: "np.ndarray | None" = None,
    n_beams: int = 0,
) -> np.ndarray:
    """Cluster index per point (points in beam order). Consecutive points join while their gap is at
    most ``alpha * (1 + r/r_max)``, with ``r`` the nearer of the two ranges (the conservative choice:
    it splits rather than merges two objects at different depths), and while no more than
    ``max_missing_beams`` beams between them are empty (``beam`` = beam index of each point): a real
    surface returns on neighbouring beams, while scattered spikes a few degrees apart would otherwise
    chain into a fake object at short range, where the Euclidean gap between beams is tiny."""
    n = x.size
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    gap = np.hypot(np.diff(x), np.diff(y))
    rr = np.minimum(r[1:], r[:-1])
    thresh = p.cluster_alpha * (1.0 + rr / p.cluster_r_max)
    breaks = gap > thresh
    if beam is not None:
        breaks |= np.diff(beam) > p.max_missing_beams + 1
    labels = np.concatenate([[0], np.cumsum(breaks)])
    if full_circle and labels[-1] > 0:
        g = math.hypot(x[0] - x[-1], y[0] - y[-1])
        wrap_ok = beam is None or (beam[0] + n_beams - beam[-1]) <= p.max_missing_beams + 1
        if wrap_ok and g <= p.cluster_alpha * (1.0 + min(r[0], r[-1]) / p.cluster_r_max):
            labels[labels == labels[-1]] = 0
    return labels


def classify_scan(
    ranges: np.ndarray,
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    p: ObstacleParams,
    origin: Tuple[float, float, float] = (0.0, 0.0, 0.0),
    direction: str = "forward",
) -> Classification:
    """Classify one scan. ``origin`` = (x, y, yaw) of the sensor in base_link; angles are the scan's
    own. ``direction`` picks the sector (forward, backward or any)."""
    r_all = np.asarray(ranges, dtype=np.float64).ravel()
    n_beams = r_all.size
    valid = valid_mask(r_all, range_min, range_max, p)
    rs = smooth(r_all, valid, p.smooth_window)
    keep = np.isfinite(rs)
    idx = np.flatnonzero(keep)
    r = rs[idx]
    ang = angle_min + angle_increment * idx.astype(np.float64)
    ox, oy, oyaw = origin
    x = ox + r * np.cos(ang + oyaw)
    y = oy + r * np.sin(ang + oyaw)
    dist = p.footprint.distance(x, y)
    outside = dist > 0.0
    self_hits = int(np.count_nonzero(~outside))
    idx, r, ang, x, y, dist = idx[outside], r[outside], ang[outside], x[outside], y[outside], dist[outside]
    rejected = int(n_beams - np.count_nonzero(valid))
    if idx.size == 0:
        return Classification("CLEAR", math.inf, (), int(np.count_nonzero(valid)), rejected, self_hits, 0)

    span_total = abs(angle_increment) * n_beams
    full_circle = span_total >= 2.0 * math.pi - 1.5 * abs(angle_increment)
    labels = cluster_labels(x, y, r, p, full_circle, idx, n_beams)
    n_cl = int(labels.max()) + 1
    insec = sector_mask(x, y, p, direction)

    counts = np.bincount(labels, minlength=n_cl)
    cx = np.bincount(labels, weights=x, minlength=n_cl) / counts
    cy = np.bincount(labels, weights=y, minlength=n_cl) / counts
    rad = np.zeros(n_cl)
    np.maximum.at(rad, labels, np.hypot(x - cx[labels], y - cy[labels]))
    dsec = np.full(n_cl, np.inf)
    np.minimum.at(dsec, labels, np.where(insec, dist, np.inf))
    # Angular span per cluster from its first and last member in beam order (wrap handled by
    # unwrapping members relative to the first one).
    order = np.arange(labels.size)
    first = np.full(n_cl, labels.size, dtype=np.int64)
    np.minimum.at(first, labels, order)
    a0 = ang[first][labels]
    rel = np.mod(ang - a0 + math.pi, 2.0 * math.pi) - math.pi
    lo = np.full(n_cl, np.inf)
    hi = np.full(n_cl, -np.inf)
    np.minimum.at(lo, labels, rel)
    np.maximum.at(hi, labels, rel)
    span = hi - lo + abs(angle_increment)

    clusters: List[Cluster] = []
    noise = 0
    nearest = math.inf
    for k in range(n_cl):
        if counts[k] < p.min_points:
            noise += 1
            continue
        d = float(dsec[k])
        ins = math.isfinite(d)
        clusters.append(
            Cluster(float(cx[k]), float(cy[k]), int(counts[k]), float(rad[k]), float(span[k]), d, ins)
        )
        if ins and d < nearest:
            nearest = d
    return Classification(
        level_for(nearest, p),
        nearest,
        tuple(clusters),
        int(np.count_nonzero(valid)),
        rejected,
        self_hits,
        noise,
    )


@dataclass
class Hysteresis:
    """Enter a more severe level at once; leave towards a calmer one only after ``clear_scans``
    consecutive scans that are all calmer than the current level. It then drops to the most severe
    level seen during those scans, so it never skips below what the recent scans showed.
    ``clear_scans`` comes from the ``[obstacles]`` settings; the other fields are state."""

    clear_scans: int
    level: str = "CLEAR"
    _calm: int = 0
    _worst_calm: int = 0

    def update(self, raw: str) -> str:
        s = SEVERITY[raw]
        cur = SEVERITY[self.level]
        if s >= cur:
            self.level = raw
            self._calm = 0
            self._worst_calm = 0
            return self.level
        self._worst_calm = s if self._calm == 0 else max(self._worst_calm, s)
        self._calm += 1
        if self._calm >= self.clear_scans:
            self.level = LEVELS[3 - self._worst_calm]
            self._calm = 0
            self._worst_calm = 0
        return self.level

    def reset(self, level: str = "CLEAR") -> None:
        self.level = level
        self._calm = 0
        self._worst_calm = 0


def worst(levels: List[str]) -> str:
    """The most severe of several levels (CLEAR for none)."""
    best = "CLEAR"
    for lv in levels:
        if SEVERITY[lv] > SEVERITY[best]:
            best = lv
    return best


__all__ = [
    "Classification",
    "Cluster",
    "Footprint",
    "Hysteresis",
    "LEVELS",
    "ObstacleParams",
    "SEVERITY",
    "classify_scan",
    "level_for",
    "worst",
]
