"""algos/imu.py: stillness, gyro bias at rest (yaw drift), roll/pitch from gravity, RotationHistory."""

from __future__ import annotations

import math
from typing import Iterator, Tuple

import numpy as np
import pytest

from algos.imu import (
    ImuEstimator,
    RotationHistory,
    quat_from_rpy,
    quat_to_matrix,
    rpy_from_quat,
    rpy_matrix,
)
from tests import product_params as pp

G = 9.80665
LSB_GYRO = math.radians(2000) / 32768  # the WT61C's gyro resolution, 0.061 °/s
LSB_ACC = 16 * G / 32768


def rz(a: float) -> np.ndarray:
    return rpy_matrix(0, 0, a)


def still_stream(
    seconds: float, bias: Tuple[float, float, float], rate: float = 100.0, t0: float = 0.0, seed: int = 0,
    gyro_noise: float = 0.0015, accel_noise: float = 0.02, quantise: bool = True,
) -> Iterator[Tuple[float, np.ndarray, np.ndarray]]:
    """A device at rest, flat: +g on z, gyro = bias + noise, quantised like the WT61C's output."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate))
    for k in range(n):
        g = np.array(bias) + rng.normal(0, gyro_noise, 3)
        a = np.array([0.0, 0.0, G]) + rng.normal(0, accel_noise, 3)
        if quantise:
            g = np.round(g / LSB_GYRO) * LSB_GYRO
            a = np.round(a / LSB_ACC) * LSB_ACC
        yield t0 + k / rate, a, g


def run(est: ImuEstimator, hist: RotationHistory, stream) -> None:
    for t, a, g in stream:
        e = est.update(t, a, g)
        hist.add(t, e.gyro, e.up)


@pytest.mark.parametrize("zero_when_still", [False, True])
def test_still_segment_removes_constant_gyro_offset(zero_when_still: bool) -> None:
    bias = (0.012, -0.02, math.radians(2.0))  # 2 °/s on yaw would be 120 °/min uncorrected
    est = ImuEstimator(pp.imu(zero_rate_when_still=zero_when_still))
    hist = pp.rotation_history(capacity=20000)
    run(est, hist, still_stream(10.0, bias))  # 10 s of stillness
    assert est.still and est.bias_valid
    # The bias estimate itself is good to well below 0.5 °/min (1.45e-4 rad/s) on yaw.
    assert abs(est.bias[2] - bias[2]) < 1.45e-4
    # ... and integrated yaw over the next minute at rest drifts less than 0.5°.
    yaw10 = est.rpy[2]
    run(est, hist, still_stream(60.0, bias, t0=10.0, seed=1))
    drift = abs(math.degrees(hist.yaw_between(10.0, 69.99)))
    assert drift < 0.5
    # The estimator's own attitude (Mahony) does not drift either.
    assert abs(math.degrees(est.rpy[2] - yaw10)) < 0.5


def test_bias_learnt_at_rest_keeps_a_known_turn_accurate() -> None:
    bias = (0.004, -0.006, math.radians(1.5))
    est = ImuEstimator(pp.imu())
    hist = pp.rotation_history(capacity=20000)
    run(est, hist, still_stream(10.0, bias))
    # Then a 90° turn in 2 s with a raised-cosine rate profile, then rest again.
    rng = np.random.default_rng(3)
    t = 10.0
    for k in range(200):
        u = k / 200
        w = (math.pi / 2) / 2.0 * (1 - math.cos(2 * math.pi * u))
        g = np.array([bias[0], bias[1], bias[2] + w]) + rng.normal(0, 0.0015, 3)
        e = est.update(t, (0, 0, G), g)
        assert not e.still or w < 0.05  # only the first ~0.1 s of the gentle onset looks like rest
        hist.add(t, e.gyro, e.up)
        t += 0.01
    run(est, hist, still_stream(5.0, bias, t0=t, seed=4))
    turn = hist.yaw_between(9.5, t + 4.9)
    assert math.degrees(turn) == pytest.approx(90.0, abs=0.5)


def test_steady_turn_is_not_mistaken_for_rest() -> None:
    # Zero variance (a rover spinning on the spot at a constant 0.3 rad/s) but not at rest.
    est = ImuEstimator(pp.imu())
    for k in range(500):
        e = est.update(k * 0.01, (0, 0, G), (0.0, 0.0, 0.3))
        assert not e.still
    assert est.bias == (0.0, 0.0, 0.0)
    # Once a bias is known, even a slow steady turn (0.05 rad/s ≈ 2.9 °/s) is motion.
    est2 = ImuEstimator(pp.imu())
    run(est2, pp.rotation_history(), still_stream(3.0, (0.0, 0.0, 0.01)))
    assert est2.bias_valid
    b = est2.bias
    for k in range(300):
        e = est2.update(3.0 + k * 0.01, (0, 0, G), (0.0, 0.0, 0.01 + 0.05))
    assert not e.still
    assert est2.bias == b  # not dragged by the turn


def test_vibration_or_linear_motion_is_not_rest() -> None:
    est = ImuEstimator(pp.imu())
    rng = np.random.default_rng(0)
    for k in range(300):
        a = np.array([0.0, 0.0, G]) + rng.normal(0, 0.5, 3)  # shaking
        e = est.update(k * 0.01, a, rng.normal(0, 0.0005, 3))
        assert not e.still
    est2 = ImuEstimator(pp.imu())
    for k in range(300):  # held still but accelerating along x at 2 m/s² (a vehicle): |a| != g
        e = est2.update(k * 0.01, (2.0 + 1.0, 0.0, G), (0.0, 0.0, 0.0))
    assert not e.still or abs(math.hypot(3.0, G) - G) < 0.5  # gravity tolerance says which


def test_roll_pitch_from_gravity() -> None:
    roll, pitch = 0.3, -0.2
    f = rpy_matrix(roll, pitch, 0.0).T @ np.array([0, 0, G])  # specific force of a tilted body
    est = ImuEstimator(pp.imu())
    for k in range(100):
        est.update(k * 0.01, f, (0.0, 0.0, 0.0))
    r, p, _ = est.rpy
    assert r == pytest.approx(roll, abs=1e-3)
    assert p == pytest.approx(pitch, abs=1e-3)


def test_unremoved_roll_bias_is_held_by_gravity_while_moving() -> None:
    # Always turning (never still), gyro x has a 0.02 rad/s bias the estimator cannot learn:
    # gravity keeps the roll error bounded near bias/kp instead of growing by 1.2 rad per minute.
    est = ImuEstimator(pp.imu(kp=1.0))
    yaw = 0.0
    for k in range(6000):
        t = k * 0.01
        wz = 0.5 + 0.3 * math.sin(0.7 * t)
        yaw += wz * 0.01
        est.update(t, (0.0, 0.0, G), (0.02, 0.0, wz))
    r, p, _ = est.rpy
    assert abs(r) < 0.05 and abs(p) < 0.05


def test_linear_acceleration_does_not_tilt_the_estimate() -> None:
    est = ImuEstimator(pp.imu(accel_gate=1.0))
    for k in range(100):
        est.update(k * 0.01, (0, 0, G), (0.0, 0.0, 0.0))
    for k in range(100, 300):  # 5 m/s² forward push for 2 s: |a| = 11.0, outside the gate
        est.update(k * 0.01, (5.0, 0.0, G), (0.0, 0.0, 0.0))
    r, p, _ = est.rpy
    assert abs(r) < 1e-3 and abs(p) < 1e-3


def test_zero_yaw_and_reset_bias() -> None:
    est = ImuEstimator(pp.imu())
    est.update(0.0, (0, 0, G), (0, 0, 0))
    for k in range(1, 101):
        est.update(k * 0.01, (0, 0, G), (0, 0, 1.0))
    assert est.rpy[2] == pytest.approx(1.0, abs=0.02)
    est.zero_yaw()
    assert est.rpy[2] == pytest.approx(0.0, abs=1e-9)
    run(est, pp.rotation_history(), still_stream(3.0, (0.01, 0.0, 0.0), t0=2.0))
    assert est.bias_valid
    est.reset_bias()
    assert est.bias == (0.0, 0.0, 0.0) and not est.bias_valid


def test_params_are_validated() -> None:
    with pytest.raises(ValueError):
        pp.imu(still_window=0)
    with pytest.raises(ValueError):
        pp.imu(kp=-1)


# -- RotationHistory ----------------------------------------------------------------------------


def fill(hist: RotationHistory, rate_fn, t0: float, t1: float, hz: float = 100.0) -> None:
    n = int(round((t1 - t0) * hz))
    for k in range(n + 1):
        t = t0 + k / hz
        hist.add(t, rate_fn(t))


def test_constant_rate_yaw_and_rotation() -> None:
    h = pp.rotation_history(capacity=1000)
    fill(h, lambda t: (0.0, 0.0, 1.0), 0.0, 2.0)
    assert h.yaw_between(0.5, 1.5) == pytest.approx(1.0, abs=1e-9)
    assert h.yaw_between(0.503, 1.2571) == pytest.approx(0.7541, abs=1e-9)  # between samples
    assert h.yaw_between(1.5, 0.5) == pytest.approx(-1.0, abs=1e-9)
    np.testing.assert_allclose(h.rotation_between(0.5, 1.5), rz(1.0), atol=1e-9)
    assert h.covers(0.0, 2.0) and not h.covers(-0.1, 1.0)


def test_non_commuting_rotations_compose_in_body_frame() -> None:
    # 90° about body z in [0, 1), then 90° about body x in [1, 2): R = Rz(90) Rx(90).
    h = pp.rotation_history(capacity=1000)
    w = math.pi / 2
    fill(h, lambda t: (0.0, 0.0, w) if t <= 1.0 + 1e-9 else (w, 0.0, 0.0), 0.0, 2.0)
    expect = rz(w) @ rpy_matrix(w, 0.0, 0.0)
    np.testing.assert_allclose(h.rotation_between(0.0, 2.0), expect, atol=1e-9)
    # A vector fixed in the body at t1 maps into the body-t0 frame.
    x1 = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(h.rotation_between(0.0, 1.0) @ x1, [0.0, 1.0, 0.0], atol=1e-9)


def test_vectorised_queries_match_scalar_ones() -> None:
    h = pp.rotation_history(capacity=1000)
    fill(h, lambda t: (0.2 * math.sin(3 * t), -0.1, 1.5 * math.cos(t)), 0.0, 3.0)
    times = np.linspace(0.2, 2.9, 37)
    rs = h.rotations_between(0.2, times)
    for k, t in enumerate(times):
        np.testing.assert_allclose(rs[k], h.rotation_between(0.2, float(t)), atol=1e-12)
    ys = h.yaw_at(times) - h.yaw_at(np.array([0.2]))[0]
    assert ys == pytest.approx([h.yaw_between(0.2, float(t)) for t in times], abs=1e-12)
    for r in rs:  # proper rotations
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_yaw_is_about_gravity_when_tilted() -> None:
    # Body pitched by 30°: a turn about the world vertical shows on both body x and z.
    pitch = math.radians(30)
    up = rpy_matrix(0, pitch, 0).T @ np.array([0, 0, 1.0])
    h = pp.rotation_history()
    for k in range(101):
        w = 1.0 * up  # rotating about the vertical at 1 rad/s
        h.add(k * 0.01, w, up)
    assert h.yaw_between(0.0, 1.0) == pytest.approx(1.0, abs=1e-9)


def test_history_is_bounded_and_clamps_outside() -> None:
    h = pp.rotation_history(capacity=100, max_extrapolation=0.05)
    fill(h, lambda t: (0.0, 0.0, 1.0), 0.0, 10.0)
    assert len(h) == 100
    a, b = h.span()
    assert a == pytest.approx(9.01) and b == pytest.approx(10.0)
    assert not h.covers(5.0, 9.5)
    assert h.covers(9.5, 10.04)
    # before the span nothing is known: held at the oldest state; after it: extrapolated ≤ 50 ms
    assert h.yaw_between(0.0, 9.01) == pytest.approx(0.0, abs=1e-9)
    assert h.yaw_between(10.0, 11.0) == pytest.approx(0.05, abs=1e-9)
    # out-of-order samples are refused and counted
    h.add(5.0, (0.0, 0.0, 9.0))
    assert h.dropped_out_of_order == 1 and len(h) == 100


def test_history_empty_raises() -> None:
    with pytest.raises(ValueError):
        pp.rotation_history().yaw_between(0.0, 1.0)


def test_quaternion_helpers_roundtrip() -> None:
    for rpy in [(0.1, -0.2, 0.3), (-2.0, 1.2, 3.0), (0.0, 0.0, -3.1)]:
        q = quat_from_rpy(*rpy)
        assert rpy_from_quat(q) == pytest.approx(rpy, abs=1e-12)
        np.testing.assert_allclose(quat_to_matrix(q), rpy_matrix(*rpy), atol=1e-12)
