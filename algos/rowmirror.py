"""The revisit archive's positions and indices as arrays, for :mod:`algos.odometry`.

Pure numpy (algos/).
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np


class ArchiveRows:
    """Per archived keyframe its pose ``(x, y, yaw)`` and scan index, in arrays that grow at the end
    and drop at the front as the archive does (amortised O(1) both ways). Why arrays: the archive is
    searched by distance at every keyframe, and converting up to ``revisit_max_archive`` Python tuples
    to arrays each time, twice, was 6 % of the laser-only fr079 front end (issue 16)."""

    def __init__(self) -> None:
        self.pos = np.empty((64, 3))
        self.idx = np.empty(64, dtype=np.int64)
        self.lo = 0
        self.hi = 0

    def append(self, pose: Sequence[float], index: int) -> None:
        if self.hi == self.pos.shape[0]:
            n = self.hi - self.lo
            cap = max(64, 2 * n)
            pos = np.empty((cap, 3))
            idx = np.empty(cap, dtype=np.int64)
            pos[:n] = self.pos[self.lo:self.hi]
            idx[:n] = self.idx[self.lo:self.hi]
            self.pos, self.idx, self.lo, self.hi = pos, idx, 0, n
        self.pos[self.hi] = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.idx[self.hi] = index
        self.hi += 1

    def popleft(self) -> None:
        self.lo += 1

    def set_poses(self, poses: np.ndarray) -> None:
        """Every row's pose at once (``(len, 3)``, in order): the archive moved to another frame."""
        self.pos[self.lo:self.hi] = np.asarray(poses, dtype=np.float64).reshape(-1, 3)

    def arrays(self) -> Tuple[np.ndarray, np.ndarray]:
        """The poses ``(N, 3)`` and indices ``(N,)``, oldest first (views)."""
        return self.pos[self.lo:self.hi], self.idx[self.lo:self.hi]

    def __len__(self) -> int:
        return self.hi - self.lo


__all__ = ["ArchiveRows"]
