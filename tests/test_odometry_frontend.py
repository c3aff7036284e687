"""The laser-only front end (algos/frontend.py, issue 16 item 3): a fast turn the constant-velocity
prior misses is recovered by the correlative search, and the pipeline status counts it."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from algos import se2
from algos.odometry import LaserOdometry
from runtime.messages import LaserScan
from runtime.pipeline2d import Pipeline2D
from runtime.settings.odometry import OdometrySettings
from tests import product_params as pp
from tests.test_icp_matcher import raycast, room_world, scan_at

START = (2.0, 0.0, 1.5)  # facing the room's long wall: a 25 deg turn slides ICP onto the wrong wall
TURN = (0.05, 0.0, math.radians(25.0))  # in one 0.1 s scan interval: 4.4 rad/s


def _fast_turn(enabled: bool):
    base = pp.odometry()
    odo = LaserOdometry(replace(base, frontend=replace(base.frontend, enabled=enabled)), initial_pose=START)
    world = room_world()
    p = np.array(START)
    for k in range(5):  # standing still: the constant-velocity model predicts no motion
        odo.update(10.0 + 0.1 * k, scan_at(world, p, noise=0.005, seed=k))
    truth = se2.compose(p, TURN)
    est = odo.update(10.5, scan_at(world, truth, noise=0.005, seed=9))
    d = se2.between(truth, est.pose)
    return odo, est, math.hypot(d[0], d[1]), abs(d[2])


def test_plain_icp_from_the_constant_velocity_prior_misses_the_fast_turn() -> None:
    odo, est, et, er = _fast_turn(False)
    assert er > math.radians(15.0), (et, math.degrees(er))
    assert est.reason == "low_score"  # the wrong minimum explains few points; the prior is kept
    assert "frontend_doubts" not in odo.counters  # off: no front-end counters at all


def test_the_correlative_front_end_recovers_the_true_pose() -> None:
    odo, est, et, er = _fast_turn(True)
    assert est.matched and est.prior == "correlative"
    assert et < 0.02 and er < math.radians(0.5), (et, math.degrees(er))
    c = odo.counters
    assert c["frontend_doubts"] == 1 and c["frontend_searches"] == 1 and c["frontend_kept"] == 1
    assert [h[0] for h in odo.last_hypotheses] == ["constant_velocity", "correlative"]


def _scan(pose, stamp: float, n: int = 361) -> LaserScan:
    r, _ = raycast(room_world(), pose, n)
    return LaserScan(stamp=stamp, recv=stamp, device="l", angle_min=-math.pi / 2, angle_increment=math.pi / (n - 1),
                     range_min=0.05, range_max=30.0, ranges=r.astype(np.float32),
                     intensities=np.zeros(n, np.float32), time_offsets=np.zeros(n, np.float32))


def test_pipeline_status_counts_doubts_and_kept_results() -> None:
    pipe = Pipeline2D(OdometrySettings(prior="constant_velocity", frontend_enabled=True))
    p = np.array(START)
    for k in range(5):
        pipe.process(_scan(p, 10.0 + 0.1 * k))
    c = pipe.status()["odometry"]
    assert c["frontend_doubts"] == 0 and c["frontend_kept"] == 0  # exact still scans: nothing doubtful
    pe = pipe.process(_scan(se2.compose(p, TURN), 10.5))
    assert pe is not None and pe.prior == "correlative"
    c = pipe.status()["odometry"]
    assert c["frontend_doubts"] == 1 and c["frontend_searches"] == 1 and c["frontend_kept"] == 1


def test_after_a_gap_the_wide_search_finds_a_large_turn() -> None:
    """aces has a 3 s gap across which the robot turned by ~80 deg: beyond the normal window."""
    world = room_world()
    base = pp.odometry()
    out = {}
    for gap in (0.0, 1.0):
        fe = replace(base.frontend, enabled=True, gap=gap)
        odo = LaserOdometry(replace(base, frontend=fe), initial_pose=(0.0, 0.0, 0.0))
        p = np.array([0.0, 0.0, 0.0])
        for k in range(5):
            odo.update(10.0 + 0.1 * k, scan_at(world, p, noise=0.005, seed=k))
        truth = se2.compose(p, (0.3, 0.1, math.radians(80.0)))
        est = odo.update(13.5, scan_at(world, truth, noise=0.005, seed=9))
        d = se2.between(truth, est.pose)
        out[gap] = (math.hypot(d[0], d[1]), abs(d[2]))
    assert out[0.0][1] > math.radians(20.0), out  # the normal window (± 25 deg) cannot reach it
    assert out[1.0][0] < 0.03 and out[1.0][1] < math.radians(0.5), out
