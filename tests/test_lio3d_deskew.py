"""Per-point deskew of a 3D frame with the IMU (algos.deskew3d) on synthetic motion with known truth,
and the gravity-aligned start."""

from __future__ import annotations

import numpy as np

from algos import se3
from algos.deskew3d import deskew, gravity_start, gyro_orientations, motion_rates, so3_exp_many


def _motion(t: np.ndarray):
    """Sensor pose at times t: yaw rate 3 rad/s with a 1 rad/s roll wobble, 1.2 m/s forward."""
    yaw = 3.0 * t
    roll = 0.2 * np.sin(5.0 * t)
    R = np.stack([se3.so3_exp(np.array([0, 0, y])) @ se3.so3_exp(np.array([r, 0, 0])) for y, r in zip(yaw, roll)])
    x = np.stack([1.2 * t, np.zeros_like(t), np.zeros_like(t)], 1)
    return R, x


def _gyro(t: np.ndarray) -> np.ndarray:
    """Body rates of _motion (numerically, from the pose a microsecond later)."""
    R0, _ = _motion(t)
    R1, _ = _motion(t + 1e-6)
    return np.stack([se3.so3_log(a.T @ b) / 1e-6 for a, b in zip(R0, R1)])


def test_so3_exp_many_matches_the_single_one() -> None:
    rng = np.random.default_rng(0)
    w = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(5, 3)) * 1e-9])
    assert np.allclose(so3_exp_many(w), np.stack([se3.so3_exp(v) for v in w]), atol=1e-12)


def test_gyro_integration_follows_the_true_rotation() -> None:
    t = np.arange(0, 0.1 + 1e-9, 0.005)  # 200 Hz
    R, _ = _motion(t)
    Ri = gyro_orientations(t, _gyro(t), np.zeros(3))
    err = [np.degrees(np.linalg.norm(se3.so3_log((R[0].T @ R[k]).T @ Ri[k]))) for k in range(t.size)]
    assert max(err) < 0.3


def test_deskew_with_imu_recovers_the_points_at_the_reference_time() -> None:
    rng = np.random.default_rng(1)
    world = rng.uniform(-15, 15, (4000, 3))
    t_pts = np.sort(rng.uniform(0.0, 0.1, world.shape[0]))
    R, x = _motion(t_pts)
    # what the sensor measures: each world point in the sensor frame at its own time
    meas = np.einsum("nji,nj->ni", R, world - x)
    t_ref = 0.1
    Rr, xr = _motion(np.array([t_ref]))
    truth = (world - xr[0]) @ Rr[0]  # the world in the sensor frame at t_ref
    t_imu = np.arange(-0.01, 0.115, 0.005)
    gyro = _gyro(t_imu)
    bias = np.array([0.01, -0.02, 0.015])
    v_ref = Rr[0].T @ np.array([1.2, 0.0, 0.0])  # the velocity in the reference frame
    fixed = deskew(meas, t_pts, t_ref, v_ref, imu=(t_imu, gyro + bias, bias))
    raw_err = np.linalg.norm(meas - truth, axis=1)
    err = np.linalg.norm(fixed - truth, axis=1)
    assert np.median(raw_err) > 0.5  # the smear is real: decimetres to metres
    assert np.max(err) < 0.03 and np.median(err) < 0.01
    # Constant-velocity only (the mean rates over the frame): better than nothing, worse than the IMU.
    w_mean = se3.so3_log(Rr[0].T @ _motion(np.array([0.0]))[0][0]) / -0.1
    cv = deskew(meas, t_pts, t_ref, v_ref, rotation_rate=w_mean)
    cv_err = np.linalg.norm(cv - truth, axis=1)
    assert np.median(err) < np.median(cv_err) < np.median(raw_err)


def test_motion_rates_and_gravity_start() -> None:
    d = np.eye(4)
    d[:3, :3] = se3.so3_exp(np.array([0, 0, 0.3]))
    d[:3, 3] = [0.1, 0, 0]
    v, w = motion_rates(d, 0.1)
    assert np.allclose(v, [1.0, 0, 0]) and np.allclose(w, [0, 0, 3.0])
    assert np.allclose(motion_rates(d, 0.0)[0], 0)
    # The sensor pitched 10 deg nose-down and rolled 5 deg: the accelerometer sees gravity tilted.
    tilt = se3.so3_exp(np.array([np.radians(5), 0, 0])) @ se3.so3_exp(np.array([0, np.radians(10), 0]))
    acc = tilt.T @ np.array([0, 0, 9.81])
    T = gravity_start(np.tile(acc, (50, 1)))
    assert np.allclose(T[:3, :3] @ acc, [0, 0, 9.81], atol=1e-9)  # body's "up" measured -> world z
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert np.allclose(gravity_start(np.array([0, 0, 9.8]))[:3, :3], np.eye(3))
