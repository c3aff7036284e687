"""Keyframe odometry (algos/odometry.py), the shared pipeline, the live task and the [odometry] config."""

from __future__ import annotations

import asyncio
import math
from typing import List

import numpy as np
import pytest

from algos import se2
from algos.odometry import LaserOdometry
from runtime import config as config_mod
from runtime.messages import ImuSample, LaserScan, RegisteredScan
from runtime.pipeline2d import Pipeline2D, odometry_params
from runtime.settings.odometry import OdometrySettings
from runtime.settings.sections import ScoutConfig
from tests import product_params as pp
from tests.conftest import run_async
from tests.test_icp_matcher import raycast, room_world, scan_at


def _path(n: int, dt: float = 0.1) -> np.ndarray:
    """A smooth loop inside the room: 0.3 m/s, turning up to ~0.5 rad/s."""
    t = np.arange(n) * dt
    x = 1.0 * np.sin(0.25 * t)
    y = -0.8 + 0.6 * (1 - np.cos(0.25 * t))
    th = 0.25 * t * 0.8
    return np.stack([x, y, th], axis=1)


def test_odometry_tracks_a_synthetic_walk() -> None:
    world = room_world()
    poses = _path(120)
    odo = LaserOdometry(pp.odometry(), initial_pose=poses[0])
    est = []
    for k, p in enumerate(poses):
        e = odo.update(10.0 + 0.1 * k, scan_at(world, p, noise=0.005, seed=k))
        est.append(e.pose)
    est_a = np.array(est)
    err = se2.between(poses[-1], est_a[-1])
    assert math.hypot(err[0], err[1]) < 0.03 and abs(err[2]) < math.radians(0.5), err
    c = odo.counters
    assert c["matched"] == 119 and c["failed"] == 0
    assert 5 < c["keyframes"] < 120  # gated by motion, not one per scan
    # constant-velocity prior: the twist estimate follows the path (0.25*0.8 rad/s)
    assert odo.twist[2] == pytest.approx(0.2, abs=0.05)


def test_keyframe_gating_distance_angle_and_count() -> None:
    world = room_world()
    prm = pp.odometry(keyframe_distance=0.1, keyframe_angle=math.radians(5), keyframe_scans=10)
    still = LaserOdometry(prm)
    kfs = [still.update(float(k), scan_at(world, (0, 0, 0), noise=0.002, seed=k)).keyframe for k in range(31)]
    assert [i for i, f in enumerate(kfs) if f] == [0, 10, 20, 30]  # standing still: every 10 scans
    moving = LaserOdometry(prm)
    kfm = [moving.update(float(k), scan_at(world, (0.06 * k, 0, 0))).keyframe for k in range(8)]
    assert kfm == [True, False, True, False, True, False, True, False]  # every 0.12 m
    turning = LaserOdometry(prm)
    kft = [turning.update(float(k), scan_at(world, (0, 0, math.radians(3.0) * k))).keyframe for k in range(5)]
    assert kft == [True, False, True, False, True]  # every 6°
    assert len(still.keyframes) == 4


def test_submap_holds_the_configured_number_of_keyframes() -> None:
    world = room_world()
    odo = LaserOdometry(pp.odometry(submap_keyframes=3, keyframe_scans=1))
    for k in range(6):
        odo.update(float(k), scan_at(world, (0, 0, 0)))
    assert len(odo.keyframes) == 3 and odo.counters["keyframes"] == 6
    assert odo.reference is not None and odo.reference.n == sum(kf.table.shape[0] for kf in odo.keyframes)


def test_wheel_odometry_prior_anchors_on_fresh_values() -> None:
    world = room_world()
    odo = LaserOdometry(pp.odometry(hypothesis_retry_score=0.0))
    odo.update(0.0, scan_at(world, (0, 0, 0)), odom_pose=(5.0, 5.0, 0.0))
    odo.update(0.1, scan_at(world, (0.1, 0, 0)), odom_pose=(5.1, 5.0, 0.0))
    # odometry repeats (stale): the odometry guess is "no motion", constant velocity the alternative
    g = odo.predict(0.2, odom_pose=(5.1, 5.0, 0.0))
    assert [n for _, n in g] == ["odometry", "constant_velocity"]
    assert np.allclose(g[0][0], odo.pose)
    assert g[1][0][0] == pytest.approx(odo.pose[0] + 0.1, abs=0.01)
    odo.update(0.2, scan_at(world, (0.2, 0, 0)), odom_pose=(5.1, 5.0, 0.0))
    # then it jumps by two intervals at once: applied whole from the last fresh value
    g = odo.predict(0.3, odom_pose=(5.3, 5.0, 0.0))
    assert g[0][1] == "odometry"
    assert g[0][0][0] == pytest.approx(0.3, abs=0.01)
    without = LaserOdometry(pp.odometry())
    without.update(0.0, scan_at(world, (0, 0, 0)))
    assert [n for _, n in without.predict(0.1)] == ["constant_velocity"]
    assert [n for _, n in without.predict(0.1, prior_rotation=0.2)] == ["imu"]
    assert without.predict(0.1, prior_rotation=0.2)[0][0][2] == pytest.approx(0.2)


