"""A 3D point cloud flattened into a 2D scan, with the semantics of ROS ``pointcloud_to_laserscan``.

The rules are those of ros-perception/pointcloud_to_laserscan (src/pointcloud_to_laserscan_node.cpp,
``cloudCallback``), re-expressed as vectorised numpy:

* beams: ``n = ceil((angle_max - angle_min) / angle_increment)``, every beam starts at +inf
  (``use_inf``; REP-117 "no return");
* a point is dropped when any coordinate is NaN, when ``z`` is outside ``[min_height, max_height]``,
  when its planar range ``hypot(x, y)`` is below ``range_min`` or above ``range_max``, or when its
  azimuth ``atan2(y, x)`` is outside ``[angle_min, angle_max]``;
* the bin is ``floor((angle - angle_min) / angle_increment)`` and each bin keeps its **nearest**
  return. (The C++ node can index one past the end for a point exactly at ``angle_max``; here that
  point goes to the last bin.)

Two additions that the flattened scan needs downstream: the ranges are measured from a configurable
``origin`` (x, y in the cloud's frame; the sensor's position, so the 2D mapper casts free space from the
right place) and each bin carries the time offset and reflectivity of the point it kept.
Pure numpy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np


@dataclass(frozen=True)
class CloudToScanParams:
    """Height band and angular grid of the flattened scan (m, rad). No defaults here: they live in the
    ``[obstacles]`` settings ``cloud_*`` (runtime/settings/obstacles.py), which build these objects."""

    min_height: float
    max_height: float
    angle_min: float
    angle_max: float
    angle_increment: float
    range_min: float
    range_max: float
    origin: Tuple[float, float]

    def __post_init__(self) -> None:
        if self.angle_increment <= 0:
            raise ValueError("angle_increment must be > 0")
        if self.angle_max <= self.angle_min:
            raise ValueError("angle_max must be > angle_min")
        if self.max_height < self.min_height:
            raise ValueError("max_height must be >= min_height")
        if self.range_max <= self.range_min:
            raise ValueError("range_max must be > range_min")

    @property
    def beams(self) -> int:
        return int(math.ceil((self.angle_max - self.angle_min) / self.angle_increment - 1e-9))


@dataclass(frozen=True)
class FlatScan:
    """The flattened scan: float32 ranges (+inf empty), intensities, per-beam time offsets (s), and
    how many points fell in the band (``used``) out of ``total``."""

    ranges: np.ndarray
    intensities: np.ndarray
    time_offsets: np.ndarray
    used: int
    total: int


def cloud_to_scan(
    xyz: np.ndarray,
    p: CloudToScanParams,
    time_offsets: Optional[np.ndarray] = None,
    reflectivity: Optional[np.ndarray] = None,
) -> FlatScan:
    """Flatten an (N, 3) cloud. ``time_offsets`` / ``reflectivity`` (N,) are optional per-point data."""
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n_total = pts.shape[0]
    nb = p.beams
    ranges = np.full(nb, np.inf, dtype=np.float32)
    inten = np.zeros(nb, dtype=np.float32)
    toff = np.zeros(nb, dtype=np.float32)
    if n_total == 0:
        return FlatScan(ranges, inten, toff, 0, 0)
    x = pts[:, 0] - p.origin[0]
    y = pts[:, 1] - p.origin[1]
    z = pts[:, 2]
    with np.errstate(invalid="ignore"):
        keep = ~(np.isnan(x) | np.isnan(y) | np.isnan(z))
        keep &= (z >= p.min_height) & (z <= p.max_height)
        r = np.hypot(x, y)
        keep &= (r >= p.range_min) & (r <= p.range_max)
        a = np.arctan2(y, x)
        keep &= (a >= p.angle_min) & (a <= p.angle_max)
    sel = np.flatnonzero(keep)
    if sel.size == 0:
        return FlatScan(ranges, inten, toff, 0, n_total)
    r = r[sel]
    b = np.floor((a[sel] - p.angle_min) / p.angle_increment).astype(np.int64)
    np.clip(b, 0, nb - 1, out=b)
    # Nearest per bin: sort by range, keep the first occurrence of each bin.
    order = np.argsort(r, kind="stable")
    bins_sorted = b[order]
    uniq, first = np.unique(bins_sorted, return_index=True)
    win = order[first]
    ranges[uniq] = r[win]
    if reflectivity is not None:
        inten[uniq] = np.asarray(reflectivity)[sel][win]
    if time_offsets is not None:
        toff[uniq] = np.asarray(time_offsets)[sel][win]
    return FlatScan(ranges, inten, toff, int(sel.size), n_total)
