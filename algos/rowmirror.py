"""Array mirrors of append-and-drop-front lists, for :mod:`algos.odometry`'s revisit archive.

Pure numpy (algos/).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np


class ArchiveRows:
    """``np.array`` of the archive's position and index lists, as arrays that grow at the end and
    drop at the front as the lists do. Why: converting the lists (up to ``revisit_max_archive``
    rows) at every keyframe, twice, was 6 % of the laser-only fr079 front end (issue 16). The lists
    stay the truth: :meth:`arrays` converts them again when they are not the ones mirrored."""

    def __init__(self) -> None:
        self.pos = np.empty((64, 3))
        self.idx = np.empty(64, dtype=np.int64)
        self.lo = 0
        self.hi = 0
        self.src: Optional[list] = None

    def append(self, row: Tuple[float, float, float], index: int) -> None:
        if self.hi == self.pos.shape[0]:
            n = self.hi - self.lo
            cap = max(64, 2 * n)
            pos = np.empty((cap, 3))
            idx = np.empty(cap, dtype=np.int64)
            pos[:n] = self.pos[self.lo:self.hi]
            idx[:n] = self.idx[self.lo:self.hi]
            self.pos, self.idx, self.lo, self.hi = pos, idx, 0, n
        self.pos[self.hi] = row
        self.idx[self.hi] = index
        self.hi += 1

    def popleft(self) -> None:
        self.lo += 1

    def arrays(self, pos: list, idx: list) -> Tuple[np.ndarray, np.ndarray]:
        """``(np.array(pos), np.array(idx))`` of the lists as they stand."""
        if self.src is not pos or self.hi - self.lo != len(pos):
            self.pos = np.array(pos, dtype=np.float64).reshape(-1, 3)
            self.idx = np.array(idx, dtype=np.int64).reshape(-1)
            self.lo, self.hi, self.src = 0, len(pos), pos
        return self.pos[self.lo:self.hi], self.idx[self.lo:self.hi]


__all__ = ["ArchiveRows"]