def test_a_wrong_prior_is_overruled_by_a_clearly_better_guess() -> None:
    world = room_world()
    odo = LaserOdometry(pp.odometry())
    odo.update(0.0, scan_at(world, (0, 0, 0)), odom_pose=(0.0, 0.0, 0.0))
    odo.update(0.1, scan_at(world, (0.05, 0, 0)), odom_pose=(0.05, 0.0, 0.0))
    # the odometry claims a 0.5 rad turn that did not happen (a glitch); the scan moved on straight
    e = odo.update(0.2, scan_at(world, (0.1, 0, 0)), odom_pose=(0.1, 0.0, 0.5))
    assert e.matched
    assert abs(e.pose[2]) < math.radians(0.5) and abs(e.pose[0] - 0.1) < 0.01
    # the two first guesses disagreed by far more than hypothesis_angle: both were matched
    assert [h[0] for h in odo.last_hypotheses][:2] == ["odometry", "constant_velocity"]


def test_failed_matches_keep_the_prior_and_add_no_keyframe() -> None:
    world = room_world()
    odo = LaserOdometry(pp.odometry(keyframe_scans=1, failed_keyframe_after=3))
    odo.update(0.0, scan_at(world, (0, 0, 0)))
    junk = np.full((361, 2), np.nan)
    junk[:5] = [[50.0, 50.0]] * 5
    kf = []
    for k in range(1, 5):
        e = odo.update(0.1 * k, junk)
        assert not e.matched and e.reason
        kf.append(e.keyframe)
    assert kf[:2] == [False, False]  # not anchored on prior-only poses ...
    assert odo.counters["failed"] == 4 and odo.fail_reasons


def test_registered_message_layout() -> None:
    pipe = Pipeline2D(OdometrySettings())
    n = 361
    r, a = raycast(room_world(), (0, 0, 0), n)
    scan = LaserScan(stamp=5.0, recv=5.01, device="l", angle_min=-math.pi / 2, angle_increment=math.pi / (n - 1),
                     range_min=0.05, range_max=30.0, ranges=r.astype(np.float32),
                     intensities=np.zeros(n, np.float32), time_offsets=np.zeros(n, np.float32))
    pe = pipe.process(scan)
    assert pe is not None
    reg = pipe.last_registered()
    assert isinstance(reg, RegisteredScan) and reg is pipe.last_registered()  # built once per scan
    assert reg.stamp == 5.0 and reg.recv == 5.01 and reg.scan is pipe.last_deskewed()
    assert reg.pose == tuple(float(v) for v in pe.pose) and reg.covariance.shape == (3, 3)
    pe.covariance = np.array([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]])
    pe.pose = np.array([1.0, 2.0, 0.5])
    msg = Pipeline2D.registered_message(pe, scan)
    assert msg.pose == (1.0, 2.0, 0.5) and msg.frame_id == "odom" and msg.scan is scan
    assert msg.covariance.tolist() == pe.covariance.tolist()
    assert pipe.process(scan) is not None and pipe.counters["out_of_order"] == 1  # same stamp again: a pose, counted


def test_hooks_see_every_pose() -> None:
    pipe = Pipeline2D(OdometrySettings())
    seen: List[float] = []
    pipe.on_registered.append(lambda reg: seen.append(reg.stamp))
    n = 181
    for k in range(3):
        r, _ = raycast(room_world(), (0.05 * k, 0, 0), n)
        pipe.process(LaserScan(stamp=float(k), recv=float(k), device="l", angle_min=-math.pi / 2,
                               angle_increment=math.pi / (n - 1), range_min=0.0, range_max=30.0,
                               ranges=r.astype(np.float32), intensities=np.zeros(n, np.float32),
                               time_offsets=np.zeros(n, np.float32)))
    assert seen == [0.0, 1.0, 2.0]
    assert pipe.timing_summary()["hooks"]["n"] == 3


