"""Memory bounded by the area explored (issue 10): once the rover's course has been driven, more laps of
it add no archived keyframes, no grid tiles and no map extent.

Why this test: the soak's RSS grew ~0.9 MB/min because the odometry's revisit archive (one keyframe
per place and heading) and the occupancy grid's tiles follow the *estimated* map. They are bounded
by the area covered only while the estimate stays on the course; ``scout bench soak-offline`` shows
that with the simulated rover (no drift) both stop after the first lap. This checks the same on a
cheaper rendering of that drive (ray-cast scans straight from the simulated world, 1 degree beams,
4 Hz):
structure sizes, never time.
"""

from __future__ import annotations

import math

import numpy as np

from algos import se2
from algos.grid import OccupancyGrid
from algos.odometry import LaserOdometry
from runtime.pipeline2d import odometry_params
from runtime.settings.odometry import OdometrySettings
from runtime.settings.sim import SimSettings
from runtime.sim.scenario import build_scenario
from tests import product_params as pp


def scan_points(sc, angles: np.ndarray, t: float, rng: np.random.Generator):
    """The truth pose at ``t``, the ranges and the body-frame points (NaN rows: no return) of a
    ray-cast scan of the simulated world with 5 mm range noise."""
    x, y, yaw = sc.pose_at(t)
    r = sc.world.raycast((x, y), angles + yaw, 30.0)
    r = r + rng.normal(0.0, 0.005, r.shape)
    pts = np.column_stack([r * np.cos(angles), r * np.sin(angles)])
    pts[~np.isfinite(r)] = np.nan
    return (x, y, yaw), r, pts


def rover_course(stride: float):
    """The simulated rover's looping drive: the scenario, the beam angles (1 degree), the noise
    generator, scans per lap at ``stride`` s, and an odometry at the drive's start (default settings)."""
    sc = build_scenario(SimSettings(motion="rover", seed=0, loop_motion=True), t0=0.0)
    angles = np.radians(np.arange(-135.0, 135.0, 1.0))
    od = LaserOdometry(odometry_params(OdometrySettings()), initial_pose=sc.pose_at(0.0))
    return sc, angles, np.random.default_rng(0), int(round(sc.trajectory.duration / stride)), od


def _laps(laps: int, stride: float = 0.25):
    sc, angles, rng, n, od = rover_course(stride)
    grid = OccupancyGrid(pp.grid(max_range=20.0))
    sizes = []
    worst = 0.0
    for k in range(laps * n):
        t = k * stride
        (x, y, _), r, pts = scan_points(sc, angles, t, rng)
        est = od.update(100.0 + t, pts)
        if k % 3 == 0:
            grid.integrate(est.pose, r, angles, stamp=t)
        worst = max(worst, math.hypot(est.pose[0] - x, est.pose[1] - y))
        if (k + 1) % n == 0:
            grid.classify()  # what a save does: the active window is written back into tiles
            sizes.append((len(od.archive), len(grid.tiles), grid.observed_bounds()))
    return sizes, worst


def test_a_second_lap_of_a_covered_course_adds_no_tiles_or_extent_and_only_the_last_window() -> None:
    sizes, worst = _laps(2)
    assert worst < 0.3  # the estimate stays on the course (the premise of the bound)
    (a1, t1, b1), (a2, t2, b2) = sizes
    assert a1 > 10 and t1 > 10  # the first lap did fill the archive and the grid
    assert (t2, b2) == (t1, b1)  # tile count and map box: nothing new once the course is covered
    # The archive may still take the places of the keyframes that were in the recent window when
    # the first lap ended (they are archived as they leave it), and nothing else.
    assert a1 <= a2 <= a1 + OdometrySettings().submap_keyframes
