"""Which scans the mapper integrates, and at which pose: the rotation gate and pose interpolation.

Why:

* **Pose at the scan's stamp.** A scan is paired with the odometry pose at its own stamp, which
  falls between two published poses: :func:`interpolate_pose` (yaw along the short arc).
* **Motion gate.** During a rotation spike the scan's deskew and the pose are least trustworthy and a
  smeared scan paints walls across free space; :class:`RotationGate` skips such scans.

Pure numpy; :mod:`algos.grid` takes the scans this lets through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np


class RotationGate:
    """Skip scans taken during rotation spikes (angular rate above ``max_rate``, rad/s).

    Rates arrive as ``(time, rate)`` samples (gyro norm or odometry yaw rate; times in any one clock);
    :meth:`allow` asks whether the peak over a scan's time span stays under the limit. A fixed ring of
    the latest samples keeps memory constant. ``max_rate <= 0`` disables the gate.
    """

    def __init__(self, max_rate: float, capacity: int = 512) -> None:
        self.max_rate = max_rate
        self._t = np.full(capacity, -np.inf)
        self._w = np.zeros(capacity)
        self._i = 0
        self.skipped = 0

    def add(self, t: float, rate: float) -> None:
        self._t[self._i] = t
        self._w[self._i] = abs(rate)
        self._i = (self._i + 1) % self._t.shape[0]

    def peak(self, t0: float, t1: float) -> float:
        """Largest |rate| among samples with ``t0 <= t <= t1`` (0 when there is none)."""
        sel = (self._t >= t0) & (self._t <= t1)
        return float(self._w[sel].max()) if sel.any() else 0.0

    def allow(self, t0: float, t1: float, extra_rate: float = 0.0) -> bool:
        """True when the scan spanning ``[t0, t1]`` may be integrated; counts refusals."""
        if self.max_rate <= 0:
            return True
        if max(self.peak(t0, t1), abs(extra_rate)) > self.max_rate:
            self.skipped += 1
            return False
        return True



@dataclass
class TrajectoryPoint:
    """One pose of the mapped trajectory: stamp (s) and ``(x, y, yaw)`` in the map frame."""

    stamp: float
    x: float
    y: float
    yaw: float


def interpolate_pose(
    t: float, t0: float, p0: Sequence[float], t1: float, p1: Sequence[float]
) -> Tuple[float, float, float]:
    """Pose at time ``t`` on the straight line between two stamped poses (yaw along the short arc);
    ``t`` outside ``[t0, t1]`` extrapolates linearly."""
    if t1 == t0:
        return float(p1[0]), float(p1[1]), float(p1[2])
    a = (t - t0) / (t1 - t0)
    dyaw = (float(p1[2]) - float(p0[2]) + math.pi) % (2 * math.pi) - math.pi
    yaw = float(p0[2]) + a * dyaw
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return (
        float(p0[0]) + a * (float(p1[0]) - float(p0[0])),
        float(p0[1]) + a * (float(p1[1]) - float(p0[1])),
        yaw,
    )



__all__ = ["RotationGate", "TrajectoryPoint", "interpolate_pose"]