def test_settings_parse_and_check() -> None:
    cfg = config_mod.parse({"odometry": {"submap_keyframes": 7, "icp": {"max_iterations": 12},
                                         "carmen": {"flaser_step": "n-1", "laser_offset": [0.1, 0.0, 0.0]}}})
    prm = odometry_params(cfg.odometry)
    assert prm.submap_keyframes == 7 and prm.icp.max_iterations == 12
    with pytest.raises(config_mod.ConfigError) as e:
        config_mod.parse({"odometry": {"icp": {"max_iteratons": 3}, "carmen": {"laser_offset": [1.0]},
                                       "min_range": 5.0, "max_range": 1.0}})
    text = "\n".join(e.value.problems)
    assert "odometry.icp.max_iteratons: unknown key" in text
    with pytest.raises(config_mod.ConfigError) as e2:
        config_mod.parse({"odometry": {"min_range": 5.0, "max_range": 1.0, "carmen": {"laser_offset": [1.0]}}})
    t2 = "\n".join(e2.value.problems)
    assert "odometry.max_range" in t2 and "odometry.carmen.laser_offset" in t2
    # the seed values of issue 7 are where the issue put them
    d = OdometrySettings()
    assert (d.keyframe_distance, round(math.degrees(d.keyframe_angle), 6), d.keyframe_scans) == (0.1, 5.0, 10)
    assert (d.icp.max_correspondence_dist, d.icp.epsilon_xy, d.icp.outliers_max_perc) == (1.0, 1e-6, 0.9)
    assert (d.icp.outliers_adaptive_order, d.icp.outliers_adaptive_mult, d.icp.max_correction_xy) == (0.7, 2.0, 1.0)
    assert round(math.degrees(d.icp.max_correction_theta), 6) == 45.0


def _scan_msg(pose, stamp: float, n: int = 361, speed: float = 0.2) -> LaserScan:
    """A scan whose beams are taken over the 0.1 s before ``stamp`` while moving along x."""
    dt = np.linspace(-0.1, 0.0, n)
    ang = -math.pi / 2 + math.pi * np.arange(n) / (n - 1)
    r = np.array([raycast(room_world(), (pose[0] + speed * dt[i], pose[1], pose[2] + ang[i]), 3, fov=1e-9)[0][1]
                  for i in range(n)])
    return LaserScan(stamp=stamp, recv=stamp, device="lidar", angle_min=-math.pi / 2, angle_increment=math.pi / (n - 1),
                     range_min=0.05, range_max=30.0, ranges=r.astype(np.float32),
                     intensities=np.zeros(n, np.float32),
                     time_offsets=dt.astype(np.float32), scan_time=0.1)


def test_live_task_publishes_registered_scans(run_dir) -> None:
    from runtime.app import App
    from runtime.supervisor import TaskState
    from runtime.tasks import odometry as task_mod

    async def body() -> None:
        cfg = ScoutConfig()
        app = App(cfg)
        specs = task_mod.build(app)
        assert [s.name for s in specs] == ["odometry"]
        odom = app.bus.subscribe("scan.registered", "t", depth=64, policy="all")
        st = TaskState(specs[0])
        task = asyncio.ensure_future(specs[0].run(st))
        await asyncio.sleep(0)
        t = 100.0
        for k in range(6):
            for i in range(10):  # the IMU (standing still) keeps ahead of the scans
                app.bus.publish("imu.corrected", ImuSample(stamp=t + 0.01 * i, recv=t, device="imu", gyro=(0, 0, 0.0)))
            app.bus.publish("scan", _scan_msg((0.02 * k, 0.0, 0.0), t + 0.05))
            app.bus.publish("scan", LaserScan(stamp=t, recv=t, device="other", angle_min=0.0, angle_increment=0.1,
                                              range_min=0.0, range_max=1.0, ranges=np.ones(3, np.float32),
                                              intensities=np.zeros(3, np.float32), time_offsets=np.zeros(3, np.float32)))
            t += 0.1
            for _ in range(200):
                await asyncio.sleep(0.005)
                if len(odom) >= k + 1:
                    break
        msgs = odom.drain()
        assert len(msgs) == 6 and all(isinstance(m, RegisteredScan) for m in msgs)
        # within the 2 cm the first keyframe is stretched by: it was taken before any velocity was
        # known, so its translation could not be deskewed
        assert msgs[-1].pose[0] == pytest.approx(0.1, abs=0.02)
        assert all(m.scan.stamp == m.stamp and m.scan.device == "lidar" for m in msgs)
        status = await app.control.handlers["odometry.status"]({})
        assert status["task"]["published"] == 6 and status["task"]["other_devices"] >= 1
        assert status["counters"]["deskew_imu"] >= 1
        assert "odom (" in app.summary_providers["odometry"]()
        assert await app.control.handlers["odometry.reset"]({}) == "odometry reset"
        assert app.status_providers["odometry"]()["task"]["resets"] == 1
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    run_async(body())


def test_disabled_task_builds_nothing() -> None:
    from runtime.app import App
    from runtime.tasks import odometry as task_mod

    cfg = config_mod.parse({"odometry": {"enabled": False}})
    assert task_mod.build(App(cfg)) == []
