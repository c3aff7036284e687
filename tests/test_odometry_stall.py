"""Issue 10: scans that come out of a socket backlog with stamps a few ms apart must not give the
constant-velocity model a twist of tens of m/s (in a starved run the pose then ran away at 70+ m/s and
the map's bounding box, which every save rasterises, grew to hundreds of MB)."""

from __future__ import annotations

import math

import numpy as np

from algos import se2
from algos.odometry import LaserOdometry
from algos.odometry_params import OdometryParams
from tests import product_params as pp
from tests.test_icp_matcher import room_world, scan_at


def _walk(params: OdometryParams) -> tuple:
    world = room_world()
    n = 60
    poses = np.stack([-1.5 + 0.05 * np.arange(n), np.full(n, -0.5), 0.02 * np.arange(n)], axis=1)  # 0.5 m/s
    stamps = 10.0 + 0.1 * np.arange(n)
    for k in range(30, 36):  # six scans out of a backlog: 3 ms apart instead of 100 ms
        stamps[k] = stamps[29] + 0.003 * (k - 29)
    stamps[36:] -= stamps[36] - (stamps[35] + 0.1)
    odo = LaserOdometry(params, initial_pose=poses[0])
    worst, vmax = 0.0, 0.0
    for k in range(n):
        e = odo.update(float(stamps[k]), scan_at(world, poses[k], noise=0.005, seed=k))
        d = se2.between(poses[k], e.pose)
        worst = max(worst, math.hypot(d[0], d[1]))
        vmax = max(vmax, math.hypot(float(odo.twist[0]), float(odo.twist[1])))
    return worst, vmax, odo


def test_compressed_stamps_do_not_inflate_the_twist() -> None:
    worst, vmax, odo = _walk(pp.odometry())
    assert worst < 0.05
    assert vmax < 1.0  # the walk's 0.5 m/s, not 0.05 m / 3 ms
    # without the interval floor the same stamps give ~17 m/s; the cap holds it at max_speed
    _, vmax_capped, odo2 = _walk(pp.odometry(min_twist_dt=0.0, max_speed=2.0))
    assert vmax_capped <= 2.0 + 1e-9 and odo2.counters.get("twist_capped", 0) > 0
    _, vmax_raw, _ = _walk(pp.odometry(min_twist_dt=0.0, max_speed=0.0, max_turn_rate=0.0))
    assert vmax_raw > 5.0  # what the bound is there for
