"""The SLAM back end's node memory is bounded by the place, not the time (issue 16, slamlive).

A synthetic rover drives the same ellipse in a ray-cast room again and again (odometry = truth, or
with a drift the loop closure takes out): after the first lap every new node stands where an older
one is, so the nodes that keep a scan (rebuild) and points (loop search) stop growing, while the
graph keeps every node's pose. ``max_node_scans`` caps them on top, the oldest dropped first.
"""

from __future__ import annotations

import math
from typing import Iterator, List, Optional, Tuple

import msgspec
import numpy as np

from algos import se2
from runtime.messages import LaserScan, RegisteredScan
from runtime.settings.mapping import MappingSettings
from runtime.settings.odometry import OdometrySettings
from runtime.settings.slam import SlamSettings
from runtime.tasks.mapping.slam import SlamBackend
from tests.test_icp_matcher import raycast, room_world

BEAMS = 360
STEP_M = 0.1  # travel between scans
#: the lap: an ellipse around the room's pillar (x 1.0-1.6, y 0.8-1.3), inside its walls
CENTRE, RX, RY = (1.3, 0.5), 3.0, 1.8


def lap_length() -> float:
    t = np.linspace(0, 2 * math.pi, 2001)
    x, y = RX * np.cos(t), RY * np.sin(t)
    return float(np.sum(np.hypot(np.diff(x), np.diff(y))))


def scan_at(pose: np.ndarray, stamp: float) -> LaserScan:
    r, _ = raycast(room_world(), tuple(pose), BEAMS + 1, fov=2 * math.pi)
    r = r[:BEAMS].astype(np.float32)
    return LaserScan(stamp=stamp, recv=stamp, device="lidar", angle_min=-math.pi, angle_increment=2 * math.pi / BEAMS,
                     range_min=0.05, range_max=30.0, ranges=r, intensities=np.zeros(BEAMS, np.float32),
                     time_offsets=np.zeros(BEAMS, np.float32))


def laps(n_laps: float, drift_per_m: float = 0.0) -> Iterator[Tuple[RegisteredScan, np.ndarray]]:
    """Registered scans along ``n_laps`` of the ellipse, counter-clockwise, one every ``STEP_M``; the
    odometry pose drifts sideways by ``drift_per_m`` per metre travelled (a slow turn of the frame).
    Yields (the registered scan with its odometry pose, the true pose)."""
    L = lap_length()
    n = int(n_laps * L / STEP_M)
    t = np.linspace(0.0, 2 * math.pi * n * STEP_M / L, n, endpoint=False)
    x, y = CENTRE[0] + RX * np.cos(t), CENTRE[1] + RY * np.sin(t)
    yaw = np.arctan2(RY * np.cos(t), -RX * np.sin(t))
    odo = np.zeros(3)
    prev: Optional[np.ndarray] = None
    for k in range(n):
        truth = np.array([x[k], y[k], yaw[k]])
        if prev is None:
            odo = truth.copy()
        else:
            step = se2.between(prev, truth)
            step[2] += drift_per_m * math.hypot(step[0], step[1])
            odo = se2.compose(odo, step)
        prev = truth
        stamp = 100.0 + 0.1 * k
        yield RegisteredScan(stamp=stamp, recv=stamp, scan=scan_at(truth, stamp),
                             pose=(float(odo[0]), float(odo[1]), float(odo[2]))), truth


def slam_settings(**kw: object) -> SlamSettings:
    """Loops within one lap of this small course (15.5 m): a shorter loop_min_travel."""
    base = dict(enabled=True, loop_min_travel=8.0, optimize_every=5)
    base.update(kw)
    return SlamSettings(**base)  # type: ignore[arg-type]


