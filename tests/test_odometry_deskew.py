"""Deskew (algos/deskew.py) on scans distorted by a known motion, and the pipeline's use of it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from algos import se2
from algos.deskew import deskew, deskew_constant_velocity, gyro_covers, skew_points, yaw_from_gyro
from algos.icp_reference import Reference
from runtime.messages import LaserScan
from runtime.pipeline2d import Pipeline2D, rebin_scan, scan_to_points
from runtime.settings.deskew import DeskewSettings
from runtime.settings.odometry import OdometrySettings
from tests import product_params as pp
from tests.test_icp_matcher import finite, raycast, room_world, scan_at


def _rotating_scan(rate: float, scan_time: float = 0.1, n: int = 721):
    """A static room measured by a sensor turning at ``rate`` rad/s during one scan.

    Beam i is taken at dt_i in [-scan_time, 0] (stamp = last beam). Returns the true points in the
    stamp frame, the distorted points as measured, and the beam times."""
    world = room_world()
    truth = scan_at(world, (0, 0, 0), n=n)  # the scene as seen at the stamp, per beam direction
    dt = np.linspace(-scan_time, 0.0, n)
    twist = np.array([0.0, 0.0, rate])
    # each beam: the sensor pose at dt_i is exp(twist * dt_i); ray-cast from it
    meas = np.full((n, 2), np.nan)
    ang = -math.pi / 2 + math.pi * np.arange(n) / (n - 1)
    for i in range(n):
        pose = se2.exp(twist * dt[i])
        # a single ray at this beam's angle from the sensor's pose at the beam's time
        rr, _ = raycast(world, (pose[0], pose[1], pose[2] + ang[i]), n=3, fov=1e-9)
        meas[i] = [rr[1] * math.cos(ang[i]), rr[1] * math.sin(ang[i])] if np.isfinite(rr[1]) else [np.nan, np.nan]
    return truth, meas, dt, twist


def _misfit(ref_pts: np.ndarray, pts: np.ndarray) -> float:
    """Median distance from points to the nearest reference point (how bent a scan is)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(finite(ref_pts))
    d, _ = tree.query(finite(pts))
    return float(np.median(d))


def test_gyro_deskew_removes_a_known_rotation() -> None:
    rate = 3.0  # rad/s, the handheld target's worst case
    _, meas, dt, twist = _rotating_scan(rate)
    still = scan_at(room_world(), (0, 0, 0), n=721)
    # gyro at 100 Hz covering the scan, each sample the rate over the interval before it
    gt = np.arange(-0.12, 0.03, 0.01)
    gw = np.full(gt.shape, rate)
    assert gyro_covers(gt, dt[0], dt[-1], 0.02)
    yaw = yaw_from_gyro(gt, gw, dt, 0.0)
    assert np.allclose(yaw, rate * dt, atol=1e-12)
    fixed = deskew(meas, dt, yaw, (0.0, 0.0))
    before = _misfit(still, meas)
    after = _misfit(still, fixed)
    assert before > 0.05  # 17° of turn during the scan bends the room by decimetres
    assert after < 0.01 and after < before / 10
    # and the scan matcher then finds the true pose (the stamp's), which the raw scan misleads
    ref = Reference.from_scan(still, **pp.table(normal_window=2))
    m = pp.matcher(max_iterations=50)
    good = m.match(ref, finite(fixed), (0.0, 0.0, 0.0))
    bad = m.match(ref, finite(meas), (0.0, 0.0, 0.0))
    assert good.ok and abs(good.pose[2]) < math.radians(0.2) and math.hypot(*good.pose[:2]) < 0.01
    assert not bad.ok or abs(bad.pose[2]) > 5 * abs(good.pose[2]) or math.hypot(*bad.pose[:2]) > 0.02


def test_constant_velocity_deskew_inverts_skew() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, (500, 2))
    dt = np.linspace(-0.1, 0.0, 500)
    twist = (1.2, -0.3, 2.5)
    meas = skew_points(pts, dt, twist)
    assert np.max(np.abs(meas - pts)) > 0.1
    back = deskew_constant_velocity(meas, dt, twist)
    assert np.allclose(back, pts, atol=1e-9)
    # NaN rows (no return) stay NaN
    meas[10] = np.nan
    assert np.all(np.isnan(deskew_constant_velocity(meas, dt, twist)[10]))


