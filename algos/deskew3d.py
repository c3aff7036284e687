"""Per-point motion correction of a 3D LiDAR frame with the IMU's rotation (issue 17, item 1).

A Livox frame is measured over ~0.1 s while the sensor moves; at 3 rad/s a point 10 m away is
smeared by up to 3 m. Every point, measured at its own time ``t_i`` (packet stamp + ``time_interval``
offsets), is moved to the frame's reference time ``t_ref``:

    p_ref = R(t_ref)^T R(t_i) p_i + v (t_i - t_ref)

``R(t)`` is the sensor's orientation integrated from the gyro (bias removed; piecewise-constant rate
between samples, the rotation at a point's time interpolated on SO(3) between the two samples around
it), and ``v`` the translation per second of the last registered motion expressed in the reference
frame (constant velocity: a handheld's translation changes little within 0.1 s, its rotation a lot).
Without IMU samples the rotation comes from the last motion too (``rotation_rate``).

:func:`gravity_start` gives the level start orientation from the accelerometer at rest (yaw 0).
Everything is vectorised over points; the only loop is over the (tens of) IMU samples of a frame.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from algos import se3


def so3_exp_many(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3) (Rodrigues, series below 1e-6 rad)."""
    w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    K = se3.skew(w)
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def gyro_orientations(t_imu: np.ndarray, gyro: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Orientations (M, 3, 3) at the sample times, relative to the first (identity), integrating the
    bias-corrected rate of each sample over the interval to the next (body-frame rates, right
    multiplication)."""
    t = np.asarray(t_imu, dtype=np.float64)
    w = np.asarray(gyro, dtype=np.float64).reshape(-1, 3) - np.asarray(bias, dtype=np.float64).reshape(1, 3)
    steps = so3_exp_many(w[:-1] * np.diff(t)[:, None])
    R = np.empty((t.size, 3, 3))
    R[0] = np.eye(3)
    for k in range(1, t.size):
        R[k] = R[k - 1] @ steps[k - 1]
    return R


def rotations_at(t_imu: np.ndarray, R_imu: np.ndarray, gyro: np.ndarray, bias: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Orientation at each of ``times`` (N, 3, 3): the sample before it, rotated on by that sample's
    rate for the time since (times outside the samples extrapolate from the nearest end)."""
    t = np.asarray(t_imu, dtype=np.float64)
    k = np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 1)
    w = np.asarray(gyro, dtype=np.float64).reshape(-1, 3) - np.asarray(bias, dtype=np.float64).reshape(1, 3)
    dt = np.asarray(times, dtype=np.float64) - t[k]
    return R_imu[k] @ so3_exp_many(w[k] * dt[:, None])


