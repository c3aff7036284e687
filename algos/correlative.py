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
    di_b, dj_b = (a.reshape(-1) for a in np.meshgrid(offs, offs, indexing="ij"))
    best_score, best = -1.0, g0.copy()
    evaluated = 0
    # every rotation's cells and coarse block scores at once (in chunks of rotations to bound the
    # memory): a Python loop per rotation costs more than the whole search on a small window
    ths = g0[2] + np.arange(-n_th, n_th + 1) * dth
    ci_all = np.empty((ths.size, q.shape[0]), dtype=np.int64)
    cj_all = np.empty_like(ci_all)
    coarse = np.empty((ths.size, di_b.size))
    step = max(1, 1_000_000 // max(1, di_b.size * q.shape[0]))
    for a in range(0, ths.size, step):
        c, s = np.cos(ths[a:a + step])[:, None], np.sin(ths[a:a + step])[:, None]
        wx = c * q[None, :, 0] - s * q[None, :, 1] + g0[0]
        wy = s * q[None, :, 0] + c * q[None, :, 1] + g0[1]
        ci = np.floor((wx - grid.origin[0]) / res).astype(np.int64)
        cj = np.floor((wy - grid.origin[1]) / res).astype(np.int64)
        ci_all[a:a + step], cj_all[a:a + step] = ci, cj
        coarse[a:a + step] = _lookup(grid.coarse, ci[:, None, :] + di_b[None, :, None],
                                     cj[:, None, :] + dj_b[None, :, None]).mean(axis=2)
    flat = coarse.reshape(-1)
    order = np.argsort(-flat, kind="stable")  # best bound first; ties in rotation, block order
    fi, fj = (a.reshape(-1) for a in np.meshgrid(np.arange(b), np.arange(b), indexing="ij"))
    nb = di_b.size
    for o in order:
        bound = float(flat[o])
        if bound <= best_score:
            break  # every remaining block is bounded below the best full-resolution score
        r, m0 = divmod(int(o), nb)
        di, dj = int(di_b[m0]) + fi, int(dj_b[m0]) + fj
        keep = (np.abs(di) <= n_xy) & (np.abs(dj) <= n_xy)
        di, dj = di[keep], dj[keep]
        sc = _lookup(grid.fine, ci_all[r][None, :] + di[:, None], cj_all[r][None, :] + dj[:, None]).mean(axis=1)
        evaluated += int(sc.shape[0])
        m = int(np.argmax(sc))
        if sc[m] > best_score:
            best_score = float(sc[m])
            best = np.array([g0[0] + di[m] * res, g0[1] + dj[m] * res, float(ths[r])])
    return CorrelativeResult(best, max(best_score, 0.0), evaluated)


__all__ = ["CorrelativeParams", "CorrelativeResult", "ScoreGrid", "match"]