def run_laps(backend: SlamBackend, n_laps: float, drift: float = 0.0) -> List[Tuple[int, int, int]]:
    """(lap, nodes, kept) at the end of every lap."""
    per_lap = int(lap_length() / STEP_M)
    out: List[Tuple[int, int, int]] = []
    for k, (reg, _) in enumerate(laps(n_laps, drift)):
        backend.add(reg)
        if (k + 1) % per_lap == 0:
            out.append(((k + 1) // per_lap, len(backend.closer.nodes), len(backend.kept)))
    return out


def test_node_memory_stops_growing_after_the_first_lap() -> None:
    b = SlamBackend(slam_settings(), OdometrySettings())
    rows = run_laps(b, 4.0)
    nodes = [r[1] for r in rows]
    kept = [r[2] for r in rows]
    assert nodes[-1] > 3.5 * nodes[0]  # the graph keeps a pose for every node ...
    assert kept[-1] <= kept[0] + 3, rows  # ... only the first lap's keep their scans
    assert max(kept[1:]) - min(kept[1:]) <= 2, rows
    closer = b.closer
    for k, n in enumerate(closer.nodes):
        held = n.points.shape[0] > 0
        assert held == (k in b.kept) and held == (b.node_scans[k] is not None)
        if not held:
            assert n.table is None
    assert b.dropped["covered"] == len(closer.nodes) - len(b.kept) and b.dropped["cap"] == 0
    # a kept scan holds its ranges only (what the rebuild uses)
    assert all(s.intensities.size == 0 and s.time_offsets.size == 0 for s in b.kept_scans())
    mem = b.status()["memory"]
    assert mem["kept_nodes"] == len(b.kept) and mem["node_scans"] == len(b.kept) * BEAMS * 4
    # the loop search still closes loops against the kept (first-lap) nodes
    assert closer.counters["loops_accepted"] >= 3, closer.counters
    # and the trajectory has every scan, at its pose (odometry = truth here)
    assert closer.trajectory().shape[0] == sum(1 for _ in laps(4.0))


def test_drifting_laps_are_pulled_back_and_then_bounded() -> None:
    """With drift (0.02 rad per metre: the odometry 2.5 m off after three laps) the revisit nodes
    are found by the loop search from the graph, the solves pull the graph onto the first lap, and
    the revisits are dropped as covered: the kept nodes are the first lap's."""
    b = SlamBackend(slam_settings(), OdometrySettings())
    per_lap = int(lap_length() / STEP_M)
    rows = []
    for k, (reg, truth) in enumerate(laps(4.0, drift_per_m=0.02)):
        b.add(reg)
        if (k + 1) % per_lap == 0:
            est = se2.compose(b.correction(), np.asarray(reg.pose))
            rows.append((len(b.kept), math.hypot(*(est[:2] - truth[:2])), math.hypot(reg.pose[0] - truth[0], reg.pose[1] - truth[1])))
    assert rows[-1][2] > 2.0, rows  # the odometry drifted ...
    assert all(r[1] < 0.25 for r in rows), rows  # ... the graph's estimate (map->odom composed) much less (solves lag)
    assert rows[-1][0] <= rows[0][0] + 3, rows
    assert b.closer.counters["loops_accepted"] >= 3


def test_no_node_is_dropped_where_no_loop_has_verified_the_revisit() -> None:
    """Two visits that coincide by the graph's poses are the same place only once a loop edge joins
    them: before that the poses are the odometry's, which can lay one corridor over another (the
    hospital log). Without loop search (``loop_every = 0``) nothing verifies a revisit, so every node
    keeps its scan and points, although the second lap runs over the first."""
    b = SlamBackend(slam_settings(loop_every=0), OdometrySettings())
    rows = run_laps(b, 2.0)
    assert rows[-1][1] > 1.8 * rows[0][1]
    assert b.closer.graph.loop_count() == 0
    assert b.dropped == {"covered": 0, "cap": 0} and len(b.kept) == len(b.closer.nodes)


def test_cap_drops_the_oldest_first() -> None:
    b = SlamBackend(slam_settings(node_cover_xy=0.0, max_node_scans=20), OdometrySettings())
    run_laps(b, 1.5)
    n = len(b.closer.nodes)
    assert n > 40
    assert b.kept == list(range(n - 20, n)) and b.dropped == {"covered": 0, "cap": n - 20}
    assert b.rebuild_grid(MappingSettings()).stats.scans == 20


def test_node_min_range_leaves_what_rides_along_out_of_the_loop_points() -> None:
    """``node_min_range``: returns nearer than it (a panel riding in front of a rover) are not loop
    points (NaN rows, so the scan's order stays); the rebuild's scan keeps every range."""
    reg, _ = next(laps(0.1))
    ranges = reg.scan.ranges.copy()
    ranges[:10] = 0.5
    reg = RegisteredScan(stamp=reg.stamp, recv=reg.recv, pose=reg.pose,
                         scan=msgspec.structs.replace(reg.scan, ranges=ranges))
    for near in (0.0, 1.0):
        b = SlamBackend(slam_settings(node_min_range=near, node_max_points=0), OdometrySettings())
        b.add(reg)
        pts = b.closer.nodes[0].points
        assert np.array_equal(np.isnan(pts[:, 0]), ~(ranges >= max(near, OdometrySettings().min_range)))
        assert np.array_equal(b.node_scans[0].ranges, ranges)


def test_matcher_tables_are_a_bounded_cache_that_changes_no_result() -> None:
    """``table_cache``: at most that many nodes hold a matcher table (the loop search's largest
    per-node structure); an evicted table is rebuilt from the node's points, so the loops and the
    trajectory are the same as with every table kept."""
    runs = {}
    for cache in (0, 4):
        b = SlamBackend(slam_settings(table_cache=cache, node_cover_xy=0.0), OdometrySettings())
        run_laps(b, 2.0, drift=0.02)
        tables = sum(1 for n in b.closer.nodes if n.table is not None)
        runs[cache] = (b.closer.trajectory(), dict(b.closer.counters), tables)
    assert runs[4][2] <= 4 < runs[0][2]
    assert runs[0][1]["loops_accepted"] >= 2
    assert runs[4][1] == runs[0][1]
    assert np.array_equal(runs[4][0], runs[0][0])


def test_live_backend_keeps_nothing_per_scan_and_corrects_the_same() -> None:
    """The live worker's back end (``per_scan=False``) keeps no per-scan links: its session keeps the
    poses and asks the graph to correct them. With monotonic stamps that correction equals the
    replay's per-scan trajectory, bit for bit; the replay's links take 32 B a scan."""
    drift = 0.02
    regs = [reg for reg, _ in laps(2.0, drift_per_m=drift)]
    replay, live = SlamBackend(slam_settings(), OdometrySettings()), SlamBackend(slam_settings(), OdometrySettings(), per_scan=False)
    for reg in regs:
        replay.add(reg)
        live.add(reg)
    assert live.closer.scans is None and len(replay.closer.scans) == len(regs)
    idx, off = replay.closer.scans.arrays()
    assert idx.nbytes + off.nbytes == 32 * len(regs)
    assert replay.closer.counters["loops_accepted"] >= 1
    stamps = np.array([r.stamp for r in regs])
    odo = np.array([r.pose for r in regs])
    assert np.array_equal(live.closer.correct(stamps, odo), replay.trajectory())
    try:
        live.trajectory()
    except RuntimeError as e:
        assert "per_scan" in str(e)
    else:
        raise AssertionError("a live back end has no per-scan trajectory")
