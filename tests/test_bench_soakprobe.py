"""scout bench soak-offline: the short form runs the soak's service-side 2D work and reports the map
structures per window (the control without the pop-up stays on the simulator's course)."""

from __future__ import annotations

import argparse

from runtime.bench import soakprobe


def test_short_control_run_reports_structures_and_stays_on_course() -> None:
    args = argparse.Namespace(seconds=12.0, window=4.0, period=1.2, on=0.6, no_popup=True, seed=0)
    res = soakprobe.run(args)
    rows = res["per_window"]
    assert [r["t_s"] for r in rows] == [4.0, 8.0, 12.0]
    assert all(r["err_max_m"] < 0.05 for r in rows)  # no pop-up: the estimate follows the drive
    # ~10 poses a second, every one kept for trajectory.tum; the first lap is still filling the map
    assert [r["trajectory"] for r in rows] == [40, 80, 120]
    assert rows[0]["map_box_cells"] > 0 and rows[-1]["archive"] >= rows[0]["archive"]
    assert res["popup"] is None
    assert res["verdict"] == ("GROWS" if res["grown_since_mid_run"] else "bounded")


def test_short_run_with_halting_obstacles_stays_on_course() -> None:
    # the soak's default scenario: world-fixed boxes the rover halts for (in the first 12 s one there
    # from 4.0 to 6.5 s, the rover standing from 5 to 7 s, and the next from 11.0 s)
    args = argparse.Namespace(seconds=12.0, window=4.0, period=1.2, on=0.6, no_popup=False, halts=12, seed=0)
    res = soakprobe.run(args)
    assert res["popup"] is None and res["halts_per_lap"] == 12 and res["lap_s"] > 91.0
    assert 30 <= res["scans_with_obstacle"] <= 40  # 3.5 s of simulated time at 10 Hz, whatever the host clock
    rows = res["per_window"]
    assert [r["trajectory"] for r in rows] == [40, 80, 120]
    assert all(r["err_max_m"] < 0.05 for r in rows), rows


def test_an_obstacle_in_the_corridor_does_not_pull_a_revisit_along_it() -> None:
    # At 32-34.5 s the rover halts in the east corridor in front of a box the archived keyframes never
    # saw; matched against them, the scan slid 0.25 m and then 0.6 m along the corridor (err 0.85 m
    # until the lap closed) until a large revisit correction had to explain the scan better.
    args = argparse.Namespace(seconds=36.0, window=36.0, period=1.2, on=0.6, no_popup=False, halts=12, seed=0)
    res = soakprobe.run(args)
    assert res["per_window"][-1]["err_max_m"] < 0.1, res["per_window"]
    assert res["odometry_counters"].get("revisit_refused", 0) >= 1


def test_short_run_with_slam_reports_the_graph_and_its_node_memory() -> None:
    args = argparse.Namespace(seconds=12.0, window=4.0, period=1.2, on=0.6, no_popup=True, seed=0, slam="on")
    res = soakprobe.run(args)
    rows = res["per_window"]
    nodes = [r["slam_nodes"] for r in rows]
    assert nodes == sorted(nodes) and nodes[-1] > nodes[0] > 0
    # the first lap has no earlier visit to cover a node: every node keeps its scan
    assert [r["slam_kept"] for r in rows] == nodes and rows[-1]["slam_mb"] > 0
    assert all(r["slam_err_max_m"] < 0.05 for r in rows), rows  # no loop yet: the graph is the odometry
    assert res["slam"]["memory"]["kept_nodes"] == nodes[-1]
    assert any(c["figure"].startswith("slam_kept") for c in soakprobe.checks(res))
