"""Where a Mid-360 sits in base_link (:class:`Mount`) and the roll/pitch/yaw rotation it applies
to points (:meth:`Mount.apply`) and to IMU vectors (:meth:`Mount.rotate`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation matrix of fixed-axis roll (x), pitch (y), yaw (z), applied in that order (REP-103)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=np.float64,
    )


@dataclass(frozen=True)
class Mount:
    """Pose of the sensor in base_link: translation (m) and fixed-axis roll/pitch/yaw (rad)."""

    xyz: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def rotation(self) -> np.ndarray:
        return rpy_matrix(*self.rpy)

    @property
    def identity_rotation(self) -> bool:
        return self.rpy == (0.0, 0.0, 0.0)

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """Sensor-frame points (N, 3) -> base_link, float32 (in place when the rotation is identity)."""
        if self.identity_rotation:
            if self.xyz != (0.0, 0.0, 0.0):
                xyz += np.asarray(self.xyz, dtype=np.float32)
            return xyz
        r = self.rotation.astype(np.float32)
        out = xyz @ r.T
        out += np.asarray(self.xyz, dtype=np.float32)
        return out

    def rotate(self, v: Sequence[float]) -> Tuple[float, float, float]:
        """Rotate a free vector (angular rate, specific force) into base_link."""
        if self.identity_rotation:
            return (float(v[0]), float(v[1]), float(v[2]))
        w = self.rotation @ np.asarray(v, dtype=np.float64)
        return (float(w[0]), float(w[1]), float(w[2]))