def test_gyro_deskew_with_translation_matches_the_exact_model() -> None:
    rng = np.random.default_rng(4)
    pts = rng.uniform(-5, 5, (300, 2))
    dt = np.linspace(-0.1, 0.0, 300)
    twist = (0.8, 0.0, 1.5)
    meas = skew_points(pts, dt, twist)
    fixed = deskew(meas, dt, twist[2] * dt, (twist[0], twist[1]))
    # first-order translation model: sub-millimetre at 0.8 m/s and 1.5 rad/s over 0.1 s
    assert np.max(np.linalg.norm(fixed - pts, axis=1)) < 1e-3


def test_yaw_from_gyro_hand_computed() -> None:
    t = np.array([0.0, 0.1, 0.2, 0.3])
    w = np.array([5.0, 1.0, 2.0, -1.0])  # sample k's rate holds over (t[k-1], t[k]]
    # from 0.0: at 0.05 -> 0.05*1; at 0.1 -> 0.1; at 0.15 -> 0.1 + 0.05*2; at 0.3 -> 0.1+0.2-0.1
    got = yaw_from_gyro(t, w, np.array([0.05, 0.1, 0.15, 0.3, 0.35]), 0.0)
    assert np.allclose(got, [0.05, 0.1, 0.2, 0.2, 0.15])  # past the end: the last rate
    rel = yaw_from_gyro(t, w, np.array([0.3]), 0.1)
    assert np.allclose(rel, [0.1])
    with pytest.raises(ValueError):
        yaw_from_gyro(np.array([]), np.array([]), np.array([0.0]), 0.0)


def test_gyro_covers() -> None:
    t = np.array([0.0, 0.01, 0.02, 0.03, 0.2, 0.21])
    assert gyro_covers(t, 0.005, 0.025, 0.02)
    assert not gyro_covers(t, 0.005, 0.1, 0.02)  # a 0.17 s hole
    assert not gyro_covers(t, -0.1, 0.02, 0.02)  # starts before the first sample
    assert not gyro_covers(t[:1], 0.0, 0.0, 0.02)


def _laser_scan(points: np.ndarray, dt: np.ndarray, stamp: float = 100.0) -> LaserScan:
    n = points.shape[0]
    r = np.hypot(points[:, 0], points[:, 1]).astype(np.float32)
    r[~np.isfinite(r)] = np.inf
    return LaserScan(
        stamp=stamp, recv=stamp, device="sim", angle_min=-math.pi / 2, angle_increment=math.pi / (n - 1),
        range_min=0.05, range_max=30.0, ranges=r, intensities=np.zeros(n, np.float32),
        time_offsets=dt.astype(np.float32), scan_time=float(-dt[0]),
    )


def test_pipeline_deskews_with_imu_and_publishes_a_rebinned_scan() -> None:
    rate = 3.0
    _, meas, dt, _ = _rotating_scan(rate)
    still = scan_at(room_world(), (0, 0, 0), n=721)
    # measured ranges on the beam grid: the distorted scan as a driver would publish it
    scan = _laser_scan(meas, dt)
    pipe = Pipeline2D(OdometrySettings(), DeskewSettings())
    for t in np.arange(99.8, 100.05, 0.01):
        pipe.add_imu(float(t), rate)
    pe = pipe.process(scan)
    assert pe is not None and pe.deskew == "imu"
    desk = pipe.last_deskewed()
    assert desk is not None and desk.ranges.shape == scan.ranges.shape
    assert np.all(desk.time_offsets == 0)
    pts = scan_to_points(desk, 0.0, math.inf)
    assert _misfit(still, pts) < 0.02 < _misfit(still, scan_to_points(scan, 0.0, math.inf))
    assert pipe.counters["deskew_imu"] == 1


