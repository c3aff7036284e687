"""The branch-and-bound correlative matcher finds a pose far outside ICP's basin (issue 16)."""

from __future__ import annotations

import math

import numpy as np

from algos import se2
from algos.correlative import match
from tests.product_params import correlative
from tests.test_odometry_pipeline import raycast, room_world


def _points(pose, n: int = 361) -> np.ndarray:
    r, a = raycast(room_world(), pose, n)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def test_finds_a_pose_half_a_metre_and_ten_degrees_off() -> None:
    ref = _points((0.0, 0.0, 0.0))
    truth = np.array([0.4, -0.3, math.radians(8.0)])
    q = _points(tuple(truth))
    prm = correlative(resolution=0.05, window_xy=1.0, window_yaw=math.radians(20), levels=3, max_points=200)
    res = match(ref, q, (0.0, 0.0, 0.0), prm)
    d = se2.between(truth, res.pose)
    assert math.hypot(d[0], d[1]) < 0.08 and abs(d[2]) < math.radians(1.5), res
    assert res.score > 0.7
    # branch and bound: far fewer full-resolution evaluations than the exhaustive search
    n_xy = int(math.ceil(1.0 / 0.05)) * 2 + 1
    assert res.evaluated < 0.2 * n_xy * n_xy * 60
