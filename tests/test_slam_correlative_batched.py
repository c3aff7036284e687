"""The batched, multi-level correlative search gives exactly the answer of the one-block-at-a-time
branch and bound it replaced (issue 16, replay speed): same pose, score and evaluation count, on
random references, windows, levels and margins (scan points off the grid included)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from algos.correlative import CorrelativeParams, CorrelativeResult, ScoreGrid, match


def _coarse(fine: np.ndarray, block: int) -> np.ndarray:
    """The coarse grid as it was built before: the max over every shift of the block."""
    h, w = fine.shape
    pad = np.pad(fine, ((0, block), (0, block)))
    out = fine.copy()
    for a in range(block):
        for c in range(block):
            np.maximum(out, pad[a:a + h, c:c + w], out=out)
    return out


def _lookup(grid: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    h, w = grid.shape
    return grid.ravel()[np.clip(i, 0, h - 1) * w + np.clip(j, 0, w - 1)]


def _one_block_at_a_time(q: np.ndarray, guess: np.ndarray, prm: CorrelativeParams, grid: ScoreGrid) -> CorrelativeResult:
    """The search as it was (e5a2f60): blocks visited best bound first, each expanded alone, until
    a bound does not beat the best; means compared, the first best kept. The oracle."""
    q = q[np.isfinite(q[:, 0]) & np.isfinite(q[:, 1])]
    if prm.max_points > 0 and q.shape[0] > prm.max_points:
        q = q[:: -(-q.shape[0] // prm.max_points)]
    res, b = grid.res, grid.block
    coarse_grid = _coarse(grid.fine, b)
    rmax = float(np.max(np.hypot(q[:, 0], q[:, 1]))) or 1.0
    dth = min(math.acos(max(-1.0, 1.0 - res * res / (2.0 * rmax * rmax))), 0.05)
    n_th, n_xy = int(math.ceil(prm.window_yaw / dth)), int(math.ceil(prm.window_xy / res))
    offs = np.arange(-n_xy, n_xy + 1, b)
    di_b, dj_b = (a.reshape(-1) for a in np.meshgrid(offs, offs, indexing="ij"))
    ths = guess[2] + np.arange(-n_th, n_th + 1) * dth
    ci_all = np.empty((ths.size, q.shape[0]), dtype=np.int64)
    cj_all = np.empty_like(ci_all)
    coarse = np.empty((ths.size, di_b.size))
    step = max(1, 1_000_000 // max(1, di_b.size * q.shape[0]))
    for a in range(0, ths.size, step):
        c, s = np.cos(ths[a:a + step])[:, None], np.sin(ths[a:a + step])[:, None]
        ci = np.floor((c * q[None, :, 0] - s * q[None, :, 1] + guess[0] - grid.origin[0]) / res).astype(np.int64)
        cj = np.floor((s * q[None, :, 0] + c * q[None, :, 1] + guess[1] - grid.origin[1]) / res).astype(np.int64)
        ci_all[a:a + step], cj_all[a:a + step] = ci, cj
        coarse[a:a + step] = _lookup(coarse_grid, ci[:, None, :] + di_b[None, :, None], cj[:, None, :] + dj_b[None, :, None]).mean(axis=2)
    flat = coarse.reshape(-1)
    fi, fj = (a.reshape(-1) for a in np.meshgrid(np.arange(b), np.arange(b), indexing="ij"))
    best_score, best, evaluated = -1.0, guess.copy(), 0
    for o in np.argsort(-flat, kind="stable"):
        if float(flat[o]) <= best_score:
            break
        r, m0 = divmod(int(o), di_b.size)
        di, dj = int(di_b[m0]) + fi, int(dj_b[m0]) + fj
        keep = (np.abs(di) <= n_xy) & (np.abs(dj) <= n_xy)
        di, dj = di[keep], dj[keep]
        sc = _lookup(grid.fine, ci_all[r][None, :] + di[:, None], cj_all[r][None, :] + dj[:, None]).mean(axis=1)
        evaluated += int(sc.shape[0])
        m = int(np.argmax(sc))
        if sc[m] > best_score:
            best_score = float(sc[m])
            best = np.array([guess[0] + di[m] * res, guess[1] + dj[m] * res, float(ths[r])])
    return CorrelativeResult(best, max(best_score, 0.0), evaluated)


def _case(seed: int):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 300))
    segs = rng.uniform(-6, 6, size=(5, 2, 2))
    u = rng.uniform(0, 1, size=(n, 1))
    k = rng.integers(0, 5, size=n)
    ref = segs[k, 0] * u + segs[k, 1] * (1 - u) + rng.normal(0, 0.02, (n, 2))
    th = rng.uniform(-0.3, 0.3)
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    q = (ref[rng.permutation(n)[: max(3, n // 2)]] - rng.uniform(-1, 1, 2)) @ rot
    if rng.uniform() < 0.3:  # points far off the reference grid
        q = np.vstack([q, rng.uniform(-25, 25, (15, 2))])
    res = float(rng.choice([0.05, 0.1, 0.25]))
    prm = CorrelativeParams(resolution=res, window_xy=float(rng.uniform(0.2, 2.5)), window_yaw=float(rng.uniform(0.05, 0.4)),
                            levels=int(rng.integers(0, 5)), max_points=int(rng.integers(10, 200)))
    guess = np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.2)])
    margin = float(rng.choice([prm.window_xy + 1.0, 0.3]))  # 0.3: the window reaches past the grid
    return ref, q, guess, prm, margin


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31))
def test_same_answer_as_one_block_at_a_time(seed: int) -> None:
    ref, q, guess, prm, margin = _case(seed)
    grid = ScoreGrid(ref, prm.resolution, margin, prm.levels)
    assert np.array_equal(grid.coarse, _coarse(grid.fine, grid.block))
    want = _one_block_at_a_time(q, guess, prm, grid)
    got = match(ref, q, guess, prm, grid=grid)
    assert np.array_equal(got.pose, want.pose), (got, want)
    assert got.score == want.score and got.evaluated == want.evaluated, (got, want)


def test_grid_reused_gives_the_same_answer() -> None:
    ref, q, guess, prm, margin = _case(7)
    grid = ScoreGrid(ref, prm.resolution, margin, prm.levels)
    a = match(ref, q, guess, prm, grid=grid)
    b = match(ref, q, guess, prm, grid=grid)  # the padded levels come from the cache now
    assert np.array_equal(a.pose, b.pose) and a.score == b.score and a.evaluated == b.evaluated
