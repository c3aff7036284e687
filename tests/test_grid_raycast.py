"""Ray casting of the occupancy grid: hand-computed cells, exactness against geometry, integration rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from algos import raytrace as RT
from algos.grid import OccupancyGrid, logit
from algos.raytrace import trace_rays
from tests import product_params as pp


def cells(start, end, res=1.0):
    cx, cy, ex, ey = trace_rays(start, np.array([end]), res)
    return set(zip(cx.tolist(), cy.tolist())), (int(ex[0]), int(ey[0]))


# -- hand-computed traversals (res = 1 m, so cell (i, j) is [i, i+1) x [j, j+1)) ---------------------


def test_axis_aligned_ray():
    got, end = cells((0.5, 0.5), (3.5, 0.5))
    assert got == {(0, 0), (1, 0), (2, 0), (3, 0)}
    assert end == (3, 0)


def test_shallow_ray_enters_each_crossed_cell():
    # y = 0.5 + (x - 0.5) / 2: crosses x=1 at y=0.75 -> (1,0); y=1 at x=1.5 -> (1,1); x=2 at y=1.25 -> (2,1)
    got, end = cells((0.5, 0.5), (2.5, 1.5))
    assert got == {(0, 0), (1, 0), (1, 1), (2, 1)}
    assert end == (2, 1)


def test_negative_direction():
    # from (0.5, 0.5) to (-1.5, -0.5): x=0 at y=0.25 -> (-1,0); y=0 at x=-0.5 -> (-1,-1); x=-1 at y=-0.25 -> (-2,-1)
    got, end = cells((0.5, 0.5), (-1.5, -0.5))
    assert got == {(0, 0), (-1, 0), (-1, -1), (-2, -1)}
    assert end == (-2, -1)


def test_steep_ray():
    got, end = cells((0.5, 0.5), (0.7, 3.2))
    assert got == {(0, 0), (0, 1), (0, 2), (0, 3)}
    assert end == (0, 3)


def test_diagonal_through_corners_enters_the_diagonal_cell():
    got, end = cells((0.5, 0.5), (2.5, 2.5))
    assert got == {(0, 0), (1, 1), (2, 2)}


def test_fine_resolution_matches_scaled_geometry():
    # The same shallow ray at 0.05 m: scale every coordinate by 20.
    got, end = cells((0.025, 0.025), (0.125, 0.075), res=0.05)
    assert got == {(0, 0), (1, 0), (1, 1), (2, 1)}
    assert end == (2, 1)


def test_zero_length_ray_is_its_start_cell():
    got, end = cells((3.2, -1.7), (3.3, -1.6))
    assert got == {(3, -2)}
    assert end == (3, -2)


def _touches(s, e, i, j, res, eps=1e-9):
    """Whether segment s->e meets the closed cell square grown by ``eps * res`` (the rounding of
    coordinates; Liang-Barsky clipping)."""
    t0, t1 = 0.0, 1.0
    d = (e[0] - s[0], e[1] - s[1])
    g = eps * res
    x0, x1, y0, y1 = i * res - g, (i + 1) * res + g, j * res - g, (j + 1) * res + g
    for p, q in ((-d[0], s[0] - x0), (d[0], x1 - s[0]), (-d[1], s[1] - y0), (d[1], y1 - s[1])):
        if p == 0:
            if q < 0:
                return False
        else:
            r = q / p
            if p < 0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
    return t1 >= t0


coord = st.floats(-20, 20, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(sx=coord, sy=coord, ex=coord, ey=coord, res=st.sampled_from([0.05, 0.1, 0.37, 1.0]))
def test_traversal_is_exact(sx, sy, ex, ey, res):
    """Every reported cell touches the segment, and every cell the segment runs through is reported."""
    got, end = cells((sx, sy), (ex, ey), res)
    assert end in got
    for i, j in got:
        assert _touches((sx, sy), (ex, ey), i, j, res), (i, j)
    n = int(math.hypot(ex - sx, ey - sy) / res * 8) + 2
    t = (np.arange(n) + 0.5) / n
    pts = np.column_stack([sx + t * (ex - sx), sy + t * (ey - sy)]) / res
    # Sample points inside cells (not within rounding distance of a cell edge) must all be covered.
    frac = pts - np.round(pts)
    clear = (np.abs(frac) > 1e-9).all(axis=1)
    inner = set(map(tuple, np.floor(pts[clear]).astype(int).tolist()))
    assert inner <= got


def test_many_rays_at_once_equal_single_rays():
    rng = np.random.default_rng(3)
    start = (0.013, -0.021)
    ends = rng.uniform(-5, 5, (200, 2))
    cx, cy, ex, ey = trace_rays(start, ends, 0.05)
    together = set(zip(cx.tolist(), cy.tolist()))
    single = set()
    for e in ends:
        a, b, _, _ = trace_rays(start, e[None, :], 0.05)
        single |= set(zip(a.tolist(), b.tolist()))
    assert together == single


# -- integration rules ------------------------------------------------------------------------------


def grid1(**kw):
    p = dict(resolution=1.0, max_range=10.0, no_return_range=2.0, tile_size=8)
    p.update(kw)
    return OccupancyGrid(pp.grid(**p))


def test_one_beam_marks_free_cells_and_its_hit():
    g = grid1()
    assert g.integrate((0.5, 0.5, 0.0), [3.0], [0.0])
    lm, lh = logit(0.4), logit(0.7)
    for ix in (0, 1, 2):
        assert g.logodds(ix, 0) == pytest.approx(lm, abs=1e-6)
    assert g.logodds(3, 0) == pytest.approx(lh, abs=1e-6)
    assert g.logodds(4, 0) == 0.0
    assert g.logodds(1, 1) == 0.0


def test_each_cell_updated_once_per_scan_and_hits_win():
    g = grid1()
    # Three beams share cells (0..2, 0); the second hits (2, 0) which the others pass through.
    g.integrate((0.5, 0.5, 0.0), [5.0, 2.0, 5.0], [0.0, 0.01, -0.01])
    assert g.logodds(1, 0) == pytest.approx(logit(0.4), abs=1e-6)  # not 3 x l_miss
    assert g.logodds(2, 0) == pytest.approx(logit(0.7), abs=1e-6)  # hit, not hit + miss
    assert g.logodds(5, 0) == pytest.approx(logit(0.7), abs=1e-6)


def test_no_return_clears_to_no_return_range_without_a_hit():
    g = grid1(no_return_range=2.0)
    g.integrate((0.5, 0.5, 0.0), [math.inf], [0.0])
    assert [g.logodds(i, 0) != 0 for i in range(5)] == [True, True, True, False, False]
    assert all(g.logodds(i, 0) < 0 for i in range(3))
    # At or beyond the sensor's range_max is also "no return".
    g2 = grid1(no_return_range=2.0)
    g2.integrate((0.5, 0.5, 0.0), [7.0], [0.0], range_max=7.0)
    assert g2.logodds(2, 0) < 0 and g2.logodds(7, 0) == 0.0 and g2.logodds(3, 0) == 0.0


def test_nan_never_clears_and_inf_clears_only_within_range_max():
    """REP-117: NaN (a blind window, an invalid reading) is no information: it touches no cell, even
    next to no-returns and with no_return_range on; +inf (nothing within range_max) clears at most
    range_max, however long no_return_range is (issue 14)."""
    g = grid1(no_return_range=3.0)
    # beams along +x (NaN), +y (+inf), -x (NaN), -y (a hit at 2 m)
    ok = g.integrate((0.5, 0.5, 0.0), [math.nan, math.inf, math.nan, 2.0],
                     [0.0, math.pi / 2, math.pi, -math.pi / 2])
    assert ok
    assert all(g.logodds(i, 0) == 0.0 for i in (1, 2, 3)) and all(g.logodds(-i, 0) == 0.0 for i in (1, 2, 3))
    assert all(g.logodds(0, i) < 0 for i in (1, 2, 3)) and g.logodds(0, 4) == 0.0
    assert g.logodds(0, -2) > 0 and g.logodds(0, -1) < 0
    assert not grid1(no_return_range=3.0).integrate((0.5, 0.5, 0.0), [math.nan] * 3, [0.0, 1.0, 2.0])
    # a sensor with a 1.2 m range_max: its no-return says nothing about cells farther than that
    g2 = grid1(no_return_range=3.0)
    g2.integrate((0.5, 0.5, 0.0), [math.inf], [0.0], range_max=1.2)
    assert g2.logodds(1, 0) < 0 and g2.logodds(2, 0) == 0.0 and g2.logodds(3, 0) == 0.0


def test_no_return_clearing_can_be_off():
    g = grid1(no_return_range=0.0)
    assert not g.integrate((0.5, 0.5, 0.0), [math.inf, math.nan], [0.0, 1.0])
    assert g.tiles == {} and g.observed_bounds() is None and g.stats.empty == 1


def test_returns_beyond_max_range_clear_to_max_range():
    g = grid1(max_range=4.0, no_return_range=1.0)
    g.integrate((0.5, 0.5, 0.0), [6.0], [0.0])
    assert all(g.logodds(i, 0) < 0 for i in range(5))
    assert g.logodds(5, 0) == 0.0 and g.logodds(6, 0) == 0.0


def test_short_and_nan_ranges_are_ignored():
    g = grid1()
    assert not g.integrate((0.5, 0.5, 0.0), [0.05, math.nan, -1.0], [0.0, 0.5, 1.0], range_min=0.1)
    assert g.observed_bounds() is None


def test_pose_and_sensor_origin():
    g = grid1()
    # Base at (10, 0) facing +y; the sensor 1 m ahead of the base -> at (10, 1); beam 0 rad = +y.
    g.integrate((10.0, 0.0, math.pi / 2), [2.2], [0.0], origin=(1.0, 0.0))
    assert g.logodds(10, 1) < 0 and g.logodds(10, 2) < 0
    assert g.logodds(10, 3) == pytest.approx(logit(0.7), abs=1e-6)
    assert g.logodds(10, 0) == 0.0 and g.logodds(11, 1) == 0.0 and g.logodds(12, 0) == 0.0


def test_clamping():
    g = grid1()
    for _ in range(60):
        g.integrate((0.5, 0.5, 0.0), [3.0], [0.0])
    assert g.logodds(3, 0) == pytest.approx(logit(0.97), abs=1e-6)
    assert g.logodds(1, 0) == pytest.approx(logit(0.12), abs=1e-6)
    # And it comes back from the clamp as fast as the clamp allows: one miss moves it.
    g.integrate((0.5, 0.5, 0.0), [5.0], [0.0])
    assert g.logodds(3, 0) == pytest.approx(logit(0.97) + logit(0.4), abs=1e-5)


def test_mismatched_lengths_and_bad_pose_raise():
    g = grid1()
    with pytest.raises(ValueError):
        g.integrate((0, 0, 0), [1.0, 2.0], [0.0])
    with pytest.raises(ValueError):
        g.integrate((math.nan, 0, 0), [1.0], [0.0])


def test_params_are_checked():
    with pytest.raises(ValueError):
        OccupancyGrid(pp.grid(p_hit=0.4))
    with pytest.raises(ValueError):
        OccupancyGrid(pp.grid(no_return_range=50.0, max_range=30.0))
    with pytest.raises(ValueError):  # the active window would need > 128 MB
        OccupancyGrid(pp.grid(resolution=0.01, max_range=60.0))


# -- shared cells crossed once (covered_fraction): the same cells, fewer crossings ---------------------


def _random_fan(rng, trial):
    n = int(rng.integers(2, 1500))
    fov = [2 * math.pi, math.radians(270), math.radians(90), 0.2][trial % 4]
    th = np.linspace(-fov / 2, fov / 2, n, endpoint=False) + rng.uniform(-math.pi, math.pi)
    if trial % 3 == 0:
        th = th + rng.normal(0.0, 0.0005, n)  # deskewed beams are not on an exact grid
    if trial % 7 == 0:
        th = rng.permutation(th)  # no order at all: nothing may be thinned wrongly
    if trial % 2:
        r = rng.uniform(0.5, 500.0, n)  # ranges that jump from beam to beam
    else:  # a room: smooth walls with objects in front
        r = 150.0 + 80.0 * np.sin(3 * th) + np.where(rng.random(n) < 0.1, -120.0, 0.0)
    return th, r


def test_thinned_traversal_crosses_exactly_the_cells_of_the_full_one():
    rng = np.random.default_rng(7)
    full_total = thin_total = 0
    for trial in range(40):
        th, r = _random_fan(rng, trial)
        ax, ay = 600.0 + rng.random(), 600.0 + rng.random()
        bx, by = ax + r * np.cos(th), ay + r * np.sin(th)
        full = RT.traverse(ax, ay, bx, by, 1300, 1300)
        thin = RT.traverse(ax, ay, bx, by, 1300, 1300, RT.covered_fraction(r, th))
        assert np.array_equal(np.unique(full), np.unique(thin)), trial
        full_total += full.size
        thin_total += thin.size
    assert thin_total < 0.8 * full_total  # and it does skip crossings


def test_covered_fraction_keeps_unbracketed_rays_whole():
    th = np.array([0.0, 0.001, 0.002, 1.5, 1.501])
    r = np.full(5, 400.0)
    f = RT.covered_fraction(r, th)
    assert f[0] == 0.0 and f[2] == 0.0 and f[4] == 0.0  # ends and the multiples of 2 of the top level
    assert 0.0 < f[1] < 1.0  # between 0 and 0.002 rad: covered up to ~1/0.002 cells less the margin
    assert f[1] == pytest.approx((min(1 / 0.002, 400.0) - RT.COVER_MARGIN) / 400.0)
    assert f[3] == 0.0  # its bracket (0.002 .. 1.501 rad) is far wider than any cell reach
    assert RT.covered_fraction(np.array([5.0, 0.0, 5.0]), np.array([0.0, 0.001, 0.002]))[1] == 0.0
    assert RT.covered_fraction(np.array([300.0, 300.0, 1.0]), np.array([0.0, 0.001, 0.002]))[1] == 0.0


def test_integration_is_the_same_with_and_without_thinning():
    maps = []
    for thin in (True, False):
        g = OccupancyGrid(pp.grid(resolution=0.05, max_range=20.0, tile_size=32))
        g.thin_rays = thin
        rs = np.random.default_rng(11)
        for k in range(15):
            th = np.linspace(-math.pi, math.pi, 1440, endpoint=False)
            r = 4.0 + 2.0 * np.cos(2 * th + k) + rs.normal(0.0, 0.02, th.size)
            r[rs.random(th.size) < 0.05] = np.inf
            g.integrate((0.1 * k, 0.05 * k, 0.1 * k), r, th, origin=(0.1, 0.0), stamp=float(k))
        g._flush()  # the active window back into the tiles: every cell's log-odds, bit for bit
        maps.append({k: v.copy() for k, v in g.tiles.items()})
    assert maps[0].keys() == maps[1].keys()
    assert all(np.array_equal(maps[0][k], maps[1][k]) for k in maps[0])
