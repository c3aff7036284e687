"""PL-ICP matcher (algos/icp.py) on synthetic scans with known transforms.

The scenes are ray-cast exactly (segments of a polygon world), so the true relative pose of two scans
is known to machine precision: rooms, a corridor (degenerate along its axis), range noise, missing
returns and clutter. Helpers here are reused by the odometry and deskew tests.
"""

from __future__ import annotations

import math
from typing import List, Sequence, Tuple

import numpy as np
import pytest

from algos import se2
from algos.icp_reference import Reference
from algos.icp_table import build_table, scan_points, segments_from_ordered, transform_table
from tests import product_params as pp

Segment = Tuple[float, float, float, float]


def room_world() -> List[Segment]:
    """An 8 m x 5 m room with a pillar and an alcove: constrains x, y and yaw."""
    segs: List[Segment] = []

    def poly(pts: Sequence[Tuple[float, float]]) -> None:
        for a, b in zip(pts, list(pts[1:]) + [pts[0]]):
            segs.append((a[0], a[1], b[0], b[1]))

    poly([(-3, -2), (5, -2), (5, 1), (6, 1), (6, 2), (5, 2), (5, 3), (-3, 3)])
    poly([(1.0, 0.8), (1.6, 0.8), (1.6, 1.3), (1.0, 1.3)])
    return segs


def corridor_world(length: float = 60.0, width: float = 2.0) -> List[Segment]:
    """Two long parallel walls along x: nothing fixes the position along the corridor."""
    h = width / 2
    return [(-length / 2, -h, length / 2, -h), (-length / 2, h, length / 2, h)]


def raycast(world: Sequence[Segment], pose: Sequence[float], n: int = 361, fov: float = math.pi,
            max_range: float = 30.0) -> Tuple[np.ndarray, np.ndarray]:
    """Ranges (+inf for no hit) and beam angles of a scan taken at ``pose`` in ``world``."""
    x, y, th = pose
    ang = -fov / 2 + fov * np.arange(n) / (n - 1)
    dx = np.cos(ang + th)
    dy = np.sin(ang + th)
    best = np.full(n, np.inf)
    for (x1, y1, x2, y2) in world:
        ex, ey = x2 - x1, y2 - y1
        den = dx * ey - dy * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x1 - x) * ey - (y1 - y) * ex) / den
            u = ((x1 - x) * dy - (y1 - y) * dx) / den
        hit = np.isfinite(t) & (t > 1e-9) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    best[best > max_range] = np.inf
    return best, ang


def scan_at(world, pose, n=361, noise=0.0, drop=0.0, seed=0) -> np.ndarray:
    r, a = raycast(world, pose, n)
    rng = np.random.default_rng(seed)
    if noise > 0:
        r = r + rng.normal(0.0, noise, r.shape)
    if drop > 0:
        r[rng.random(r.shape) < drop] = np.inf
    return scan_points(r, a)


def finite(p: np.ndarray) -> np.ndarray:
    return p[np.isfinite(p[:, 0])]


def err(a, b) -> Tuple[float, float]:
    d = se2.between(a, b)
    return math.hypot(d[0], d[1]), abs(d[2])


@pytest.mark.parametrize("window", [0, 2])
@pytest.mark.parametrize("truth", [(0.3, -0.2, 0.1), (-0.15, 0.25, -0.2), (0.05, 0.0, 0.0)])
def test_exact_recovery_of_known_transforms(window: int, truth) -> None:
    world = room_world()
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=window))
    pts = finite(scan_at(world, truth))
    res = pp.matcher(max_iterations=50, degeneracy_threshold=0.0).match(ref, pts, (0, 0, 0))
    assert res.ok and res.converged
    et, er = err(truth, res.pose)
    # noise-free: only the discretisation of the walls into beams remains
    assert et < 2e-3 and er < math.radians(0.05), (et, math.degrees(er))


def test_recovery_with_noise_and_missing_returns() -> None:
    world = room_world()
    truth = (0.2, 0.1, 0.08)
    ref = Reference.from_scan(scan_at(world, (0, 0, 0), noise=0.01, seed=1), **pp.table(normal_window=2))
    pts = finite(scan_at(world, truth, noise=0.01, drop=0.3, seed=2))
    res = pp.matcher(max_iterations=50).match(ref, pts, (0, 0, 0))
    assert res.ok
    et, er = err(truth, res.pose)
    assert et < 0.01 and er < math.radians(0.3), (et, math.degrees(er))
    # the covariance is a real, positive-definite 3x3
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_degenerate_corridor_keeps_the_prior_along_it() -> None:
    world = corridor_world()
    truth = (0.4, 0.05, 0.02)  # moved along the corridor: the scan cannot see it
    guess = (0.1, 0.0, 0.0)  # the prior says 0.1 m
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=2))
    pts = finite(scan_at(world, truth))
    res = pp.matcher(max_iterations=50, degeneracy_threshold=0.03).match(ref, pts, guess)
    assert res.ok
    assert "x" in res.degenerate
    assert abs(res.pose[0] - guess[0]) < 1e-6  # along the corridor: the prior, not a slide
    assert abs(res.pose[1] - truth[1]) < 1e-3  # across it and in yaw: the scan
    assert abs(res.pose[2] - truth[2]) < 1e-3
    # the covariance says which direction is unconstrained
    assert res.covariance[0, 0] > 1e4 * res.covariance[1, 1]
    # without the rule a perfectly degenerate system blows up: a failed match, never a silent slide
    free = pp.matcher(max_iterations=50, degeneracy_threshold=0.0).match(ref, pts, guess)
    assert free.degenerate == ()
    assert not free.ok  # (singular, or the huge step leaves the corridor: either way not trusted)


