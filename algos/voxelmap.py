"""Voxel grids for 3D odometry: downsampling, and a bounded local map around the sensor.

Voxel keys are the three integer cell indices packed into one int64 (21 bits each, offset so that
negative indices pack too: +-2^20 cells, +-1,048 km at 1 mm cells), so one numpy sort or ``unique``
groups points by voxel; no Python dict, no per-point loop.

:class:`VoxelMap` keeps at most ``max_points_per_voxel`` points in each voxel of ``voxel_size`` (the
first ones that arrived: later points of a full voxel add nothing new at that resolution), and drops
every point further than ``max_distance`` from the sensor at each update, so its size is bounded by
the volume of that ball whatever the length of the run; and, with ``max_points``, by a count: a 40 m
ball at 0.5 m voxels holds millions of points, and an odometry that drifts over laps (no loop
closure) smears the same walls into new voxels lap after lap, so without the count the map grew by
thousands of points a minute (247,000 after 30 min) and, with the arrays an update copies, ~200
bytes a point of peak memory. Beyond the count the farthest points go first: the ball shrinks for
that update. The points are kept sorted by voxel key: the existing points are one sorted run, so
numpy's stable sort (timsort) of existing + new costs about the new points' sort plus one merge.
:meth:`VoxelMap.tree` is a ``scipy.spatial.cKDTree`` over all map points, rebuilt only when the map
changed, used for every correspondence query of a frame.
"""

from __future__ import annotations

import mmap
from typing import List, Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per point (N, 3) for cells of edge ``voxel`` (m)."""
    idx = np.floor(points / voxel).astype(np.int64) + _OFF
    np.clip(idx, 0, _MASK, out=idx)
    return (idx[:, 0] << (2 * _BITS)) | (idx[:, 1] << _BITS) | idx[:, 2]


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first in input order), ascending: the KISS-ICP
    choice of keeping a measured point rather than a centroid (no smearing across surfaces)."""
    if points.shape[0] == 0 or voxel <= 0:
        return np.arange(points.shape[0])
    _, first = np.unique(voxel_keys(points, voxel), return_index=True)
    first.sort()
    return first


#: A capped buffer is made for the cap plus this share of it at once: a frame's points go in before the
#: farthest are dropped (the map), or a keyframe's before the cloud is thinned
HEADROOM = 8


