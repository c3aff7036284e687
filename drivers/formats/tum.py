"""TUM trajectory files (``timestamp x y z qx qy qz qw`` per line, readable by the ``evo`` tool) of
planar poses ``[stamp, x, y, yaw]``."""

from __future__ import annotations

import io
from typing import Any

import numpy as np


def trajectory_array(trajectory: Any) -> np.ndarray:
    """``(N, 4)`` float64 ``[stamp, x, y, yaw]`` from an array, or a sequence of tuples/objects with
    ``stamp, x, y, yaw`` attributes."""
    if isinstance(trajectory, np.ndarray):
        arr = np.asarray(trajectory, dtype=np.float64)
    else:
        items = list(trajectory)
        if items and hasattr(items[0], "stamp"):
            arr = np.array([(p.stamp, p.x, p.y, p.yaw) for p in items], dtype=np.float64)
        else:
            arr = np.array(items, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 4))
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"a trajectory is (N, 4) [stamp, x, y, yaw], got shape {arr.shape}")
    return arr


def encode_tum(trajectory: Any) -> bytes:
    """TUM trajectory text: ``timestamp x y z qx qy qz qw`` per line (z = 0, rotation about z)."""
    arr = trajectory_array(trajectory)
    buf = io.StringIO()
    buf.write("# timestamp x y z qx qy qz qw\n")
    if arr.shape[0]:
        half = arr[:, 3] * 0.5
        cols = np.column_stack(
            [arr[:, 0], arr[:, 1], arr[:, 2], np.zeros(arr.shape[0]), np.zeros(arr.shape[0]),
             np.zeros(arr.shape[0]), np.sin(half), np.cos(half)]
        )
        np.savetxt(buf, cols, fmt=["%.6f", "%.6f", "%.6f", "%.6f", "%.1f", "%.1f", "%.9f", "%.9f"])
    return buf.getvalue().encode()


__all__ = ["encode_tum", "trajectory_array"]
