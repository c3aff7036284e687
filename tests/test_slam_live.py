"""The SLAM back end live (issue 16 item 5): the worker's bounded latest-wins queue, and the handheld
demo (twins over real wire bytes) closing its loop with the back end in the mapping session.

The demo test runs the whole 53 s walk around the block at ``--speed 3`` (about 20 s wall): the walk
comes back to its start only at its end, so a shorter run has no loop to close. At speed 3 the
IMU twin does not speed up, so the odometry is worse than at speed 1 (ATE ~0.1-0.25 m instead of
~0.01 m); the test asks for an accepted loop, a saved odometry.tum beside trajectory.tum, and an
optimised ATE not worse than the odometry's by more than ``ATE_TOLERANCE_M`` (at speed 1 both are
~0.009 m and the loop edges' sigma floors move the poses by a few mm either way).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from runtime.tasks.mapping.live_slam import SlamWorker
from tests.conftest import REPO, eventually, run_async

ATE_TOLERANCE_M = 0.01


class _Backend:
    """A stand-in back end whose ``add`` blocks until released (the worker is 'behind')."""

    def __init__(self, gate: threading.Event, seen: List[Any]) -> None:
        self.gate = gate
        self.seen = seen

    def add(self, reg: Any) -> bool:
        self.gate.wait(10.0)
        self.seen.append(reg)
        return True

    def status(self) -> Dict[str, Any]:
        return {"counters": {"nodes": len(self.seen)}}


def test_worker_queue_is_bounded_latest_wins_and_keeps_jobs() -> None:
    gate = threading.Event()
    seen: List[Any] = []
    w = SlamWorker(lambda: _Backend(gate, seen), depth=5, name="test-slam")
    try:
        w.submit(0)
        # the worker takes scan 0 and blocks in add(); wait for that, not for a time
        assert run_async(eventually(lambda: w.status()["worker"]["waiting"] == 0, 10.0))
        job = w.call(lambda b: list(b.seen))  # queued behind nothing yet: never skipped
        for k in range(1, 13):
            w.submit(k)
        st = w.status()["worker"]
        assert st["waiting"] == 5 and st["skipped"] == 7 and st["submitted"] == 13
        assert not w.idle()
        gate.set()
        assert run_async(eventually(w.idle, 10.0))
        # scan 0 (already taken), then the job, then the 5 newest scans: the oldest waiting were skipped
        assert job.result(5.0) == [0]
        assert seen == [0, 8, 9, 10, 11, 12]
        st = w.status()
        assert st["worker"]["processed"] == 6 and st["worker"]["max_depth"] == 5
        assert st["counters"]["nodes"] == 6
        # reset: a fresh backend, after what was queued
        w.submit(13)
        w.reset().result(5.0)
        assert seen[-1] == 13
    finally:
        gate.set()
        w.close()
    assert w.call(lambda b: 1).exception(1.0) is not None  # closed: jobs fail instead of hanging


def test_worker_survives_a_failing_scan() -> None:
    class Bad(_Backend):
        def add(self, reg: Any) -> bool:
            if reg == "bad":
                raise ValueError("broken scan")
            return super().add(reg)

    gate = threading.Event()
    gate.set()
    seen: List[Any] = []
    w = SlamWorker(lambda: Bad(gate, seen), depth=4, name="test-slam")
    try:
        for r in ("a", "bad", "b"):
            w.submit(r)
        assert run_async(eventually(w.idle, 10.0))
        st = w.status()["worker"]
        assert seen == ["a", "b"] and st["errors"] == 1 and "broken scan" in st["last_error"]
    finally:
        w.close()


def test_handheld_demo_closes_its_loop(tmp_path: Path) -> None:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.run(
        # at speed 1: the WT61C twin does not speed up, and at speed 3 on a loaded machine the walk's
        # odometry sometimes drifted past the loop's candidate radius (no loop tried at all)
        [sys.executable, "-m", "runtime.cli", "demo", "--json", "--out", str(tmp_path / "maps")],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    s = json.loads(p.stdout)
    assert not s["problems"], s["problems"]
    slam = s["slam"]
    c = slam["counters"]
    assert c["loops_accepted"] >= 1 and c["optimizations"] >= 1, slam
    assert c["loops_tried"] >= c["loops_accepted"]
    assert slam["worker"]["errors"] == 0
    session = Path(s["session_dir"])
    odo = np.loadtxt(session / "odometry.tum")
    opt = np.loadtxt(session / "trajectory.tum")
    assert odo.shape == opt.shape and np.array_equal(odo[:, 0], opt[:, 0])
    assert not np.array_equal(odo[:, 1:3], opt[:, 1:3])  # the graph moved the poses
    after, before = s["accuracy"]["ate_rmse_m"], s["accuracy_odometry"]["ate_rmse_m"]
    assert after <= before + ATE_TOLERANCE_M, (before, after)
    meta = json.loads((session / "session.json").read_text())
    assert meta["slam"]["map_rebuilt"] is True


def test_correct_carries_every_pose_by_its_nodes_correction() -> None:
    """A live save corrects the session's own trajectory (every scan, also those the worker
    skipped): each pose moves with the newest node not after it, its correction blended towards the
    next node's as the pose progresses towards that node (node spacing units)."""
    from algos import se2
    from algos.loops import LoopCloser
    from runtime.pipeline2d import icp_params
    from runtime.settings.odometry import OdometrySettings
    from runtime.settings.slam import SlamSettings
    from runtime.tasks.mapping.slam import loop_params

    od = OdometrySettings()
    c = LoopCloser(loop_params(SlamSettings(enabled=True, loop_every=0), od), icp_params(od))
    pts = np.column_stack([np.cos(np.linspace(0, 3, 50)), np.sin(np.linspace(0, 3, 50))]) * 5
    for k in range(4):
        c.add(float(k), (0.6 * k, 0.0, 0.0), pts)
    stamps = np.array([-1.0, 0.5, 2.0, 2.5, 9.0])
    odo = np.array([[-0.1, 0, 0], [0.3, 0, 0], [1.2, 0, 0], [1.5, 0.1, 0.2], [2.0, 0, 0]])
    assert np.allclose(c.correct(stamps, odo), odo)  # no loop: the graph is the odometry
    c.graph.poses[2] = np.array([1.2, 0.5, 0.1])  # as if a solve moved node 2 (stamp 2.0)
    out = c.correct(stamps, odo)
    assert np.allclose(out[:2], odo[:2])
    # node 2's own pose (stamp 2.0) moves with node 2 exactly
    assert np.allclose(out[2], c.graph.poses[2])
    # stamp 2.5, between node 2 and node 3: node 2's correction (map->odom) blended towards node 3's
    # (the identity: node 3 did not move) by the progress from node 2 to node 3
    prm = c.params
    off = se2.between(np.array([1.2, 0, 0]), odo[3])
    w = max(np.hypot(off[0], off[1]) / prm.node_distance, abs(off[2]) / prm.node_angle) / (0.6 / prm.node_distance)
    assert 0.0 < w < 1.0
    c2 = se2.compose(c.graph.poses[2], se2.inverse(np.array([1.2, 0, 0])))
    blended = se2.compose(c2 * (1.0 - w), odo[3])  # linear in (x, y, yaw) towards the identity
    assert np.allclose(out[3], blended, atol=1e-9), (out[3], blended)
    # after the newest node: its correction alone
    assert np.allclose(out[4], se2.compose(c.graph.poses[3], se2.between(np.array([1.8, 0, 0]), odo[4])))