def _capacity(cap: int, need: int, limit: int) -> int:
    """A buffer's new capacity for ``need`` entries. Under a cap (``limit`` > 0) it is made for the
    cap at once (:func:`_buffer`, reserved): the pages not written yet cost no memory, and a buffer
    that never moves leaves no hole in glibc's heap; growing by half, each move freed the old buffer
    into the heap, where it stayed resident. Without a cap it grows by half."""
    if limit and need <= limit + limit // HEADROOM:
        return max(cap, limit + limit // HEADROOM)
    return max(need, cap + cap // 2, 1024)


def _buffer(rows: int, dtype: np.dtype, width: int = 0, reserved: bool = False) -> np.ndarray:
    """An uninitialised ``(rows,)`` or ``(rows, width)`` array; ``reserved``: in an anonymous memory
    mapping of its own (pages mapped by the kernel on first touch), not from malloc. Why not
    ``np.empty``: a block glibc maps is the same on first touch, but one that is never freed keeps
    glibc's dynamic mmap threshold low (it rises only as mapped blocks are freed), and numpy asks for
    huge pages on large blocks, so a touched byte made 2 MiB resident. (Memory, not I/O: the mapping
    is anonymous and private.)"""
    shape = (rows, width) if width else (rows,)
    if not reserved:
        return np.empty(shape, dtype=dtype)
    count = rows * max(width, 1)
    private = getattr(mmap, "MAP_PRIVATE", 0) | getattr(mmap, "MAP_ANONYMOUS", 0)  # (Python's default is shared)
    size = max(count * np.dtype(dtype).itemsize, 1)
    region = mmap.mmap(-1, size, flags=private) if private else mmap.mmap(-1, size)
    return np.frombuffer(region, dtype=dtype, count=count).reshape(shape)


def _regrown(bufs: Sequence[np.ndarray], used: int, need: int, limit: int) -> Optional[List[np.ndarray]]:
    """Parallel buffers ``bufs`` (same rows) made anew for ``need`` rows by :func:`_capacity`, their
    first ``used`` rows copied; None when they have room already."""
    cap = bufs[0].shape[0]
    if need <= cap:
        return None
    cap = _capacity(cap, need, limit)
    reserved = cap == limit + limit // HEADROOM  # made for the cap (see _capacity)
    out = []
    for b in bufs:
        nb = _buffer(cap, b.dtype, b.shape[1] if b.ndim == 2 else 0, reserved)
        nb[:used] = b[:used]
        out.append(nb)
    return out


def _insert(buf: np.ndarray, n: int, pos: np.ndarray, values: np.ndarray) -> None:
    """``buf[: n + m] = np.insert(buf[:n], pos, values)`` in place (``pos`` ascending, ``m`` values;
    ``buf`` has room): the map's arrays stay in their buffers instead of a new array per update."""
    m = pos.shape[0]
    if m == 0:
        return
    at = pos + np.arange(m)  # where the values land (np.insert's rule: before buf[pos], in order)
    old = np.ones(n + m, dtype=bool)
    old[at] = False
    buf[: n + m][old] = buf[:n].copy()  # (the copy: source and destination overlap)
    buf[at] = values


class VoxelMap:
    """Bounded local map of points, at most ``max_points_per_voxel`` per voxel of ``voxel_size``,
    none further than ``max_distance`` from the last sensor position.

    Memory (issue 17): the points, keys, normals and pending flags live in buffers made for
    ``max_points`` (:func:`_capacity`) and updated in place (:func:`_insert`, a compaction for the
    dropped points); each
    update made four new arrays of the map's size that outlived the frame, interleaved with its
    temporaries, and glibc's heap (whose mmap threshold rises to the largest block freed, so arrays
    of a few MB come from the heap) grew around them: +17 MB of free but resident heap in 300 s of
    walk while +3 MB were in use. ``points``, ``keys``, ``normals`` are views (copy to keep)."""

    def __init__(self, voxel_size: float, max_points_per_voxel: int, max_distance: float, max_points: int = 0) -> None:
        if voxel_size <= 0 or max_points_per_voxel < 1 or max_distance <= 0 or max_points < 0:
            raise ValueError("voxel_size > 0, max_points_per_voxel >= 1, max_distance > 0 and max_points >= 0 "
                             "are required")
        self.voxel_size = float(voxel_size)
        self.cap = int(max_points_per_voxel)
        self.max_distance = float(max_distance)
        #: at most this many points in all (0: no cap but the ball's)
        self.max_points = int(max_points)
        #: points the ``max_points`` cap dropped so far
        self.trimmed = 0
        self._n = 0
        self._P = np.zeros((0, 3))
        self._K = np.zeros(0, dtype=np.int64)
        self._N = np.zeros((0, 3))
        self._Q = np.zeros(0, dtype=bool)
        self._tree: Optional[cKDTree] = None

    @property
    def points(self) -> np.ndarray:
        """(N, 3) world points, sorted by voxel key (a view)."""
        return self._P[: self._n]

    @property
    def keys(self) -> np.ndarray:
        """(N,) their voxel keys, ascending (a view)."""
        return self._K[: self._n]

    @property
    def normals(self) -> np.ndarray:
        """(N, 3) their normals, NaN where none (a view)."""
        return self._N[: self._n]

    @property
    def _pending(self) -> np.ndarray:
        return self._Q[: self._n]

    def __len__(self) -> int:
        return self._n

    @property
    def empty(self) -> bool:
        return self._n == 0

    def voxels(self) -> int:
        """Number of occupied voxels."""
        return int(np.count_nonzero(np.diff(self.keys)) + 1) if self._n else 0

    def _reserve(self, n: int) -> None:
        grown = _regrown((self._P, self._K, self._N, self._Q), self._n, n, self.max_points)
        if grown is not None:
            self._P, self._K, self._N, self._Q = grown

    def update(self, points_world: np.ndarray, sensor_position: np.ndarray) -> None:
        """Add points (world frame), then drop those further than ``max_distance`` from the sensor,
        and beyond ``max_points`` the farthest (the ball shrinks for this update: see the class doc).
        A voxel takes new points, in input order, until it holds ``max_points_per_voxel``; within a
        voxel the older points come first."""
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        origin = np.asarray(sensor_position, dtype=np.float64).reshape(3)
        if pts.shape[0]:
            near_new = np.einsum("ij,ij->i", pts - origin, pts - origin) <= self.max_distance ** 2
            pts = pts[near_new]
            kn = voxel_keys(pts, self.voxel_size)
            order = np.argsort(kn, kind="stable")
            kn, pts = kn[order], pts[order]
            # the points a voxel holds already, and each new point's rank among the new of its voxel
            after = np.searchsorted(self.keys, kn, side="right")
            held = after - np.searchsorted(self.keys, kn, side="left")
            start = np.flatnonzero(np.r_[True, kn[1:] != kn[:-1]]) if kn.size else np.zeros(0, dtype=np.int64)
            rank = np.arange(kn.size) - np.repeat(start, np.diff(np.r_[start, kn.size]))
            take = held + rank < self.cap
            kn, pts, after = kn[take], pts[take], after[take]
            m = kn.size
            self._reserve(self._n + m)
            n = self._n
            _insert(self._P, n, after, pts)
            _insert(self._K, n, after, kn)
            _insert(self._N, n, after, np.full(pts.shape, np.nan))
            _insert(self._Q, n, after, np.ones(m, dtype=bool))
            self._n = n + m
        d = self.points - origin
        d2 = np.einsum("ij,ij->i", d, d)
        near = d2 <= self.max_distance ** 2
        inside = int(np.count_nonzero(near))
        if self.max_points and inside > self.max_points:
            nearest = np.zeros(near.size, dtype=bool)
            nearest[np.argpartition(np.where(near, d2, np.inf), self.max_points - 1)[: self.max_points]] = True
            self.trimmed += inside - self.max_points
            near &= nearest
        if not near.all():
            k = int(np.count_nonzero(near))
            for buf in (self._P, self._K, self._N, self._Q):
                buf[:k] = buf[: self._n][near]
            self._n = k
        self._tree = None

    def nbytes(self) -> int:
        """Bytes of the map's points (57 a point: the part of the buffers in use; not its KD-tree,
        which scipy allocates outside numpy)."""
        return self._n * int(self._P.itemsize * 3 + self._K.itemsize + self._N.itemsize * 3 + self._Q.itemsize)

    def estimate_normals(self, neighbours: int, planarity: float) -> int:
        """Normals of the points added since the last call, from their ``neighbours`` nearest map
        points (the smallest principal axis of their scatter); NaN where the scatter is not flat
        (smallest eigenvalue >= ``planarity`` x the middle one) or too few neighbours. Points keep
        their normal afterwards (a plane does not change as the map densifies around it). Returns
        how many were estimated."""
        todo = np.flatnonzero(self._pending)
        if todo.size == 0 or self.points.shape[0] < 3:
            return 0
        k = min(int(neighbours), self.points.shape[0])
        _, nb = self.tree().query(self.points[todo], k=k)
        q = self.points[nb]  # (n, k, 3)
        c = q - q.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", c, c)
        evals, evecs = np.linalg.eigh(cov)
        flat = evals[:, 0] < planarity * evals[:, 1]
        n = evecs[:, :, 0]
        n[~flat] = np.nan
        self.normals[todo] = n
        self._pending[todo] = False
        return int(todo.size)

    def tree(self) -> cKDTree:
        """KD-tree over the map points (built once per map change; ``balanced_tree=False`` builds in
        about half the time and queries as fast on scattered LiDAR points)."""
        if self._tree is None:
            self._tree = cKDTree(self.points, balanced_tree=False, compact_nodes=False)
        return self._tree


class VoxelCloud:
    """A global cloud for saving (``cloud.pcd``): one point per voxel of ``voxel`` (the first seen),
    at most ``max_points``: when it would grow past that, the voxel doubles and the cloud is thinned
    to it, so memory stays bounded on any length of run and the cloud stays evenly spread.

    Memory (issue 17, a 30 min run): points and intensities are kept as float32 (what ``cloud.pcd``
    stores) in buffers made for ``max_points`` (:func:`_capacity`: untouched pages cost nothing), and
    the voxel keys sorted beside them (inserted in place: a new keys array per add outlived it, as the
    map's did, see :class:`VoxelMap`); a batch's new voxels are found by binary search in those keys.
    So a keyframe costs its own points plus a temporary copy of the keys, not several copies of the
    whole cloud: 24 bytes a point held, where the concatenating version held 40 and made about 60
    more of temporaries per add."""

    def __init__(self, voxel: float, max_points: int) -> None:
        if voxel <= 0 or max_points < 1:
            raise ValueError("voxel > 0 and max_points >= 1 are required")
        self.voxel = float(voxel)
        self.max_points = int(max_points)
        self._n = 0
        self._xyz = np.zeros((0, 3), dtype=np.float32)
        self._inten = np.zeros(0, dtype=np.float32)
        self._K = np.zeros(0, dtype=np.int64)  # sorted in [:n]: the occupied voxels

    def __len__(self) -> int:
        return self._n

    @property
    def points(self) -> np.ndarray:
        """(N, 3) float32, in the order the voxels were first seen (a view: copy to keep)."""
        return self._xyz[: self._n]

    @property
    def intensity(self) -> np.ndarray:
        """(N,) float32 (a view)."""
        return self._inten[: self._n]

    @property
    def _keys(self) -> np.ndarray:
        return self._K[: self._n]

    def nbytes(self) -> int:
        """Bytes of the points held (24 a point: the part of the buffers in use)."""
        return self._n * int(self._xyz.itemsize * 3 + self._inten.itemsize + self._K.itemsize)

    def _reserve(self, n: int) -> None:
        grown = _regrown((self._xyz, self._inten, self._K), self._n, n, self.max_points)
        if grown is not None:
            self._xyz, self._inten, self._K = grown

    def add(self, points: np.ndarray, intensity: Optional[np.ndarray] = None) -> None:
        """Add world points (and their intensities; zeros when absent)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        keys = voxel_keys(pts, self.voxel)
        uk, first = np.unique(keys, return_index=True)
        pos = np.searchsorted(self._keys, uk)
        seen = np.zeros(uk.size, dtype=bool)
        inside = pos < self._keys.size
        seen[inside] = self._keys[pos[inside]] == uk[inside]
        new = first[~seen]
        n, m = self._n, self._n + new.size
        self._reserve(m)
        self._xyz[n: m] = pts[new]
        self._inten[n: m] = 0.0 if intensity is None else np.asarray(intensity, dtype=np.float64).reshape(-1)[new]
        _insert(self._K, n, pos[~seen], uk[~seen])
        self._n = m
        while self._n > self.max_points:
            self.voxel *= 2.0
            keys, idx = np.unique(voxel_keys(self.points.astype(np.float64), self.voxel), return_index=True)
            idx.sort()
            k = idx.size
            self._xyz[:k], self._inten[:k], self._K[:k] = self._xyz[idx], self._inten[idx], keys
            self._n = k


__all__ = ["VoxelCloud", "VoxelMap", "voxel_downsample", "voxel_keys"]