def test_prior_information_holds_unconstrained_directions() -> None:
    world = corridor_world()
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=2))
    pts = finite(scan_at(world, (0.4, 0.05, 0.0)))
    guess = (0.2, 0.0, 0.0)
    info = np.diag([1e-2, 1e-2, 1e-2])  # weak: any real constraint wins
    res = pp.matcher(max_iterations=50).match(ref, pts, guess, prior_information=info)
    assert res.ok
    assert abs(res.pose[0] - 0.2) < 1e-3  # along: the prior
    assert abs(res.pose[1] - 0.05) < 1e-3  # across: the scan


def test_iteration_cap_and_convergence() -> None:
    world = room_world()
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=2))
    pts = finite(scan_at(world, (0.3, 0.2, 0.15)))
    one = pp.matcher(max_iterations=1).match(ref, pts, (0, 0, 0))
    assert one.iterations == 1 and not one.converged
    many = pp.matcher(max_iterations=100).match(ref, pts, (0, 0, 0))
    assert many.converged and many.iterations < 100
    # looser epsilon: converges no later
    loose = pp.matcher(max_iterations=100, epsilon_xy=1e-3, epsilon_theta=1e-3).match(ref, pts, (0, 0, 0))
    assert loose.converged and loose.iterations <= many.iterations


def test_gate_limits_correspondences() -> None:
    world = room_world()
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=2))
    pts = finite(scan_at(world, (0.0, 0.0, 0.0)))
    far = pts + np.array([0.0, 0.0])
    far = np.vstack([far, far[:50] * 3.0 + 40.0])  # 50 points tens of metres from anything
    res = pp.matcher(max_iterations=5).match(ref, far, (0, 0, 0))
    assert res.ok
    assert res.correspondences <= pts.shape[0]  # the far points found no partner inside the gate


def test_trimming_rejects_clutter() -> None:
    world = room_world()
    truth = (0.15, -0.1, 0.05)
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=2))
    pts = finite(scan_at(world, truth))
    rng = np.random.default_rng(5)
    k = pts.shape[0] // 4
    clutter = pts[rng.choice(pts.shape[0], k, replace=False)] + rng.normal(0, 0.25, (k, 2))  # 25 % junk near walls
    both = np.vstack([pts, clutter])
    trimmed = pp.matcher(max_iterations=60).match(ref, both, (0, 0, 0))
    plain = pp.matcher(
        max_iterations=60, outliers_max_perc=1.0, outliers_adaptive_mult=1e9
    ).match(ref, both, (0, 0, 0))
    assert trimmed.ok and plain.ok
    et_t, _ = err(truth, trimmed.pose)
    et_p, _ = err(truth, plain.pose)
    assert et_t < 0.01
    assert trimmed.inliers < both.shape[0] * 0.9  # the rules dropped points
    assert et_t < et_p  # and that helped


def test_max_correction_and_too_few_points_fail_cleanly() -> None:
    world = room_world()
    ref = Reference.from_scan(scan_at(world, (0, 0, 0)), **pp.table(normal_window=2))
    pts = finite(scan_at(world, (0.3, 0.0, 0.0)))
    res = pp.matcher(max_iterations=50, max_correction_xy=0.1).match(ref, pts, (0, 0, 0))
    assert not res.ok and res.reason == "max_correction"
    assert np.allclose(res.pose, 0.0)  # a failed match returns the first guess
    few = pp.matcher(min_correspondences=20).match(ref, pts[:5], (0, 0, 0))
    assert not few.ok and few.reason == "too_few_points"
    empty_area = pp.matcher().match(ref, pts + 100.0, (0, 0, 0))
    assert not empty_area.ok and empty_area.reason == "too_few_correspondences"


def test_walking_search_agrees_with_full_search_on_small_motion() -> None:
    world = room_world()
    ref = Reference.from_scan(scan_at(world, (0, 0, 0), n=721), **pp.table(normal_window=2))
    pts = finite(scan_at(world, (0.02, 0.01, 0.005), n=721))
    full = pp.matcher(max_iterations=40, full_search_iterations=40).match(ref, pts, (0, 0, 0))
    walk = pp.matcher(max_iterations=40, full_search_iterations=2, walk_below=0.01).match(ref, pts, (0, 0, 0))
    assert full.ok and walk.ok
    assert err(full.pose, walk.pose)[0] < 2e-3


