"""3D registration: known transforms on synthetic scenes and real Avia pairs, the voxel map's bounds,
the saved cloud's cap, the adaptive threshold, and the odometry on a synthetic walk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from algos import se3
from algos.odometry3d import Odometry3D
from algos.register3d import AdaptiveThreshold, RegisterParams, ThresholdParams, register
from algos.voxelmap import VoxelCloud, VoxelMap, voxel_downsample, voxel_keys
from algos.metrics3d import ate3d
from drivers.formats.pcd import load_xyz
from drivers.formats.poses3d import read_kitti
from runtime.pipeline3d import odometry_params
from runtime.settings.lio import LioSettings

REG = RegisterParams(max_iterations=100, convergence=1e-6, prior_translation=0.0)


def _room(rng: np.random.Generator, n: int = 60000) -> np.ndarray:
    """Points on the walls, floor and ceiling of a 20 x 10 x 4 m room with two boxes."""
    def plane(c, u, v, k):
        a = rng.uniform(-1, 1, (k, 2))
        return np.asarray(c) + a[:, :1] * np.asarray(u) + a[:, 1:] * np.asarray(v)
    k = n // 10
    return np.concatenate([
        plane([0, 0, 0], [10, 0, 0], [0, 5, 0], 2 * k), plane([0, 0, 4], [10, 0, 0], [0, 5, 0], 2 * k),
        plane([10, 0, 2], [0, 5, 0], [0, 0, 2], k), plane([-10, 0, 2], [0, 5, 0], [0, 0, 2], k),
        plane([0, 5, 2], [10, 0, 0], [0, 0, 2], k), plane([0, -5, 2], [10, 0, 0], [0, 0, 2], k),
        plane([3, 2, 1], [0.5, 0, 0], [0, 0, 1], k // 2), plane([-4, -2, 1], [0, 0.7, 0], [0, 0, 1], k // 2),
        plane([3, 2, 1], [0, 0.5, 0], [0, 0, 1], k // 2), plane([-4, -2, 1], [0.7, 0, 0], [0, 0, 1], k // 2),
    ])


def _pose(rv, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = se3.so3_exp(np.asarray(rv, dtype=float))
    T[:3, 3] = t
    return T


def test_register_recovers_a_known_transform_on_a_synthetic_room() -> None:
    rng = np.random.default_rng(0)
    world = _room(rng)
    m = VoxelMap(0.5, 20, 100.0)
    m.update(world, np.zeros(3))
    truth = _pose([0.02, -0.03, 0.12], [0.4, -0.25, 0.1])
    src = se3.transform(se3.inv(truth), world[rng.choice(len(world), 3000, replace=False)])
    r = register(src, m.tree(), m.points, np.eye(4), 1.5, 0.5, REG)
    err = se3.inv(truth) @ r.pose
    assert np.linalg.norm(err[:3, 3]) < 0.02
    assert np.linalg.norm(se3.so3_log(err[:3, :3])) < np.radians(0.3)
    assert r.inliers > 2500
    assert r.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(r.covariance) > 0)
    assert np.allclose(r.pose[:3, :3] @ r.pose[:3, :3].T, np.eye(3), atol=1e-12)  # stays a rotation


def test_register_recovers_real_avia_pairs(shared_data: Path) -> None:
    d = shared_data / "avia_hku_mb"
    if not d.is_dir():
        pytest.skip("avia_hku_mb absent")
    gt = read_kitti(d / "sc_pgo_poses.txt")
    for a, b in ((0, 1), (38, 39), (100, 101)):
        pa, pb = load_xyz(d / "scans" / f"{a:06d}.pcd")[0], load_xyz(d / "scans" / f"{b:06d}.pcd")[0]
        m = VoxelMap(1.0, 20, 100.0)
        m.update(pa[voxel_downsample(pa, 0.5)], np.zeros(3))
        fb = pb[voxel_downsample(pb, 0.5)]
        src = fb[voxel_downsample(fb, 1.5)]
        rel = se3.inv(gt[a]) @ gt[b]
        r = register(src, m.tree(), m.points, np.eye(4), 2.0, 2.0, RegisterParams(500, 1e-4, 0.0))
        err = se3.inv(rel) @ r.pose
        # One sparse scan against another: a few cm and a few tenths of a degree of the loop-closed
        # reference (which is itself an estimate), from a start up to 10 deg away.
        assert np.linalg.norm(err[:3, 3]) < 0.12, (a, b, err[:3, 3])
        assert np.degrees(np.linalg.norm(se3.so3_log(err[:3, :3]))) < 0.8


def test_voxel_map_bounds() -> None:
    rng = np.random.default_rng(1)
    m = VoxelMap(1.0, 5, 20.0)
    for i in range(30):  # a dense cloud around a sensor that walks 3 m per frame along x
        c = np.array([3.0 * i, 0.0, 0.0])
        m.update(c + rng.uniform(-30, 30, (20000, 3)), c)
        d = np.linalg.norm(m.points - c, axis=1)
        assert d.max() <= 20.0  # nothing beyond the radius
        _, counts = np.unique(voxel_keys(m.points, 1.0), return_counts=True)
        assert counts.max() <= 5  # the per-voxel cap
        assert len(m) <= 5 * (4 / 3 * np.pi * 22 ** 3)  # bounded by the ball's voxels
    assert np.all(np.diff(m.keys) >= 0) and np.array_equal(m.keys, voxel_keys(m.points, 1.0))
    assert m.voxels() == np.unique(m.keys).size


def test_voxel_map_point_cap_keeps_the_nearest() -> None:
    # An odometry drifting over laps smears walls into new voxels: the ball alone does not bound the
    # map then (issue 17, 247,000 points after 30 min); max_points does, dropping the farthest first.
    rng = np.random.default_rng(4)
    m = VoxelMap(0.5, 20, 40.0, max_points=5000)
    for i in range(40):
        c = np.array([0.3 * i, 0.1 * i, 0.0])
        m.update(c + rng.uniform(-20, 20, (4000, 3)), c)
        assert len(m) <= 5000
        assert np.all(np.diff(m.keys) >= 0) and np.array_equal(m.keys, voxel_keys(m.points, 0.5))
    assert m.trimmed > 0 and len(m) == 5000 and m.nbytes() == 5000 * (24 + 8 + 24 + 1)
    # what a last update keeps are the nearest points: the new ones near the sensor are all in
    c = np.array([13.0, 4.0, 0.0])
    near = c + rng.uniform(-2, 2, (300, 3))
    before = m.points.copy()
    m.update(near, c)
    d_kept = np.linalg.norm(m.points - c, axis=1)
    assert len(m) == 5000 and d_kept.max() <= 40.0 and all(tuple(p) in {tuple(q) for q in m.points} for p in near)
    kept = {tuple(p) for p in m.points}
    dropped = np.array([p for p in before if tuple(p) not in kept])
    assert dropped.size == 0 or np.linalg.norm(dropped - c, axis=1).min() >= d_kept.max() - 1e-9


def test_voxel_map_keeps_existing_points_first() -> None:
    m = VoxelMap(1.0, 2, 100.0)
    m.update(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2]]), np.zeros(3))
    m.update(np.array([[0.3, 0.3, 0.3], [5.5, 0.5, 0.5]]), np.zeros(3))
    assert len(m) == 3 and not np.any(np.all(np.isclose(m.points, 0.3), axis=1))


def test_voxel_cloud_is_capped_and_spread() -> None:
    rng = np.random.default_rng(2)
    c = VoxelCloud(0.1, 5000)
    for _ in range(10):
        c.add(rng.uniform(0, 20, (5000, 3)), rng.uniform(0, 100, 5000))
        assert len(c) <= 5000
    assert c.voxel > 0.1 and c.intensity.shape == (len(c),)
    _, n = np.unique(voxel_keys(c.points, c.voxel), return_counts=True)
    assert n.max() == 1


def test_voxel_cloud_keeps_the_first_point_per_voxel_in_bounded_buffers() -> None:
    rng = np.random.default_rng(6)
    c = VoxelCloud(0.2, 200_000)
    seen: dict = {}
    order = []
    for _ in range(20):  # overlapping batches: most voxels are seen again
        p = rng.uniform(0, 8, (3000, 3))
        inten = rng.uniform(0, 255, 3000)
        c.add(p, inten)
        k = voxel_keys(p, 0.2)
        _, first = np.unique(k, return_index=True)  # a batch's new voxels, in key order
        for i in first:
            if int(k[i]) not in seen:
                seen[int(k[i])] = (p[i], inten[i])
                order.append(int(k[i]))
    assert len(c) == len(order) and c.points.dtype == np.float32
    assert np.allclose(c.points, np.float32([seen[k][0] for k in order]))
    assert np.allclose(c.intensity, np.float32([seen[k][1] for k in order]))
    # held: float32 x y z + intensity and an int64 key a point
    assert c.nbytes() == 24 * len(c)


def test_adaptive_threshold_blends_with_the_initial_value() -> None:
    a = AdaptiveThreshold(ThresholdParams(initial_threshold=2.0, min_motion=0.1, max_range=100.0))
    assert a.sigma == 2.0
    a.update(_pose([0, 0, 0], [0.05, 0, 0]))  # below min_motion: ignored
    assert a.sigma == 2.0
    a.update(_pose([0, 0, 0.01], [0, 0, 0]))  # 2 * 100 * sin(0.005) = 1.0 m
    assert a.sigma == pytest.approx(np.sqrt((4.0 + 0.99999583 ** 2) / 2), rel=1e-6)


def test_odometry_follows_a_synthetic_walk() -> None:
    rng = np.random.default_rng(3)
    world = _room(rng, 150000)
    n = 30
    truth = np.stack([_pose([0.02 * np.sin(i / 5), 0.01, 0.04 * i], [-6 + 0.3 * i, 0.5 * np.sin(i / 6), 1.5])
                      for i in range(n)])
    odo = Odometry3D(odometry_params(LioSettings(), voxel_size=0.5), initial=truth[0])
    for i in range(n):
        pts = se3.transform(se3.inv(truth[i]), world[rng.choice(len(world), 6000, replace=False)])
        f = odo.process(pts + rng.normal(0, 0.01, pts.shape), float(i))
        assert f.keyframe
    st, P = odo.trajectory()
    assert ate3d(st, P, np.arange(n, dtype=float), truth)["rmse"] < 0.05


def test_keyframes_only_grow_the_map_after_enough_motion() -> None:
    rng = np.random.default_rng(4)
    world = _room(rng, 100000)
    odo = Odometry3D(odometry_params(LioSettings(), voxel_size=0.5, keyframe_distance=0.5, keyframe_angle=1.0))
    keys = []
    for i in range(10):  # 0.2 m per frame: a keyframe every third frame
        T = _pose([0, 0, 0], [0.2 * i, 0, 1.5])
        f = odo.process(se3.transform(se3.inv(T), world[rng.choice(len(world), 5000, replace=False)]), float(i))
        keys.append(f.keyframe)
        assert f.frame_world.shape[0] == (f.frame_index.size if f.keyframe else 0)
    assert keys == [True, False, False, True, False, False, True, False, False, True]
    assert odo.keyframes == 4
