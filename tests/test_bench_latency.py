"""scout bench latency: the pop-up obstacle world, and a short live run of the rover rig (the twins in
their own process, the real drivers here) that must time chain events and loop stalls. Timing figures
are printed, never asserted (benchmarks report numbers; tests check that they are measured)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from runtime.bench import _common as common
from runtime.bench import latency
from runtime.emulators.livox.geometry import IMU_PERIOD_NS, PACKET_PERIOD_NS
from runtime.emulators.livox.state import EmulatorOptions
from runtime.tasks.viz import TOPICS
from tests.conftest import run_async


def test_ray_segment_distances() -> None:
    seg = np.array([1.0, -1.0, 1.0, 1.0])  # a wall at x = 1 from y = -1 to 1
    a = np.array([0.0, math.pi / 4, -math.pi / 4, math.pi / 2, math.pi, 0.9])
    r = common.ray_segment((0.0, 0.0), a, seg)
    assert r[0] == 1.0
    assert np.allclose(r[1:3], math.sqrt(2.0))
    assert np.isinf(r[3]) and np.isinf(r[4])  # parallel, behind
    assert np.isinf(r[5])  # passes beyond the end (tan 0.9 > 1)
    assert np.isinf(common.ray_segment((0.0, 0.0), a[:1], seg, max_range=0.5))[0]


def test_popup_panel_is_in_front_of_the_rover_only_while_on() -> None:
    from runtime.sim.world import World

    base = World.from_dict({"box": [{"center": [10.0, 0.0], "size": [0.2, 8.0], "height": 1.0}]})
    pose = [2.0, 1.0, math.pi / 2]  # facing +y
    w = common.PopupWorld(base, lambda: tuple(pose), distance=0.55, width=0.6, period=1.0, on=0.5, t0=100.0)
    ahead = np.array([math.pi / 2])
    assert w.active(100.2) and not w.active(100.7) and w.active(101.1)
    assert w.appearances == 2
    w.t0 = -1e9  # a schedule that is "on" whenever the test runs
    w.period, w.on = 1e12, 1e12
    r = w.raycast((2.0, 1.0), ahead, 40.0, z=0.3)
    assert abs(r[0] - 0.55) < 1e-9
    sideways = w.raycast((2.0, 1.0), np.array([0.0]), 40.0, z=0.3)  # towards the box at x = 9.9
    assert abs(sideways[0] - 7.9) < 1e-9
    assert w.segments is base.segments  # the Mid-360 twin casts against the plain building


def test_rig_configs_are_valid(tmp_path: Path) -> None:
    cfg = common.rover_rig_config(tmp_path, mid360=True)
    assert {n: d.type_name for n, d in cfg.enabled_devices().items()} == {
        "lidar": "lakibeam-emulator", "motor": "arduino-emulator", "mid360": "livox-emulator"}
    ep = {"arduino": "/tmp/x", "lakibeam": {"ip": "127.9.0.2", "dest_port": 4000}, "livox": {"ip": "127.9.0.3"}}
    cfg = common.rover_real_config(tmp_path, ep)
    assert {n: d.type_name for n, d in cfg.enabled_devices().items()} == {
        "lidar": "lakibeam", "motor": "arduino", "mid360": "livox"}
    assert cfg.obstacles.sources == ["lidar"]
    assert cfg.control.socket == str(tmp_path / "scout-bench.sock")


def test_short_live_run_times_the_chain(tmp_path: Path) -> None:
    args = argparse.Namespace(seconds=4.0, warmup=1.0, period=1.0, on=0.5, no_mid360=False, no_mapping=False,
                              loop="auto", twins="process")
    res = run_async(latency.measure(tmp_path, args))
    print("latency bench (short):", res["latency_ms"], res["loop_stall_ms"], res["loop_stall_excluding_cpu_wait_ms"])
    assert res["exit_code"] == 0
    chain = res["latency_ms"]["chain"]
    assert chain["n"] >= 2 and chain["p99"] is not None and chain["p99"] > 0
    assert res["latency_ms"]["chain_to_stop"]["n"] >= 1  # the pop-up panel made the rover stop
    assert res["loop_stall_ms"]["n"] >= 50
    assert res["latency_verdict"] in ("pass", "FAIL") and res["stall_verdict"] in ("pass", "FAIL")
    devs = res["in_service"]["devices"]
    assert {n: d["state"] for n, d in devs.items()} == {"lidar": "connected", "motor": "connected", "mid360": "connected"}
    tw = res["twins_counters"]
    # The Mid-360 twin ran at full rate alongside, in sensor time: its IMU stream (200 Hz, never held
    # back) is the twin's clock, and every point packet due by then was sent, skipped behind (counted)
    # or still in its bounded backlog at the stop (max_backlog, plus a 0.5 s margin for the points switched
    # on after the IMU). How many it managed to send in time is the machine's speed (on a CPU-starved
    # twin 7561-8073 with its steps made 5x slower, ~10 700 idle), which the benchmark reports, not this test.
    mid = tw["livox"]
    due_s = mid["imu_packets"] * IMU_PERIOD_NS * 1e-9 - EmulatorOptions().max_backlog - 0.5
    print("Mid-360 twin:", {k: mid[k] for k in ("point_packets", "backlog_skipped", "imu_packets")}, "due_s", due_s)
    assert due_s > 3.0 and mid["point_packets"] > 2000
    assert mid["point_packets"] + mid["backlog_skipped"] >= due_s / (PACKET_PERIOD_NS * 1e-9)
    assert tw["popup_appearances"] >= 4


def test_short_run_with_a_viewer_has_the_viewer_rows(tmp_path: Path) -> None:
    """--viewer reading: the bench opens its window only once the viewer (its own process) has received
    /scan and /drive (a condition it waits for, with a deadline), and reports the viewer's rows."""
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    args = argparse.Namespace(seconds=2.0, warmup=0.5, period=1.0, on=0.5, no_mid360=True, no_mapping=False,
                              loop="auto", twins="process", viewer="reading")
    res = run_async(latency.measure(tmp_path, args))
    v = res["viewer"]
    print("latency bench with a viewer (short):", res["latency_ms"]["chain"], res["loop_stall_ms"], v)
    assert res["exit_code"] == 0 and v["mode"] == "reading" and v["closed"] is None
    assert v["received_total"]["/scan"] >= 1 and v["received_total"]["/drive"] >= 1
    assert set(v["received_total"]) == set(TOPICS)  # subscribed to every advertised channel
    assert v["live_view"]["port"] > 0 and v["live_view"]["host"] == "127.0.0.1"
    rows = {c["figure"]: c for c in latency.checks(res)}
    assert rows["viewer (Foxglove client of the live view)"]["value"] == "reading"
    assert rows["messages received by the viewer (measured window)"]["verdict"] == common.INFO
    assert rows["loop stall p99"]["verdict"] in (common.PASS, common.FAIL)
    assert rows["last packet -> drive command on the pty, p99"]["budget"] == "<= 20 ms"


def test_viewer_without_the_extra_is_one_line(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setitem(sys.modules, "foxglove", None)
    args = argparse.Namespace(seconds=1.0, warmup=0.0, viewer="stalled")
    env = common.run_bench(latency, args)
    assert env["verdict"] == common.ERROR
    assert "\n" not in env["error"] and "pip install 'scout[foxglove]'" in env["error"]
