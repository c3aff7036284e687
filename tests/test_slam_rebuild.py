"""The map follows the graph: the grid rebuilt from corrected node poses (issue 16)."""

from __future__ import annotations

import math

import numpy as np

from runtime.messages import LaserScan
from runtime.settings.mapping import MappingSettings
from algos.grid import OccupancyGrid
from runtime.tasks.mapping.builder import grid_params, integrate
from runtime.tasks.mapping.rebuild import rebuild
from tests.test_odometry_pipeline import raycast, room_world


def _scan(pose, n: int = 361) -> LaserScan:
    r, _ = raycast(room_world(), pose, n)
    return LaserScan(stamp=float(pose[0]), recv=0.0, device="l", angle_min=-math.pi, angle_increment=2 * math.pi / n,
                     range_min=0.0, range_max=30.0, ranges=r.astype(np.float32),
                     intensities=np.zeros(n, np.float32), time_offsets=np.zeros(n, np.float32))


def test_rebuilt_grid_is_the_scans_integrated_at_the_corrected_poses() -> None:
    truth = np.array([[0.0, 0.0, 0.0], [0.5, 0.2, 0.1], [1.0, -0.2, -0.1]])
    scans = [_scan(tuple(p)) for p in truth]
    good = rebuild(MappingSettings(), scans, truth)
    wrong = truth + np.array([[0, 0, 0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.05]])
    bad = rebuild(MappingSettings(), scans, wrong)
    assert good.stats.scans == 3 and bad.stats.scans == 3
    direct = OccupancyGrid(grid_params(MappingSettings()))
    for sc, p in zip(scans, truth):
        integrate(direct, sc, (float(p[0]), float(p[1]), float(p[2])))
    a, _ = good.classify()
    b, _ = bad.classify()
    d, _ = direct.classify()
    assert np.array_equal(a, d)  # exactly the map of those scans at those poses
    assert a.shape != b.shape or not np.array_equal(a, b)  # and the poses matter
