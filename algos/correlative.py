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

How it is computed (for speed: a loop closure search was most of a `scout replay` with ``[slam]``):
the grids are padded with their edge cells, so a candidate's cells are a flat index plus an offset
(no clipping per candidate); blocks are expanded in batches, one gather per batch; and a block is
narrowed through the intermediate levels (2^(h-1), ..., 1) before the full-resolution scoring,
dropping quarters whose bound cannot beat the best. The answer is that of the plain
one-block-at-a-time search (tests/test_slam_correlative_batched.py keeps it as the oracle).

Score: the mean grid value under the scan's points (0..1). Pure numpy (algos/).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np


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
        # (extremes column by column: a reduction over the short axis of (N, 2) is several times slower)
        x, y = p[:, 0], p[:, 1]
        lo = np.array([x.min(), y.min()]) - margin if p.shape[0] else np.zeros(2)
        hi = np.array([x.max(), y.max()]) + margin if p.shape[0] else np.ones(2)
        self.origin = lo
        shape = (np.ceil((hi - lo) / self.res).astype(int) + 1)
        g = np.zeros((int(shape[0]), int(shape[1])), dtype=np.float32)
        if p.shape[0]:
            ij = np.floor((p - lo) / self.res).astype(int)
            g[ij[:, 0], ij[:, 1]] = 1.0
            g = np.maximum(g, _dilate3(g) * 0.5)
        g[0, :] = g[-1, :] = 0.0
        g[:, 0] = g[:, -1] = 0.0
        self.fine = g
        self.block = 1 << int(level)
        # levels[h][i, j] = max of fine[i:i+2^h, j:j+2^h] (0 past the far edges): the bound of every
        # translation in a block of 2^h x 2^h; each level is the max of four cells of the one below
        h, w = g.shape
        self.levels = [g]
        for k in range(int(level)):
            s = 1 << k
            prev = np.zeros((h + s, w + s), dtype=np.float32)
            prev[:h, :w] = self.levels[-1]
            self.levels.append(np.maximum(np.maximum(prev[:h, :w], prev[s:, :w]), np.maximum(prev[:h, s:], prev[s:, s:])))
        self.coarse = self.levels[-1]
        self._padded: Dict[int, Tuple[List[np.ndarray], int]] = {}

    def padded(self, pad: int) -> Tuple[List[np.ndarray], int]:
        """The :attr:`levels` flattened, each edge cell repeated ``pad`` cells outwards, and the
        padded row width. An index up to ``pad`` cells outside reads the edge cell, which is what
        clipping the index onto the grid reads: 0 on the fine grid (its border is 0), and a valid
        bound on the others, so a search adds offsets to flat indices without clipping every
        candidate. Cached per ``pad`` (a caller that keeps its grid searches it again)."""
        got = self._padded.get(pad)
        if got is None:
            flat = [np.pad(m, pad, mode="edge") for m in self.levels]
            got = ([m.ravel() for m in flat], int(flat[0].shape[1]))
            self._padded[pad] = got
        return got

    def cells(self, pts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        ij = np.floor((pts - self.origin) / self.res).astype(np.int64)
        return ij[:, 0], ij[:, 1]


def _dilate3(g: np.ndarray) -> np.ndarray:
    """The maximum over each cell's 3 × 3 neighbourhood, edge cells over the part that exists: the
    values of ``scipy.ndimage.maximum_filter(g, size=3)`` (its default edge mode reflects, which
    adds no new value). Four shifted maxima: a fraction of the filter's cost on the front end's
    small grids (issue 16)."""
    r = g.copy()
    np.maximum(r[1:], g[:-1], out=r[1:])
    np.maximum(r[:-1], g[1:], out=r[:-1])
    out = r.copy()
    np.maximum(out[:, 1:], r[:, :-1], out=out[:, 1:])
    np.maximum(out[:, :-1], r[:, 1:], out=out[:, :-1])
    return out


#: elements (candidates × points) gathered per numpy call: large calls, bounded memory (~16 MB of indices)
_CHUNK = 1 << 21


def match(
    reference: np.ndarray, points: np.ndarray, guess: Sequence[float], prm: CorrelativeParams,
    grid: Optional[ScoreGrid] = None,
) -> CorrelativeResult:
    """Best pose of ``points`` (scan frame) on ``reference`` (points in the reference frame) within
    the window around ``guess``; ``grid`` can be passed when the same reference is searched again.

    The result is that of visiting the coarse blocks best bound first, one at a time, and stopping
    at the first whose bound does not beat the best full score (see the module doc): the first
    best candidate in that order. It is computed in batches of blocks (:func:`_expand`), on sums
    rather than means (the grid holds multiples of 0.5, so a sum of a few hundred is exact in
    float32 and orders the candidates as their means do)."""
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
    # in-window offsets reach +-n_xy (a block's out-of-window ones n_xy + b - 1, read and ignored); a
    # cell index more than n_xy + 1 outside the grid is moved to n_xy + 1 outside (every in-window
    # offset from there still reads the padding, the edge, as clipping would)
    pad = 2 * n_xy + b
    grids, width = grid.padded(pad)
    coarse_grid = grids[-1]
    h, w = grid.fine.shape
    ths = g0[2] + np.arange(-n_th, n_th + 1) * dth
    base = np.empty((ths.size, q.shape[0]), dtype=np.int64)
    boff = di_b * width + dj_b
    bounds = np.empty((ths.size, di_b.size), dtype=np.float32)
    # every rotation's cells and coarse block sums at once, in chunks of rotations (the chunks,
    # and so the cos/sin calls, are those of the one-block-at-a-time search this reproduces)
    step = max(1, 1_000_000 // max(1, di_b.size * q.shape[0]))
    for a in range(0, ths.size, step):
        c, s = np.cos(ths[a:a + step])[:, None], np.sin(ths[a:a + step])[:, None]
        wx = c * q[None, :, 0] - s * q[None, :, 1] + g0[0]
        wy = s * q[None, :, 0] + c * q[None, :, 1] + g0[1]
        ci = np.clip(np.floor((wx - grid.origin[0]) / res).astype(np.int64), -n_xy - 1, h + n_xy)
        cj = np.clip(np.floor((wy - grid.origin[1]) / res).astype(np.int64), -n_xy - 1, w + n_xy)
        base[a:a + step] = (ci + pad) * width + (cj + pad)
    per = max(1, _CHUNK // max(1, di_b.size * q.shape[0]))
    for a in range(0, ths.size, per):
        bounds[a:a + per] = coarse_grid[base[a:a + per, None, :] + boff[None, :, None]].sum(axis=2, dtype=np.float32)
    flat = bounds.reshape(-1)
    order = np.argsort(-flat, kind="stable")  # best bound first; ties in rotation, block order
    best_sum, win, pos_win = _expand(grids, base, flat, order, di_b, dj_b, n_xy, width)
    r, m0 = divmod(int(order[pos_win]), di_b.size)
    di, dj = _block_candidates(int(di_b[m0]), int(dj_b[m0]), b, n_xy)
    best = np.array([g0[0] + di[win] * res, g0[1] + dj[win] * res, float(ths[r])])
    score = float(np.float32(float(best_sum) / q.shape[0]))  # the mean, as numpy's float32 mean rounds it
    # the one-at-a-time search scores every block bounded above the best, and those bounded equal
    # up to the winner's
    n_vis = max(int(np.count_nonzero(flat > best_sum)), pos_win + 1)
    span = np.minimum(offs + b - 1, n_xy) - offs + 1  # in-window offsets per block corner, each axis
    cnt = np.multiply.outer(span, span).reshape(-1)
    evaluated = int(cnt[order[:n_vis] % di_b.size].sum())
    return CorrelativeResult(best, max(score, 0.0), evaluated)


def _expand(
    grids: List[np.ndarray], base: np.ndarray, flat: np.ndarray, order: np.ndarray, di_b: np.ndarray,
    dj_b: np.ndarray, n_xy: int, width: int,
) -> Tuple[float, int, int]:
    """Branch and bound over the blocks in ``order`` (best bound first): (best fine sum, the
    winner's index among its block's in-window candidates, the winner block's position in ``order``).

    Same answer as expanding one block at a time and stopping at the first block whose bound is
    not above the best so far, keeping the first best. Each batch takes the next blocks still
    bounded above the best (a prefix, as the bounds are sorted), narrows them down the levels
    (a quarter block is kept only while its bound beats the best before the batch, which no
    candidate in a dropped one can), scores what is left at full resolution in one gather, and
    replays the one-at-a-time rule on the block maxima to find where it stops."""
    top_level = len(grids) - 1
    b = 1 << top_level
    nb, n_pts = di_b.size, base.shape[1]
    sorted_bounds = flat[order]
    best, win, pos_win = -1.0, 0, 0
    pos, size, cap = 0, 4, max(1, 4 * _CHUNK // (b * b * n_pts))
    while pos < order.size:
        live = int(np.searchsorted(-sorted_bounds[pos:], -best, side="left"))
        if live == 0:
            break
        k = min(size, live, cap)
        size *= 2
        r, m0 = np.divmod(order[pos:pos + k], nb)
        # (block in batch, offset i, offset j) of the sub-blocks still alive, level by level
        blk = np.arange(k)
        di, dj = di_b[m0], dj_b[m0]
        for lev in range(top_level - 1, -1, -1):
            s = 1 << lev
            blk = np.repeat(blk, 4)
            di = (np.repeat(di, 4).reshape(-1, 4) + np.array([0, 0, s, s])).reshape(-1)
            dj = (np.repeat(dj, 4).reshape(-1, 4) + np.array([0, s, 0, s])).reshape(-1)
            keep = (di <= n_xy) & (dj <= n_xy)  # quarters wholly past the window's far edge
            blk, di, dj = blk[keep], di[keep], dj[keep]
            sc = _sums(grids[lev], base, r[blk], di * width + dj)
            if lev == 0:
                break
            alive = sc > best
            blk, di, dj = blk[alive], di[alive], dj[alive]
        if top_level == 0:
            blk, di, dj = np.arange(k), di_b[m0], dj_b[m0]
            sc = _sums(grids[0], base, r, di * width + dj)
        sc = np.where((np.abs(di) <= n_xy) & (np.abs(dj) <= n_xy), sc, np.float32(-1.0))
        # per block: its best sum and, among candidates with it, the first in the block's row order
        top = np.full(k, -1.0)
        np.maximum.at(top, blk, sc.astype(np.float64))
        before = np.maximum.accumulate(np.concatenate(([best], top)))
        stop = np.flatnonzero(sorted_bounds[pos:pos + k] <= before[:-1])
        end = int(stop[0]) if stop.size else k
        if before[end] > best:
            first = int(np.flatnonzero(top[:end] == before[end])[0])
            best, pos_win = float(before[end]), pos + first
            mine = (blk == first) & (sc == top[first])
            fi, fj = di[mine] - di_b[m0[first]], dj[mine] - dj_b[m0[first]]
            lin = int(np.min(fi * b + fj))
            # its index among the block's in-window candidates (they keep the block's row order)
            inside = _inside(int(di_b[m0[first]]), int(dj_b[m0[first]]), b, n_xy)
            win = int(np.count_nonzero(inside[:lin]))
        if stop.size:
            break
        pos += k
    return best, win, pos_win


def _sums(grid: np.ndarray, base: np.ndarray, rot: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Sum over the points of ``grid`` at each candidate: ``base[rot]`` its rotation's flat cells
    of the points, ``off`` its flat offset; in chunks (bounded memory)."""
    out = np.empty(off.shape[0], dtype=np.float32)
    step = max(1, _CHUNK // max(1, base.shape[1]))
    for a in range(0, off.shape[0], step):
        out[a:a + step] = grid[base[rot[a:a + step]] + off[a:a + step, None]].sum(axis=1, dtype=np.float32)
    return out


def _inside(di0: int, dj0: int, b: int, n_xy: int) -> np.ndarray:
    """Which of the block's b × b fine offsets (row by row) are inside the window."""
    fi, fj = (a.reshape(-1) for a in np.meshgrid(np.arange(b), np.arange(b), indexing="ij"))
    return (np.abs(di0 + fi) <= n_xy) & (np.abs(dj0 + fj) <= n_xy)


def _block_candidates(di0: int, dj0: int, b: int, n_xy: int) -> Tuple[np.ndarray, np.ndarray]:
    """The fine offsets of the block with corner (di0, dj0) inside the window, row by row."""
    fi, fj = (a.reshape(-1) for a in np.meshgrid(np.arange(b), np.arange(b), indexing="ij"))
    keep = _inside(di0, dj0, b, n_xy)
    return (di0 + fi)[keep], (dj0 + fj)[keep]


__all__ = ["CorrelativeParams", "CorrelativeResult", "ScoreGrid", "match"]
