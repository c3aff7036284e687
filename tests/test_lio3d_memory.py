"""The 3D odometry's long-lived arrays stay in their buffers (issue 17, RSS growing 3x the heap in use
over a 30 min walk): the voxel map and the saved cloud are updated in place, and the trajectory grows
in two arrays, with the results of the concatenating versions they replace."""

from __future__ import annotations

import numpy as np

from algos.odometry3d import PoseTrack
from algos.voxelmap import VoxelCloud, VoxelMap, voxel_keys


def _reference_update(points: np.ndarray, keys: np.ndarray, new: np.ndarray, voxel: float, cap: int) -> np.ndarray:
    """The map's points after adding ``new`` as the concatenate-and-sort version did (no ball, no cap)."""
    allp = np.concatenate([points, new])
    allk = np.concatenate([keys, voxel_keys(new, voxel)])
    order = np.argsort(allk, kind="stable")
    k = allk[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    rank = np.arange(k.size) - np.repeat(start, np.diff(np.r_[start, k.size]))
    return allp[order[rank < cap]]


def test_voxel_map_updates_in_place_with_the_same_points_as_before() -> None:
    rng = np.random.default_rng(7)
    m = VoxelMap(0.5, 4, 1000.0)
    ref = np.zeros((0, 3))
    moves, prev = 0, None
    for i in range(30):
        new = rng.normal(0.0, 3.0, (800, 3)) + 0.05 * i  # the same places again and again: voxels fill up
        ref = _reference_update(ref, voxel_keys(ref, 0.5), new, 0.5, 4)
        m.update(new, np.zeros(3))
        assert np.array_equal(m.points, ref)
        assert np.array_equal(m.keys, voxel_keys(m.points, 0.5)) and np.all(np.diff(m.keys) >= 0)
        assert np.isnan(m.normals).all() and m._pending.all()
        if m._P is not prev:  # (the previous buffer held here: an id() of a freed one can be reused)
            moves, prev = moves + 1, m._P
    # one buffer per growth by half (from 1024 rows), not a new array per update
    grown = int(np.ceil(np.log(m._P.shape[0] / 1024) / np.log(1.5)))
    assert moves <= 1 + grown < 30, (moves, grown, m._P.shape)
    before = m.points
    m.update(rng.normal(0.0, 3.0, (50, 3)), np.zeros(3))  # the voxels are full: nothing new, same buffer
    assert np.shares_memory(before, m.points)


def test_voxel_map_drops_far_points_in_place() -> None:
    m = VoxelMap(1.0, 10, 5.0)
    m.update(np.array([[1.0, 0, 0], [4.0, 0, 0], [2.0, 1.0, 0]]), np.zeros(3))
    m.estimate_normals(3, 0.3)
    m.update(np.array([[7.5, 0, 0]]), np.array([4.0, 0, 0]))  # the sensor moved: the first point is now 3 m away
    assert sorted(map(tuple, m.points)) == [(1.0, 0, 0), (2.0, 1.0, 0), (4.0, 0, 0), (7.5, 0, 0)]
    m.update(np.zeros((0, 3)), np.array([8.0, 0, 0]))
    assert sorted(map(tuple, m.points)) == [(4.0, 0, 0), (7.5, 0, 0)]
    assert np.array_equal(m.keys, voxel_keys(m.points, 1.0)) and len(m) == 2


def test_voxel_cloud_keys_stay_in_their_buffer() -> None:
    rng = np.random.default_rng(3)
    c = VoxelCloud(0.2, 1_000_000)
    c.add(rng.uniform(-5, 5, (2000, 3)))
    c.add(rng.uniform(-5, 5, (50, 3)))  # full: the buffers grow by half
    keys = c._keys
    c.add(rng.uniform(-5, 5, (50, 3)))  # room left in the buffers: the keys are inserted in place
    assert np.shares_memory(keys, c._keys)
    assert np.array_equal(np.sort(voxel_keys(c.points.astype(np.float64), 0.2)), c._keys)
    assert np.unique(c._keys).size == len(c)


def test_pose_track_grows_in_two_arrays_and_gives_the_poses_back() -> None:
    t = PoseTrack()
    rng = np.random.default_rng(1)
    poses = []
    for i in range(2500):
        p = np.eye(4)
        p[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        p[:3, 3] = rng.normal(size=3)
        poses.append(p)
        t.append(0.1 * i, p)
    assert len(t) == 2500 and np.array_equal(t.stamps, 0.1 * np.arange(2500))
    assert np.array_equal(t.poses(), np.stack(poses))
    assert t._P.shape[0] < 2 * 2500  # grown by half: a few reallocations, not one per frame


def test_capped_buffers_are_made_once_and_only_touched_as_they_fill() -> None:
    rng = np.random.default_rng(5)
    m = VoxelMap(0.5, 20, 40.0, max_points=5000)
    c = VoxelCloud(0.05, 5000)
    ids = set()
    for i in range(40):
        centre = np.array([0.3 * i, 0.1 * i, 0.0])
        m.update(centre + rng.uniform(-20, 20, (600, 3)), centre)  # a batch within the cap's headroom
        c.add(rng.uniform(-20, 20, (600, 3)))
        ids.add((id(m._P), id(c._xyz)))
        assert len(m) <= 5000 and len(c) <= 5000
    assert len(ids) == 1 and m.trimmed > 0 and c.voxel > 0.05  # both capped, neither buffer moved
    assert m._P.shape[0] == c._xyz.shape[0] == 5000 + 5000 // 8
