"""Rigid motions in 3D as 4x4 homogeneous matrices (``T = [[R, t], [0, 1]]``, ``p_world = R p + t``),
and the rotation conversions the 3D odometry and its evaluation need.

Matrices rather than quaternions: numpy applies a (4, 4) to (N, 3) points in one matmul, and stacks
of poses ``(N, 4, 4)`` compose with ``@``. Quaternions appear only in files
(:mod:`drivers.formats.poses3d`).
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]x`` for one vector (3,) or a stack (N, 3) -> (3, 3) / (N, 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [np.stack([z, -v[..., 2], v[..., 1]], -1),
         np.stack([v[..., 2], z, -v[..., 0]], -1),
         np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (3,) (Rodrigues), exact for small angles too."""
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    K = skew(w)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / (th * th)) * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of the rotation matrix ``R`` (3, 3) or of a stack (N, 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(tr)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(th)
    small = s < 1e-6
    scale = np.where(small, 0.5 + th * th / 12.0, th / (2.0 * np.where(small, 1.0, s)))
    out = v * scale[..., None]
    # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
    near_pi = small & (th > 3.0)
    if np.any(near_pi):
        Rs = R[near_pi] if R.ndim == 3 else R[None]
        ax = []
        for M in Rs:
            d = np.diag(M)
            k = int(np.argmax(d))
            a = M[:, k] + np.eye(3)[k]
            ax.append(a / np.linalg.norm(a) * np.pi)
        if R.ndim == 3:
            out[near_pi] = np.array(ax)
        else:
            out = np.array(ax[0])
    return out


def exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of a 6-vector ``(rx, ry, rz, tx, ty, tz)``: rotation vector and translation
    applied as ``p' = R p + t`` (the retraction the Gauss-Newton steps use; not the SE(3) exponential
    with its V matrix, which only changes the step's parametrisation)."""
    T = np.eye(4)
    T[:3, :3] = so3_exp(xi[:3])
    T[:3, 3] = xi[3:6]
    return T


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation projected back onto SO(3) (nearest rotation by SVD): products of many
    small updates drift from orthogonality by rounding."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, 2] *= -1.0
        R = U @ Vt
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = R
    return out


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of one transform (4, 4) or a stack (N, 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by ``T``."""
    return pts @ T[:3, :3].T + T[:3, 3]


def from_parts(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack of transforms (N, 4, 4) from rotations (N, 3, 3) and translations (N, 3)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    T = np.zeros((R.shape[0], 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.asarray(t, dtype=np.float64).reshape(-1, 3)
    T[:, 3, 3] = 1.0
    return T


def gravity_aligned(accel: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) taking the body frame to a level frame, from the mean specific force
    ``accel`` (3,) measured at rest (it points up, +z, in the level frame); yaw is left at zero
    (gravity does not observe it)."""
    a = np.asarray(accel, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        return np.eye(3)
    u = a / n
    z = np.array([0.0, 0.0, 1.0])
    c = float(u @ z)
    v = np.cross(u, z)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(v / s * np.arctan2(s, c))
