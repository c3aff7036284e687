"""The grid as a map: growth in every direction, the active window against a plain reference,
decay, the rotation gate, rebuilding from keyframes, trinary classification."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algos.grid import GridParams, Keyframe, OccupancyGrid, build_from_keyframes, logit
from algos.raytrace import trace_rays
from algos.scan_pose import RotationGate, interpolate_pose
from tests import product_params as pp


class ReferenceGrid:
    """The update rule written the slow, obvious way: a dict of cells, one scan at a time."""

    def __init__(self, p: GridParams) -> None:
        self.p = p
        self.cells = {}

    def integrate(self, pose, ranges, angles):
        p = self.p
        x, y, yaw = pose
        free, hit = set(), set()
        for r, a in zip(ranges, angles):
            if not np.isfinite(r):
                if p.no_return_range <= 0:
                    continue
                d, is_hit = p.no_return_range, False
            elif r > p.max_range:
                d, is_hit = p.max_range, False
            else:
                d, is_hit = r, True
            e = (x + d * math.cos(a + yaw), y + d * math.sin(a + yaw))
            cx, cy, ex, ey = trace_rays((x, y), np.array([e]), p.resolution)
            free |= set(zip(cx.tolist(), cy.tolist()))
            if is_hit:
                hit.add((int(ex[0]), int(ey[0])))
        lh, lm, lo, hi = (np.float32(logit(v)) for v in (p.p_hit, p.p_miss, p.p_min, p.p_max))
        for c in free - hit:
            self.cells[c] = max(np.float32(self.cells.get(c, 0.0)) + lm, lo)
        for c in hit:
            self.cells[c] = min(np.float32(self.cells.get(c, 0.0)) + lh, hi)


def random_scan(rng, n=90, rmax=4.0):
    angles = np.sort(rng.uniform(-math.pi, math.pi, n))
    ranges = rng.uniform(0.3, rmax, n)
    ranges[rng.random(n) < 0.1] = np.inf
    return ranges, angles


def test_window_and_tiles_equal_the_reference_along_a_long_walk():
    """Many re-centrings of the active window (short max_range, small tiles) lose nothing."""
    p = pp.grid(resolution=0.1, max_range=3.0, no_return_range=1.5, tile_size=16)
    g = OccupancyGrid(p)
    ref = ReferenceGrid(p)
    rng = np.random.default_rng(7)
    pose = np.array([0.0, 0.0, 0.0])
    for k in range(150):
        # a wandering walk that goes out in all directions and comes back over old ground
        pose += (0.6 * math.cos(k / 9.0), 0.6 * math.sin(k / 13.0), 0.2)
        r, a = random_scan(rng)
        g.integrate(tuple(pose), r, a)
        ref.integrate(tuple(pose), r, a)
    assert g.recentres > 5
    for (ix, iy), v in ref.cells.items():
        assert g.logodds(ix, iy) == pytest.approx(float(v), abs=1e-5), (ix, iy)
    # and nothing else was touched
    codes, (x0, y0) = g.classify(0.6, 0.45)
    known = np.argwhere(codes != -1)
    for iy, ix in known:
        assert (ix + x0, iy + y0) in ref.cells


def test_growth_in_every_direction_without_a_preset_size():
    # max_cells=0: the extent cap (see tests/test_grid_extent.py) would refuse the far spots
    g = OccupancyGrid(pp.grid(resolution=0.05, max_range=10.0, tile_size=64, max_cells=0))
    ang = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    spots = [(0, 0), (400, 0), (-400, 0), (0, 400), (0, -400), (-300, -350), (350, 300)]
    for x, y in spots:
        g.integrate((x, y, 0.0), np.full(360, 2.0), ang)
    for x, y in spots:
        assert g.probability(x + 2.0, y + 0.01) > 0.65  # the ring of hits around each spot
        assert g.probability(x + 1.0, y + 0.01) < 0.45  # free inside it
    x0, y0, x1, y1 = g.observed_bounds()
    assert x0 * 0.05 < -401 and x1 * 0.05 > 401 and y0 * 0.05 < -401 and y1 * 0.05 > 401
    # Storage follows what was seen, not the 800 m x 800 m bounding box (which would be 1 GB).
    assert g.memory_bytes() < 40 * 2**20
    assert any(tx < 0 for _, tx in g.tiles) and any(ty < 0 for ty, _ in g.tiles)
    assert g.probability(200.0, 200.0) == 0.5  # never seen: unknown


def test_classify_thresholds_are_strict_like_nav2():
    g = OccupancyGrid(pp.grid(resolution=1.0, max_range=10.0, tile_size=8))
    g.integrate((0.5, 0.5, 0.0), [3.0], [0.0])  # cells 0..2 p=0.4, cell 3 p=0.7
    codes, (x0, y0) = g.classify(0.69, 0.41)
    row = codes[0 - y0]
    assert list(row[0 - x0 : 4 - x0]) == [0, 0, 0, 100]
    codes, _ = g.classify(0.71, 0.39)
    assert list(codes[0 - y0][0 - x0 : 4 - x0]) == [-1, -1, -1, -1]
    codes, _ = g.classify(0.65, 0.196, occupied=0, free=254, unknown=205, dtype=np.uint8)
    assert codes.dtype == np.uint8 and list(codes[0 - y0][0 - x0 : 4 - x0]) == [205, 205, 205, 0]


def test_classify_layout_rows_start_at_lowest_y():
    g = OccupancyGrid(pp.grid(resolution=1.0, max_range=10.0, tile_size=8))
    g.integrate((0.5, 0.5, 0.0), [2.0], [math.pi / 2])  # up: (0,0),(0,1) free, (0,2) hit
    codes, (x0, y0) = g.classify(0.65, 0.45)
    assert (x0, y0) == (0, 0) and codes.shape == (3, 1)
    assert codes[2 - y0, 0 - x0] == 100 and codes[0 - y0, 0 - x0] == 0
    bounds = (0, 0, 0, 2)
    codes, origin = g.classify(0.65, 0.45, bounds=bounds)
    assert origin == (0, 0) and codes[:, 0].tolist() == [0, 0, 100]


def test_empty_map_classifies_to_one_unknown_cell():
    g = OccupancyGrid(pp.grid())
    codes, origin = g.classify()
    assert codes.shape == (1, 1) and codes[0, 0] == -1 and origin == (0, 0)


def test_decay_fades_cells_towards_unknown():
    p = pp.grid(resolution=1.0, max_range=10.0, tile_size=8, decay_time=10.0)
    g = OccupancyGrid(p)
    g.integrate((0.5, 0.5, 0.0), [3.0], [0.0], stamp=0.0)
    lh = logit(0.7)
    assert g.logodds(3, 0, now=0.0) == pytest.approx(lh, abs=1e-6)
    assert g.logodds(3, 0, now=10.0) == pytest.approx(lh * math.exp(-1.0), rel=1e-5)
    # A scan far away advances the clock; the old cell decays without being touched.
    g.integrate((500.5, 0.5, 0.0), [3.0], [0.0], stamp=20.0)
    assert g.logodds(3, 0) == pytest.approx(lh * math.exp(-2.0), rel=1e-5)
    codes, (x0, y0) = g.classify(0.65, 0.45)
    assert codes[0 - y0, 3 - x0] == -1  # p(e^-2 * 0.847) = 0.53: no longer occupied
    assert codes[0 - y0, 503 - x0] == 100
    # Touching it again applies the pending decay first, then the update.
    g.integrate((0.5, 0.5, 0.0), [3.0], [0.0], stamp=20.0)
    assert g.logodds(3, 0) == pytest.approx(lh * math.exp(-2.0) + lh, rel=1e-5)


def test_rotation_gate():
    gate = RotationGate(max_rate=1.0)
    gate.add(0.00, 0.2)
    gate.add(0.05, 2.5)
    gate.add(0.30, 0.1)
    assert gate.peak(0.0, 0.1) == 2.5
    assert not gate.allow(0.0, 0.1)
    assert gate.allow(0.2, 0.35)
    assert not gate.allow(0.2, 0.35, extra_rate=-1.5)
    assert gate.skipped == 2
    assert RotationGate(0.0).allow(0.0, 1.0, extra_rate=100.0)


def test_rebuild_from_keyframes_equals_integration_and_follows_moved_poses():
    p = pp.grid(resolution=0.1, max_range=5.0, tile_size=16)
    rng = np.random.default_rng(1)
    kfs = []
    for k in range(12):
        r, a = random_scan(rng)
        kfs.append(Keyframe(pose=(0.3 * k, 0.1 * k, 0.05 * k), ranges=r, angles=a, stamp=float(k)))
    g = OccupancyGrid(p)
    for kf in kfs:
        g.integrate(kf.pose, kf.ranges, kf.angles, stamp=kf.stamp)
    direct = g.classify(0.6, 0.45)
    rebuilt = build_from_keyframes(reversed(kfs), p)  # order does not matter: sorted by stamp
    again = rebuilt.classify(0.6, 0.45)
    assert again[1] == direct[1] and np.array_equal(again[0], direct[0])
    # Loop closure moved every pose by (+5 m, 0): the rebuilt map moves with it.
    moved = [Keyframe((k.pose[0] + 5.0, k.pose[1], k.pose[2]), k.ranges, k.angles, stamp=k.stamp) for k in kfs]
    assert g.rebuild(moved) == len(kfs)
    shifted = g.classify(0.6, 0.45)
    assert shifted[1] == (direct[1][0] + 50, direct[1][1])
    assert np.array_equal(shifted[0], direct[0])


def test_interpolate_pose_takes_the_short_way_round():
    x, y, yaw = interpolate_pose(0.5, 0.0, (0.0, 0.0, 3.0), 1.0, (2.0, 4.0, -3.0))
    assert (x, y) == (1.0, 2.0)
    assert abs(abs(yaw) - math.pi) < 0.3  # through +-pi, not through 0