def test_pipeline_without_imu_uses_constant_velocity_and_off_means_off() -> None:
    _, meas, dt, _ = _rotating_scan(1.0)
    pipe = Pipeline2D(OdometrySettings(), DeskewSettings())
    pipe.process(_laser_scan(meas, dt, 100.0))
    pipe.odometry.twist[:] = (0.0, 0.0, 1.0)  # as if the last interval turned at 1 rad/s
    pe = pipe.process(_laser_scan(meas, dt, 100.1))
    assert pe is not None and pe.deskew == "constant_velocity"
    off = Pipeline2D(OdometrySettings(), DeskewSettings(mode="off"))
    off.process(_laser_scan(meas, dt, 100.0))
    off.odometry.twist[:] = (0.0, 0.0, 1.0)
    pe = off.process(_laser_scan(meas, dt, 100.1))
    assert pe is not None and pe.deskew == "none"


def test_rebin_keeps_the_nearest_point_per_beam() -> None:
    n = 181
    scan = _laser_scan(np.column_stack([np.cos(np.linspace(-math.pi / 2, math.pi / 2, n)),
                                        np.sin(np.linspace(-math.pi / 2, math.pi / 2, n))]) * 2.0,
                       np.zeros(n))
    pts = np.array([[2.0, 0.0], [1.0, 0.0], [np.nan, np.nan], [0.0, 3.0]])
    out = rebin_scan(scan, pts)
    mid = (n - 1) // 2
    assert out.ranges[mid] == pytest.approx(1.0)  # two points on the centre beam: the nearer
    assert out.ranges[n - 1] == pytest.approx(3.0)  # +90°
    assert np.isnan(out.ranges[0])  # its return (2 m) is no point of this set: nothing measured there
    assert out.ranges.dtype == np.float32


def test_rebin_keeps_nan_and_no_return_apart() -> None:
    """Beams without a point after the deskew keep what they said: NaN (not measured, e.g. a blind
    window) stays NaN, +inf (nothing within range) stays +inf, a reading the deskew left out (beyond
    its max_range) stays as read, and a beam whose return moved to a neighbour is NaN; so the mapper
    never clears free space along a beam that measured nothing (issue 14)."""
    n = 9
    ang = np.linspace(-math.pi / 2, math.pi / 2, n)
    pts = np.column_stack([np.cos(ang), np.sin(ang)]) * 2.0
    scan = _laser_scan(pts, np.zeros(n))
    scan.ranges[1] = np.nan
    scan.ranges[2] = np.inf
    scan.ranges[3] = 50.0  # beyond the pipeline's max_range: no point, but a measurement
    moved = scan_to_points(scan, 0.0, 40.0)
    moved[5] = moved[6]  # beam 5's return lands on beam 6 (the nearer one of the two wins)
    out = rebin_scan(scan, moved)
    assert np.isnan(out.ranges[1]) and np.isposinf(out.ranges[2]) and out.ranges[3] == 50.0
    assert np.isnan(out.ranges[5]) and out.ranges[6] == pytest.approx(2.0)
    np.testing.assert_allclose(out.ranges[[0, 4, 7, 8]], 2.0, rtol=1e-6)


def test_bench_deskew_short_walk_reports_both_modes() -> None:
    """``scout bench deskew`` on a 3 s piece of the handheld walk: every mode runs the real drivers
    and pipeline, deskews with the source it names, and scores against the walk."""
    import argparse

    from runtime.bench import deskew as bench

    out = bench.run(argparse.Namespace(seconds=3.0, seed=0, modes="imu,off",
                                       config=str(bench.REPO / "config" / "handheld.toml")))
    imu, off = out["modes"]["imu"], out["modes"]["off"]
    assert imu["poses"] >= 25 and off["poses"] == imu["poses"]
    assert imu["deskewed_imu"] >= imu["poses"] - 2 and off["deskewed_imu"] == 0 and off["deskewed_cv"] == 0
    assert math.isfinite(imu["ate_rmse_m"]) and math.isfinite(off["ate_rmse_m"])
    assert out["verdict"] in ("pass", "FAIL") and out["ratio_imu_over_off"] is not None
