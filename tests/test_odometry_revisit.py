"""Revisits (matching against archived keyframes of places seen before) and the pipeline's mid-scan
reference time."""

from __future__ import annotations

import math

import numpy as np

from algos import se2
from algos.icp_reference import Reference
from algos.icp_table import transform_table
from algos.odometry import LaserOdometry
from runtime.messages import LaserScan
from runtime.pipeline2d import Pipeline2D
from runtime.settings.deskew import DeskewSettings
from runtime.settings.odometry import OdometrySettings
from tests import product_params as pp
from tests.test_icp_matcher import raycast, room_world, scan_at


def _first_visit(odo: LaserOdometry, world, poses, t0: float = 10.0) -> float:
    t = t0
    for p in poses:
        odo.update(t, scan_at(world, p, noise=0.003, seed=int(t * 10)))
        t += 0.1
    return t


def _drift(odo: LaserOdometry, d) -> None:
    """Move the pose and the recent window by ``d`` (what accumulated drift looks like)."""
    odo.pose = se2.compose(d, odo.pose)
    for k in odo.keyframes:
        k.pose = se2.compose(d, k.pose)
        k.table = transform_table(k.table, d)
    odo.reference = Reference.from_tables([k.table for k in odo.keyframes])
    if odo._odom_anchor is not None:  # noqa: SLF001 - test reaches in on purpose
        o, e = odo._odom_anchor
        odo._odom_anchor = (o, se2.compose(d, e))


def _run(revisit: int):
    world = room_world()
    prm = pp.odometry(keyframe_scans=1, submap_keyframes=3, revisit_keyframes=revisit, revisit_min_age=5,
                         revisit_spacing=0.05, revisit_radius=3.0)
    out_path = [(0.1 * k, -0.5, 0.0) for k in range(12)]  # walk out along x
    odo = LaserOdometry(prm, initial_pose=out_path[0])
    t = _first_visit(odo, world, out_path)
    drift = np.array([0.12, -0.08, math.radians(1.5)])
    _drift(odo, drift)
    back = [(1.1 - 0.1 * k, -0.5, 0.0) for k in range(12)]  # and back over the same places
    errs = []
    for p in back:
        e = odo.update(t, scan_at(world, p, noise=0.003, seed=int(t * 10)))
        t += 0.1
        d = se2.between(np.array(p), e.pose)
        errs.append((math.hypot(d[0], d[1]), abs(d[2])))
    return odo, errs


def test_revisit_snaps_a_drifted_estimate_back_onto_the_old_map() -> None:
    odo, errs = _run(revisit=5)
    assert odo.counters.get("revisit_snaps", 0) >= 1
    assert len(odo.archive) >= 3
    final_xy, final_yaw = errs[-1]
    assert final_xy < 0.01 and final_yaw < math.radians(0.3), errs[-1]


def test_without_revisits_the_drift_stays() -> None:
    odo, errs = _run(revisit=0)
    assert "revisit_snaps" not in odo.counters and not odo.archive
    # the estimate follows the drifted local map: the injected 0.144 m offset is still there
    assert errs[-1][0] > 0.08


def test_revisit_ignores_keyframes_younger_than_min_age() -> None:
    world = room_world()
    prm = pp.odometry(keyframe_scans=1, submap_keyframes=2, revisit_keyframes=5, revisit_min_age=1000,
                         revisit_spacing=0.01)
    odo = LaserOdometry(prm, initial_pose=(0.0, -0.5, 0.0))
    _first_visit(odo, world, [(0.05 * k, -0.5, 0.0) for k in range(10)])
    assert odo.archive  # archived, but too young to count as a place seen before
    assert odo._revisit() == []  # noqa: SLF001
    assert odo.counters.get("revisit_tries", 0) == 0


