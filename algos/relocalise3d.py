"""Relocalising a lost 3D odometry: a level translation search of a frame against the local map.

Why: a live odometry on a loaded host can lose the map (issue 17: a stretch of partial frames, or gaps
of seconds between registered frames, leaves the held pose metres from the sensor; every frame is
then rejected, since its points fall beyond the correspondence reach). The IMU keeps the rotation
(the gyro, bias removed, drifts degrees per minute), so what is unknown is mostly the position, and
mostly level (the walker walked on while the pose was held). A registration started within half a
voxel of the truth converges; so the search only has to find a start: every offset on a level grid
``step`` apart within ``radius`` of the held pose, scored by how many of the frame's registration
points have a map point within ``reach`` there (one KD-tree query per point and offset, vectorised;
no iteration), the best kept, ties going to the offset nearest the held pose (a corridor scores
alike along its length; the nearest is the least surprising).

Pure numpy/scipy; :class:`runtime.pipeline3d.Pipeline3D` decides when to search and gives the start to
:meth:`algos.odometry3d.Odometry3D.process`, whose acceptance rule (``min_inliers``) still decides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: Offsets scored per KD-tree query batch (bounds the temporaries: batch x source points x 3 floats).
BATCH = 64


@dataclass(frozen=True)
class Relocalisation:
    """The best start found: its pose (world from sensor), its score (source points with a map point
    within reach) and the score of the held pose itself, and how many offsets were scored."""

    pose: np.ndarray
    score: int
    held_score: int
    offsets: int


def level_offsets(radius: float, step: float) -> np.ndarray:
    """``(M, 3)`` offsets ``(dx, dy, 0)`` on a grid ``step`` apart within ``radius`` (the origin
    included), nearest first."""
    n = int(np.floor(radius / step))
    g = np.arange(-n, n + 1, dtype=np.float64) * step
    xx, yy = np.meshgrid(g, g, indexing="ij")
    off = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    d = np.hypot(off[:, 0], off[:, 1])
    keep = d <= radius + 1e-9
    off, d = off[keep], d[keep]
    return off[np.argsort(d, kind="stable")]


def search_translation(source: np.ndarray, tree: cKDTree, pose: np.ndarray, radius: float, step: float,
                       reach: float) -> Relocalisation:
    """Score the held ``pose`` moved by every :func:`level_offsets` offset (see the module doc);
    ``source``: the frame's registration points in the sensor frame. The offsets come nearest first
    and ``argmax`` takes the first of equal scores, so ties go to the nearest."""
    src_w = np.asarray(source, dtype=np.float64) @ pose[:3, :3].T + pose[:3, 3]
    off = level_offsets(radius, step)
    scores = np.zeros(off.shape[0], dtype=np.int64)
    for b in range(0, off.shape[0], BATCH):
        o = off[b:b + BATCH]
        q = (src_w[None, :, :] + o[:, None, :]).reshape(-1, 3)
        dist, _ = tree.query(q, k=1, distance_upper_bound=reach)
        scores[b:b + o.shape[0]] = np.isfinite(dist).reshape(o.shape[0], -1).sum(axis=1)
    best = int(np.argmax(scores)) if scores.size else 0
    out = np.array(pose, dtype=np.float64)
    if scores.size:
        out[:3, 3] = pose[:3, 3] + off[best]
    return Relocalisation(out, int(scores[best]) if scores.size else 0, int(scores[0]) if scores.size else 0,
                          int(off.shape[0]))


__all__ = ["Relocalisation", "level_offsets", "search_translation"]
