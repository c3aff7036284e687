"""``[slam] drift_unmatched_m``: a scan whose front-end match failed counts as extra travel.

A laser-only front end jumps where it cannot match (fr-clinic: a turn into a corridor coasted on
the constant-velocity model) rather than drifting per metre. The odometry edge across such scans
gets the sigma of that much more travel, and the drift gate (``graph_distance``) expects that much
more drift between nodes on either side of them. With the default 0 nothing changes."""

from __future__ import annotations

import numpy as np

from algos.loops import LoopCloser
from runtime.pipeline2d import icp_params
from runtime.settings.odometry import OdometrySettings
from runtime.settings.slam import SlamSettings
from runtime.tasks.mapping.slam import loop_params

POINTS = np.zeros((4, 2))


def _chain(doubt_m: float) -> LoopCloser:
    od = OdometrySettings()
    c = LoopCloser(loop_params(SlamSettings(enabled=True, loop_every=0, drift_unmatched_m=doubt_m), od), icp_params(od))
    for k in range(6):  # a node every 0.5 m; scan 3 (between nodes 2 and 3) failed to match
        c.add(float(k), (0.5 * k, 0.0, 0.0), POINTS, matched=k != 3)
    return c


def test_a_failed_match_widens_its_edge_and_the_gate_distance() -> None:
    plain, doubt = _chain(0.0), _chain(10.0)
    assert len(plain.nodes) == len(doubt.nodes) == 6
    assert abs(plain.graph_distance(0, 5) - 2.5) < 1e-5
    assert abs(doubt.graph_distance(0, 5) - 12.5) < 1e-5  # 2.5 m of travel + 10 m for the failed scan
    assert abs(doubt.graph_distance(3, 5) - 1.0) < 1e-5  # edges after it are not widened
    info_plain = np.array(plain.graph.eo[2]).reshape(3, 3)  # edge 2 -> 3 holds scan 3
    info_doubt = np.array(doubt.graph.eo[2]).reshape(3, 3)
    assert info_doubt[0, 0] < 0.1 * info_plain[0, 0] and info_doubt[2, 2] < 0.1 * info_plain[2, 2]
    assert np.array_equal(np.array(plain.graph.eo[1]), np.array(doubt.graph.eo[1]))
