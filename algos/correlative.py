"""A multi-resolution correlative scan matcher (branch and bound over max-pooled grids).

Why: ICP needs a first guess within its basin (a few decimetres, a few degrees). A loop after a
long walk, or a fast turn without odometry, can be further off than that. The correlative matcher
searches a whole window (± ``window_xy`` m, ± ``window_yaw`` rad) exhaustively in effect, and ICP
then refines its answer.

How (the idea of Olson 2009 and of Cartographer's fast correlative matcher, Hess et al. 2016): the
reference points are rasterised into a score grid (each hit cell 1, its 8 neighbours 0.5: a
tolerance of about one cell). For a coarse level ``h``, a precomputed grid holds at each cell the
maximum of the fine grid over the ``2^h × 2^h`` block of translations starting there, so the score
of a coarse candidate bounds every fine translation in its block from above. Per yaw step (chosen
so the farthest point moves about one cell) all coarse candidates are scored, visited best first,
and a block is expanded at full resolution only when its bound beats the best full score so far.
The result is the same as the exhaustive search at full resolution, at a fraction of the cost.

Score: the mean grid value under the scan's points (0..1). Pure numpy (algos/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np
from scipy.ndimage import maximum_filter


@dataclass(frozen=True)
class CorrelativeParams:
    """No defaults here: they live in the ``[slam]`` settings (runtime/settings/slam.py)."""

    resolution: float
    window_xy: float
    window_yaw: float
    #: coarse level h: blocks of 2^h × 2^h fine translations
    levels: int
    max_points: int


@dataclass
class CorrelativeResult:
    pose: np.ndarray
    score: float
    #: candidates scored at full resolution (the work done)
    evaluated: int


class ScoreGrid:
    """The reference points rasterised (fine grid) with its max-pooled coarse version."""

    def __init__(self, points: np.ndarray, resolution: float, margin: float, level: int) -> None:
        p = np.asarray(points, dtype=np.float64)
        p = p[np.isfinite(p[:, 0]) & np.isfinite(p[:, 1])]
        self.res = float(resolution)
        lo = p.min(axis=0) - margin if p.shape[0] else np.zeros(2)
        hi = p.max(axis=0) + margin if p.shape[0] else np.ones(2)
        self.origin = lo
        shape = (np.ceil((hi - lo) / self.res).astype(int) + 1)
        g = np.zeros((int(shape[0]), int(shape[1])), dtype=np.float32)
        if p.shape[0]:
            ij = np.floor((p - lo) / self.res).astype(int)
            g[ij[:, 0], ij[:, 1]] = 1.0
            soft = maximum_filter(g, size=3) * 0.5
            g = np.maximum(g, soft)
        g[0, :] = g[-1, :] = 0.0
        g[:, 0] = g[:, -1] = 0.0
        self.fine = g
        self.block = 1 << int(level)
        # coarse[i, j] = max of fine[i:i+b, j:j+b]: the bound of every translation in the block
        pad = np.pad(g, ((0, self.block), (0, self.block)))
        h, w = g.shape
        coarse = g.copy()
        for a in range(self.block):
            for c in range(self.block):
                np.maximum(coarse, pad[a:a + h, c:c + w], out=coarse)
        self.coarse = coarse

    def cells(self, pts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        ij = np.floor((pts - self.origin) / self.res).astype(np.int64)
        return ij[:, 0], ij[:, 1]


def _lookup(grid: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Grid values at (i, j) with 0 outside; i/j can be (K, N) arrays. The grid's border row and
    column are 0 (the margin), so clipping an index onto the border reads 0."""
    h, w = grid.shape
    return grid.ravel()[np.clip(i, 0, h - 1) * w + np.clip(j, 0, w - 1)]


def match(
    reference: np.ndarray, points: np.ndarray, guess: Sequence[float], prm: CorrelativeParams,
    grid: Optional[ScoreGrid] = None,
) -> CorrelativeResult:
    """Best pose of ``points`` (scan frame) on ``reference`` (points in the reference frame) within
    the window around ``guess``; ``grid`` can be passed when the same reference is searched again."""
    q = np.asarray(points, dtype=np.float64)
    q = q[np.isfinite(q[:, 0]) & np.isfinite(q[:, 1])]
    g0 = np.asarray(guess, dtype=np.float64)
    if q.shape[0] == 0:
        return CorrelativeResult(g0.copy(), 0.0, 0)
    if prm.max_points > 0 and q.shape[0] > prm.max_points:
        q = q[:: -(-q.shape[0] // prm.max_points)]
    if grid is None:
        grid = ScoreGrid(reference, prm.resolution, prm.window_xy + 1.0, prm.levels)
    res, b = grid.res, grid.block
    rmax = float(np.max(np.hypot(q[:, 0], q[:, 1]))) or 1.0
    dth = min(math.acos(max(-1.0, 1.0 - res * res / (2.0 * rmax * rmax))), 0.05)
    n_th = int(math.ceil(prm.window_yaw / dth))
    n_xy = int(math.ceil(prm.window_xy / res))
    offs = np.arange(-n_xy, n_xy + 1, b)  # block corners (fine-cell offsets)
    best_score, best = -1.0, g0.copy()
    evaluated = 0
    cands = []
    rots = []
    for k in range(-n_th, n_th + 1):
        th = g0[2] + k * dth
        c, s = math.cos(th), math.sin(th)
        w = np.column_stack([c * q[:, 0] - s * q[:, 1] + g0[0], s * q[:, 0] + c * q[:, 1] + g0[1]])
        ci, cj = grid.cells(w)
        rots.append((th, ci, cj))
        # coarse scores of every block: (len(offs)^2,)
        di, dj = np.meshgrid(offs, offs, indexing="ij")
        sc = _lookup(grid.coarse, ci[None, :] + di.reshape(-1, 1), cj[None, :] + dj.reshape(-1, 1)).mean(axis=1)
        for m in range(sc.shape[0]):
            cands.append((float(sc[m]), len(rots) - 1, int(di.reshape(-1)[m]), int(dj.reshape(-1)[m])))
    cands.sort(key=lambda t: -t[0])
    fi, fj = (a.reshape(-1) for a in np.meshgrid(np.arange(b), np.arange(b), indexing="ij"))
    for bound, r, i0, j0 in cands:
        if bound <= best_score:
            break  # every remaining block is bounded below the best full-resolution score
        th, ci, cj = rots[r]
        di, dj = i0 + fi, j0 + fj
        keep = (np.abs(di) <= n_xy) & (np.abs(dj) <= n_xy)
        di, dj = di[keep], dj[keep]
        sc = _lookup(grid.fine, ci[None, :] + di[:, None], cj[None, :] + dj[:, None]).mean(axis=1)
        evaluated += int(sc.shape[0])
        m = int(np.argmax(sc))
        if sc[m] > best_score:
            best_score = float(sc[m])
            best = np.array([g0[0] + di[m] * res, g0[1] + dj[m] * res, th])
    return CorrelativeResult(best, max(best_score, 0.0), evaluated)


__all__ = ["CorrelativeParams", "CorrelativeResult", "ScoreGrid", "match"]