def test_segments_break_at_depth_jumps_and_scale_with_range() -> None:
    pts = np.array([[1.0, 0.0], [1.0, 0.05], [1.0, 0.10], [3.0, 0.3], [3.0, 0.35], [np.nan, np.nan], [3.0, 0.45]])
    ok = segments_from_ordered(pts, 0.2)
    assert ok.tolist() == [True, True, False, True, False, False, False]
    far = np.array([[30.0, 0.0], [30.0, 0.5]])  # 1° beams at 30 m are 0.5 m apart
    assert not segments_from_ordered(far, 0.2)[0]
    assert segments_from_ordered(far, 0.2, range_factor=0.03)[0]


def test_tables_move_with_the_pose_and_concatenate() -> None:
    world = room_world()
    a = scan_at(world, (0, 0, 0))
    t = build_table(a, **pp.table(normal_window=2))
    pose = (1.0, -2.0, 0.7)
    moved = transform_table(t, pose)
    assert np.allclose(moved[:, :2], se2.transform_points(pose, t[:, :2]))
    nrm = moved[:, 6:8]
    assert np.allclose(np.linalg.norm(nrm[np.any(nrm != 0, axis=1)], axis=1), 1.0)
    ref = Reference.from_tables([moved, moved])
    assert ref.n == 2 * t.shape[0]
    # a scan taken at `pose` matches the moved table at `pose`
    pts = finite(scan_at([(se2.transform_points(pose, np.array([[s[0], s[1]]]))[0].tolist()
                          + se2.transform_points(pose, np.array([[s[2], s[3]]]))[0].tolist()) for s in world],
                         pose))
    res = pp.matcher(max_iterations=30).match(Reference(moved), pts, (pose[0] + 0.05, pose[1], pose[2]))
    assert res.ok


def test_thinned_table_keeps_lines_and_neighbours() -> None:
    a = scan_at(room_world(), (0, 0, 0), n=1441)
    full = build_table(a, **pp.table(normal_window=2))
    thin = build_table(a, **pp.table(normal_window=2), stride=4)
    assert thin.shape[0] == -(-full.shape[0] // 4)
    assert np.allclose(thin[:, :2], full[::4, :2])
    # a kept row's next neighbour is the next kept row (or none)
    nxt = thin[:-1, 2:4]
    has = nxt[:, 0] < 1e8
    assert np.allclose(nxt[has], thin[1:, :2][has])


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError):
        pp.icp(max_iterations=0)
    with pytest.raises(ValueError):
        pp.icp(outliers_max_perc=0.0)
    with pytest.raises(ValueError):
        Reference(np.zeros((1, 10)))
    ref = Reference.from_scan(scan_at(room_world(), (0, 0, 0)), **pp.table())
    with pytest.raises(ValueError):
        pp.matcher().match(ref, finite(scan_at(room_world(), (0, 0, 0))), (0, 0, 0), weights=np.ones(3))


@pytest.mark.parametrize("fov_deg", [180.0, 270.0, 360.0])
@pytest.mark.parametrize("window", [0, 2])
def test_bearing_search_equals_kdtree(fov_deg: float, window: int) -> None:
    """A scan reference's bearing-window search is exact: for points moved by up to 0.5 m / 20°
    (some far from any reference point, some behind the sensor, across a 360° scan's seam), the
    nearest point and whether it is within the gate are the kd-tree's."""
    fov = math.radians(fov_deg)
    n = 541
    r, a = raycast(room_world(), (0.3, 0.2, 0.4), n, fov=fov - (fov / n if fov_deg == 360.0 else 0.0))
    rng = np.random.default_rng(7)
    r[rng.random(n) < 0.1] = np.inf  # missing returns
    ref = Reference.from_scan(scan_points(r, a), **pp.table(normal_window=window))
    assert ref.ordered is not None
    checked = 0
    for _ in range(20):
        pose = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.35, 0.35))
        q = se2.transform_points(pose, ref.points)
        q = np.vstack([q, rng.uniform(-8.0, 8.0, (50, 2))])  # plus points anywhere, most far from walls
        for gate in (0.3, 1.0):
            j, found, best = ref.ordered.nearest(q, gate, ref)
            dist, jj = ref.tree.query(q, k=1, distance_upper_bound=gate)
            kd_found = jj < ref.n
            assert np.array_equal(found, kd_found)
            assert np.allclose(np.sqrt(best[found]), dist[kd_found], rtol=0, atol=1e-12)
            # the same point (ties aside: equal distances)
            same = j[found] == jj[kd_found]
            dj = np.hypot(*(ref.points[j[found]] - q[found]).T)
            assert np.all(same | (np.abs(dj - dist[kd_found]) < 1e-12))
            checked += int(np.count_nonzero(found))
    assert checked > 1000