def deskew(points: np.ndarray, times: np.ndarray, t_ref: float, velocity: np.ndarray,
           imu: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None,
           rotation_rate: Optional[np.ndarray] = None) -> np.ndarray:
    """Points (N, 3) moved to ``t_ref`` (see the module doc).

    ``imu`` = ``(t_imu (M,), gyro (M, 3) rad/s in the sensor frame, bias (3,))`` covering the frame
    (M >= 2); without it, ``rotation_rate`` (3,) rad/s (the last motion's) or no rotation.
    ``velocity`` (3,) m/s in the sensor frame (the last motion's).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ts = np.asarray(times, dtype=np.float64).reshape(-1)
    if p.shape[0] == 0:
        return p.copy()
    dt = ts - float(t_ref)
    if imu is not None and np.asarray(imu[0]).size >= 2:
        t_imu, gyro, bias = imu
        R_imu = gyro_orientations(t_imu, gyro, bias)
        R_pts = rotations_at(t_imu, R_imu, gyro, bias, ts)
        R_ref = rotations_at(t_imu, R_imu, gyro, bias, np.array([float(t_ref)]))[0]
        R_rel = np.einsum("ji,njk->nik", R_ref, R_pts)  # R_ref^T R(t_i)
    elif rotation_rate is not None:
        R_rel = so3_exp_many(np.asarray(rotation_rate, dtype=np.float64)[None] * dt[:, None])
    else:
        R_rel = None
    out = p if R_rel is None else np.einsum("nij,nj->ni", R_rel, p)
    return out + dt[:, None] * np.asarray(velocity, dtype=np.float64).reshape(1, 3)


def imu_motion(t_imu: np.ndarray, gyro: np.ndarray, accel: np.ndarray, bias: np.ndarray, R0: np.ndarray,
               t0: float, t1: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the IMU says happened from ``t0`` to ``t1``, starting at world orientation ``R0`` (a
    gravity-aligned world, z up): ``(R_rel (3, 3) sensor frame t0 -> t1, A (3,) the velocity change,
    D (3,) the position change less v(t0) (t1 - t0))``, both world frame and level (z 0: see the
    comment in the code), from the specific force rotated into the world, trapezoidal over the samples
    and the two ends (rates and forces interpolated linearly; no accelerometer bias: the Mid-360's is
    small beside what it measures over the second or two a skipped stretch lasts).

    Why the prior wants it: a frame skipped latest-wins leaves a gap of up to seconds in which a
    walker stops at a corner and turns; constant velocity then predicts the frame a metre or more
    past the corner, in a corridor too far for the registration to pull back. The accelerometer
    sees the stop; with the velocity at ``t0`` from two registered poses it predicts to centimetres.
    """
    t = np.asarray(t_imu, dtype=np.float64)
    g = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(accel, dtype=np.float64).reshape(-1, 3)
    inner = (t > t0) & (t < t1)
    tau = np.concatenate([[t0], t[inner], [t1]])
    R_imu = gyro_orientations(t, g, bias)
    R_tau = rotations_at(t, R_imu, g, bias, tau)
    R_rel = np.einsum("ji,njk->nik", R_tau[0], R_tau)  # R(t0)^T R(tau)
    f = np.column_stack([np.interp(tau, t, a[:, k]) for k in range(3)])
    acc_w = np.einsum("ij,njk,nk->ni", np.asarray(R0, dtype=np.float64), R_rel, f)
    # Level only: the vertical channel carries gravity (the accelerometer's scale and the level's
    # error, 0.1 m/s^2 each a few tenths of a percent and degree off: 0.2 m over 2 s) and a walker's
    # bounce; a handheld or rover moves little vertically, so z is left to the constant velocity.
    acc_w[:, 2] = 0.0
    h = np.diff(tau)[:, None]
    dv = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * h * (acc_w[1:] + acc_w[:-1]), axis=0)])
    D = np.sum(0.5 * h * (dv[1:] + dv[:-1]), axis=0)
    return R_rel[-1], dv[-1], D


def motion_rates(delta: np.ndarray, dt: float) -> Tuple[np.ndarray, np.ndarray]:
    """``(velocity m/s, rotation rate rad/s)`` in the sensor frame from the last frame-to-frame motion
    ``delta`` (4x4, previous -> current) over ``dt`` s; zeros when ``dt`` <= 0."""
    if dt <= 0:
        return np.zeros(3), np.zeros(3)
    return delta[:3, 3] / dt, se3.so3_log(delta[:3, :3]) / dt


def gravity_start(accel: np.ndarray) -> np.ndarray:
    """A 4x4 start pose, level (z up, from the mean accelerometer reading at rest, (M, 3) or (3,)),
    yaw 0, at the origin."""
    a = np.asarray(accel, dtype=np.float64).reshape(-1, 3).mean(axis=0)
    T = np.eye(4)
    T[:3, :3] = se3.gravity_aligned(a)
    return T


__all__ = ["deskew", "gravity_start", "gyro_orientations", "imu_motion", "motion_rates", "rotations_at", "so3_exp_many"]
