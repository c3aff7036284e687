"""The SLAM back end's map->odom fed back to the 2D odometry (issue 16): the revisit archive is kept at
the graph's places, so repeated laps of a covered course stop adding keyframes even while the
odometry's own frame drifts.

Why: in the riding-panel soak the laser-only odometry drifts metres per lap, and its archive, keyed by
the drifting pose, took every lap for new places (81 -> 742 keyframes in 12 laps) although the graph
knew the rover was going round the same building. Here the drift is put in by hand at every lap's end
(the pose and the recent window moved rigidly, as accumulated drift looks) and the test plays the back
end: it hands the odometry the inverse of the drift so far, which is what a graph that closed its loops
would say map->odom is. Sans-loop, ray-cast scans of the simulated building (as
tests/test_odometry_bounded.py), structure sizes only.
"""

from __future__ import annotations

import math
from typing import List, Tuple

import numpy as np

from algos import se2
from algos.odometry import LaserOdometry
from runtime.settings.odometry import OdometrySettings
from tests.test_odometry_bounded import rover_course, scan_points
from tests.test_odometry_revisit import _drift

#: drift put in at each lap's end: far beyond [odometry] revisit_radius, so nothing of the first lap is
#: "near" by the odometry's own pose (the soak's drift reaches that after a few laps)
LAP_DRIFT = np.array([0.0, 40.0, math.radians(20.0)])


def _laps(laps: int, feed: bool, stride: float = 0.25) -> Tuple[List[int], float, LaserOdometry]:
    """Drive ``laps`` laps, drifting after each; with ``feed`` the odometry gets map->odom after each
    drift. Returns the archive size at each lap's end, the worst error of the map-frame estimate
    (map->odom composed with the pose) in the last lap, and the odometry."""
    sc, angles, rng, n, od = rover_course(stride)
    drift = np.zeros(3)  # odom <- map: where the odometry believes it is, from where it is
    sizes: List[int] = []
    worst = 0.0
    for k in range(laps * n):
        t = k * stride
        (x, y, _), _, pts = scan_points(sc, angles, t, rng)
        est = od.update(100.0 + t, pts)
        if k >= (laps - 1) * n:
            c = getattr(od, "map_odom", None)  # (the control runs on the odometry before the feedback too)
            m = est.pose if c is None else se2.compose(c, est.pose)
            worst = max(worst, math.hypot(m[0] - x, m[1] - y))
        if (k + 1) % n == 0:
            sizes.append(len(od.archive))
            if k + 1 < laps * n:
                _drift(od, LAP_DRIFT)
                drift = se2.compose(LAP_DRIFT, drift)
                if feed:
                    od.set_map_odom(se2.inverse(drift))
    return sizes, worst, od


def test_with_the_graphs_correction_the_archive_stops_growing_on_repeated_drifting_laps() -> None:
    sizes, worst, od = _laps(3, feed=True)
    a1, a2, a3 = sizes
    assert a1 > 10
    # The keyframes in the recent window when a lap ended are archived as they leave it; nothing else.
    window = OdometrySettings().submap_keyframes
    assert a2 <= a1 + window and a3 <= a2 + window
    assert worst < 0.3  # the map-frame estimate stays on the course
    assert od.counters.get("revisit_snaps", 0) > 0  # the first lap's keyframes were matched again


def test_without_it_the_archive_follows_the_drift() -> None:
    """The control, and the failure the feedback removes: every drifted lap is new places."""
    sizes, _, _ = _laps(2, feed=False)
    a1, a2 = sizes
    assert a2 >= 1.8 * a1


def test_a_new_graph_takes_the_archive_back_to_odom() -> None:
    """set_map_odom(None) (a new mapping session's graph, whose map frame is odom at its start): the
    archived places are re-expressed in odom, and lookups use the odometry's own pose again."""
    sizes, _, od = _laps(2, feed=True)
    c = od.map_odom
    assert c is not None
    before = [k.pose.copy() for k in od.archive]
    pose = od.pose.copy()
    od.set_map_odom(None)
    assert od.map_odom is None
    np.testing.assert_array_equal(od.pose, pose)  # the odometry's own pose never moves
    for b, k in zip(before, od.archive):
        np.testing.assert_allclose(se2.compose(c, k.pose)[:2], b[:2], atol=1e-9)
    np.testing.assert_allclose(od._arch_rows.arrays()[0][:, :2], np.array([k.pose[:2] for k in od.archive]))  # noqa: SLF001