def test_wide_candidates_take_turns_beyond_the_local_radius() -> None:
    """The wide search's candidates: older nodes further than the local radius (capped at
    loop_max_radius) but within the grown one, one per submap width, in turns along the trajectory,
    each with the guess "at that node's place, with the graph's relative heading"."""
    from algos import se2
    from algos.loops import LoopCloser
    from runtime.pipeline2d import icp_params
    from runtime.settings.odometry import OdometrySettings
    from runtime.settings.slam import SlamSettings
    from runtime.tasks.mapping.slam import loop_params

    od = OdometrySettings()
    s = SlamSettings(enabled=True, loop_every=0, node_distance=0.9, loop_radius_per_m=0.5, loop_global_every=1,
                     loop_global_candidates=3, loop_submap_nodes=2)
    c = LoopCloser(loop_params(s, od), icp_params(od))
    pts = np.zeros((10, 2))
    # out 40 m along y = 0, across 20 m, back along y = 20: the last node is 20 m from the first
    path = [(float(x), 0.0, 0.0) for x in range(41)] + [(40.0, float(y), np.pi / 2) for y in range(1, 20)]
    path += [(float(x), 20.0, np.pi) for x in range(40, -1, -1)]
    for k, p in enumerate(path):
        c.add(float(k), p, pts)
    j = len(c.nodes) - 1
    X = c.graph.pose_array()
    seen = []
    for _ in range(4):
        got = c.wide_candidates(j)
        assert len(got) == 3
        for k, guess in got:
            d = float(np.hypot(*(X[k, :2] - X[j, :2])))
            grow = 2.0 + 0.5 * (c.nodes[j].travel - c.nodes[k].travel)
            assert k % 5 == 0 and 15.0 <= d < min(grow, 50.0)
            assert np.allclose(guess, [0.0, 0.0, se2.wrap(X[j, 2] - X[k, 2])])
        seen.append([k for k, _ in got])
    travel = np.array([n.travel for n in c.nodes[:j]])
    d = np.hypot(X[:j, 0] - X[j, 0], X[:j, 1] - X[j, 1])
    grow = 2.0 + 0.5 * (c.nodes[j].travel - travel)
    eligible = [k for k in range(j) if k % 5 == 0 and c.nodes[j].travel - travel[k] >= 15.0
                and 15.0 <= d[k] < min(grow[k], 50.0)]
    assert len(eligible) > 6
    # in turns: each call goes on after the last node the previous one tried, wrapping around
    assert seen == [[eligible[(3 * n + m) % len(eligible)] for m in range(3)] for n in range(4)]
