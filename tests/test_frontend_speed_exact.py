"""The laser front end's speed-ups give the answers of the code they replace (issue 16).

Each piece is compared with the plain computation it stands in for: the archive's array mirror with
``np.array`` of its lists, the correlative score grid's dilation with ``maximum_filter``, and a
remembered ICP match with a fresh one.
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import maximum_filter

from algos.correlative import ScoreGrid, _dilate3
from algos.icp import Matcher
from algos.icp_reference import Reference
from algos.rowmirror import ArchiveRows
from tests import product_params as pp
from tests.test_icp_matcher import finite, room_world, scan_at


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["add", "pop", "replace"]), st.floats(-50, 50)), max_size=300))
def test_archive_rows_mirror_the_lists(ops) -> None:
    rows = ArchiveRows()
    pos: list = []
    idx: list = []
    for i, (op, v) in enumerate(ops):
        if op == "add" or not pos:
            pos.append((v, -v, 0.5 * v))
            idx.append(i)
            rows.append(pos[-1], i)
        elif op == "pop":
            pos.pop(0)
            idx.pop(0)
            rows.popleft()
        else:  # every pose moved at once (the archive into another frame)
            pos = [(a + 1.0, b, c) for a, b, c in pos]
            rows.set_poses(np.array(pos))
        assert len(rows) == len(pos)
        if pos:
            p, k = rows.arrays()
            assert np.array_equal(p, np.array(pos)) and p.dtype == np.float64
            assert np.array_equal(k, np.array(idx)) and k.dtype == np.array(idx).dtype


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 40), st.integers(1, 40), st.integers(0, 10**6))
def test_dilation_equals_maximum_filter(h: int, w: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    g = (rng.random((h, w)) < 0.1).astype(np.float32)
    assert np.array_equal(_dilate3(g), maximum_filter(g, size=3))


def test_score_grid_equals_the_filtered_construction() -> None:
    rng = np.random.default_rng(3)
    for level in (0, 1, 3):
        p = rng.normal(size=(300, 2)) * 4.0
        grid = ScoreGrid(p, 0.1, 0.5, level)
        lo = p.min(axis=0) - 0.5
        assert np.array_equal(grid.origin, lo)
        ij = np.floor((p - lo) / 0.1).astype(int)
        g = np.zeros_like(grid.fine)
        g[ij[:, 0], ij[:, 1]] = 1.0
        g = np.maximum(g, maximum_filter(g, size=3) * 0.5)
        g[0, :] = g[-1, :] = 0.0
        g[:, 0] = g[:, -1] = 0.0
        assert np.array_equal(grid.fine, g)
        for k in range(1, level + 1):  # each level: the max of the level below over 2^k blocks
            s = 1 << (k - 1)
            prev = np.pad(grid.levels[k - 1], ((0, s), (0, s)))
            h, w = g.shape
            want = np.maximum(np.maximum(prev[:h, :w], prev[s:, :w]), np.maximum(prev[:h, s:], prev[s:, s:]))
            assert np.array_equal(grid.levels[k], want)


def test_remembered_match_is_a_fresh_match_and_a_copy() -> None:
    world = room_world()
    ref = Reference.from_tables([np.concatenate([
        Reference.from_scan(scan_at(world, (0, 0, 0), noise=0.01, seed=s), **pp.table()).table for s in (1, 2)
    ])])
    pts = finite(scan_at(world, (0.1, 0.05, 0.03), noise=0.01, seed=4))
    fresh = pp.matcher().match(ref, pts, (0.0, 0.0, 0.0))
    mem = Matcher(pp.icp(), remember_last=True)
    a = mem.match(ref, pts, (0.0, 0.0, 0.0))
    a.ok = False
    a.pose[0] = 99.0
    b = mem.match(ref, pts.copy(), (0.0, 0.0, 0.0))  # equal points, another array: still remembered
    for r in (b,):  # the caller's changes to a did not reach the remembered result
        assert r.ok == fresh.ok and np.array_equal(r.pose, fresh.pose)
        assert np.array_equal(r.covariance, fresh.covariance) and r.iterations == fresh.iterations
    moved = pts + 1e-3  # other points: matched again
    c = mem.match(ref, moved, (0.0, 0.0, 0.0))
    assert np.array_equal(c.pose, pp.matcher().match(ref, moved, (0.0, 0.0, 0.0)).pose)