def _moving_scan(world, p0, v: float, stamp: float, n: int = 361, scan_time: float = 0.1) -> LaserScan:
    """A scan whose beam i is measured at stamp + i·scan_time/(n-1) from a sensor moving at ``v``
    m/s along its x axis (first beam at pose ``p0``)."""
    dt = np.arange(n) * scan_time / (n - 1)
    r = np.empty(n)
    ang = None
    for i in range(n):
        ri, a = raycast(world, (p0[0] + v * dt[i] * math.cos(p0[2]), p0[1] + v * dt[i] * math.sin(p0[2]), p0[2]), n)
        r[i] = ri[i]
        ang = a
    assert ang is not None
    # range noise: noise-free scans let the adaptive trimming threshold collapse to 0 (2 x a zero
    # quantile), which keeps only the walls along the motion and loses the one across it
    rr = (r + np.random.default_rng(int(stamp * 10)).normal(0.0, 0.003, n)).astype(np.float32)
    return LaserScan(
        stamp=stamp, recv=stamp, device="sim", angle_min=float(ang[0]), angle_increment=float(ang[1] - ang[0]),
        range_min=0.05, range_max=30.0, ranges=rr, intensities=np.zeros(n, np.float32),
        time_offsets=dt.astype(np.float32), scan_time=scan_time,
    )


def test_pipeline_reports_the_pose_at_the_stamp_for_scans_with_beam_times() -> None:
    """Scans are matched at mid-scan; the published pose must still be the one at the stamp (first
    beam): at 0.5 m/s a pose taken at mid-scan would be 2.5 cm ahead."""
    world = room_world()
    v = 0.5
    pipe = Pipeline2D(OdometrySettings(imu_topic=""), DeskewSettings(mode="constant_velocity"))
    y0 = -0.5
    truth = []
    est = []
    for k in range(12):
        t = 50.0 + 0.1 * k
        p = (-1.0 + v * 0.1 * k, y0, 0.0)
        pe = pipe.process(_moving_scan(world, p, v, t))
        assert pe is not None and pe.stamp == t
        truth.append(p)
        est.append(pe.pose)
    # The odom origin is the first scan's mid-scan pose (its motion is not known when it arrives,
    # so its own pose is reported unmoved); from then on the pose at stamp k is v*(0.1 k - 0.05)
    # from there. Poses taken at mid-scan would read v*0.1 k: 2.5 cm ahead.
    for k in range(1, len(est)):
        want = v * (0.1 * k - 0.05)
        assert abs(est[k][0] - want) < 0.008 and abs(est[k][1]) < 0.008, (k, est[k], want)
    assert pipe.counters["deskew_cv"] >= 8


def _drifted_return(**over) -> LaserOdometry:
    world = room_world()
    over.setdefault("revisit_gain_check", True)
    prm = pp.odometry(keyframe_scans=1, submap_keyframes=3, revisit_keyframes=5, revisit_min_age=5,
                         revisit_spacing=0.05, revisit_radius=3.0, **over)
    out_path = [(0.1 * k, -0.5, 0.0) for k in range(12)]
    odo = LaserOdometry(prm, initial_pose=out_path[0])
    t = _first_visit(odo, world, out_path)
    _drift(odo, np.array([0.12, -0.08, math.radians(1.5)]))
    for k in range(12):
        odo.update(t, scan_at(world, (1.1 - 0.1 * k, -0.5, 0.0), noise=0.003, seed=int(t * 10)))
        t += 0.1
    return odo


def test_a_large_revisit_correction_must_explain_the_scan_better() -> None:
    # 0.144 m of drift: the drifted pose explains the old map's scan poorly, so the snap gains a lot
    odo = _drifted_return()
    assert odo.counters.get("revisit_snaps", 0) >= 1 and not odo.counters.get("revisit_refused")
    # a gain no match can reach: every correction beyond revisit_free_correction is refused, counted
    odo = _drifted_return(revisit_min_gain=1.0)
    assert odo.counters.get("revisit_refused", 0) >= 1
    d = se2.between(np.array((0.0, -0.5, 0.0)), odo.pose)  # the drift stays (small snaps of the first visit aside)
    assert math.hypot(d[0], d[1]) > 0.08, d
    # ... unless the correction is within the free one
    odo = _drifted_return(revisit_min_gain=1.0, revisit_free_correction=0.5, revisit_free_angle=0.1)
    assert odo.counters.get("revisit_snaps", 0) >= 1 and not odo.counters.get("revisit_refused")
    # ... and without the check (the default: the CARMEN logs do better without it) nothing is refused
    odo = _drifted_return(revisit_min_gain=1.0, revisit_gain_check=False)
    assert not odo.counters.get("revisit_refused")
    d = se2.between(np.array((0.0, -0.5, 0.0)), odo.pose)
    assert math.hypot(d[0], d[1]) < 0.01, d
