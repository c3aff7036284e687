"""3D trajectory files: TUM (``timestamp x y z qx qy qz qw``) and KITTI odometry poses (12 numbers a
line, the row-major 3x4 ``[R | t]`` of each pose, no stamps).

Formats: TUM RGB-D benchmark "File Formats" page (quaternion ``qx qy qz qw``, Hamilton, unit); KITTI
odometry devkit readme (``poses/XX.txt``: each row the 3x4 matrix of a pose, first three rows of the
4x4, row-major). KITTI files carry no time: the caller gives a times file (one time a line, as KITTI's
``times.txt``) or the stamps of another trajectory with the same count.

Poses are stacks of 4x4 float64 matrices. The quaternion maths is inlined (numpy) rather than taken from
``algos.se3`` because drivers do not import algos.
"""

from __future__ import annotations

import io
import math
import os
from typing import List, Tuple, Union

import numpy as np

PathLike = Union[str, "os.PathLike[str]"]


def read_rows(path: PathLike, width: Tuple[int, ...], what: str) -> np.ndarray:
    """Numeric rows of a whitespace text file (``#`` comments and blank lines skipped), each with one
    of ``width`` fields; ValueError names the file, line and problem (``what`` names a line)."""
    rows: List[List[float]] = []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) not in width:
                raise ValueError(f"{path}:{n}: a {what} line has {' or '.join(map(str, width))} fields, got {len(parts)}")
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise ValueError(f"{path}:{n}: not a number in {s[:60]!r}") from None
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"{path}:{n}: non-finite value")
            rows.append(vals)
    return np.array(rows, dtype=np.float64).reshape(len(rows), -1) if rows else np.zeros((0, width[0]))


def quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` of quaternions ``(N, 4)`` (x, y, z, w), normalised first.
    Public: the ROS bag reader turns /tf_static rotations into matrices with it too."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], 1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], 1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], 1),
    ], 1)


def rotations_to_quat(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) with w >= 0 of each rotation matrix of ``R`` (N, 3, 3), by Shepperd's method
    (largest diagonal term first). Public: the 3D task's ``odom.lio`` message uses it too."""
    n = R.shape[0]
    q = np.empty((n, 4))
    tr = np.trace(R, axis1=1, axis2=2)
    for i in range(n):
        M = R[i]
        d = [M[0, 0], M[1, 1], M[2, 2], tr[i]]
        k = int(np.argmax(d))
        if k == 3:
            s = 2.0 * math.sqrt(1.0 + tr[i])
            q[i] = [(M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s, 0.25 * s]
        else:
            b, c = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * math.sqrt(max(1.0 + M[k, k] - M[b, b] - M[c, c], 1e-300))
            v = np.empty(4)
            v[k] = 0.25 * s
            v[b] = (M[b, k] + M[k, b]) / s
            v[c] = (M[c, k] + M[k, c]) / s
            v[3] = (M[c, b] - M[b, c]) / s
            q[i] = v
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _stack(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros((R.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def read_tum3d(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Stamps ``(N,)`` and poses ``(N, 4, 4)`` of a TUM file."""
    a = read_rows(path, (8,), "TUM")
    return a[:, 0], _stack(quaternions_to_matrices(a[:, 4:8]) if a.shape[0] else np.zeros((0, 3, 3)), a[:, 1:4])


def read_kitti(path: PathLike) -> np.ndarray:
    """Poses ``(N, 4, 4)`` of a KITTI 3x4 file."""
    a = read_rows(path, (12,), "KITTI pose")
    m = a.reshape(-1, 3, 4)
    return _stack(m[:, :, :3], m[:, :, 3])


def read_times(path: PathLike) -> np.ndarray:
    """One time a line (s), as KITTI's ``times.txt`` (first column used)."""
    a = read_rows(path, (1, 2), "times")
    return a[:, 0].copy()


def is_kitti(path: PathLike) -> bool:
    """Whether the first data line has 12 fields (KITTI) rather than 8 (TUM)."""
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for line in f:
            s = line.strip()
            if s and not s.startswith("#"):
                return len(s.split()) == 12
    return False


def encode_tum3d(stamps: np.ndarray, poses: np.ndarray) -> bytes:
    """TUM text of 3D poses (``timestamp x y z qx qy qz qw``; header comment line)."""
    st = np.asarray(stamps, dtype=np.float64).reshape(-1)
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    buf = io.StringIO()
    buf.write("# timestamp x y z qx qy qz qw\n")
    if st.size:
        cols = np.column_stack([st, T[:, :3, 3], rotations_to_quat(T[:, :3, :3])])
        np.savetxt(buf, cols, fmt="%.6f %.6f %.6f %.6f %.9f %.9f %.9f %.9f")
    return buf.getvalue().encode()


def encode_kitti(poses: np.ndarray) -> bytes:
    """KITTI 3x4 text of poses (12 numbers a line)."""
    T = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    buf = io.StringIO()
    if T.shape[0]:
        np.savetxt(buf, T[:, :3, :].reshape(-1, 12), fmt="%.9g")
    return buf.getvalue().encode()


__all__ = ["encode_kitti", "encode_tum3d", "is_kitti", "read_kitti", "read_rows", "read_times", "read_tum3d",
           "rotations_to_quat"]
